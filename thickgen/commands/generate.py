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
  thickgen generate --config data/s/config-train.json             # the same run again (resumes)
  thickgen generate solids --out data/s --backend dask --dask-scheduler tcp://head:8786
"""

log = logging.getLogger(__name__)

#: exit statuses: 1 the run wrote no samples (every model failed), 2 bad options or input,
#: 75 (EX_TEMPFAIL) a fault of the node (GL, import, memory, disk): rerun elsewhere
EXIT_NOTHING_WRITTEN = 1
EXIT_NODE_FAULT = 75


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
    from shards.cli import add_dataclass_arguments
    from thickgen.plan import GenerateConfig

    p.add_argument("source", nargs="?", default=None,
                   help="solids[:N] | meshes:PATH | shapenet:PATH | python:MODULE:FACTORY")
    p.add_argument("--config", help="JSON/YAML file with GenerateConfig fields in their flat "
                   "form, or the config-{split}.json beside a run (flags override)")
    # the GenerateConfig flags come from its fields (defaults and help live there)
    g = add_dataclass_arguments(p, GenerateConfig, title="what to generate",
                                titles={"view": "views"})
    g.add_argument("--source-option", type=_kv, action="append", default=[], metavar="KEY=VALUE",
                   help="source option (JSON value), e.g. n=500 or denylist=\"bad.txt\"")
    g.add_argument("--strict-materials", action="store_true",
                   help="fail a model whose MTL file is missing or whose material or texture "
                   "cannot be read (default: render its geometry with the default material, "
                   "log it and record it in the samples' JSON)")
    # how to run: generate()'s arguments, not the configuration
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


def config_from_args(args):
    """Defaults < --config file < explicit flags."""
    from shards.cli import dataclass_kwargs, load_config_file, merge_flat
    from thickgen.plan import GenerateConfig, saved_config_dict

    # a run's own config-{split}.json is a config file too (keys it predates: as it was made)
    d = saved_config_dict(load_config_file(args.config)) if args.config else {}
    d.pop("config_sha256", None)
    flags = dataclass_kwargs(args, GenerateConfig)
    if args.source is not None:
        flags["source"] = args.source
    if flags.get("source_split") == "all":
        flags["source_split"] = None
    for given, other in (("num_samples", "views_per_model"), ("views_per_model", "num_samples")):
        if given in flags:   # one count replaces the file's other one
            d.pop(other, None)
    opts = dict(d.get("source_options") or {})
    opts.update(dict(args.source_option))
    if args.strict_materials:
        opts["prepare"] = dict(opts.get("prepare") or {}, strict_materials=True)
    d = merge_flat(d, flags)
    d["source_options"] = opts   # --source-option replaces a key of the file's whole
    if "out" not in d:
        raise ValueError("--out is required (or 'out' in --config)")
    if "source" not in d:
        raise ValueError("a SOURCE is required (or 'source' in --config)")
    try:
        return GenerateConfig.from_dict(d)  # a wrong view key is named by GenerateConfig
    except ValueError as exc:
        if args.config:  # name the file as well as the key
            raise ValueError(f"{args.config}: {exc}") from None
        raise


def _size(n: float) -> str:
    for unit, f in (("TB", 1e12), ("GB", 1e9), ("MB", 1e6)):
        if n >= f:
            return f"{n / f:.2f} {unit}"
    return f"{n / 1e3:.1f} kB"


def _print_plan(cfg, info) -> None:
    """The ``--dry-run`` report of :func:`thickgen.generate.dry_run`'s ``info``."""
    from shards.progress import format_duration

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


def run(args) -> int:
    from thickgen.generate import GenerateFault, GenerateInterrupted, dry_run, generate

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
        _print_plan(cfg, info)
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
