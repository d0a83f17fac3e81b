"""Evaluate a geometry checkpoint on a shard split, with two baselines in the same pass.

Metrics (all on the G x G grid, thickness in image-width units, foreground = cell > 1/32):

``mae``            mean |pred - target| over all cells of all samples
``fg_mae``         the same over cells whose *target* is foreground
``rmse``           root mean squared error over all cells
``iou``            foreground IoU pooled over all cells (pred > 1/32 vs target > 1/32)
``iou_mean``       per-sample foreground IoU, averaged (1 when both are empty)
``sum_rel_err``    mean over samples of |sum(pred) - sum(target)| / sum(target) (volume proxy;
                   samples with an empty target are skipped)
``sum_rel_bias``   the signed version (over- or under-estimation on average)
``max_err``        mean over samples of |max(pred) - max(target)|

Damaged data: a split whose shards cannot all be read (a corrupt or truncated tar, fewer
samples than the manifest lists, a sample that does not decode) is refused with a
``ValueError`` naming the shard and the reason, unless ``skip_bad=True``: then the readable
samples are scored and the result says how many the manifest lists (``manifest_samples``), how
many were lost (``skipped_samples``) and where (``skipped``).

Baselines: ``zeros`` (predict nothing) and ``silhouette``: the share of non-white pixels of each
cell times the training set's mean foreground thickness (``extra["train_fg_mean"]`` stored in
the checkpoint by ``train.fit``).

Beyond the pooled metrics, :mod:`train_geometry.metrics` reports per category, on hollow and
thin objects, the shares of empty predicted masks and the calibrated volume metric
(``categories``, ``hollow``, ``thin``, ``masks``, ``volume``).
"""

from __future__ import annotations

import json
import logging
import os
from typing import Any, Dict, List, Optional, Sequence, Union

import torch

from shards.atomic import atomic_write

from .data import FOREGROUND, LoaderConfig, make_eval_loader, normalize_images, split_info
from .metrics import EvalReport, GridMetrics, ModelAndBaselines, WorstCases
from .model import load_checkpoint, resolve_device
from .skips import describe
from .tta import check_reduce, tta_predict

__all__ = ["GridMetrics", "evaluate", "predict_batches", "save_worst_cases", "METRICS"]

log = logging.getLogger(__name__)

METRICS = ("mae", "fg_mae", "rmse", "iou", "iou_mean", "sum_rel_err", "sum_rel_bias", "max_err")

@torch.no_grad()
def predict_batches(model, batches, device, amp_dtype=None, channels_last=True,
                    tta: Optional[str] = None):
    """Yield ``(batch, pred)`` with ``pred`` (B, G, G) float32 on the CPU.

    ``tta``: ``None`` (one forward pass), or ``"median"`` / ``"mean"``: the paper's test-time
    augmentation, the 8 flips/rotations of each image reduced so
    (:func:`train_geometry.tta.tta_predict`, as :class:`train_geometry.predict.Predictor`
    does; 8 times the compute).
    """
    cfg = model.config
    for batch in batches:
        x = normalize_images(batch["image"], cfg.mean, cfg.std, device, channels_last)
        with torch.autocast(device_type=torch.device(device).type, dtype=amp_dtype,
                            enabled=amp_dtype is not None):
            pred = model(x) if tta is None else tta_predict(model, x, tta)
        yield batch, pred.float().cpu()


