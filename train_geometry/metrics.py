"""What ``train-geometry eval`` reports beyond the pooled grid metrics: groups and volumes.

Groups
------
Every view belongs to its **category** (``json["category"]``; ``"unknown"`` without one) and
possibly to **hollow** (the object is hollow, :func:`shards.objects.read_object`) and
**thin** (the view's true maximum thickness, at full resolution, is below 1/32 image widths:
its true grid mask is empty). Each group gets the grid metrics of :class:`GridMetrics` (the
pooled metrics, defined in :mod:`train_geometry.evaluate`) for the model and both baselines,
the mask shares below, and the volume metric on the views that have one.

Masks
-----
A grid mask is *empty* when no cell exceeds 1/32. ``empty_pred_share``: share of the views
whose true mask is not empty where the prediction is empty; ``false_fg_share``: share of the
views whose true mask is empty where the prediction is not.

Volume
------
For views whose JSON records the object's extents ``L, W, H`` (``object.extents_world``) and
volume ``V`` (``object.volume_world``, world units), each estimator gives
``V_hat = o1(mask) * L * W * H`` with ``o1`` the occupied share of the mask's box
(:func:`train_geometry.features.geometric_features`): ``model`` (the predicted mask),
``true`` (the true grid mask), ``silhouette`` (the silhouette baseline's mask) and ``lwh``
(``o1 = 1``: the box alone). ``o1 * L * W * H`` is a volume in units of the box, so each
estimator is **calibrated** by one global log-scale factor fitted on the evaluated views:
``c = median(ln V - ln V_hat)``, the factor that minimises the metric itself,
``err = mean |ln V_hat + c - ln V|`` (reported per estimator with its ``log_scale`` c).
Groups use the factors of the whole evaluated set. ``gap_closed = (err_lwh - err_model) /
(err_lwh - err_true)``: the share of the gap between the box and the true mask that the
predicted masks close (None when the true mask does not beat the box).

The views compared are those with a volume and extents whose true *and* predicted masks are
not empty (an empty mask has no box and no volume estimate). The others are counted under
``excluded``: ``no_volume`` (no volume or extents recorded), ``empty_true`` (the true mask is
empty: thin views), ``empty_model`` (a true mask but an empty prediction; these also make
``empty_pred_share``). The silhouette estimator is scored on the
subset where its mask is not empty too (``silhouette_views``).
"""

from __future__ import annotations

import math
from typing import Any, Dict, List, Optional, Sequence

import numpy as np
import torch

from shards.objects import read_object

from .data import FOREGROUND
from .features import geometric_features

__all__ = ["ESTIMATORS", "GridMetrics", "ModelAndBaselines", "EvalReport", "WorstCases",
           "occupancy", "volume_errors"]

#: Volume estimators, in report order.
ESTIMATORS = ("model", "true", "silhouette", "lwh")

# accumulator slots (sums; summed across DDP ranks with one all_reduce)
_SLOTS = ("cells", "abs", "sq", "fg_cells", "fg_abs", "inter", "union", "samples",
          "iou_sum", "rel_n", "rel_abs", "rel_signed", "max_abs")


