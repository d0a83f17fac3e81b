"""``thickgen preview``: a PNG contact sheet of samples (RGB, thickness, grid target)."""

from __future__ import annotations

import itertools
import os
from typing import List, Optional

HELP = "write a PNG contact sheet: RGB, thickness heatmap with colour bar, grid target"

EXAMPLES = """\
  thickgen preview data/solids --out preview.png
  thickgen preview data/sn --split val --num 12 --out val.png
"""


def add_arguments(p):
    p.add_argument("dir", help="shard folder (with _info.json)")
    p.add_argument("--out", required=True, help="PNG to write")
    p.add_argument("--split", default="train")
    p.add_argument("--num", type=int, default=8, help="samples to show (default 8)")
    p.add_argument("--skip", type=int, default=0, help="start after this many samples")


def contact_sheet(directory: str, out_png: str, split: str = "train", num: int = 8,
                  skip: int = 0, samples: Optional[List[dict]] = None) -> str:
    """Write a contact sheet of ``num`` samples (one row each) and return its path.

    Columns: the RGB view with its key; the thickness map (image-width units) with a colour
    bar; the grid target with its own colour bar and the foreground cells (> 1/32) outlined.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from shards.reader import iter_samples

    if samples is None:
        samples = list(itertools.islice(iter_samples(directory, split), skip, skip + num))
    if not samples:
        raise ValueError(f"{directory}: split {split!r} has no samples to preview")
    rows = len(samples)
    fig, axes = plt.subplots(rows, 3, figsize=(10.5, 3.2 * rows), squeeze=False)
    for r, s in enumerate(samples):
        meta = s.get("meta", {})
        a0, a1, a2 = axes[r]
        a0.imshow(s["rgb"])
        cam = meta.get("camera", {})
        key = s["__key__"]
        if len(key) > 40:  # long ShapeNet keys would run off the page: wrap them
            key = "\n".join(key[i:i + 40] for i in range(0, len(key), 40))
        a0.set_title(f"{key}\n{cam.get('projection', '')}", fontsize=8)
        t = s["thick"]
        im = a1.imshow(t, cmap="magma", vmin=0.0, vmax=max(float(t.max()), 1e-6))
        a1.set_title(f"thickness (image widths), max {t.max():.3f}", fontsize=8)
        fig.colorbar(im, ax=a1, fraction=0.046, pad=0.04)
        g = s["target"]
        im2 = a2.imshow(g, cmap="magma", vmin=0.0, vmax=max(float(g.max()), 1e-6),
                        interpolation="nearest")
        fg = g > 1.0 / 32
        if fg.any() and not fg.all():
            a2.contour(fg.astype(float), levels=[0.5], colors="cyan", linewidths=0.8)
        a2.set_title(f"{s['grid']}x{s['grid']} target ({int(fg.sum())} cells > 1/32)",
                     fontsize=8)
        fig.colorbar(im2, ax=a2, fraction=0.046, pad=0.04)
        for a in (a0, a1, a2):
            a.set_xticks([])
            a.set_yticks([])
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(out_png)), exist_ok=True)
    from shards.atomic import atomic_write

    try:
        with atomic_write(out_png) as f:
            fig.savefig(f, dpi=80, format=os.path.splitext(out_png)[1][1:] or "png")
    finally:
        plt.close(fig)
    return out_png


def run(args) -> int:
    if args.num < 1 or args.skip < 0:
        bad = f"--num must be a positive integer, got {args.num}" if args.num < 1 else \
            f"--skip must be >= 0, got {args.skip}"
        print(f"thickgen preview: error: {bad}")
        return 2
    try:
        path = contact_sheet(args.dir, args.out, args.split, args.num, args.skip)
    except ValueError as exc:
        print(f"thickgen preview: error: {exc}")
        return 2
    print(f"wrote {path}")
    return 0
