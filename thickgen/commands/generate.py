"""``thickgen generate``: turn a mesh source into webdataset shards."""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import threading

HELP = "generate thickness + RGB training shards from a mesh source"

EXAMPLES = """\
  thickgen generate solids --out data/solids --num-samples 2000 --workers 4
  thickgen generate meshes:~/meshes --out data/mine --views-per-model 10 --rgb-size 256
  thickgen generate shapenet:/data/ShapeNetCore.v2 --out data/sn --views-per-model 10 \\
      --samples-per-shard 1000 --workers 16
  thickgen generate shapenet:/data/ShapeNetCore.v2 --out data/sn --split val --views-per-model 2
  thickgen generate solids --out data/s --num-samples 200 --dry-run
  thickgen generate --config gen.yaml --shard-range 0:50          # one SLURM array task
  thickgen generate solids --out data/s --backend dask --dask-scheduler tcp://head:8786
"""

log = logging.getLogger(__name__)

#: exit statuses: 1 the run wrote no samples (every model failed), 2 bad options or input,
#: 75 (EX_TEMPFAIL) a fault of the node (GL, import, memory, disk): rerun elsewhere
EXIT_NOTHING_WRITTEN = 1
EXIT_NODE_FAULT = 75


def _pair(text):
    try:
        a, b = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LO,HI, got {text!r}") from None
    return (a, b)


def _kv(text):
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    k, v = text.split("=", 1)
    try:
        v = json.loads(v)
    except ValueError:
        pass
    return k, v


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("source", nargs="?", default=None,
                   help="solids[:N] | meshes:PATH | shapenet:PATH | python:MODULE:FACTORY")
    p.add_argument("--out", help="output folder (shards, _info.json, config, failures.jsonl)")
    p.add_argument("--config", help="JSON/YAML file with GenerateConfig fields (flags override)")
    g = p.add_argument_group("what to generate")
    n = g.add_mutually_exclusive_group()
    n.add_argument("--num-samples", type=int, help="total samples (spread over the models)")
    n.add_argument("--views-per-model", type=int, help="views per model (default 10)")
    g.add_argument("--max-models", type=int, help="use only the first N models of the mix")
    g.add_argument("--split", help="output split name (default train); also selects the "
                   "source's split when its models carry splits")
    g.add_argument("--source-split", help="source split to draw from ('all' for every model)")
    g.add_argument("--source-option", type=_kv, action="append", default=[], metavar="KEY=VALUE",
                   help="source option (JSON value), e.g. n=500 or denylist=\"bad.txt\"")
    g.add_argument("--strict-materials", action="store_true",
                   help="fail a model whose MTL file is missing or whose material or texture "
                   "cannot be read (default: render its geometry with the default material, "
                   "log it and record it in the samples' JSON)")
    g.add_argument("--seed", type=int, help="run seed (default 0)")
    g.add_argument("--rgb-size", type=int, help="RGB side in pixels (default 256)")
    g.add_argument("--thickness-size", type=int,
                   help="thickness side, a multiple of --grid (default 152)")
    g.add_argument("--grid", type=int, help="target grid side (default 19)")
    g.add_argument("--image-format", choices=["png", "jpg"], help="RGB encoding (default png)")
    g.add_argument("--jpeg-quality", type=int)
    g.add_argument("--samples-per-shard", type=int, help="default 1000")
    g.add_argument("--model-timeout", type=float, dest="model_timeout_s",
                   help="seconds per model and shard before it is recorded as failed (0: none)")
    v = p.add_argument_group("views")
    v.add_argument("--view-distribution", choices=["sphere", "ranges"])
    v.add_argument("--azimuth", type=_pair, metavar="LO,HI", help="degrees (ranges mode)")
    v.add_argument("--elevation", type=_pair, metavar="LO,HI", help="degrees (ranges mode)")
    v.add_argument("--roll", type=_pair, metavar="LO,HI", help="in-plane roll, degrees")
    v.add_argument("--fov", type=_pair, metavar="LO,HI", help="vertical field of view, degrees")
    v.add_argument("--orthographic-prob", type=float, help="share of orthographic cameras")
    v.add_argument("--fill", type=_pair, metavar="LO,HI", help="frame fill fraction (<= 1)")
    r = p.add_argument_group("running")
    r.add_argument("--workers", type=int, default=None,
                   help="parallel workers (default: the CPUs this process may use, as "
                   "os.sched_getaffinity says; never more than the shards to build)")
    r.add_argument("--backend", default="loky",
                   help="joblib backend: loky (default), dask, multiprocessing, threading")
    r.add_argument("--dask-scheduler", help="address of a Dask scheduler (tcp://host:8786); "
                   "default with --backend dask: a LocalCluster with --workers processes")
    r.add_argument("--shard-range", help="A:B -- only shards A..B-1 of the plan (SLURM arrays)")
    r.add_argument("--check", choices=["checksum", "size", "exists"], default="checksum",
                   help="how existing shards are validated before being skipped")
    r.add_argument("--dry-run", action="store_true",
                   help="print the plan and estimates from a few measured samples")
    r.add_argument("--no-progress", action="store_true", help="no progress bar")


_VIEW_FLAGS = {"view_distribution": "distribution", "azimuth": "azimuth_range",
               "elevation": "elevation_range", "roll": "roll_range", "fov": "fov_range",
               "orthographic_prob": "orthographic_prob", "fill": "fill_range"}