class GridMetrics:
    """Streaming grid metrics (defined in :mod:`train_geometry.evaluate`'s docstring); ``state``
    is a float64 vector that can be summed across processes (``torch.distributed.all_reduce``)
    before :meth:`result`."""

    def __init__(self, threshold: float = FOREGROUND):
        self.threshold = float(threshold)
        self.state = torch.zeros(len(_SLOTS), dtype=torch.float64)

    def update(self, pred, target) -> torch.Tensor:
        """Add a batch; ``pred``, ``target`` (B, G, G). Returns per-sample MAE (B,)."""
        p = torch.as_tensor(pred).detach().double().cpu()
        t = torch.as_tensor(target).detach().double().cpu()
        if p.shape != t.shape or p.ndim != 3:
            raise ValueError(f"pred and target must both be (B, G, G), got {tuple(p.shape)} "
                             f"and {tuple(t.shape)}")
        err = (p - t).abs()
        pf, tf = p > self.threshold, t > self.threshold
        inter = (pf & tf).sum(dim=(1, 2)).double()
        union = (pf | tf).sum(dim=(1, 2)).double()
        ps, ts = p.sum(dim=(1, 2)), t.sum(dim=(1, 2))
        ok = ts > 0
        rel = torch.where(ok, (ps - ts) / ts.clamp_min(1e-12), torch.zeros_like(ts))
        iou = torch.where(union > 0, inter / union.clamp_min(1), torch.ones_like(union))
        add = torch.stack([
            torch.tensor(float(err.numel())), err.sum(), (err ** 2).sum(),
            tf.sum().double(), err[tf].sum(), inter.sum(), union.sum(),
            torch.tensor(float(p.shape[0])), iou.sum(), ok.sum().double(), rel.abs()[ok].sum(),
            rel[ok].sum(),
            (p.amax(dim=(1, 2)) - t.amax(dim=(1, 2))).abs().sum(),
        ]).double()
        self.state += add
        return err.mean(dim=(1, 2))

    def result(self) -> Dict[str, float]:
        s = dict(zip(_SLOTS, self.state.tolist()))
        div = lambda a, b: float(a / b) if b > 0 else float("nan")  # noqa: E731
        return {
            "mae": div(s["abs"], s["cells"]),
            "fg_mae": div(s["fg_abs"], s["fg_cells"]),
            "rmse": float(np.sqrt(div(s["sq"], s["cells"]))),
            "iou": div(s["inter"], s["union"]),
            "iou_mean": div(s["iou_sum"], s["samples"]),
            "sum_rel_err": div(s["rel_abs"], s["rel_n"]),
            "sum_rel_bias": div(s["rel_signed"], s["rel_n"]),
            "max_err": div(s["max_abs"], s["samples"]),
            "samples": int(s["samples"]),
        }


class ModelAndBaselines:
    """The :class:`GridMetrics` of one set of views for the model and the two baselines:
    ``zeros`` (predict nothing) and ``silhouette`` (see :mod:`train_geometry.evaluate`)."""

    def __init__(self):
        self.metrics = {k: GridMetrics() for k in ("model", "zeros", "silhouette")}

    def update(self, pred, target, silhouette) -> torch.Tensor:
        """Add a batch: (B, G, G) ``pred``, ``target`` and the silhouette baseline's grids;
        returns the model's per-sample MAE (B,)."""
        per = self.metrics["model"].update(pred, target)
        self.metrics["zeros"].update(torch.zeros_like(target), target)
        self.metrics["silhouette"].update(silhouette, target)
        return per

    def result(self) -> Dict[str, Any]:
        """``{"model": metrics, "baselines": {"zeros": metrics, "silhouette": metrics}}``."""
        m = self.metrics
        return {"model": m["model"].result(),
                "baselines": {"zeros": m["zeros"].result(),
                              "silhouette": m["silhouette"].result()}}


def occupancy(mask: np.ndarray) -> float:
    """o1 of a (G, G) thickness grid (0 for an empty mask)."""
    return float(geometric_features(mask)["o1"])


def volume_errors(log_est: np.ndarray, log_true: np.ndarray,
                  offsets: Optional[np.ndarray] = None):
    """Calibrated absolute log errors.

    Parameters
    ----------
    log_est : (n, k) float, ``ln V_hat`` of k estimators; log_true : (n,) float, ``ln V``.
    offsets : (k,) float, the calibration ``c``; default ``median(ln V - ln V_hat)`` per column.

    Returns
    -------
    errors : (n, k) float ``|ln V_hat + c - ln V|``; offsets : (k,) float.
    """
    r = np.asarray(log_true, dtype=np.float64)[:, None] - np.asarray(log_est, dtype=np.float64)
    if offsets is None:
        offsets = np.median(r, axis=0) if len(r) else np.zeros(r.shape[1])
    return np.abs(r - offsets[None, :]), np.asarray(offsets, dtype=np.float64)


