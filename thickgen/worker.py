"""The shard task: runs inside a worker process and writes one shard atomically.

Per process (per thread under threaded backends) the worker keeps

* the opened source (one per spec),
* one :class:`render.rgb.RGBRenderer`,
* the loaded models of the current shard with their :class:`render.raycast.Tracer` (one
  Embree scene per mesh) and silhouette points -- the views of a model are consecutive in
  the plan, so each mesh is loaded once per shard. The cache is cleared at the start of each
  shard, so a shard's bytes never depend on what the process did before.

While it works the task appends JSON lines to ``_state/{shard}.progress``
(``start``/``done`` per model, with the pid and time), so the driver can tell which model was
being processed when a worker died or hung. When the tar is in place it writes
``_state/{shard}.done.json`` (count, size, sha256, plan fingerprint, failures): the shard's
commit record.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any, Dict, FrozenSet, List, Optional, Tuple

from shards.writer import ShardWriter
from thickgen.plan import GenerateConfig, ShardPlan, resolve_source
from thickgen.sample import make_sample, object_points, sample_view, view_rng

__all__ = ["ShardTask", "build_shard", "worker_init", "state_dir", "progress_path", "done_path",
           "read_progress", "read_done", "ModelTimeout"]

log = logging.getLogger(__name__)

STATE_DIR = "_state"
FAILURES_NAME = "failures.jsonl"


def state_dir(out: str) -> str:
    return os.path.join(out, STATE_DIR)


def progress_path(out: str, name: str) -> str:
    return os.path.join(state_dir(out), f"{name}.progress")


def done_path(out: str, name: str) -> str:
    return os.path.join(state_dir(out), f"{name}.done.json")


def write_json_atomic(path: str, obj) -> None:
    tmp = f"{os.path.dirname(path)}/.{os.path.basename(path)}.{os.getpid()}.tmp"
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(obj, f, sort_keys=True, indent=1)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def read_done(out: str, name: str) -> Optional[Dict[str, Any]]:
    try:
        with open(done_path(out, name), encoding="utf-8") as f:
            return json.load(f)
    except (FileNotFoundError, ValueError):
        return None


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


def worker_init() -> None:
    """Initializer of the driver's worker processes: ignore SIGINT.

    A Ctrl-C in a terminal reaches the whole process group; the driver handles it (shuts the
    pool down, keeps the committed shards), so the workers must not die half-way with a
    traceback each. A worker killed mid-shard leaves only a hidden temporary file, which the
    next run removes.
    """
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)


class ModelTimeout(Exception):
    """A model took longer than ``model_timeout_s``."""


@dataclass(frozen=True)
class ShardTask:
    """What a worker needs to build one shard (picklable)."""

    config: GenerateConfig
    plan: ShardPlan
    exclude: FrozenSet[str] = frozenset()
    attempt: int = 0


# ---------------------------------------------------------------------------- worker state
class _State(threading.local):
    def __init__(self):
        self.sources: Dict[Tuple[str, str], Any] = {}
        self.renderer = None
        self.models: "OrderedDict[str, Tuple[Any, Any, Any]]" = OrderedDict()

    def source(self, cfg: GenerateConfig):
        k = (cfg.source, json.dumps(cfg.source_options, sort_keys=True, default=str))
        if k not in self.sources:
            self.sources[k] = resolve_source(cfg.source, **cfg.source_options)
        return self.sources[k]

    def get_renderer(self):
        if self.renderer is None:
            from render.rgb import RGBRenderer

            self.renderer = RGBRenderer()
        return self.renderer

    def reset_renderer(self):
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None

    def model(self, source, record, keep: int = 2, timings=None):
        mk = f"{record.source}|{record.id}"
        if mk in self.models:
            self.models.move_to_end(mk)
            return self.models[mk]
        from render.raycast import Tracer

        t0 = time.perf_counter()
        loaded = source.load(record)
        tracer = Tracer(loaded.trace_mesh)
        pts = object_points(loaded.mesh)
        if timings is not None:
            timings["load"] = timings.get("load", 0.0) + time.perf_counter() - t0
        self.models[mk] = (loaded, tracer, pts)
        while len(self.models) > keep:
            self.models.popitem(last=False)
        return self.models[mk]


_STATE = _State()


class _Alarm:
    """Per-model soft timeout with SIGALRM (main thread only; otherwise a no-op)."""

    def __init__(self, seconds: float):
        self.seconds = float(seconds)
        self.active = (self.seconds > 0 and hasattr(signal, "setitimer")
                       and threading.current_thread() is threading.main_thread())

    def _fire(self, signum, frame):
        raise ModelTimeout(f"timed out after {self.seconds:g} s")

    def __enter__(self):
        if self.active:
            self._old = signal.signal(signal.SIGALRM, self._fire)
            signal.setitimer(signal.ITIMER_REAL, self.seconds)
        return self

    def __exit__(self, *exc):
        if self.active:
            signal.setitimer(signal.ITIMER_REAL, 0)
            signal.signal(signal.SIGALRM, self._old)
        return False


class _Progress:
    def __init__(self, path: str):
        self.path = path
        self.fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_APPEND, 0o644)

    def event(self, **ev):
        ev.setdefault("pid", os.getpid())
        ev.setdefault("t", time.time())
        os.write(self.fd, (json.dumps(ev, sort_keys=True) + "\n").encode("utf-8"))

    def close(self):
        os.close(self.fd)


# ---------------------------------------------------------------------------- the task
def build_shard(task: ShardTask) -> Dict[str, Any]:
    """Build, write and commit one shard. Returns its done record (plus ``timings``).

    Bad models (load errors, render errors, timeouts) are left out and listed under
    ``failures``; models in ``task.exclude`` (crashed a worker before) are skipped.
    """
    cfg, plan = task.config, task.plan
    out = cfg.out
    os.makedirs(state_dir(out), exist_ok=True)
    t_start = time.perf_counter()
    timings: Dict[str, float] = {}
    prog = _Progress(progress_path(out, plan.name))
    try:
        prog.event(event="begin", shard=plan.name, attempt=task.attempt)
        # a shard's bytes must depend on its plan only, never on what this process did before
        _STATE.models.clear()
        source = _STATE.source(cfg)
        renderer = _STATE.get_renderer()
        scfg = cfg.sample_config()
        groups: "OrderedDict[str, list]" = OrderedDict()
        for it in plan.items:
            groups.setdefault(it.record.id, []).append(it)
        # model-major plan order: a model shared with the previous shard comes first
        order = [m for m in plan.models if m in groups]
        samples: Dict[str, Dict[str, Any]] = {}
        failures: List[Dict[str, Any]] = []
        done_samples = 0
        for mid in order:
            items = sorted(groups[mid], key=lambda it: it.view)
            rec = items[0].record
            if mid in task.exclude:
                continue
            prog.event(event="start", model=mid)
            got: Dict[str, Dict[str, Any]] = {}
            try:
                with _Alarm(cfg.model_timeout_s):
                    loaded, tracer, pts = _STATE.model(source, rec, timings=timings)
                    for it in items:
                        view = sample_view(pts, view_rng(it.seed), scfg.view,
                                           width=scfg.rgb_size, height=scfg.rgb_size)
                        got[it.key] = make_sample(loaded, view, tracer, renderer, scfg, it.seed,
                                                  view_index=it.view, run_seed=cfg.seed,
                                                  timings=timings)
            except ModelTimeout as exc:
                failures.append(_failure(rec, "timeout", str(exc)))
                _record(out, failures[-1])
                _STATE.models.pop(f"{rec.source}|{rec.id}", None)
                _STATE.reset_renderer()  # the alarm may have interrupted it mid-render
                renderer = _STATE.get_renderer()
                got = {}
            except Exception as exc:  # one bad model never kills the shard: record it
                stage, reason, path = _describe(exc)
                log.warning("model %s (%s) failed at %s: %s", mid, rec.path, stage, reason)
                failures.append(_failure(rec, stage, reason, path))
                _record(out, failures[-1])
                got = {}
            samples.update(got)
            done_samples += len(got)
            prog.event(event="done", model=mid, samples=done_samples)
        prog.event(event="write")
        t_w = time.perf_counter()
        path = os.path.join(out, plan.name)
        with ShardWriter(path) as w:
            for it in plan.items:
                s = samples.get(it.key)
                if s is not None:
                    w.write(s)
        timings["write"] = time.perf_counter() - t_w
        info = w.info
        record = {
            "split": plan.split, "index": plan.index, "name": plan.name,
            "count": info.count, "size": info.size, "sha256": info.sha256,
            "fingerprint": plan.fingerprint, "planned": len(plan.items),
            "excluded": sorted(task.exclude),
            "failures": failures,
        }
        write_json_atomic(done_path(out, plan.name), record)
        prog.event(event="commit", samples=info.count)
        timings["total"] = time.perf_counter() - t_start
        return dict(record, timings=timings)
    finally:
        prog.close()


def _record(out: str, f: Dict[str, Any]) -> None:
    """Append a failure to ``failures.jsonl`` right away (survives a later crash)."""
    from thickgen.failures import FailureLog

    FailureLog(os.path.join(out, FAILURES_NAME)).record(f["id"], f["stage"], f["error"],
                                                        path=f["path"], source=f["source"])


def _failure(rec, stage: str, error: str, path: str = "") -> Dict[str, Any]:
    return {"id": rec.id, "category": rec.category, "stage": stage, "error": error,
            "path": path or str(rec.path), "source": rec.source}


def _describe(exc: Exception) -> Tuple[str, str, str]:
    from thickgen.failures import MeshLoadError

    if isinstance(exc, MeshLoadError):
        return exc.stage, exc.reason, exc.path
    return "render", f"{type(exc).__name__}: {exc}", ""
