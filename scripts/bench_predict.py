"""Benchmark the predictor: images/s with and without 8-way TTA, model-only and end to end.

The baseline is the same model without TTA, run in the same process; ratios are printed
against it. The paper reports 13 images/s with 8-way TTA on a 2017 GPU; the target for this
project is >= 100 images/s with TTA on a current GPU (xception41, 299 px, grid 19).

Examples::

    python scripts/bench_predict.py                          # xception41 @ 299, auto device
    python scripts/bench_predict.py --device cpu --images 16 --batch-size 4
    python scripts/bench_predict.py --backbone resnet18 --input-size 224 --amp
    python scripts/bench_predict.py --checkpoint runs/geo/best.pt --json bench.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402


def photos(n: int, size: int, rng: np.random.Generator) -> list:
    """Photo-like test images: a shaded two-part object on white at a random place and scale."""
    out = []
    for _ in range(n):
        img = np.full((size, size, 3), 255, np.uint8)
        c = rng.uniform(0.35, 0.65, 2) * size
        ax = rng.uniform(0.12, 0.3, 2) * size
        col = tuple(int(v) for v in rng.integers(20, 220, 3))
        cv2.ellipse(img, (int(c[0]), int(c[1])), (int(ax[0]), int(ax[1])),
                    float(rng.uniform(0, 180)), 0, 360, col, -1)
        w = int(ax.min() * 0.6)
        cv2.rectangle(img, (int(c[0]) - w, int(c[1] - ax[1] * 1.2)), (int(c[0]) + w, int(c[1])),
                      tuple(255 - v for v in col), -1)
        out.append(img)
    return out


def sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_model(model, device, size, batch, tta, n_batches, amp):
    from train_geometry.tta import N_TRANSFORMS, tta_predict

    x = torch.randn(batch, 3, size, size, device=device)
    ks = range(N_TRANSFORMS) if tta else [0]

    def step():
        with torch.inference_mode():
            if amp:
                with torch.autocast("cuda", dtype=torch.bfloat16):
                    return tta_predict(model, x, "median", ks)
            return tta_predict(model, x, "median", ks)

    step()                                                  # warm-up (cudnn autotune)
    sync(device)
    t = time.perf_counter()
    for _ in range(n_batches):
        step()
    sync(device)
    return batch * n_batches / (time.perf_counter() - t)


def time_predictor(predictor, images, tta):
    predictor.tta = tta
    predictor.predict(images[:predictor.batch_size])        # warm-up
    sync(predictor.device)
    t = time.perf_counter()
    predictor.predict(images)
    sync(predictor.device)
    return len(images) / (time.perf_counter() - t)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", help="checkpoint to load (default: a fresh model)")
    ap.add_argument("--backbone", default="xception41")
    ap.add_argument("--input-size", type=int, default=299)
    ap.add_argument("--grid", type=int, default=19)
    ap.add_argument("--device", default="auto")
    ap.add_argument("--batch-size", type=int, default=None,
                    help="images per forward (each is 8 inputs with TTA); default 32 GPU, 4 CPU")
    ap.add_argument("--images", type=int, default=None,
                    help="images per measurement (default 512 GPU, 16 CPU)")
    ap.add_argument("--photo-size", type=int, default=480, help="side of the test photos, px")
    ap.add_argument("--amp", action="store_true", help="bfloat16 autocast (CUDA)")
    ap.add_argument("--json", help="also write the results here")
    args = ap.parse_args(argv)

    from train_geometry.model import create_geometry_model, resolve_device, save_checkpoint
    from train_geometry.predict import Predictor

    device = resolve_device(args.device)
    gpu = device.type == "cuda"
    batch = args.batch_size or (32 if gpu else 4)
    n_images = args.images or (512 if gpu else 16)
    if gpu:
        torch.backends.cudnn.benchmark = True
    with tempfile.TemporaryDirectory() as tmp:
        ckpt = args.checkpoint
        if ckpt is None:
            ckpt = os.path.join(tmp, "bench.pt")
            save_checkpoint(ckpt, create_geometry_model(args.backbone, grid=args.grid,
                                                        input_size=args.input_size))
        predictor = Predictor(ckpt, device=str(device), batch_size=batch, amp=args.amp)
        cfg = predictor.config
        name = (torch.cuda.get_device_name(device) if gpu
                else f"CPU ({torch.get_num_threads()} threads)")
        print(f"device: {name}; {cfg.backbone} @ {cfg.input_size} px -> {cfg.grid}x{cfg.grid}; "
              f"batch {batch} images; amp {predictor.amp}")
        n_batches = max(1, n_images // batch)
        res = {"device": name, "backbone": cfg.backbone, "input_size": cfg.input_size,
               "grid": cfg.grid, "batch_size": batch, "amp": predictor.amp}
        res["model_no_tta"] = time_model(predictor.model, device, cfg.input_size, batch, False,
                                         n_batches, predictor.amp)
        res["model_tta"] = time_model(predictor.model, device, cfg.input_size, batch, True,
                                      n_batches, predictor.amp)
        images = photos(n_batches * batch, args.photo_size, np.random.default_rng(0))
        res["predict_no_tta"] = time_predictor(predictor, images, False)
        res["predict_tta"] = time_predictor(predictor, images, True)
    base = res["model_no_tta"]
    print(f"{'measurement':<34}{'images/s':>10}{'vs baseline':>13}")
    for key, label in [("model_no_tta", "model, no TTA (baseline)"),
                       ("model_tta", "model, 8-way TTA"),
                       ("predict_no_tta", f"Predictor ({args.photo_size} px photos), no TTA"),
                       ("predict_tta", f"Predictor ({args.photo_size} px photos), TTA")]:
        print(f"{label:<34}{res[key]:>10.2f}{res[key] / base:>12.3f}x")
    print(f"paper (2017 GPU, TTA): 13 images/s; target with TTA on a GPU: >= 100 images/s "
          f"-> {res['predict_tta'] / 13:.1f}x the paper")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
