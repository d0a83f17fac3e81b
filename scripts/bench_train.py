#!/usr/bin/env python
"""Training throughput (images/s) of the geometry module: forward + backward + AdamW step.

Default: xception41 truncated at stride 16, 299 x 299 input, batch 64, bf16 autocast and
channels_last on a CUDA GPU. Without a GPU it runs on the CPU with a small batch and says so
(CPU numbers are not comparable with GPU numbers). The baseline, run in the same process on the
same device, is the plain fp32 / contiguous-memory step; the table gives the ratio.

Input tensors are synthetic (this measures the model, not the loader: see bench_loader.py).

Examples::

    python scripts/bench_train.py                          # GPU if present, else CPU batch 4
    python scripts/bench_train.py --compile --steps 50
    python scripts/bench_train.py --backbone resnet18 --input-size 128 --batch-size 32
"""

from __future__ import annotations

import argparse
import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


def bench(model, x, t, steps, warmup, amp_dtype, channels_last, device):
    import torch

    from train_geometry.train import grid_loss

    m = model.to(memory_format=torch.channels_last if channels_last else torch.contiguous_format)
    x = x.contiguous(memory_format=torch.channels_last if channels_last else torch.contiguous_format)
    opt = torch.optim.AdamW(m.parameters(), lr=1e-4)
    m.train()

    def step():
        with torch.autocast(device.type, dtype=amp_dtype, enabled=amp_dtype is not None):
            pred = m(x)
        loss = grid_loss(pred.float(), t, "l1", 0.5)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(m.parameters(), 1.0)
        opt.step()

    for _ in range(warmup):
        step()
    if device.type == "cuda":
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    for _ in range(steps):
        step()
    if device.type == "cuda":
        torch.cuda.synchronize()
    dt = time.perf_counter() - t0
    return x.shape[0] * steps / dt


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--backbone", default="xception41")
    ap.add_argument("--input-size", type=int, default=299)
    ap.add_argument("--grid", type=int, default=19)
    ap.add_argument("--batch-size", type=int, default=None, help="default 64 on GPU, 4 on CPU")
    ap.add_argument("--steps", type=int, default=None, help="default 30 on GPU, 3 on CPU")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--compile", action="store_true", help="also time torch.compile")
    ap.add_argument("--no-baseline", action="store_true")
    args = ap.parse_args(argv)

    import torch

    from train_geometry.model import create_geometry_model, resolve_device

    dev = resolve_device(args.device)
    gpu = dev.type == "cuda"
    bs = args.batch_size or (64 if gpu else 4)
    steps = args.steps or (30 if gpu else 3)
    warmup = 5 if gpu else 1
    if gpu:
        torch.backends.cudnn.benchmark = True
        torch.backends.cuda.matmul.allow_tf32 = True
        torch.backends.cudnn.allow_tf32 = True
        name = torch.cuda.get_device_name(dev)
    else:
        name = f"CPU ({torch.get_num_threads()} threads) -- NOT a GPU number"
    torch.manual_seed(0)
    model = create_geometry_model(args.backbone, grid=args.grid, input_size=args.input_size).to(dev)
    c = model.config
    x = torch.randn(bs, 3, c.input_size, c.input_size, device=dev)
    t = torch.rand(bs, c.grid, c.grid, device=dev) * 0.3
    amp = torch.bfloat16 if gpu and torch.cuda.is_bf16_supported() else None
    print(f"device: {name}")
    print(f"model: {c.backbone} level {c.feature_index} (stride {c.feature_reduction}, "
          f"{c.feature_channels} ch, {c.feature_size}x{c.feature_size}) -> {c.grid}x{c.grid}, "
          f"input {c.input_size}, batch {bs}, {steps} timed steps")
    rows = []
    if not args.no_baseline:
        rows.append(("baseline fp32, contiguous", bench(model, x, t, steps, warmup, None, False, dev)))
    rows.append((f"{'bf16' if amp else 'fp32'} + channels_last",
                 bench(model, x, t, steps, warmup, amp, True, dev)))
    if args.compile:
        cm = torch.compile(model)
        rows.append((f"{'bf16' if amp else 'fp32'} + channels_last + compile",
                     bench(cm, x, t, steps, warmup + 2, amp, True, dev)))
    base = rows[0][1]
    print(f"{'configuration':42s}{'images/s':>10s}{'ratio':>8s}")
    for label, ips in rows:
        print(f"{label:42s}{ips:10.1f}{ips / base:8.2f}")
    if gpu:
        print(f"peak memory: {torch.cuda.max_memory_allocated(dev) / 2**30:.1f} GiB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
