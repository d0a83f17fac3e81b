"""Benchmark pyrender RGB views: ms per view, renderer reuse vs a new renderer per view.

For a ~20k- and a 200k-face mesh at 224^2, 256^2 and 299^2 it times three ways of
rendering random views (random camera pose, random scene options):

* ``reuse``        one RGBRenderer, the same mesh every view (its GPU buffers are cached:
                   several views of one model, as in dataset generation);
* ``reuse+upload`` one RGBRenderer, a new Trimesh object (same data) every view: the
                   first view of a new model (mesh preparation -- normals, closedness
                   test -- and upload);
* ``new``          a new RGBRenderer (OpenGL context, shaders, upload) every view.

and prints a table plus the speed-up of ``reuse`` over ``new``, measured in the same
process.  Each view is the colour pass (4x MSAA) plus the single-sample depth pass.

Examples
--------
    python scripts/bench_render.py
    python scripts/bench_render.py --views 20 --sizes 224 299
    python scripts/bench_render.py --quick --json bench_render.json
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from render.gl import setup_headless_gl  # noqa: E402

PLATFORM = setup_headless_gl()

import trimesh  # noqa: E402

from render.camera import Camera, look_at  # noqa: E402
from render.rgb import RGBRenderer, sample_scene_options  # noqa: E402


def make_meshes():
    small = trimesh.creation.icosphere(5)  # 20,480 faces
    big = trimesh.creation.torus(0.7, 0.28, major_sections=500, minor_sections=200)  # 200,000
    rng = np.random.default_rng(0)
    for m in (small, big):  # bumpy, so that it is not a trivially smooth surface
        m.vertices += m.vertex_normals * rng.normal(scale=0.004, size=(len(m.vertices), 1))
    return {f"{len(small.faces) // 1000}k faces": small, f"{len(big.faces) // 1000}k faces": big}


def cameras(rng, size, n):
    out = []
    for _ in range(n):
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        out.append(Camera.perspective(size, size, np.radians(40), look_at(d * 3.0)))
    return out


def fresh_copy(mesh):
    """A new Trimesh object (same data), so the renderer's cache misses."""
    return trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)


def time_views(fn, cams, opts):
    times = []
    for cam, opt in zip(cams, opts):
        t = time.perf_counter()
        fn(cam, opt)
        times.append((time.perf_counter() - t) * 1000.0)
    return times


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        epilog="Examples:\n  python scripts/bench_render.py\n"
               "  python scripts/bench_render.py --views 20 --sizes 224 299\n"
               "  python scripts/bench_render.py --quick --json bench_render.json",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=int, nargs="+", default=[224, 256, 299],
                        help="square image sizes in pixels (default: 224 256 299)")
    parser.add_argument("--views", type=int, default=12,
                        help="timed views per (mesh, size, mode) for the reuse modes (default 12)")
    parser.add_argument("--new-views", type=int, default=4,
                        help="timed views with a new renderer each view (default 4)")
    parser.add_argument("--quick", action="store_true", help="4 views, 2 new-renderer views")
    parser.add_argument("--json", help="also write the results to this JSON file")
    args = parser.parse_args(argv)
    if args.quick:
        args.views, args.new_views = 4, 2

    meshes = make_meshes()
    rng = np.random.default_rng(1)
    print(f"platform: {PLATFORM.name} ({PLATFORM.renderer})")
    rows, results = [], []
    with RGBRenderer() as shared:
        # first render ever in this process: context creation + shader compilation
        t = time.perf_counter()
        shared.render(trimesh.creation.icosphere(2), cameras(rng, 64, 1)[0])
        first_ms = (time.perf_counter() - t) * 1000.0
        print(f"first render of the process (context + shaders): {first_ms:.0f} ms")
        for name, mesh in meshes.items():
            for size in args.sizes:
                cams = cameras(rng, size, args.views + 1)
                opts = [sample_scene_options(rng) for _ in cams]
                shared.render(mesh, cams[0], opts[0])  # warm: upload + this size

                def new_each(c, o):
                    with RGBRenderer() as r:
                        r.render(mesh, c, o)

                # interleaved, so that load from other processes affects all modes alike
                reuse, upload, new = [], [], []
                for i, (c, o) in enumerate(zip(cams[1:], opts[1:])):
                    reuse += time_views(lambda c, o: shared.render(mesh, c, o), [c], [o])
                    copy = fresh_copy(mesh)
                    upload += time_views(lambda c, o: shared.render(copy, c, o), [c], [o])
                    if i < args.new_views:
                        new += time_views(new_each, [c], [o])
                med = {k: statistics.median(v) for k, v in
                       (("reuse", reuse), ("reuse+upload", upload), ("new", new))}
                ratio = med["new"] / med["reuse"]
                rows.append((name, f"{size}x{size}", med["reuse"], med["reuse+upload"],
                             med["new"], ratio))
                results.append(dict(mesh=name, faces=len(mesh.faces), size=size,
                                    **{f"{k}_ms": v for k, v in med.items()},
                                    speedup_new_over_reuse=ratio))
    head = ("mesh", "image", "reuse ms", "reuse+upload ms", "new renderer ms",
            "speed-up (new / reuse)")
    print()
    print("| " + " | ".join(head) + " |")
    print("|" + "|".join("---" for _ in head) + "|")
    for name, size, a, b, c, r in rows:
        print(f"| {name} | {size} | {a:.1f} | {b:.1f} | {c:.1f} | {r:.1f}x |")
    ratios = [r[-1] for r in rows]
    print(f"\nreuse speed-up over a new renderer per view: median {statistics.median(ratios):.1f}x "
          f"(min {min(ratios):.1f}x, max {max(ratios):.1f}x); medians over views")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(dict(platform=PLATFORM.name, renderer=PLATFORM.renderer,
                           first_render_ms=first_ms, results=results), fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
