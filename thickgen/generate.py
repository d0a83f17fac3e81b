"""Parallel shard generation: resume, crash tolerance, progress, manifest.

:func:`generate` plans the split (:mod:`thickgen.plan`), skips shards that are already
complete and valid, runs the rest as independent shard tasks (:func:`thickgen.worker.build_shard`)
on a joblib backend, and rebuilds ``_info.json``.

Backends
--------
* ``loky`` (default): a loky process pool driven directly (also for one worker), so that a
  worker that dies (segfault in a native library, OOM kill) or hangs past the hard timeout
  breaks only its shard: the shards that were in flight are rerun one at a time in a fresh
  worker; a model that kills the worker again is excluded (recorded in ``failures.jsonl``)
  and its shard is rebuilt without it.
* any other joblib backend (``threading``, ``multiprocessing``, ``dask``, ...) through
  ``joblib.parallel_config``. ``dask`` starts a ``distributed.LocalCluster`` with one
  single-threaded process per worker, or connects to ``dask_scheduler``. If a task fails
  by a worker's death, the unfinished shards fall back to the isolated loky path above.

Faults
------
* A model's fault (load or render error, a crash, a timeout repeated alone) leaves the model
  out; its views are re-drawn from the shard's reserve (:mod:`thickgen.plan`).
* A model's timeout in a shared pass is retried: the shard is rebuilt alone afterwards.
* A fault of the node (:class:`thickgen.failures.NodeFault`) stops the run
  (:class:`GenerateFault`) before anything built under it is committed or recorded.
* Runs lock the shards they build (:mod:`thickgen.locks`); workers die with the driver.

Output never depends on the backend, the number of workers, the shard range or when a
model failed.
"""

from __future__ import annotations

import logging
import os
import signal
import time
from concurrent.futures import FIRST_COMPLETED, wait
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional, Sequence, Tuple

from shards.manifest import build_manifest, write_manifest
from shards.schema import SCHEMA_VERSION, sample_fields
from thickgen.failures import FailureLog, NodeFault, exc_chain
from thickgen.locks import ShardLocks, manifest_lock
from thickgen.plan import (GenerateConfig, ShardPlan, parse_shard_range, plan_shards,
                           resolve_source, select_records)
from shards.progress import progress_bar
from thickgen.runstate import (current_model, done_records, failures_path,
                               load_exclusions, load_saved_config, read_progress,
                               remove_temporaries, save_config, save_exclusion, shard_status,
                               started_since, state_dir)
from thickgen.worker import ShardTask, build_shard_or_retry, worker_init

__all__ = ["GenerateConfig", "GenerateSummary", "GenerateInterrupted", "GenerateFault", "generate",
           "prepare_run", "default_workers", "rebuild_manifest", "dry_run", "worker_pids"]

log = logging.getLogger(__name__)



# ---------------------------------------------------------------------------- summary
@dataclass
class GenerateSummary:
    """What a run did."""

    planned_shards: int = 0
    selected_shards: int = 0
    written_shards: int = 0
    skipped_shards: int = 0
    written_samples: int = 0
    skipped_samples: int = 0
    failed_models: int = 0
    redrawn_views: int = 0
    short_samples: int = 0
    retried_alone: int = 0
    crashes: int = 0
    workers: int = 0
    interrupted: bool = False
    seconds: float = 0.0
    timings: Dict[str, float] = field(default_factory=dict)

    @property
    def samples_per_s(self) -> float:
        return self.written_samples / self.seconds if self.seconds > 0 else 0.0

    def line(self) -> str:
        short = f" ({self.short_samples} fewer than planned)" if self.short_samples else ""
        return (f"{self.written_samples} samples written in {self.written_shards} shards{short}, "
                f"{self.skipped_samples} skipped ({self.skipped_shards} shards already done), "
                f"{self.failed_models} models failed, {self.redrawn_views} views re-drawn "
                f"from other models, {self.seconds:.1f} s, {self.samples_per_s:.2f} samples/s")


class GenerateInterrupted(KeyboardInterrupt):
    """Ctrl-C during :func:`generate`; ``summary`` says what was committed before it."""

    def __init__(self, summary: GenerateSummary):
        super().__init__("generation interrupted")
        self.summary = summary


