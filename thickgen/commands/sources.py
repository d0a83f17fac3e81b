"""``thickgen sources SOURCE``: models per category and split."""

from __future__ import annotations

import argparse
import json
import logging
import sys

HELP = "count the models of a mesh source per category and split"

EXAMPLES = """\
  thickgen sources solids
  thickgen sources solids:500 --json
  thickgen sources shapenet:/data/ShapeNetCore.v2 --synsets chair,mug,02876657
  thickgen sources shapenet:/data/ShapeNetCore.v2 --split-file all.csv --json
  thickgen sources meshes:~/scans --axes z_up --check --cache-dir /tmp/thickgen-cache
"""

log = logging.getLogger(__name__)


def add_source_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments shared by ``sources`` and ``inspect`` (and usable by other commands)."""
    parser.add_argument("source", metavar="SOURCE",
                        help="solids | solids:N | meshes:PATH | shapenet:PATH")
    parser.add_argument("--synsets", default=None,
                        help="shapenet: comma-separated synset ids or names (e.g. chair,03797390)")
    parser.add_argument("--split-seed", type=int, default=0,
                        help="seed of the model-level split (default 0)")
    parser.add_argument("--split-fractions", default=None, metavar="TRAIN,VAL,TEST",
                        help="split fractions (default 0.8,0.1,0.1)")
    parser.add_argument("--split-file", default=None, help="CSV (id,split) or JSON split file")
    parser.add_argument("--denylist", action="append", default=None,
                        help="denylist file (id reason per line); may be repeated")
    parser.add_argument("--axes", default=None,
                        help="meshes: axis convention of the files (y_up, z_up)")
    parser.add_argument("--manifest", default=None, help="meshes: CSV manifest path,category")
    parser.add_argument("--category-from", choices=("top", "parent"), default=None,
                        help="meshes: category = first folder under PATH (top, default) or the "
                             "file's own folder (parent)")
    parser.add_argument("--seed", type=int, default=None,
                        help="solids: seed of the solids (default 0)")
    parser.add_argument("--cache-dir", default=None, help="cache prepared meshes here")
    parser.add_argument("--max-faces", type=int, default=None, help="face limit (default 2000000)")
    parser.add_argument("--face-limit", choices=("skip", "simplify"), default=None,
                        help="over the face limit: skip the model or simplify it")
    parser.add_argument("--timeout", type=float, default=None, help="per-model load time limit, s")
    parser.add_argument("--strict-materials", action="store_true",
                        help="fail models whose MTL is missing or whose material or texture "
                             "cannot be read (default: geometry with the default material)")


def open_from_args(args):
    """The :class:`~thickgen.sources.Source` that the shared arguments describe."""
    from ..meshes import PrepareOptions
    from ..sources import open_source

    prep = {}
    if args.max_faces is not None:
        prep["max_faces"] = args.max_faces
    if args.face_limit is not None:
        prep["face_limit"] = args.face_limit
    if args.timeout is not None:
        prep["timeout_s"] = args.timeout
    if getattr(args, "strict_materials", False):
        prep["strict_materials"] = True
    fractions = None
    if args.split_fractions:
        fractions = [float(x) for x in args.split_fractions.split(",")]
    kind = args.source.split(":", 1)[0].lower()
    opts = dict(split_seed=args.split_seed, split_fractions=fractions, split_file=args.split_file,
                denylist=args.denylist, prepare=PrepareOptions(**prep), cache=args.cache_dir)
    if kind == "shapenet":
        opts["synsets"] = args.synsets
    elif args.synsets:
        raise ValueError("--synsets applies to shapenet:PATH sources only")
    if kind == "meshes":
        opts.update(axes=args.axes, manifest=args.manifest, category_from=args.category_from)
    elif args.axes or args.manifest or args.category_from:
        raise ValueError("--axes, --manifest and --category-from apply to meshes:PATH sources only")
    if kind == "solids":
        opts["seed"] = args.seed
    return open_source(args.source, **opts)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_source_arguments(parser)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--check", action="store_true",
                        help="load every model to find the ones that fail (slow without a cache)")
    parser.add_argument("--failures", default=None,
                        help="with --check: append failures to this failures.jsonl")
    parser.add_argument("-j", "--jobs", type=int, default=1,
                        help="with --check: worker processes (default 1)")


def _check_batch(source, records):
    """[(record, None | (stage, reason, path))] for each record."""
    from ..failures import MeshLoadError

    out = []
    for rec in records:
        try:
            source.load(rec)
            out.append((rec, None))
        except MeshLoadError as exc:
            out.append((rec, (exc.stage, exc.reason, exc.path)))
    return out


def check_models(source, failures_path=None, progress=True, jobs=1):
    """Load every record (``jobs`` processes); returns (loadable records, failure dicts).

    The order of both lists follows ``source.records()`` whatever ``jobs`` is.
    """
    from shards.progress import progress_bar

    from ..failures import FailureLog

    records = source.records()
    flog = FailureLog(failures_path) if failures_path else None
    if jobs > 1 and len(records) > 1:
        from joblib import Parallel, delayed

        size = max(1, min(64, len(records) // (4 * jobs)))
        batches = [records[i:i + size] for i in range(0, len(records), size)]
        results = Parallel(n_jobs=jobs, return_as="generator")(
            delayed(_check_batch)(source, b) for b in batches)
        bar = progress_bar(len(records), desc="checking", unit="model", disable=not progress)
        flat = []
        for res in results:
            flat.extend(res)
            bar.update(len(res))
        bar.close()
    else:
        bar = progress_bar(len(records), desc="checking", unit="model", disable=not progress)
        flat = []
        for rec in records:
            flat.extend(_check_batch(source, [rec]))
            bar.update(1)
        bar.close()
    ok, failed = [], []
    for rec, err in flat:
        if err is None:
            ok.append(rec)
            continue
        stage, reason, path = err
        failed.append({"id": rec.id, "stage": stage, "error": reason, "path": path})
        if flog is not None:
            flog.record(rec.id, stage, reason, path=path, source=str(source))
    return ok, failed


def run(args) -> int:
    try:
        source = open_from_args(args)
        found = len(source.records())
    except (ValueError, KeyError) as exc:
        print(f"thickgen sources: {exc}", file=sys.stderr)
        return 2
    load_failed = []
    if args.check:
        ok, load_failed = check_models(source, args.failures, progress=not args.json,
                                       jobs=max(1, args.jobs))
        summary = source.summary(ok)
    else:
        summary = source.summary()
    failed = list(summary["failed"]) + load_failed
    summary["found"] = found + len(summary["failed"])
    summary["checked"] = bool(args.check)
    summary["failed"] = failed
    if args.json:
        print(json.dumps(summary, indent=None, sort_keys=True))
        return 0
    print(f"source: {summary['source']}")
    print(f"models: {summary['models']}" + (" loadable (checked)" if args.check else "")
          + f", failed: {len(failed)}, denylisted: {len(summary['denylisted'])}")
    splits = sorted(summary["splits"])
    cats = summary["categories"]
    width = max([8] + [len(c) for c in cats])
    print(f"{'category':<{width}} " + " ".join(f"{s:>8}" for s in splits) + f" {'total':>8}")
    for c, n in cats.items():
        row = [summary["split_categories"].get(s, {}).get(c, 0) for s in splits]
        print(f"{c:<{width}} " + " ".join(f"{x:>8}" for x in row) + f" {n:>8}")
    print(f"{'total':<{width}} " + " ".join(f"{summary['splits'][s]:>8}" for s in splits)
          + f" {sum(cats.values()):>8}")
    for f in failed:
        print(f"failed {f['id']} [{f['stage']}]: {f['error']}")
    for k, v in summary["denylisted"].items():
        print(f"denylisted {k}: {v}")
    return 0
