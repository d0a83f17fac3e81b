"""Run state of an output folder: what the driver and its workers tell each other on disk.

Everything lives in the output folder, so a run can be resumed (or a dead one diagnosed) from
the folder alone::

    config-{split}.json         the split's GenerateConfig (flat form) + its fingerprint
    _state/{shard}.progress     the last attempt at a shard: JSON lines (begin, start/done per
                                model with pid and time, write, commit); written by the worker
    _state/{shard}.done.json    the shard's commit record (count, size, sha256, plan
                                fingerprint, failures); written by the worker after the tar
    _state/{shard}.exclude.json models that crashed or hung a worker (driver)
    _state/{split}.lock         shard locks (:mod:`thickgen.locks`)
    failures.jsonl              failed models (:class:`thickgen.failures.FailureLog`)

The driver (:mod:`thickgen.generate`) and the workers (:mod:`thickgen.worker`) use only this
API; every whole-file write goes through :mod:`shards.atomic`.

Worker side: :class:`ProgressLog`, :func:`write_done`.
Driver side: :func:`save_config` / :func:`load_saved_config`, :func:`shard_status`,
:func:`done_records`, :func:`read_progress` / :func:`current_model` / :func:`started_since`,
:func:`load_exclusions` / :func:`save_exclusion`, :func:`remove_temporaries`.
"""

from __future__ import annotations

import glob
import json
import os
import time
from typing import Any, Dict, Iterator, List, Optional, Tuple

from shards.atomic import write_json
from shards.cli import load_config_file
from shards.manifest import parse_shard_name
from shards.writer import sha256_file
from thickgen.plan import GenerateConfig, saved_config_dict

__all__ = ["STATE_DIR", "FAILURES_NAME", "state_dir", "progress_path", "done_path",
           "failures_path", "config_path", "save_config", "load_saved_config", "write_done",
           "read_done", "done_records", "shard_status", "ProgressLog", "read_progress",
           "current_model", "started_since", "load_exclusions", "save_exclusion",
           "remove_temporaries"]

STATE_DIR = "_state"
FAILURES_NAME = "failures.jsonl"


# ---------------------------------------------------------------------------- paths
def state_dir(out: str) -> str:
    return os.path.join(out, STATE_DIR)


def progress_path(out: str, name: str) -> str:
    return os.path.join(state_dir(out), f"{name}.progress")


def done_path(out: str, name: str) -> str:
    return os.path.join(state_dir(out), f"{name}.done.json")


def _exclusions_path(out: str, name: str) -> str:
    return os.path.join(state_dir(out), f"{name}.exclude.json")


def failures_path(out: str) -> str:
    return os.path.join(out, FAILURES_NAME)


def config_path(out: str, split: str) -> str:
    return os.path.join(out, f"config-{split}.json")


# ---------------------------------------------------------------------------- config
def save_config(config: GenerateConfig) -> str:
    """Save the resolved config beside the shards (its flat
    form plus ``config_sha256``); refuses to mix different configs in one split."""
    path = config_path(config.out, config.split)
    old = load_saved_config(config.out, config.split)
    if old is not None and old.fingerprint() != config.fingerprint():
        diff = sorted(k for k, v in config.fingerprint_dict().items()
                      if old.fingerprint_dict().get(k) != v)
        raise ValueError(f"{path}: {config.out} holds split {config.split!r} generated with a "
                         f"different configuration (differs in {diff}); use another --out or "
                         f"delete the old shards")
    if old is None:
        write_json(path, dict(config.to_dict(), config_sha256=config.fingerprint()))
    return path


def load_saved_config(out: str, split: str) -> Optional[GenerateConfig]:
    """The config saved for ``split`` (its ``out`` set to ``out``), or ``None``."""
    path = config_path(out, split)
    if not os.path.isfile(path):
        return None
    d = saved_config_dict(load_config_file(path))
    d.pop("config_sha256", None)
    d["out"] = out
    return GenerateConfig.from_dict(d)


# ---------------------------------------------------------------------------- done records
def write_done(out: str, name: str, record: Dict[str, Any]) -> None:
    """Commit a shard's record (after its tar is in place)."""
    write_json(done_path(out, name), record)


def read_done(out: str, name: str) -> Optional[Dict[str, Any]]:
    try:
        with open(done_path(out, name), encoding="utf-8") as f:
            return json.load(f)
    except (FileNotFoundError, ValueError):
        return None