class GenerateFault(RuntimeError):
    """The run stopped on a fault of the node (:class:`~thickgen.failures.NodeFault`);
    ``summary`` says what was committed before it. Nothing built under the fault was
    committed or recorded as a model failure; rerunning on a healthy node resumes."""

    def __init__(self, fault: NodeFault, summary: GenerateSummary):
        super().__init__(fault.reason)
        self.fault = fault
        self.summary = summary


def default_workers() -> int:
    """The CPUs this process may run on (its affinity mask, as SLURM and taskset set it)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # no affinity API (macOS)
        return max(1, os.cpu_count() or 1)


# ---------------------------------------------------------------------------- manifest
def rebuild_manifest(out: str, plans: Optional[Sequence[ShardPlan]] = None,
                     config: Optional[GenerateConfig] = None) -> Dict[str, Any]:
    """Rebuild ``_info.json`` from the shards' done records.

    With ``plans`` (one split's full plan), that split lists only the planned shards whose
    record matches the plan; other splits are taken as recorded.
    """
    with manifest_lock(out):
        return _rebuild_manifest(out, plans, config)


def _rebuild_manifest(out, plans, config) -> Dict[str, Any]:
    planned = {p.name: p for p in plans} if plans else {}
    split_of_plan = plans[0].split if plans else None
    entries = []
    for split, name, rec in done_records(out):
        if split == split_of_plan:
            p = planned.get(name)
            if p is None or rec.get("fingerprint") != p.fingerprint:
                continue
        entries.append({"split": split, "name": name, "count": rec["count"],
                        "sha256": rec["sha256"], "size": rec["size"]})
    manifest = build_manifest(entries, name=config.name if config else "thickgen")
    for split, info in manifest["splits"].items():
        cfg = config if (config and split == config.split) else load_saved_config(out, split)
        if cfg is not None:
            info["thickgen"] = {
                "schema_version": SCHEMA_VERSION,
                "fields": sample_fields(cfg.sample.grid, cfg.sample.image_format),
                "rgb_size": cfg.sample.rgb_size, "thickness_size": cfg.sample.thickness_size,
                "grid": cfg.sample.grid, "config_sha256": cfg.fingerprint(),
            }
        if plans and split == split_of_plan:
            info["thickgen"]["planned_shards"] = len(plans)
            info["thickgen"]["planned_samples"] = sum(len(p.items) for p in plans)
            info["thickgen"]["complete"] = len(info["filenames"]) == len(plans)
    write_manifest(out, manifest)
    return manifest


# ---------------------------------------------------------------------------- running
class _Run:
    """Bookkeeping shared by the backends: results, failures, progress bar."""

    def __init__(self, config: GenerateConfig, summary: GenerateSummary, progress: bool,
                 total: int):
        self.config = config
        self.summary = summary
        self.flog = FailureLog(failures_path(config.out))
        self.bar = progress_bar(total=total, unit="sample", disable=not progress,
                                desc=f"generate {config.split}")
        self.credited: Dict[str, int] = {}
        self.hard_timeout = _hard_timeout(config)
        self.failed_ids = set()

    def credit(self, name: str, n: int) -> None:
        d = n - self.credited.get(name, 0)
        if d > 0:
            self.bar.update(d)
            self.credited[name] = n

    def finished(self, plan: ShardPlan, rec: Dict[str, Any]) -> None:
        self.credit(plan.name, len(plan.items))
        s = self.summary
        s.written_shards += 1
        s.written_samples += int(rec["count"])
        s.redrawn_views += int(rec.get("redrawn", 0))
        s.short_samples += max(0, len(plan.items) - int(rec["count"]))
        for k, v in (rec.get("timings") or {}).items():
            s.timings[k] = s.timings.get(k, 0.0) + float(v)
        for f in rec.get("failures", []):  # already in failures.jsonl (the worker wrote them)
            self.fail(f["id"], f["stage"], f["error"], f.get("path", ""), f.get("source", ""),
                      log_it=False)

    def settle(self, task: ShardTask, rec: Dict[str, Any]) -> bool:
        """Take one result of :func:`thickgen.worker.build_shard_or_retry` (every backend's
        task): a done record is counted; ``retry_alone`` (a model timed out in a shared pass)
        is logged and returns True: the shard is to be rebuilt alone."""
        if "retry_alone" in rec:
            log.warning("%s", rec["retry_alone"])
            self.summary.retried_alone += 1
            return True
        self.finished(task.plan, rec)
        return False

    def fail(self, model_id, stage, error, path="", source="", log_it=True) -> None:
        if log_it:
            self.flog.record(model_id, stage, error, path=path, source=source)
        if model_id not in self.failed_ids:
            self.failed_ids.add(model_id)
            self.summary.failed_models += 1
            self.bar.set_postfix(failed=self.summary.failed_models)

    def poll(self, plans: Sequence[ShardPlan]) -> None:
        for p in plans:
            ev = read_progress(self.config.out, p.name)
            done = [e for e in ev if e.get("event") == "done"]
            if done:
                self.credit(p.name, int(done[-1].get("samples", 0)))

    def close(self):
        self.bar.close()


def _hard_timeout(config: GenerateConfig) -> float:
    return 0.0 if config.model_timeout_s <= 0 else 1.5 * config.model_timeout_s + 30.0


def _run_loky(run: _Run, tasks: List[ShardTask], workers: int) -> List[Tuple[ShardTask, str]]:
    """Run tasks on a loky pool; returns (task, reason) of tasks to rerun alone: broken by a
    worker's death (reason: the error) or stopped by a model's timeout (``RETRY_ALONE``)."""
    from joblib.externals.loky import ProcessPoolExecutor

    # a private pool, not loky's process-wide reusable executor: joblib.Parallel reuses that
    # one and breaks on an executor it did not create (and a worker killed here must not
    # break someone else's pool); its workers die with this process (even by kill -9)
    executor = ProcessPoolExecutor(max_workers=max(1, workers), timeout=60,
                                   env=_worker_env(workers), initializer=worker_init,
                                   initargs=(os.getpid(),))
    try:
        return _drive_loky(run, executor, tasks)
    finally:
        executor.shutdown(wait=True, kill_workers=True)


RETRY_ALONE = "retry alone"
HARD_TIMEOUT = "hard timeout"


def _drive_loky(run: _Run, executor, tasks: List[ShardTask]) -> List[Tuple[ShardTask, str]]:
    cfg = run.config
    since = time.time()
    futures = {executor.submit(build_shard_or_retry, t): t for t in tasks}
    broken: List[Tuple[ShardTask, str]] = []
    pending = set(futures)
    hard = run.hard_timeout
    killed = {}
    while pending:
        done, pending = wait(pending, timeout=0.5, return_when=FIRST_COMPLETED)
        for fut in done:
            t = futures[fut]
            exc = fut.exception()
            if exc is None:
                if run.settle(t, fut.result()):
                    broken.append((t, RETRY_ALONE))
            elif _is_worker_death(exc):
                broken.append((t, HARD_TIMEOUT if t.plan.name in killed else str(exc)))
            else:
                raise exc
        # only progress files of attempts begun in this round (not stale ones of a killed run)
        running = [futures[f] for f in pending
                   if started_since(cfg.out, futures[f].plan.name, since, inside=False)]
        run.poll([t.plan for t in running])
        if hard:
            pids = worker_pids(executor)
            for t in running:
                p = t.plan
                cur = current_model(cfg.out, p.name)
                if (cur and cur[1] and int(cur[1]) in pids and p.name not in killed
                        and time.time() - cur[2] > hard):
                    killed[p.name] = cur[0]
                    if t.isolated:  # alone on the node and still stuck: the model's fault
                        log.warning("model %s in %s exceeded the hard timeout (%.0f s) running "
                                    "alone: killing worker %s", cur[0], p.name, hard, cur[1])
                        save_exclusion(cfg.out, p.name, cur[0], f"timed out after {hard:.0f} s")
                        run.fail(cur[0], "timeout",
                                 f"worker killed after {hard:.0f} s (hard timeout)")
                    else:
                        log.warning("model %s in %s exceeded the hard timeout (%.0f s): killing "
                                    "worker %s; the shard is retried alone", cur[0], p.name,
                                    hard, cur[1])
                        run.summary.retried_alone += 1
                    try:
                        os.kill(int(cur[1]), signal.SIGKILL)
                    except (ProcessLookupError, PermissionError):
                        pass
    return broken


def worker_pids(executor) -> set:
    """The pids of a loky pool's live workers (the hard timeout kills only those).

    loky has no public API for it: this reads ``executor._processes`` (pid -> process), which
    ``tests/test_generate.py::test_worker_pids_are_the_pools_workers`` checks against the pids
    the workers report, so a loky release that changes it fails that test instead of silently
    disabling the hard timeout."""
    procs = getattr(executor, "_processes", None)
    if procs is None:
        raise RuntimeError("this loky version has no executor._processes: the hard timeout "
                           "cannot tell its workers (see thickgen.generate.worker_pids)")
    return {int(pid) for pid in dict(procs)}


def _worker_env(workers: int) -> Dict[str, str]:
    """Environment of loky workers: share the cores between the workers' software
    rasterisers (Mesa llvmpipe spawns one thread per core in every process otherwise)."""
    # one BLAS/OpenMP thread per worker (as Dask's nanny does): the parallelism is across
    # workers, and results must not depend on a thread count
    env = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    if "LP_NUM_THREADS" not in os.environ:
        env["LP_NUM_THREADS"] = str(max(1, default_workers() // max(1, workers)))
    return env


def _is_worker_death(exc: BaseException) -> bool:
    names = {type(e).__name__ for e in exc_chain(exc)}
    return bool(names & {"TerminatedWorkerError", "BrokenProcessPool", "KilledWorker",
                         "ShutdownExecutorError", "CommClosedError"})


def _task(config: GenerateConfig, plan: ShardPlan, attempt: int = 0,
          isolated: bool = False) -> ShardTask:
    return ShardTask(config, plan, frozenset(load_exclusions(config.out, plan.name)), attempt,
                     isolated)


def _isolate(run: _Run, tasks: List[Tuple[ShardTask, str]], max_attempts: int) -> None:
    """Rerun shards one at a time, alone (a model's timeout now counts as its failure);
    exclude models that kill the worker again."""
    cfg = run.config
    for t, _ in tasks:
        attempt = 0
        while True:
            attempt += 1
            broken = _run_loky(run, [_task(cfg, t.plan, attempt, isolated=True)], 1)
            if not broken:
                break
            run.summary.crashes += 1
            if broken[0][1] == HARD_TIMEOUT:  # excluded and recorded when it was killed
                continue
            cur = current_model(cfg.out, t.plan.name)
            if cur is None or attempt >= max_attempts:
                raise RuntimeError(f"shard {t.plan.name}: worker died {attempt} times "
                                   f"outside any model (last error: "
                                   f"{_death_reason(broken[0][1])})")
            model_id = cur[0]
            rec = next(r for r in (*(it.record for it in t.plan.items), *t.plan.reserve)
                       if r.id == model_id)
            reason = (f"worker process died while processing this model "
                      f"({_death_reason(broken[0][1])})")
            log.warning("model %s (%s) crashed its worker; rebuilding %s without it",
                        model_id, rec.path, t.plan.name)
            save_exclusion(cfg.out, t.plan.name, model_id, reason)
            run.fail(model_id, "crash", reason, str(rec.path), rec.source)


def _death_reason(msg: str) -> str:
    return " ".join(msg.split())[:200] or "terminated"


def _run_joblib(run: _Run, tasks: List[ShardTask], workers: int, backend: str,
                dask_scheduler: Optional[str]) -> List[Tuple[ShardTask, str]]:
    """Run tasks on any joblib backend; returns the tasks left unfinished by an error."""
    import joblib

    client = cluster = None
    if backend == "dask":
        from distributed import Client, LocalCluster

        if dask_scheduler:
            client = Client(dask_scheduler)
        else:
            cluster = LocalCluster(n_workers=max(1, workers), threads_per_worker=1,
                                   processes=True, dashboard_address=None)
            client = Client(cluster)
    left = {t.plan.name: t for t in tasks}
    retry: List[Tuple[ShardTask, str]] = []
    try:
        with joblib.parallel_config(backend=backend, n_jobs=max(1, workers)):
            # results as they come where the backend can (progress, early retries); the
            # multiprocessing backend returns only the whole list
            active, _ = joblib.parallel.get_active_backend()
            as_ = ("generator_unordered" if getattr(active, "supports_return_generator", False)
                   else "list")
            try:
                gen = joblib.Parallel(return_as=as_, **_fresh_processes(backend, workers))(
                    joblib.delayed(build_shard_or_retry)(t) for t in tasks)
                for rec in gen:
                    t = left.pop(rec["name"])
                    if run.settle(t, rec):
                        retry.append((t, RETRY_ALONE))
            except Exception as exc:  # a worker died (or the cluster went away)
                if not _is_worker_death(exc):
                    raise
                log.warning("backend %s lost a worker (%s); finishing %d shards in isolated "
                            "processes", backend, type(exc).__name__, len(left))
                return retry + [(t, f"{type(exc).__name__}: {exc}") for t in left.values()]
    finally:
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()
    return retry


def _fresh_processes(backend: str, workers: int) -> Dict[str, Any]:
    """``joblib.Parallel`` arguments that start the ``multiprocessing`` backend's workers as
    fresh interpreters (``spawn``) instead of forks of this process (joblib's default on
    Linux) when this process has rendered (:func:`render.rgb.gl_started_in_process`), unless
    ``JOBLIB_START_METHOD`` says how to start them.

    A fork copies only the calling thread: after a render here, Mesa llvmpipe's rasteriser
    threads are missing in the child, whose first render waits forever on one, in native
    code where neither the model timeout (``SIGALRM``) nor the hard timeout (loky only) can
    stop it. loky and dask workers are fresh interpreters already. Spawned workers import
    the calling script again: a script that renders before such a run must guard its call
    with ``if __name__ == "__main__":`` (one that does not render keeps forked workers)."""
    from render.rgb import gl_started_in_process

    if (backend != "multiprocessing" or os.environ.get("JOBLIB_START_METHOD", "").strip()
            or not gl_started_in_process()):
        return {}
    import multiprocessing

    return {"backend": multiprocessing.get_context("spawn"), "n_jobs": max(1, workers)}


@dataclass
class PreparedRun:
    config: GenerateConfig
    plans: List[ShardPlan]
    selected: List[ShardPlan]
    records: list
    discovery_failures: list = field(default_factory=list)  # thickgen.failures.Failure


def prepare_run(config: GenerateConfig, shard_range: Optional[str] = None) -> PreparedRun:
    """Open the source, list its records and plan the shards (no output written)."""
    source = resolve_source(config.source, **config.source_options)
    records = select_records(source, config)
    plans = plan_shards(config, records)
    lo, hi = parse_shard_range(shard_range, len(plans))
    try:  # models found but unusable at discovery (e.g. a model folder without its file)
        found_bad = list(getattr(source, "failures", None) or [])
    except Exception as exc:  # a plugin's property: never fatal
        log.warning("%s: cannot read discovery failures (%s)", config.source, exc)
        found_bad = []
    return PreparedRun(config, plans, plans[lo:hi], records, found_bad)


def _record_discovery_failures(run: "_Run", failures: Sequence[Any]) -> None:
    """Put the source's discovery failures into ``failures.jsonl`` (once per output folder)."""
    if not failures:
        return
    logged = {(f.id, f.stage) for f in run.flog.read()}
    for f in failures:
        fid, stage = str(getattr(f, "id", "")), str(getattr(f, "stage", "discover"))
        run.fail(fid, stage, str(getattr(f, "error", "")), str(getattr(f, "path", "")),
                 str(getattr(f, "source", "")), log_it=(fid, stage) not in logged)
        logged.add((fid, stage))


def _make_out(out: str) -> None:
    """Create the output folder (and ``_state``), or a ``ValueError`` naming the path."""
    if os.path.exists(out) and not os.path.isdir(out):
        raise ValueError(f"output {out} exists and is not a folder")
    try:
        os.makedirs(state_dir(out), exist_ok=True)
    except OSError as exc:
        raise ValueError(f"cannot create output folder {out}: {exc.strerror or exc}") from exc
    if not os.access(out, os.W_OK | os.X_OK):
        raise ValueError(f"output folder {out} is not writable")


def generate(config: GenerateConfig, *, workers: Optional[int] = None, backend: str = "loky",
             shard_range: Optional[str] = None, dask_scheduler: Optional[str] = None,
             check: str = "checksum", progress: bool = True,
             max_crash_attempts: int = 20,
             hard_timeout_s: Optional[float] = None) -> GenerateSummary:
    """Generate (or resume) one split.

    Parameters
    ----------
    config : GenerateConfig
    workers : int, optional
        Parallel workers (default: the CPUs in this process's affinity mask); never more
        than the shards to build.
    backend : str
        ``'loky'`` (default) or any joblib backend name (``'dask'``, ``'threading'``...);
        ``'multiprocessing'`` workers are spawned, not forked, once this process has rendered
        (:func:`_fresh_processes`).
    shard_range : str, optional
        ``'A:B'``: only shards A (inclusive) to B (exclusive) of the plan.
    dask_scheduler : str, optional
        Address of a running Dask scheduler (``tcp://host:8786``) for ``backend='dask'``.
    check : {'checksum', 'size', 'exists'}
        How existing shards are validated before being skipped.
    hard_timeout_s : float, optional
        Seconds after which a worker stuck in one model (in native code, where the soft
        ``model_timeout_s`` alarm cannot interrupt it) is killed (loky backend); its shard is
        rebuilt alone, where a second hard timeout records the model as timed out. Default
        ``1.5 * model_timeout_s + 30``; 0 disables.

    Returns
    -------
    GenerateSummary

    Raises
    ------
    GenerateFault
        A fault of the node (:class:`~thickgen.failures.NodeFault`: no working renderer,
        ``ImportError``, ``MemoryError``, a full disk...): the run stopped; ``.summary`` says
        what was committed before it.
    thickgen.locks.ShardsBusy
        Another run holds some of the selected shards (a ``ValueError``).
    GenerateInterrupted
        Ctrl-C / SIGTERM.
    """
    t0 = time.perf_counter()
    if workers is not None and int(workers) < 0:
        raise ValueError(f"workers must be a positive integer (0 or None: the CPUs of this "
                         f"process's affinity mask), got {workers}")
    workers = int(workers or default_workers())
    # an absolute path: workers may run elsewhere
    config = config.with_(out=os.path.abspath(os.path.expanduser(config.out)))
    _make_out(config.out)
    prep = prepare_run(config, shard_range)
    save_config(config)
    summary = GenerateSummary(planned_shards=len(prep.plans), selected_shards=len(prep.selected))
    with ShardLocks(config.out, config.split) as locks:
        todo = _claim_shards(prep, check, summary, locks)
        if not prep.selected:
            log.warning("--shard-range %s selects no shards: the plan has %d (0:%d)",
                        shard_range, len(prep.plans), len(prep.plans))
        # never more workers than shards: a shard is the unit of work
        summary.workers = max(1, min(workers, len(todo)))
        log.info("%d shards planned, %d selected, %d to do, %d workers", len(prep.plans),
                 len(prep.selected), len(todo), summary.workers)
        run = _Run(config, summary, progress, sum(len(p.items) for p in todo))
        if hard_timeout_s is not None:
            run.hard_timeout = float(hard_timeout_s)
        _run_or_stop(run, prep, todo, t0, backend, dask_scheduler, max_crash_attempts)
        rebuild_manifest(config.out, prep.plans, config)
    summary.seconds = time.perf_counter() - t0
    return summary


def _run_or_stop(run: _Run, prep: PreparedRun, todo: List[ShardPlan], t0: float, backend: str,
                 dask_scheduler: Optional[str], max_crash_attempts: int) -> None:
    """Run the shards to do; on Ctrl-C or a node fault, list what was committed and raise
    :class:`GenerateInterrupted` / :class:`GenerateFault` with the summary."""
    summary = run.summary
    try:
        _record_discovery_failures(run, prep.discovery_failures)
        _run_rounds(run, todo, summary.workers, backend, dask_scheduler, max_crash_attempts)
    except KeyboardInterrupt:
        # Ctrl-C: the workers are gone (their pool was shut down on the way out) and
        # shards in flight never became visible; list the committed ones so the output
        # is usable, then let the interrupt through (rerunning the command resumes)
        summary.interrupted = True
        _stop(run, todo, prep.plans)
        summary.seconds = time.perf_counter() - t0
        raise GenerateInterrupted(summary) from None
    except NodeFault as fault:
        # the node, not the models: nothing built under it is committed or recorded as
        # a model failure; the shards committed before it stay (a rerun resumes)
        _stop(run, todo, prep.plans)
        summary.seconds = time.perf_counter() - t0
        raise GenerateFault(fault, summary) from fault
    finally:
        run.close()


def _claim_shards(prep: PreparedRun, check: str, summary: GenerateSummary,
                  locks: ShardLocks) -> List[ShardPlan]:
    """The selected shards that are not done yet (done ones are counted as skipped), locked
    for this run and cleaned of a killed writer's temporaries."""
    out = prep.config.out
    todo: List[ShardPlan] = []
    for p in prep.selected:
        rec = shard_status(out, p, check)
        if rec is not None:
            summary.skipped_shards += 1
            summary.skipped_samples += int(rec["count"])
        else:
            todo.append(p)
    # one run per shard: a second run on these shards refuses (disjoint ranges run on)
    locks.acquire([(p.index, p.name) for p in todo])
    for p in todo:
        # a killed writer's temporaries, and what is left of an older build of the shard
        remove_temporaries(out, p.name, stale=True)
    return todo


def _run_rounds(run: _Run, todo: List[ShardPlan], workers: int, backend: str,
                dask_scheduler: Optional[str], max_crash_attempts: int) -> None:
    """Run the shards on the pool; shards broken by a worker's death, or stopped by a
    model's timeout, are rebuilt one at a time, alone (:func:`_isolate`)."""
    config, summary = run.config, run.summary
    queue = [_task(config, p) for p in todo]
    while queue:
        round_start = time.time()
        if backend == "loky":
            broken = _run_loky(run, queue, workers)
        else:
            broken = _run_joblib(run, queue, workers, backend, dask_scheduler)
        if not broken:
            break
        retry = [(t, why) for t, why in broken if why == RETRY_ALONE]
        dead = [(t, why) for t, why in broken if why != RETRY_ALONE]
        if dead:
            summary.crashes += 1
        # shards that were being worked on when the worker died are suspects: rerun them
        # one at a time; the others were only cancelled and go back to the pool
        suspects = [(t, why) for t, why in dead
                    if why == HARD_TIMEOUT or started_since(config.out, t.plan.name, round_start)]
        rest = [t for t, why in dead if (t, why) not in suspects]
        if dead and not suspects:
            suspects, rest = dead, []
        _isolate(run, retry + suspects, max_crash_attempts)
        queue = [_task(config, t.plan) for t in rest]


def _stop(run: _Run, todo: Sequence[ShardPlan], plans: Sequence[ShardPlan]) -> None:
    """After an interrupt or a node fault: count what was committed (a worker may have
    committed a shard whose result never came back), clean temporaries, list the shards."""
    run.close()
    s = run.summary
    s.written_shards = s.written_samples = 0
    for p in todo:
        remove_temporaries(run.config.out, p.name)
        rec = shard_status(run.config.out, p, "size")
        if rec is not None:
            s.written_shards += 1
            s.written_samples += int(rec["count"])
    try:
        rebuild_manifest(run.config.out, plans, run.config)
    except OSError as exc:  # a full disk may refuse the manifest too; the next run rebuilds it
        log.warning("cannot rebuild the manifest: %s", exc)


# ---------------------------------------------------------------------------- dry run
def dry_run(config: GenerateConfig, shard_range: Optional[str] = None, workers: Optional[int] = None,
            measure: int = 4) -> Dict[str, Any]:
    """The plan with estimates: shards, samples, models, disk and time from ``measure``
    samples built in this process (0 skips the measurement)."""
    import numpy as np

    from thickgen.worker import _STATE

    workers = int(workers or default_workers())
    prep = prepare_run(config, shard_range)
    n = sum(len(p.items) for p in prep.selected)
    info: Dict[str, Any] = {
        "source": config.source, "models": len(prep.records),
        "planned_shards": len(prep.plans), "selected_shards": len(prep.selected),
        "samples": n, "workers": workers,
        "first_shard": prep.selected[0].name if prep.selected else None,
        "last_shard": prep.selected[-1].name if prep.selected else None,
    }
    if measure and prep.selected:
        items = []
        for p in prep.selected:
            items.extend(p.items)
            if len(items) >= measure:
                break
        items = sorted(items[:measure], key=lambda it: (it.record.id, it.view))
        from thickgen.sample import build_sample

        scfg = config.sample
        source = _STATE.source(config)
        renderer = _STATE.get_renderer()
        nbytes, times = 0, []
        for it in items:
            t = time.perf_counter()
            loaded, tracer, pts = _STATE.model(source, it.record)
            s = build_sample(loaded, tracer, pts, renderer, scfg, it.seed, view_index=it.view,
                             run_seed=config.seed)
            times.append(time.perf_counter() - t)
            nbytes += sum(len(v) + 1024 for k, v in s.items() if not k.startswith("__"))
        per_s = float(np.median(times[1:] if len(times) > 2 else times))
        info.update(measured_samples=len(items), seconds_per_sample=per_s,
                    bytes_per_sample=nbytes / len(items),
                    estimated_bytes=int(nbytes / len(items) * n),
                    estimated_seconds=per_s * n / workers)
    return info