def evaluate(checkpoint: str, data_dir: Union[str, Sequence[str]], split: str = "val", *,
             batch_size: int = 32, num_workers: int = 2, device: str = "auto",
             fg_mean: Optional[float] = None, out_json: Optional[str] = None,
             worst_png: Optional[str] = None, worst_k: int = 8,
             max_samples: Optional[int] = None,
             categories: Optional[Sequence[str]] = None,
             skip_bad: bool = False, tta: Optional[str] = None) -> Dict[str, Any]:
    """Evaluate ``checkpoint`` on ``split`` of ``data_dir`` (see the module docstring).

    Parameters
    ----------
    data_dir : one shard folder or a sequence of them (every sample of each read once).
    categories : evaluate only the samples whose ``json["category"]`` is listed.
    fg_mean : override the silhouette baseline's foreground thickness (default: the checkpoint's
        ``extra["train_fg_mean"]``).
    out_json : write the result there (atomically). worst_png : write the ``worst_k`` samples
        with the largest model MAE (image, target, prediction) there, and those of each
        category beside it (``{stem}_{category}.png``, listed in ``categories``).
    max_samples : stop after this many samples (quick looks).
    skip_bad : score a damaged split's readable samples instead of refusing it (see the module
        docstring); the result then has ``skipped_samples`` and ``skipped``.
    tta : ``None`` (default: one forward pass per image) or ``"median"`` / ``"mean"``: score
        the reduction of the predictions on the 8 flips/rotations of each image (the paper's
        test time, :func:`predict_batches`); recorded as ``result["tta"]``. The baselines
        and the targets are not transformed.

    Returns
    -------
    dict with ``model``, ``baselines`` (``zeros``, ``silhouette``), each a metrics dict, plus
    ``checkpoint``, ``data``, ``split``, ``grid``, ``num_samples``, ``train_fg_mean``, and
    :meth:`train_geometry.metrics.EvalReport.result`'s ``masks``, ``volume``, ``categories``,
    ``hollow``, ``thin``.
    """
    _check_eval_args(worst_k, max_samples, batch_size, tta)
    if worst_k == 0:
        worst_png = None          # nothing to show
    model, config, fg_mean, dev, amp = _load_for_eval(checkpoint, device, fg_mean)
    lcfg = LoaderConfig(input_size=config.input_size, grid=config.grid, batch_size=batch_size,
                        num_workers=num_workers, augment=False, shuffle_buffer=0)
    dirs = [data_dir] if isinstance(data_dir, (str, os.PathLike)) else list(data_dir)
    if categories is not None:
        categories = sorted({str(c) for c in categories})
        if not categories:
            raise ValueError("categories: give at least one category (or None for all)")
    loader = make_eval_loader(dirs, split, lcfg, with_silhouette=True, categories=categories,
                              with_meta=True)
    metrics = ModelAndBaselines()
    report = EvalReport(worst_k if worst_png else 0)
    worst = WorstCases(worst_k if worst_png else 0)
    skips = _SkipTally(dirs, split, skip_bad)
    batches = predict_batches(model, skips.watch(loader), dev, amp,
                              channels_last=dev.type == "cuda", tta=tta)
    n = _score(batches, fg_mean, max_samples, metrics, report, worst)
    where = skips.data_dir
    if n == 0:
        which = f" of categories {categories}" if categories is not None else ""
        raise ValueError(f"{where}: split {split!r} has no samples{which}"
                         + (f" that could be read ({skips.lost} damaged)" if skips.lost else ""))
    result = {
        "checkpoint": os.path.abspath(checkpoint),
        "data": (os.path.abspath(dirs[0]) if len(dirs) == 1
                 else [os.path.abspath(d) for d in dirs]),
        "categories_filter": categories, "split": split, "grid": config.grid,
        "backbone": config.backbone, "input_size": config.input_size, "tta": tta,
        "num_samples": n, "foreground_threshold": FOREGROUND,
        "train_fg_mean": fg_mean,
        **metrics.result(),
        **report.result(),
        **skips.summary(),
    }
    _write_outputs(result, worst_png, worst.items, report, out_json)
    return result


def _check_eval_args(worst_k, max_samples, batch_size, tta) -> None:
    """Refuse :func:`evaluate`'s bad arguments with a clear error."""
    if int(worst_k) < 0:
        raise ValueError(f"worst_k must be >= 0, got {worst_k}")
    if max_samples is not None and int(max_samples) < 1:
        raise ValueError(f"max_samples must be >= 1, got {max_samples}")
    if int(batch_size) < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    check_reduce(tta, "tta", allow_none=True)


def _score(batches, fg_mean: float, max_samples: Optional[int], metrics, report,
           worst) -> int:
    """Feed (batch, prediction) pairs to the metrics, the report and the worst cases (the
    model, the zeros baseline and the silhouette baseline); returns the samples scored."""
    n = 0
    for batch, pred in batches:
        t = batch["target"]
        if max_samples is not None and n + len(t) > max_samples:
            keep = max_samples - n
            batch = {k: v[:keep] for k, v in batch.items()}
            pred, t = pred[:keep], t[:keep]
        sil = batch["silhouette"] * fg_mean
        per = metrics.update(pred, t, sil).tolist()
        report.update(batch, pred, sil, per)
        for i, e in enumerate(per):
            worst.push(e, lambda: (batch["key"][i], batch["image"][i].numpy(), t[i].numpy(),
                                   pred[i].numpy()))
        n += len(t)
        if max_samples is not None and n >= max_samples:
            break
    return n


