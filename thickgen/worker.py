"""The shard task: runs inside a worker process and writes one shard atomically.

Per process (per thread under threaded backends) the worker keeps

* the opened source (one per spec),
* one RGB renderer (:func:`render.renderers.make_renderer`; ``$THICKGEN_RGB_BACKEND``,
  default ``pyrender``),
* the loaded models of the current shard with their :class:`render.raycast.Tracer` (one
  Embree scene per mesh) and silhouette points -- the views of a model are consecutive in
  the plan, so each mesh is loaded once per shard. The cache is cleared at the start of each
  shard, so a shard's bytes never depend on what the process did before.

While it works the task appends JSON lines to ``_state/{shard}.progress``
(:class:`thickgen.runstate.ProgressLog`: ``start``/``done`` per model, with the pid and
time), so the driver can tell which model was being processed when a worker died or hung.
When the tar's bytes are final (synced, still under its temporary name) it writes
``_state/{shard}.done.json`` (:func:`thickgen.runstate.write_done`: count, size, sha256, plan
fingerprint, failures), then renames the tar into place: a shard is done when both are
there, and a worker killed between the two leaves a record without its tar (not done; the
driver removes stale records and tars of the shards it is about to build).
"""

from __future__ import annotations

import json
import logging
import os
import signal
import sys
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any, Dict, FrozenSet, List, Optional, Tuple

from shards.writer import ShardWriter
from thickgen.failures import FailureLog, MeshLoadError, NodeFault, node_fault
from thickgen.plan import GenerateConfig, PlanItem, ShardPlan, resolve_source
from thickgen.runstate import ProgressLog, failures_path, write_done
from thickgen.sample import build_sample, object_points

__all__ = ["ShardTask", "build_shard", "worker_init", "ModelTimeout", "RetryAlone",
           "check_renderer", "build_shard_or_retry"]

log = logging.getLogger(__name__)

def worker_init(parent_pid: Optional[int] = None) -> None:
    """Initializer of the driver's worker processes: ignore SIGINT, die with the driver.

    A Ctrl-C in a terminal reaches the whole process group; the driver handles it (shuts the
    pool down, keeps the committed shards), so the workers must not die half-way with a
    traceback each. A worker killed mid-shard leaves only a hidden temporary file, which the
    next run removes.

    With ``parent_pid`` (the driver) the worker also ends when the driver is gone, even
    after ``kill -9`` (an OOM kill): on Linux the kernel sends it SIGKILL
    (``prctl(PR_SET_PDEATHSIG)``), and a watchdog thread checks the parent pid every
    0.5 s elsewhere or when the kernel's signal did not apply (it follows the thread that
    started the worker, not the process).
    """
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    if parent_pid is None:
        return
    _die_with_parent(int(parent_pid))


def _die_with_parent(parent_pid: int, period: float = 0.5) -> None:
    if sys.platform.startswith("linux"):
        import ctypes

        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(1, signal.SIGKILL, 0, 0, 0)  # PR_SET_PDEATHSIG = 1
        except (OSError, AttributeError) as exc:  # no prctl: the watchdog still works
            log.debug("prctl(PR_SET_PDEATHSIG) unavailable: %s", exc)
    if os.getppid() != parent_pid:  # the parent died before prctl took effect
        os._exit(1)

    def watch():
        while True:
            time.sleep(period)
            if os.getppid() != parent_pid:
                os._exit(1)

    threading.Thread(target=watch, name="thickgen-parent-watchdog", daemon=True).start()


class ModelTimeout(Exception):
    """A model took longer than ``model_timeout_s``."""


class RetryAlone(Exception):
    """A model timed out while other workers shared the node: the shard is not committed
    and the driver rebuilds it alone (``ShardTask.isolated``), where a second timeout is
    the model's failure. A timeout on a loaded node is no proof that the model is bad."""

    def __init__(self, shard: str, model_id: str, reason: str):
        self.shard, self.model_id, self.reason = str(shard), str(model_id), str(reason)
        super().__init__(f"{self.shard}: model {self.model_id} {self.reason}; retrying alone")

    def __reduce__(self):
        return (type(self), (self.shard, self.model_id, self.reason))


@dataclass(frozen=True)
class ShardTask:
    """What a worker needs to build one shard (picklable)."""

    config: GenerateConfig
    plan: ShardPlan
    exclude: FrozenSet[str] = frozenset()
    attempt: int = 0
    isolated: bool = False  # the only worker of the run: a timeout is the model's failure


