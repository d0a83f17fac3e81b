"""Which factor of o1 = S / (A * M) carries a model's volume error (docs/train.md).

``o1`` (:func:`train_geometry.features.geometric_features`) is the sum ``S`` of a mask's
foreground cells (> 1/32) over the area ``A`` of their minimum-area rectangle times the
maximum ``M``. For every view of a shard folder whose JSON records the object's volume and
extents (the views ``train-geometry eval``'s volume metric scores, with a foreground cell in
both the predicted and the true mask), this script takes ``S``, ``A``, ``M`` of the model's
prediction and of the true grid, builds o1 with each factor (or pair) taken from the model
and the rest from the truth, plus ``o1_fg`` (the prediction read on the true mask's
foreground cells, as ``train-geometry fit --sum-kind o1_fg`` does), and prints the calibrated
mean |ln V_hat / V| of ``o1 * L * W * H`` and the share of the L*W*H-to-true-mask gap each
closes (:func:`train_geometry.metrics.volume_errors`, the metric's own calibration), with
the median log ratios of the factors and how well ln o1 follows the truth.

Examples
--------
    python scripts/o1_factors.py --checkpoint heldout/abl/base/run/best.pt \
        --data heldout/shards/heldout --split test
    python scripts/o1_factors.py --checkpoint heldout/abl/base/run/best.pt \
        --data heldout/shards/solids --data heldout/shards/ycb --split val
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import torch  # noqa: E402

from shards.objects import read_object  # noqa: E402
from train_geometry.data import FOREGROUND, LoaderConfig, make_eval_loader  # noqa: E402
from train_geometry.evaluate import predict_batches  # noqa: E402
from train_geometry.features import geometric_features  # noqa: E402
from train_geometry.metrics import volume_errors  # noqa: E402
from train_geometry.model import load_checkpoint, resolve_device  # noqa: E402

#: o1 variants: name -> which of S, A, M come from the model (the rest from the truth)
VARIANTS = (("model", "SAM"), ("true", ""), ("model A", "A"), ("model M", "M"),
            ("model S", "S"), ("model S and M", "SM"))


def factors(pred: np.ndarray, target: np.ndarray):
    """``(S, A, M)`` of ``pred`` and of ``target`` ((G, G) thickness grids; S and M in image
    widths, A in cells^2; :func:`train_geometry.features.geometric_features`' ``mask_sum``,
    ``rect_area`` and ``depth``, which it counts in cells), and ``(S, M)`` of ``pred`` over
    ``target``'s foreground cells; None when either mask has no foreground cell."""
    g = target.shape[-1]
    out = []
    for m in (pred, target):
        f = geometric_features(m)
        if not f["nonzero"]:
            return None
        out.append((f["mask_sum"] / g, f["rect_area"], f["depth"] / g))
    tf = target > FOREGROUND
    return out[0], out[1], (float(pred[tf].sum()), float(pred[tf].max()))


def gap_table(log_v: np.ndarray, log_box: np.ndarray, model, true, on_true_fg):
    """Calibrated volume error and gap closed per variant (:data:`VARIANTS` plus ``o1_fg``
    and ``lwh``). ``model``, ``true``: (n, 3) arrays of S, A, M; ``on_true_fg``: (n, 2)
    S, M of the prediction over the true foreground. Returns ``{name: (err, gap_closed)}``."""
    est = {"lwh": np.zeros_like(log_v)}
    for name, from_model in VARIANTS:
        s, a, m = (model[:, j] if k in from_model else true[:, j] for j, k in enumerate("SAM"))
        est[name] = np.log(s / (a * m))
    est["o1_fg (model on the true fg)"] = np.log(on_true_fg[:, 0] / (true[:, 1]
                                                                     * on_true_fg[:, 1]))
    err = {k: float(volume_errors((e + log_box)[:, None], log_v)[0].mean())
           for k, e in est.items()}
    gap = err["lwh"] - err["true"]
    return {k: (v, (err["lwh"] - v) / gap if gap > 1e-12 else float("nan"))
            for k, v in err.items()}, est


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", required=True, help="train-geometry checkpoint (best.pt)")
    ap.add_argument("--data", action="append", required=True,
                    help="shard folder (repeat for several)")
    ap.add_argument("--split", default="test", help="split to read (default test)")
    ap.add_argument("--device", default="cpu", help="cpu (default), cuda, auto")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    dev = resolve_device(args.device)
    model, config, _ = load_checkpoint(args.checkpoint, map_location=dev)  # on dev, eval mode
    lcfg = LoaderConfig(input_size=config.input_size, grid=config.grid, batch_size=32,
                        num_workers=1, augment=False, shuffle_buffer=0)
    loader = make_eval_loader(args.data, args.split, lcfg, with_silhouette=False,
                              with_meta=True)
    rows = []
    with torch.no_grad():
        for batch, pred in predict_batches(model, loader, dev, channels_last=False):
            for i in range(len(pred)):
                obj = read_object(batch["meta"][i])
                if not (obj["volume"] and obj["extents"]):
                    continue
                f = factors(pred[i].numpy().astype(np.float64),
                            batch["target"][i].numpy().astype(np.float64))
                if f is not None:
                    rows.append((np.log(obj["volume"]), np.log(np.prod(obj["extents"])),
                                 *f[0], *f[1], *f[2]))
    if not rows:
        raise SystemExit(f"{args.data}: split {args.split!r} has no view with a volume and "
                         "a foreground cell in both masks")
    r = np.asarray(rows)
    table, est = gap_table(r[:, 0], r[:, 1], r[:, 2:5], r[:, 5:8], r[:, 8:10])
    print(f"{len(r)} views ({', '.join(args.data)}, split {args.split})")
    print(f"{'o1 from':34s} {'volume err':>10s} {'gap closed':>10s}")
    for k, (e, g) in table.items():
        print(f"{k:34s} {e:10.3f} {g:+10.3f}")
    lr = np.log(r[:, 2:5] / r[:, 5:8])
    print("median ln(model / true): S {:+.3f}  A {:+.3f}  M {:+.3f}".format(
        *np.median(lr, axis=0)))
    print("ln o1: correlation model-true {:.3f}, sd model {:.3f}, sd true {:.3f}".format(
        np.corrcoef(est["model"], est["true"])[0, 1], est["model"].std(), est["true"].std()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