def _load_for_eval(checkpoint: str, device: str, fg_mean: Optional[float]):
    """(model in eval mode on the device, its config, the silhouette thickness, device,
    autocast dtype or None)."""
    dev = resolve_device(device)
    model, config, extra = load_checkpoint(checkpoint, map_location=dev)
    if fg_mean is None:
        fg_mean = extra.get("train_fg_mean")
        if fg_mean is None:
            raise ValueError(f"{checkpoint}: no train_fg_mean stored; pass fg_mean=")
    model.to(dev).eval()
    if dev.type == "cuda":
        model.to(memory_format=torch.channels_last)
    amp = torch.bfloat16 if dev.type == "cuda" and torch.cuda.is_bf16_supported() else None
    return model, config, float(fg_mean), dev, amp


def _write_outputs(result: Dict[str, Any], worst_png: Optional[str], worst_items, report,
                   out_json: Optional[str]) -> None:
    """The worst-case sheets (overall and per category, paths added to ``result``) and the
    JSON (atomically)."""
    if worst_png:
        save_worst_cases(worst_png, worst_items)
        result["worst_png"] = os.path.abspath(worst_png)
        stem = os.path.splitext(worst_png)[0]
        for cat, items in report.worst_cases().items():
            path = f"{stem}_{_sanitize(cat)}.png"
            save_worst_cases(path, items)
            result["categories"][cat]["worst_png"] = os.path.abspath(path)
    if out_json:
        d = os.path.dirname(os.path.abspath(out_json))
        os.makedirs(d, exist_ok=True)
        with atomic_write(out_json, "w") as f:
            json.dump(result, f, indent=2, sort_keys=True)
            f.write("\n")


def _sanitize(name: str) -> str:
    from shards.schema import sanitize

    try:
        return sanitize(name)
    except ValueError:
        return "unnamed"


class _SkipTally:
    """The damaged samples an evaluation meets: refuses at the first unless ``skip_bad``."""

    def __init__(self, dirs: Sequence[str], split: str, skip_bad: bool):
        self.data_dir = ", ".join(os.fspath(d) for d in dirs)
        self.split, self.skip_bad = split, bool(skip_bad)
        self.listed = int(sum(split_info(d, split).num_samples for d in dirs))
        self.records: List[Dict[str, Any]] = []
        self.lost = 0

    def watch(self, batches):
        """Pass the batches with samples through, taking their ``skipped`` records."""
        for batch in batches:
            for r in batch.get("skipped", ()):
                self.lost += 1 if r.get("lost") is None else int(r["lost"])
                self.records.append(r)
                if not self.skip_bad:
                    raise ValueError(
                        f"{describe(r)}: split {self.split!r} of {self.data_dir} is damaged "
                        f"(the manifest lists {self.listed} samples); refusing to score part "
                        "of it: pass --skip-bad (skip_bad=True) to score the readable samples "
                        "and report the count, or regenerate the shard")
                log.warning("skipped damaged data: %s", describe(r))
            if batch["key"]:
                yield batch

    def summary(self) -> Dict[str, Any]:
        out: Dict[str, Any] = {"manifest_samples": self.listed}
        if self.skip_bad:
            out.update(skipped_samples=self.lost, skipped=list(self.records))
        return out


def save_worst_cases(path: str, worst) -> str:
    """PNG with one row per case: image, target grid, predicted grid (shared colour scale).

    ``worst``: list of ``(mae, key, image (S, S, 3) uint8, target (G, G), pred (G, G))``.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    rows = max(1, len(worst))
    fig, axes = plt.subplots(rows, 3, figsize=(7.5, 2.5 * rows), squeeze=False)
    for r, (e, key, img, t, p) in enumerate(worst):
        vmax = float(max(t.max(), p.max(), 1e-6))
        axes[r, 0].imshow(img)
        axes[r, 0].set_title(key, fontsize=7)
        axes[r, 1].imshow(t, vmin=0, vmax=vmax, cmap="viridis")
        axes[r, 1].set_title(f"target (max {t.max():.3f})", fontsize=7)
        im = axes[r, 2].imshow(p, vmin=0, vmax=vmax, cmap="viridis")
        axes[r, 2].set_title(f"prediction (MAE {e:.4f})", fontsize=7)
        fig.colorbar(im, ax=axes[r, 2], fraction=0.046)
    for ax in axes.ravel():
        ax.set_xticks([])
        ax.set_yticks([])
    fig.tight_layout()
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    with atomic_write(path) as f:
        fig.savefig(f, dpi=80, format="png")
    plt.close(fig)
    return path