# ---------------------------------------------------------------------------- worker state
class _State(threading.local):
    def __init__(self):
        self.sources: Dict[Tuple[str, str], Any] = {}
        self.renderer = None
        self.renderer_checked = False
        self.models: "OrderedDict[str, Tuple[Any, Any, Any]]" = OrderedDict()

    def source(self, cfg: GenerateConfig):
        k = (cfg.source, json.dumps(cfg.source_options, sort_keys=True, default=str))
        if k not in self.sources:
            self.sources[k] = resolve_source(cfg.source, **cfg.source_options)
        return self.sources[k]

    def get_renderer(self):
        if self.renderer is None:
            from render.renderers import env_backend, make_renderer

            self.renderer = make_renderer(env_backend(default="pyrender"))
        return self.renderer

    def reset_renderer(self):
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None

    def checked_renderer(self, force: bool = False):
        """The renderer, after one tiny real render of a built-in solid in this process
        (again with ``force``); :class:`NodeFault` when that fails."""
        if force:
            self.reset_renderer()
        if force or not self.renderer_checked:
            check_renderer(self.get_renderer())
            self.renderer_checked = True
        return self.get_renderer()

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


def check_renderer(renderer) -> None:
    """Render and trace a known-good solid (a box, 32 px) end to end; any error, or a
    blank image, means the node cannot render (no OpenGL context, a missing library):
    :class:`NodeFault`, whatever the exception type."""
    import io

    import numpy as np
    from PIL import Image

    from render.raycast import Tracer
    from thickgen.sample import SampleConfig
    from thickgen.sources import SolidsSource

    try:
        src = SolidsSource(1, kinds=("box",))
        loaded = src.load(src.records()[0])
        scfg = SampleConfig(rgb_size=32, thickness_size=19, grid=19)
        s = build_sample(loaded, Tracer(loaded.trace_mesh), object_points(loaded.mesh), renderer,
                         scfg, 1)
        rgb = np.asarray(Image.open(io.BytesIO(s["rgb.png"])))
    except Exception as exc:  # whatever it is, a built-in box must render on a healthy node
        raise NodeFault(f"the renderer does not work on this node (a built-in box failed: "
                        f"{type(exc).__name__}: {' '.join(str(exc).split())[:300]})") from exc
    if rgb.std() == 0:
        raise NodeFault("the renderer does not work on this node (a built-in box rendered as "
                        "a blank image)")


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


# ---------------------------------------------------------------------------- the task
class _Shard:
    """One attempt at a shard inside a worker: builds models' views, sorts failures."""

    def __init__(self, task: ShardTask, prog: ProgressLog, timings: Dict[str, float]):
        self.task, self.prog, self.timings = task, prog, timings
        self.cfg = task.config
        self.scfg = self.cfg.sample
        self.source = _STATE.source(self.cfg)
        self.renderer = _STATE.checked_renderer()
        self.bad = set(task.exclude)  # models that crashed a worker or failed in this shard
        self.failures: List[Dict[str, Any]] = []
        self.done = 0

    def model_samples(self, items: List[PlanItem]) -> Dict[str, Dict[str, Any]]:
        """Samples of one model's items (all or none: a failure is recorded, ``{}``)."""
        rec = items[0].record
        if rec.id in self.bad:
            return {}
        cfg = self.cfg
        self.prog.event(event="start", model=rec.id)
        got: Dict[str, Dict[str, Any]] = {}
        try:
            with _Alarm(cfg.model_timeout_s):
                loaded, tracer, pts = _STATE.model(self.source, rec, timings=self.timings)
                for it in items:
                    got[it.key] = build_sample(loaded, tracer, pts, self.renderer, self.scfg,
                                               it.seed, view_index=it.view, run_seed=cfg.seed,
                                               timings=self.timings)
        except Exception as exc:  # sorted below: node fault, timeout or the model's failure
            got = {}
            self._failed(rec, exc)
        self.done += len(got)
        self.prog.event(event="done", model=rec.id, samples=self.done)  # samples so far
        return got

    def _failed(self, rec, exc: Exception) -> None:
        fault = node_fault(exc)
        if fault is not None:
            raise fault from exc
        timeout = isinstance(exc, ModelTimeout) or (isinstance(exc, MeshLoadError)
                                                    and exc.stage == "timeout")
        if timeout:
            _STATE.models.pop(f"{rec.source}|{rec.id}", None)
            # the alarm may have interrupted it mid-render
            self.renderer = _STATE.checked_renderer(force=True)
            if not self.task.isolated:
                raise RetryAlone(self.task.plan.name, rec.id, str(exc)) from None
            stage, reason, path = "timeout", (exc.reason if isinstance(exc, MeshLoadError)
                                              else str(exc)), ""
        else:
            stage, reason, path = _describe(exc)
            if stage == "render":  # the model, or the renderer? ask the renderer
                self.renderer = _STATE.checked_renderer(force=True)
        log.warning("model %s (%s) failed at %s: %s", rec.id, rec.path, stage, reason)
        self.bad.add(rec.id)
        self.failures.append(_failure(rec, stage, reason, path))
        _record(self.cfg.out, self.failures[-1])