class WorstCases:
    """The ``k`` views with the largest model MAE: ``items`` of ``(mae, key, image, target,
    pred)``, largest first (what :func:`train_geometry.evaluate.save_worst_cases` draws)."""

    def __init__(self, k: int):
        self.k, self.items = int(k), []

    def push(self, e: float, make):
        """Offer a view with MAE ``e``; ``make()`` returns its ``(key, image, target, pred)``
        and is only called when the view is kept."""
        if self.k > 0 and (len(self.items) < self.k or e > self.items[-1][0]):
            self.items.append((e, *make()))
            self.items.sort(key=lambda w: -w[0])
            del self.items[self.k:]


class EvalReport:
    """Per-view records and per-group grid metrics of one evaluation pass.

    Parameters
    ----------
    worst_k : views kept per category for the contact sheets (0 = none).
    """

    def __init__(self, worst_k: int = 0):
        self.worst_k = int(worst_k)
        self.groups: Dict[str, ModelAndBaselines] = {}
        self.rows: List[Dict[str, Any]] = []
        self.worst: Dict[str, WorstCases] = {}

    def _group(self, name: str) -> ModelAndBaselines:
        if name not in self.groups:
            self.groups[name] = ModelAndBaselines()
        return self.groups[name]

    def update(self, batch: Dict[str, Any], pred: torch.Tensor, silhouette: torch.Tensor,
               per_sample_mae: Sequence[float]):
        """Add one batch: ``batch`` from an eval loader with ``with_meta``, ``pred`` and
        ``silhouette`` (B, G, G) (the silhouette baseline's prediction)."""
        t = batch["target"]
        metas = batch.get("meta") or [{}] * len(t)
        tmax = batch.get("thick_max")
        members: Dict[str, List[int]] = {}
        for i in range(len(t)):
            obj = read_object(metas[i])
            cat = obj["category"] or "unknown"
            ti, pi, si = t[i].numpy(), pred[i].numpy(), silhouette[i].numpy()
            true_max = float(tmax[i]) if tmax is not None else float(ti.max())
            row = {"key": batch["key"][i], "category": cat, "hollow": obj["hollow"],
                   "thin": true_max < FOREGROUND, "volume": obj["volume"],
                   "box": float(np.prod(obj["extents"])) if obj["extents"] else None,
                   "empty": {"true": not (ti > FOREGROUND).any(),
                             "model": not (pi > FOREGROUND).any(),
                             "silhouette": not (si > FOREGROUND).any()}}
            if row["volume"] and row["box"]:
                row["o1"] = {"model": occupancy(pi), "true": occupancy(ti),
                             "silhouette": occupancy(si), "lwh": 1.0}
            self.rows.append(row)
            names = [f"category:{cat}"]
            if row["hollow"]:
                names.append("hollow")
            if row["thin"]:
                names.append("thin")
            for n in names:
                members.setdefault(n, []).append(i)
            if self.worst_k:
                img = batch["image"][i]
                self.worst.setdefault(cat, WorstCases(self.worst_k)).push(
                    float(per_sample_mae[i]),
                    lambda: (batch["key"][i], img.numpy(), ti, pi))
        for name, idx in members.items():
            ix = torch.as_tensor(idx)
            self._group(name).update(pred[ix], t[ix], silhouette[ix])

    # ------------------------------------------------------------------ results

    def _masks(self, rows) -> Dict[str, Any]:
        full = [r for r in rows if not r["empty"]["true"]]
        empty = [r for r in rows if r["empty"]["true"]]
        share = lambda sel, est, want: (  # noqa: E731
            float(np.mean([r["empty"][est] == want for r in sel])) if sel else None)
        return {"nonempty_true": len(full), "empty_true": len(empty),
                **{est: {"empty_pred_share": share(full, est, True),
                         "false_fg_share": share(empty, est, False)}
                   for est in ("model", "silhouette")}}

    def _volume_rows(self):
        with_v = [r for r in self.rows if "o1" in r]
        keep = [r for r in with_v if r["o1"]["true"] > 0 and r["o1"]["model"] > 0]
        excluded = {"empty_true": sum(r["o1"]["true"] <= 0 for r in with_v),
                    "empty_model": sum(r["o1"]["true"] > 0 >= r["o1"]["model"]
                                       for r in with_v),
                    "no_volume": len(self.rows) - len(with_v)}
        return keep, excluded

    def _volume(self, rows, offsets) -> Optional[Dict[str, Any]]:
        if not rows:
            return None
        logv = np.log([r["volume"] for r in rows])
        est = np.log([[r["o1"][e] * r["box"] if r["o1"][e] > 0 else math.nan
                       for e in ESTIMATORS] for r in rows])
        err, _ = volume_errors(np.nan_to_num(est, nan=0.0), logv, offsets)
        sil_ok = np.isfinite(est[:, ESTIMATORS.index("silhouette")])
        mean = {}
        for j, e in enumerate(ESTIMATORS):
            col = err[sil_ok, j] if e == "silhouette" else err[:, j]
            mean[e] = float(col.mean()) if len(col) else None
        gap = mean["lwh"] - mean["true"]
        return {"views": len(rows), "silhouette_views": int(sil_ok.sum()), "error": mean,
                "gap_closed": (mean["lwh"] - mean["model"]) / gap if gap > 1e-12 else None}

    def _offsets(self, rows) -> np.ndarray:
        logv = np.log([r["volume"] for r in rows])
        est = np.log([[max(r["o1"][e], 1e-300) * r["box"] for e in ESTIMATORS] for r in rows])
        off = volume_errors(est, logv)[1]  # the default calibration
        j = ESTIMATORS.index("silhouette")
        ok = [r["o1"]["silhouette"] > 0 for r in rows]
        if any(ok):
            off[j] = float(np.median((logv[:, None] - est)[ok, j]))
        return off

    def _summary(self, name: str, rows, keep_ids, offsets) -> Dict[str, Any]:
        return {"num_samples": len(rows), **self.groups[name].result(),
                "masks": self._masks(rows),
                "volume": (self._volume([r for r in rows if id(r) in keep_ids], offsets)
                           if offsets is not None else None)}

    def result(self) -> Dict[str, Any]:
        """``masks``, ``volume`` (None without volumes), ``categories`` (name -> group),
        ``hollow`` and ``thin`` (groups, None when no view belongs): see the module docstring.
        A group holds ``num_samples``, ``model`` and ``baselines`` (grid metrics), ``masks``
        and ``volume``."""
        keep, excluded = self._volume_rows()
        offsets = self._offsets(keep) if keep else None
        ids = {id(r) for r in keep}
        out: Dict[str, Any] = {"masks": self._masks(self.rows)}
        if keep:
            vol = self._volume(keep, offsets)
            vol["log_scale"] = {e: float(c) for e, c in zip(ESTIMATORS, offsets)}
            vol["excluded"] = excluded
            vol["calibration"] = "median(ln V - ln V_hat) per estimator, fitted on these views"
            out["volume"] = vol
        else:
            out["volume"] = None
        cats = sorted({r["category"] for r in self.rows})
        out["categories"] = {c: self._summary(f"category:{c}",
                                              [r for r in self.rows if r["category"] == c],
                                              ids, offsets) for c in cats}
        for flag in ("hollow", "thin"):
            rows = [r for r in self.rows if r[flag]]
            out[flag] = self._summary(flag, rows, ids, offsets) if rows else None
        return out

    def worst_cases(self) -> Dict[str, list]:
        """Category -> worst views (``(mae, key, image, target, pred)``, largest MAE first)."""
        return {c: w.items for c, w in sorted(self.worst.items())}
