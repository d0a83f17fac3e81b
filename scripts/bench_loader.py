#!/usr/bin/env python
"""Loader throughput: decoded + jointly augmented samples per second on ONE core at 299 px.

Target: >= 250 samples/s per core (16 loader cores feed >= 4000 images/s).

Runs in one process, one thread, over real shards (``--data``) or over synthetic shards it
writes first (shaded, textured ellipsoids: 299 px PNG RGB, 152 px float16 thickness, grid 19),
and prints, for the same samples:

* ``read``      tar reading only (``shards.reader.iter_raw_samples``)
* ``baseline``  ``shards.schema.decode_sample`` (PIL decode of every field), no augmentation
* ``val``       train_geometry decode + resize + grid target (no augmentation)
* ``train``     train_geometry decode + joint augmentation (rotation, shift, zoom, mirror,
                colour) + grid target from the warped full-resolution thickness
* ``collate``   ``train`` plus batching into tensors (what a loader worker does)

with the ratio of each to the baseline and to the 250/s target.

Example::

    python scripts/bench_loader.py                       # synthetic shards
    python scripts/bench_loader.py --data demo/shards --split train --samples 2000
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402


def write_synthetic(root: str, n: int, rgb_size: int = 299, thick_size: int = 152,
                    grid: int = 19, per_shard: int = 200, seed: int = 0) -> str:
    import webdataset as wds

    from shards import manifest, schema
    from shards.grid import area_average

    rng = np.random.default_rng(seed)
    c = (np.arange(rgb_size) + 0.5) / rgb_size - 0.5
    u, v = np.meshgrid(c, c)
    ct = (np.arange(thick_size) + 0.5) / thick_size - 0.5
    ut, vt = np.meshgrid(ct, ct)
    entries = []
    for si in range((n + per_shard - 1) // per_shard):
        name = manifest.shard_name("train", si)
        path = os.path.join(root, name)
        count = min(per_shard, n - si * per_shard)
        with wds.TarWriter(path, mtime=946684800) as w:
            for j in range(count):
                a, b = rng.uniform(0.12, 0.35, 2)
                cx, cy = rng.uniform(-0.1, 0.1, 2)
                q = 1 - ((u - cx) / a) ** 2 - ((v - cy) / b) ** 2
                nz = np.sqrt(np.clip(q, 0, None))
                col = rng.uniform(0.2, 0.9, 3)
                tex = 0.85 + 0.15 * np.sin(40 * u + 25 * v + rng.uniform(0, 6))
                img = col * (0.3 + 0.7 * nz[..., None]) * tex[..., None]
                img = np.where((q > 0)[..., None], img, 1.0)
                img = img + rng.normal(0, 0.01, img.shape)  # sensor noise: realistic PNG sizes
                rgb = np.clip(img * 255 + 0.5, 0, 255).astype(np.uint8)
                qt = 1 - ((ut - cx) / a) ** 2 - ((vt - cy) / b) ** 2
                thick = (2 * np.sqrt(a * b) * np.sqrt(np.clip(qt, 0, None))).astype(np.float16)
                key = schema.make_key("ellipsoid", f"s{si}m{j}", j)
                w.write({"__key__": key, "rgb.png": schema.encode_png(rgb),
                         "thick.npy": schema.encode_npy(thick),
                         schema.grid_field(grid): schema.encode_npy(
                             area_average(thick.astype(np.float32), grid).astype(np.float32)),
                         "mask.png": schema.encode_png(((q > 0) * 255).astype(np.uint8)),
                         "json": schema.encode_json({"key": key})})
        entries.append({"split": "train", "name": name, "count": count, "sha256": "-",
                        "size": os.path.getsize(path)})
    manifest.write_manifest(root, manifest.build_manifest(entries))
    return root


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=None, help="shard folder (default: synthetic)")
    ap.add_argument("--split", default="train")
    ap.add_argument("--samples", type=int, default=600)
    ap.add_argument("--input-size", type=int, default=299)
    ap.add_argument("--grid", type=int, default=19)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--repeats", type=int, default=3, help="best of N passes per stage")
    args = ap.parse_args(argv)

    import cv2
    import torch

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    from shards import manifest, reader, schema
    from train_geometry import data as D

    tmp = None
    if args.data is None:
        tmp = tempfile.TemporaryDirectory(prefix="bench_loader_")
        t = time.perf_counter()
        args.data = write_synthetic(tmp.name, args.samples, grid=args.grid)
        print(f"wrote {args.samples} synthetic samples in {time.perf_counter() - t:.1f} s")
    urls = manifest.split_urls(args.data, args.split)

    def raw_samples():
        n = 0
        while True:
            for u in urls:
                for s in reader.iter_raw_samples(u):
                    yield s
                    n += 1
                    if n >= args.samples:
                        return

    raws = list(raw_samples())  # warm the page cache; timings below exclude disk
    n = len(raws)
    rgb_shape = schema.decode_sample(raws[0])["rgb"].shape
    aug = D.SampleTransform(args.input_size, args.grid, D.AugmentConfig())
    val = D.SampleTransform(args.input_size, args.grid, None)
    rng = np.random.default_rng(0)

    def run(name, fn):
        best = float("inf")
        for _ in range(args.repeats):  # best of N: the machine may be shared
            t = time.perf_counter()
            fn()
            best = min(best, time.perf_counter() - t)
        return name, n / best

    results = [
        run("read", lambda: sum(1 for _ in raw_samples())),
        run("baseline", lambda: [schema.decode_sample(s) for s in raws]),
        run("val", lambda: [val(s) for s in raws]),
        run("train", lambda: [aug(s, rng) for s in raws]),
        run("collate", lambda: [D.collate([aug(s, rng) for s in raws[i:i + args.batch_size]])
                                for i in range(0, n, args.batch_size)]),
    ]
    base = dict(results)["baseline"]
    print(f"{n} samples, rgb {rgb_shape}, thickness {schema.decode_npy(raws[0]['thick.npy']).shape}"
          f" -> input {args.input_size}, grid {args.grid}; one process, one thread, "
          f"best of {args.repeats}")
    print(f"{'stage':10s}{'samples/s/core':>16s}{'vs baseline':>13s}{'vs 250/s':>10s}")
    for name, r in results:
        print(f"{name:10s}{r:16.1f}{r / base:13.2f}{r / 250:10.2f}")
    ok = dict(results)["collate"] >= 250
    print(f"target >= 250 samples/s per core (augmented + collated): {'met' if ok else 'NOT met'}")
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
