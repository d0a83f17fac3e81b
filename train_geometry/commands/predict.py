"""``train-geometry predict``: thickness grids and geometric features from photos."""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import sys

import numpy as np

from train_geometry.tta import REDUCTIONS

HELP = "predict the thickness grid (and geometric features) of objects in photos"

EXAMPLES = """\
  train-geometry predict --checkpoint runs/geo/best.pt mug.jpg
  train-geometry predict --checkpoint best.pt mug.jpg --dims 4.5 3.2 3.9 --overlay mug_overlay.png
  train-geometry predict --checkpoint best.pt photos/*.jpg --dims 4 3 2 --json > grids.json
  train-geometry predict --checkpoint best.pt a.png b.png --overlay overlays/   # one PNG each
  train-geometry predict --checkpoint best.pt a.png --no-tta --device cuda --fill 0.8
"""

log = logging.getLogger(__name__)


def add_arguments(parser) -> None:
    parser.add_argument("images", nargs="+", metavar="IMAGE", help="photos (any size)")
    parser.add_argument("--checkpoint", required=True, help="geometry-module checkpoint (.pt)")
    parser.add_argument("--dims", nargs=3, type=float, metavar=("L", "W", "H"),
                        help="object dimensions (any length unit; the authors used inches), "
                             "applied to every IMAGE; enables the features and the 35-vector")
    parser.add_argument("--json", action="store_true",
                        help="print one JSON document (a list, one object per image)")
    parser.add_argument("--overlay", metavar="PNG",
                        help="write the photo with the predicted thickness and the fitted "
                             "rectangle; a directory (or several IMAGEs) gives "
                             "DIR/<image-stem>_overlay.png")
    parser.add_argument("--device", default="auto", help="cpu, cuda, cuda:N or auto (default)")
    parser.add_argument("--no-tta", action="store_true",
                        help="disable the 8-way flip/rotation test-time augmentation")
    parser.add_argument("--reduce", choices=REDUCTIONS, default=REDUCTIONS[0],
                        help="how the 8 TTA predictions are combined (default median)")
    parser.add_argument("--batch-size", type=int, default=16, help="images per forward pass")
    parser.add_argument("--keep-background", action="store_true",
                        help="do not turn a uniform non-white background white before finding "
                             "the object (photos on white are never changed)")
    parser.add_argument("--max-pixels", type=int, default=None,
                        help="largest image (pixels) to open; default PIL's decompression-bomb "
                             "limit (about 179 M); bigger files are reported, not opened")
    parser.add_argument("--fill", type=float, default=None,
                        help="override the framing: share of the frame the object's bounding "
                             "square spans (default: from the checkpoint, else 0.775)")


def _overlay_paths(target: str, images) -> list:
    single_file = len(images) == 1 and target.lower().endswith(".png") and not os.path.isdir(target)
    if single_file:
        d = os.path.dirname(os.path.abspath(target))
        os.makedirs(d, exist_ok=True)
        return [target]
    os.makedirs(target, exist_ok=True)
    out, seen = [], {}
    for im in images:
        stem = os.path.splitext(os.path.basename(im))[0]
        n = seen.get(stem, 0)
        seen[stem] = n + 1
        name = f"{stem}_overlay.png" if n == 0 else f"{stem}_{n}_overlay.png"
        out.append(os.path.join(target, name))
    return out


def _write_png(path: str, rgb: np.ndarray) -> None:
    """Atomic PNG write."""
    from PIL import Image

    from shards.atomic import atomic_write

    with atomic_write(path) as f:
        Image.fromarray(rgb).save(f, format="PNG")


def _text(pred) -> str:
    lines = [f"{pred.source}: {pred.image_size[1]}x{pred.image_size[0]} px, "
             f"crop x0={pred.box[0]} y0={pred.box[1]} side={pred.box[2]}"
             + ("" if pred.found else " (no object found: whole image)"),
             f"  max thickness {float(pred.grid.max()):.4f} photo widths "
             f"({float(pred.grid_framed.max()):.4f} crop widths), "
             f"{int(pred.grid_mask.sum())} foreground cells of {pred.grid.size}"]
    if pred.features is not None:
        lines.append("  features (grid cells; angle in degrees; volumes in dims units):")
        for k, v in pred.features.items():
            lines.append(f"    {k:<11} {v:.6g}")
    return "\n".join(lines)


def run(args) -> int:
    if args.dims is not None and not all(np.isfinite(v) and v > 0 for v in args.dims):
        print(f"error: --dims: the object's L W H must be finite and > 0, got "
              f"{' '.join(f'{v:g}' for v in args.dims)}", file=sys.stderr)
        return 1
    if args.fill is not None and not 0 < args.fill <= 1:
        print(f"error: --fill must be in (0, 1], got {args.fill:g}", file=sys.stderr)
        return 1
    if args.batch_size < 1:
        print(f"error: --batch-size must be >= 1, got {args.batch_size}", file=sys.stderr)
        return 1
    if args.max_pixels is not None and args.max_pixels < 1:
        print(f"error: --max-pixels must be >= 1, got {args.max_pixels}", file=sys.stderr)
        return 1
    from PIL import Image

    limit = Image.MAX_IMAGE_PIXELS
    try:
        if args.max_pixels is not None:
            Image.MAX_IMAGE_PIXELS = max(1, args.max_pixels // 2)  # PIL refuses at twice it
        return _predict(args)
    finally:
        Image.MAX_IMAGE_PIXELS = limit


def _predict(args) -> int:
    from train_geometry.predict import Predictor, render_overlay

    try:
        predictor = Predictor(args.checkpoint, device=args.device, tta=not args.no_tta,
                              reduce=args.reduce, batch_size=args.batch_size)
        if args.fill is not None:
            predictor.framing = dataclasses.replace(predictor.framing, fill=args.fill)
        if args.keep_background:
            predictor.framing = dataclasses.replace(predictor.framing, background=False)
        results = predictor.predict(args.images, dims=args.dims, return_errors=True)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    failed = [r for r in results if isinstance(r, ValueError)]
    for exc in failed:          # each bad image on its own line; the others are predicted
        print(f"error: {exc}", file=sys.stderr)
    preds = [r for r in results if not isinstance(r, ValueError)]
    if args.overlay:
        from shards.atomic import DiskFullError

        for path, image, pred in zip(_overlay_paths(args.overlay, args.images), args.images,
                                     results):
            if isinstance(pred, ValueError):
                continue
            try:
                _write_png(path, render_overlay(image, pred))
            except DiskFullError as exc:
                print(f"error: {exc}", file=sys.stderr)
                return 1
            log.info("wrote %s", path)
    if args.json:
        json.dump([p.to_dict() for p in preds], sys.stdout)
        sys.stdout.write("\n")
    elif preds:
        print("\n".join(_text(p) for p in preds))
    if failed:
        print(f"error: {len(failed)} of {len(results)} images could not be predicted",
              file=sys.stderr)
        return 1
    return 0