def build_shard(task: ShardTask) -> Dict[str, Any]:
    """Build, write and commit one shard. Returns its done record (plus ``timings``).

    Bad models (load or render errors; timeouts when ``task.isolated``) are left out, listed
    under ``failures`` and their views replaced from the plan's reserve (``redrawn``);
    models in ``task.exclude`` (crashed a worker before) are skipped the same way.
    Environment errors raise :class:`~thickgen.failures.NodeFault` and a timeout in a
    shared run raises :class:`RetryAlone`: the shard is then not committed.
    """
    cfg, plan = task.config, task.plan
    out = cfg.out
    t_start = time.perf_counter()
    timings: Dict[str, float] = {}
    try:
        prog = ProgressLog(out, plan.name)
    except OSError as exc:
        raise (node_fault(exc) or exc) from exc
    try:
        prog.event(event="begin", shard=plan.name, attempt=task.attempt)
        # a shard's bytes must depend on its plan only, never on what this process did before
        _STATE.models.clear()
        sh = _Shard(task, prog, timings)
        groups: "OrderedDict[str, list]" = OrderedDict()
        for it in plan.items:
            groups.setdefault(it.record.id, []).append(it)
        samples: Dict[str, Dict[str, Any]] = {}
        # model-major plan order: a model shared with the previous shard comes first
        for mid in (m for m in plan.models if m in groups):
            samples.update(sh.model_samples(sorted(groups[mid], key=lambda it: it.view)))
        missing = sum(1 for it in plan.items if it.key not in samples)
        fill = _redraw(sh, missing)
        prog.event(event="write")
        t_w = time.perf_counter()
        path = os.path.join(out, plan.name)
        refill = iter(fill)
        record: Dict[str, Any] = {}

        def mark_done(info) -> None:
            # the record first, then the rename: a worker killed in between leaves a record
            # whose shard is missing (not done, rebuilt on resume), never a visible shard
            # that no record lists
            record.update(
                split=plan.split, index=plan.index, name=plan.name, count=info.count,
                size=info.size, sha256=info.sha256, fingerprint=plan.fingerprint,
                planned=len(plan.items), excluded=sorted(task.exclude), redrawn=len(fill),
                failures=sh.failures)
            write_done(out, plan.name, record)

        with ShardWriter(path, before_rename=mark_done) as w:
            for it in plan.items:  # a failed model's views are replaced in write order
                s = samples.get(it.key) or next(refill, None)
                if s is not None:
                    w.write(s)
        timings["write"] = time.perf_counter() - t_w
        prog.event(event="commit", samples=w.info.count)
        timings["total"] = time.perf_counter() - t_start
        return dict(record, timings=timings)
    except OSError as exc:  # the output folder: a full disk, a vanished mount
        fault = node_fault(exc, out)
        if fault is None:
            raise
        raise fault from exc
    finally:
        prog.close()


def build_shard_or_retry(task: ShardTask) -> Dict[str, Any]:
    """The task every driver submits (loky and the joblib backends alike): :func:`build_shard`,
    with a :class:`RetryAlone` coming back as the result ``{"name": shard, "retry_alone":
    message}`` instead of an exception (which would stop a joblib batch), so the driver
    reads "retry alone" from one place (``thickgen.generate._Run.settle``)."""
    try:
        return build_shard(task)
    except RetryAlone as exc:
        return {"name": task.plan.name, "retry_alone": str(exc)}


def _redraw(sh: _Shard, n: int) -> List[Dict[str, Any]]:
    """``n`` samples from the plan's reserve, slot by slot, skipping models that fail."""
    plan, fill, j = sh.task.plan, [], 0
    while len(fill) < n and j < plan.reserve_slots and plan.reserve:
        group_end = min((j // plan.reserve_views + 1) * plan.reserve_views, plan.reserve_slots)
        items = [plan.reserve_item(k, sh.cfg.seed)
                 for k in range(j, min(group_end, j + n - len(fill)))]
        got = sh.model_samples(items)
        fill.extend(got[it.key] for it in items if it.key in got)
        j = group_end
    if len(fill) < n:
        log.warning("%s: %d of %d failed views could not be re-drawn (every reserve model "
                    "failed)", plan.name, n - len(fill), n)
    return fill


def _record(out: str, f: Dict[str, Any]) -> None:
    """Append a failure to ``failures.jsonl`` right away (survives a later crash)."""
    FailureLog(failures_path(out)).record(f["id"], f["stage"], f["error"], path=f["path"],
                                          source=f["source"])


def _failure(rec, stage: str, error: str, path: str = "") -> Dict[str, Any]:
    return {"id": rec.id, "category": rec.category, "stage": stage, "error": error,
            "path": path or str(rec.path), "source": rec.source}


def _describe(exc: Exception) -> Tuple[str, str, str]:
    from thickgen.failures import MeshLoadError

    if isinstance(exc, MeshLoadError):
        return exc.stage, exc.reason, exc.path
    return "render", f"{type(exc).__name__}: {exc}", ""