def config_from_args(args):
    """Defaults < --config file < explicit flags."""
    from shards.cli import flat_names, load_config_file
    from thickgen.plan import GenerateConfig

    d = load_config_file(args.config) if args.config else {}
    view = dict(d.pop("view", {}) or {})
    for name in set(flat_names(GenerateConfig)) - {"view", "source_options"}:
        val = getattr(args, name, None)
        if val is not None:
            d[name] = val
    if args.source is not None:
        d["source"] = args.source
    if args.num_samples is not None:
        d.pop("views_per_model", None)
    if args.views_per_model is not None:
        d.pop("num_samples", None)
    if args.source_split == "all":
        d["source_split"] = None
    opts = dict(d.get("source_options") or {})
    opts.update(dict(args.source_option))
    if getattr(args, "strict_materials", False):
        opts["prepare"] = dict(opts.get("prepare") or {}, strict_materials=True)
    d["source_options"] = opts
    for flag, key in _VIEW_FLAGS.items():
        val = getattr(args, flag, None)
        if val is not None:
            view[key] = val
    if view:
        d["view"] = view  # checked (naming a wrong key) by GenerateConfig
    if "out" not in d:
        raise ValueError("--out is required (or 'out' in --config)")
    if "source" not in d:
        raise ValueError("a SOURCE is required (or 'source' in --config)")
    try:
        return GenerateConfig.from_dict(d)
    except ValueError as exc:
        if args.config:  # name the file as well as the key
            raise ValueError(f"{args.config}: {exc}") from None
        raise


def _size(n: float) -> str:
    for unit, f in (("TB", 1e12), ("GB", 1e9), ("MB", 1e6)):
        if n >= f:
            return f"{n / f:.2f} {unit}"
    return f"{n / 1e3:.1f} kB"


def run(args) -> int:
    from thickgen.generate import GenerateFault, GenerateInterrupted, dry_run, generate
    from shards.progress import format_duration

    try:
        if args.workers is not None and args.workers < 1:
            raise ValueError(f"--workers must be a positive integer, got {args.workers}")
        cfg = config_from_args(args)
        if args.dry_run:
            info = dry_run(cfg, args.shard_range, args.workers)
    except ValueError as exc:
        print(f"thickgen generate: error: {exc}")
        return 2
    if args.dry_run:
        print(f"plan for {cfg.source} -> {cfg.out} (split {cfg.split}):")
        print(f"  models      {info['models']}")
        print(f"  shards      {info['selected_shards']} of {info['planned_shards']} "
              f"({info['first_shard']} .. {info['last_shard']})")
        print(f"  samples     {info['samples']} ({cfg.samples_per_shard} per shard)")
        if "seconds_per_sample" in info:
            print(f"  measured    {info['measured_samples']} samples: "
                  f"{info['seconds_per_sample']:.3f} s/sample/worker (median), "
                  f"{info['bytes_per_sample'] / 1e3:.1f} kB/sample")
            print(f"  estimate    {_size(info['estimated_bytes'])} on disk, "
                  f"{format_duration(info['estimated_seconds'], 2)} with {info['workers']} workers")
        return 0
    got = [signal.SIGINT]

    def _terminate(signum, frame):  # SIGTERM (kill, SLURM time limit): stop like Ctrl-C
        got[0] = signum
        raise KeyboardInterrupt

    main = threading.current_thread() is threading.main_thread()
    old = signal.signal(signal.SIGTERM, _terminate) if main else None
    try:
        summary = generate(cfg, workers=args.workers, backend=args.backend,
                           shard_range=args.shard_range, dask_scheduler=args.dask_scheduler,
                           check=args.check, progress=not args.no_progress)
    except ValueError as exc:
        print(f"thickgen generate: error: {exc}")
        return 2
    except OSError as exc:  # the driver's own writes (config, manifest) before any worker ran
        from thickgen.failures import node_fault

        fault = node_fault(exc, cfg.out)
        print(f"thickgen generate: error: {fault.reason if fault else exc}")
        return EXIT_NODE_FAULT if fault else 2
    except GenerateFault as exc:  # the node, not the models: rerun elsewhere to resume
        s = exc.summary
        print(f"thickgen generate: error: {exc.fault.reason}")
        print(f"stopped on a fault of this node: {s.written_shards} shards committed before "
              f"it are kept; nothing built under the fault was committed or recorded as a "
              f"model failure. Rerun the same command on a healthy node to resume. "
              f"{s.failed_models} models failed")
        return EXIT_NODE_FAULT
    except GenerateInterrupted as exc:
        s = exc.summary
        print(f"interrupted: {s.written_samples} samples written in {s.written_shards} shards "
              f"this run ({s.skipped_shards} shards were already done); shards in progress "
              f"were discarded. Rerun the same command to resume. "
              f"{s.failed_models} models failed")
        return 128 + int(got[0])
    except KeyboardInterrupt:
        print("interrupted before any shard was started; nothing was written")
        return 128 + int(got[0])
    finally:
        if main:
            signal.signal(signal.SIGTERM, old)
    print(f"output: {os.path.abspath(cfg.out)}")
    if summary.selected_shards and summary.written_samples + summary.skipped_samples == 0:
        print(f"thickgen generate: error: the run wrote no samples: all "
              f"{summary.failed_models} models failed (see failures.jsonl)")
        print(summary.line())
        return EXIT_NOTHING_WRITTEN
    print(summary.line())  # last line: the count of failed models, in every case
    return 0