def done_records(out: str) -> Iterator[Tuple[str, str, Dict[str, Any]]]:
    """``(split, shard name, record)`` of every shard whose tar and record are both there,
    in name order."""
    for path in sorted(glob.glob(os.path.join(state_dir(out), "*.done.json"))):
        name = os.path.basename(path)[: -len(".done.json")]
        parsed = parse_shard_name(name)
        if parsed is None or not os.path.isfile(os.path.join(out, name)):
            continue
        rec = read_done(out, name)
        if rec is not None:
            yield parsed[0], name, rec


def shard_status(out: str, plan, check: str = "checksum") -> Optional[dict]:
    """The done record of a shard when it is complete and valid for this
    :class:`~thickgen.plan.ShardPlan`, else None.

    ``check``: ``'checksum'`` (sha256 of the tar), ``'size'`` or ``'exists'``.
    """
    rec = read_done(out, plan.name)
    path = os.path.join(out, plan.name)
    if rec is None or rec.get("fingerprint") != plan.fingerprint or not os.path.isfile(path):
        return None
    if check in ("size", "checksum") and os.path.getsize(path) != rec.get("size"):
        return None
    if check == "checksum" and sha256_file(path) != rec.get("sha256"):
        return None
    return rec


# ---------------------------------------------------------------------------- progress
class ProgressLog:
    """The worker's event log of one attempt at a shard (truncated when it begins); one
    ``write`` per line, each stamped with the pid and the time."""

    def __init__(self, out: str, name: str):
        os.makedirs(state_dir(out), exist_ok=True)
        self.path = progress_path(out, name)
        self.fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_APPEND, 0o644)

    def event(self, **ev):
        ev.setdefault("pid", os.getpid())
        ev.setdefault("t", time.time())
        os.write(self.fd, (json.dumps(ev, sort_keys=True) + "\n").encode("utf-8"))

    def close(self):
        os.close(self.fd)


def read_progress(out: str, name: str) -> List[Dict[str, Any]]:
    """Events of the last attempt at a shard (a torn last line is ignored)."""
    events = []
    try:
        with open(progress_path(out, name), encoding="utf-8") as f:
            for line in f:
                try:
                    events.append(json.loads(line))
                except ValueError:
                    pass
    except FileNotFoundError:
        pass
    return events


def current_model(out: str, name: str):
    """(model id, pid, start time) of the model being processed, or None."""
    ev = read_progress(out, name)
    if not ev or ev[-1].get("event") != "start":
        return None
    e = ev[-1]
    return e.get("model"), e.get("pid"), float(e.get("t", 0.0))


def started_since(out: str, name: str, since: float, inside: bool = True) -> bool:
    """Whether the last attempt at a shard began after ``since`` (and, with ``inside``, is
    in the middle of a model)."""
    ev = read_progress(out, name)
    begin = [e for e in ev if e.get("event") == "begin"]
    return bool(begin and float(begin[-1].get("t", 0)) >= since - 1.0
                and (not inside or ev[-1].get("event") == "start"))


# ---------------------------------------------------------------------------- exclusions
def load_exclusions(out: str, name: str) -> Dict[str, str]:
    """Models left out of a shard (id -> reason) after they crashed or hung a worker."""
    try:
        with open(_exclusions_path(out, name), encoding="utf-8") as f:
            return dict(json.load(f))
    except (FileNotFoundError, ValueError):
        return {}


def save_exclusion(out: str, name: str, model_id: str, reason: str) -> None:
    ex = load_exclusions(out, name)
    ex[model_id] = reason
    write_json(_exclusions_path(out, name), ex)


# ---------------------------------------------------------------------------- cleaning
def remove_temporaries(out: str, name: str, stale: bool = False) -> None:
    """Remove the hidden temporaries of one shard (the tar and its state files) left by a
    killed writer; with ``stale`` also its done record and tar (a shard about to be rebuilt:
    neither is valid for its plan, and a record written just before a kill must never
    stand beside an older tar of the same name). Only call it holding the shard's lock."""
    paths = [p for pattern in (os.path.join(out, f".{name}.*.tmp"),
                               os.path.join(state_dir(out), f".{name}.*.tmp"))
             for p in glob.glob(pattern)]
    if stale:
        paths += [done_path(out, name), os.path.join(out, name)]
    for path in paths:
        try:
            os.remove(path)
        except FileNotFoundError:
            pass
