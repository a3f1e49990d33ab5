"""Where plans run: the :class:`Executor` interface and :class:`LocalProcessExecutor`, a pool of spawned worker
processes on this machine (a distributed engine can implement the same interface later).

Each worker has its own pair of pipes (task in, messages out) and its own cancel flag in shared memory, so a
worker can be killed without harming the others. A worker streams ``("event", task_id, event)`` messages while
it plans and ends each task with ``("done", task_id, outcome)`` on the same pipe, so a task's events always
arrive before its outcome. One I/O thread in the server reads all pipes, watches the processes, and enforces
two deadlines: a cancelled task that has not stopped by itself within ``cancel_grace_s`` has its worker killed
(and replaced), so a cancel stops the planner within that grace whatever stage it is in; a task that outlives
its hard deadline (budget + grace) is cancelled the same way and reported as ``timeout``.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import multiprocessing.connection as mpc
import os
import threading
import time
from dataclasses import dataclass, field
from multiprocessing.process import BaseProcess
from typing import TYPE_CHECKING, Any, Protocol

from kinopt.core.errors import ErrorCode, ErrorDetail
from kinopt.ocp.cache import DEFAULT_MAX_BYTES, DEFAULT_MAX_ENTRIES, CacheStats
from kinopt.planning.resources import ResourceLimits
from kinopt.service.errors import ServiceErrorCode
from kinopt.service.tasks import Task, TaskOutcome

if TYPE_CHECKING:
    from kinopt.service.settings import Settings

log = logging.getLogger(__name__)

_TIMED_OUT = ErrorDetail(ErrorCode.TIMEOUT, "the plan outlived its budget and was stopped")
_CANCELLED = ErrorDetail(ErrorCode.CANCELLED, "cancelled")


@dataclass(frozen=True)
class WorkerConfig:
    """What a worker process is told at start-up (from the server's ``Settings``; the worker reads no
    environment): its logging, whether it warms up replans while idle (``service.worker.after_task``), the
    resource limits its plans are checked against (``planning.resources``) and its NLP cache's bounds
    (``ocp.cache``)."""

    log_level: str = "INFO"
    log_format: str = "json"
    replan_warm_up: bool = True
    resources: ResourceLimits = field(default_factory=ResourceLimits)
    nlp_cache_entries: int = DEFAULT_MAX_ENTRIES
    nlp_cache_bytes: int = DEFAULT_MAX_BYTES

    @classmethod
    def from_settings(cls, settings: Settings) -> WorkerConfig:
        return cls(
            settings.log_level,
            settings.log_format,
            settings.replan_warm_up,
            settings.resource_limits(),
            settings.nlp_cache_entries,
            settings.nlp_cache_bytes,
        )


@dataclass(frozen=True)
class PoolStats:
    """What the pool reports for ``/metrics``: the NLP caches of the live workers (entries and estimated bytes
    now, summed), the caches' hits, misses (builds), evictions and rejections since the pool started (a
    replaced worker's counts are kept), and the worker processes that died on their own (not killed on
    purpose after a cancel or a deadline)."""

    nlp_entries: int = 0
    nlp_bytes: int = 0
    nlp_hits: int = 0
    nlp_misses: int = 0
    nlp_evictions: int = 0
    nlp_rejected: int = 0
    worker_crashes: int = 0


class CacheTotals:
    """A pool's NLP-cache counts, summed over its workers' reports (each report is cumulative for its worker;
    a replaced worker's counts are kept)."""

    def __init__(self) -> None:
        self.counts = {"hits": 0, "misses": 0, "evictions": 0, "rejected": 0}

    def add(self, last: CacheStats | None, stats: CacheStats) -> CacheStats:
        """Count what a worker's cache counted since its ``last`` report; returns ``stats`` (its new last)."""
        for name in self.counts:
            self.counts[name] += max(0, getattr(stats, name) - (getattr(last, name) if last else 0))
        return stats

    def pool_stats(self, live: list[CacheStats], crashes: int) -> PoolStats:
        """The :class:`PoolStats` of the live workers' caches ``live`` and ``crashes`` worker crashes."""
        t = self.counts
        return PoolStats(
            sum(c.entries for c in live),
            sum(c.bytes for c in live),
            t["hits"],
            t["misses"],
            t["evictions"],
            t["rejected"],
            crashes,
        )


class TaskSink(Protocol):
    """Receives what the executor reports, from its I/O thread. Must not block for long."""

    def on_events(self, task_id: str, events: list[dict[str, Any]]) -> None: ...
    def on_done(self, task_id: str, outcome: TaskOutcome) -> None: ...
    def on_capacity(self) -> None: ...
    def on_pool(self, stats: PoolStats) -> None: ...


class Executor(Protocol):
    """Runs tasks (``service.tasks``) by task id; at most ``workers`` at a time."""

    @property
    def workers(self) -> int: ...
    def start(self, sink: TaskSink) -> None: ...
    def idle(self) -> int: ...
    def busy(self) -> int: ...
    def submit(self, task_id: str, task: Task, hard_deadline_s: float, events: bool = True) -> bool: ...
    def cancel(self, task_id: str) -> bool: ...
    def shutdown(self, timeout_s: float = 10.0) -> None: ...


# --- the worker process ------------------------------------------------------------------------------------
class SharedFlag:
    """A cancel flag in shared memory: ``is_set()`` is a plain memory read (no lock, no IPC), cheap enough for
    the planner to poll every iteration."""

    def __init__(self, value: Any) -> None:  # a ctypes c_byte in shared memory
        self._value = value

    def is_set(self) -> bool:
        return bool(self._value.value)

    def set(self) -> None:
        self._value.value = 1

    def clear(self) -> None:
        self._value.value = 0


def _watch_parent() -> None:
    """Exit when the server process dies (e.g. SIGKILL), instead of planning for nobody."""
    parent = multiprocessing.parent_process()
    if parent is None:
        return
    mpc.wait([parent.sentinel])
    os._exit(0)


def worker_main(
    worker_id: int,
    tasks: mpc.Connection,
    out: mpc.Connection,
    flag_value: Any,
    config: WorkerConfig,
) -> None:
    """Entry point of a worker process: warm up, then run tasks until the pipe closes or ``None`` arrives."""
    # Process set-up, not configuration: one thread per worker (the pool already has a process per core, so
    # BLAS/OpenMP threads would only oversubscribe the machine). Set before numpy is first imported in this
    # process, which is why the worker module (it imports numpy) is imported only below.
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    from kinopt.service.logs import configure_logging, job_id_var
    from kinopt.service.worker import after_task, cache_stats, run_task, warm_up

    configure_logging(config.log_level, config.log_format)
    threading.Thread(target=_watch_parent, name="watch-parent", daemon=True).start()
    flag = SharedFlag(flag_value)
    warm_up(config.nlp_cache_entries, config.nlp_cache_bytes)
    out.send(("ready", None, None))
    while True:
        try:
            msg = tasks.recv()
        except (EOFError, OSError):
            break
        if msg is None:
            break
        task_id, task, want_events = msg
        token = job_id_var.set(task_id)
        try:
            sink = ThrottledEvents(out, task_id) if want_events else None
            outcome = run_task(task, flag, sink, config.resources)
            if sink is not None:
                sink.flush()
            # The cache as the task left it, before its answer: /metrics is current once the answer is in.
            out.send(("stats", task_id, cache_stats()))
            out.send(("done", task_id, outcome))
            # idle-time work; a task sent meanwhile waits in the pipe
            if after_task(task, outcome, replan_warm_up=config.replan_warm_up) is not None:
                out.send(("stats", None, cache_stats()))
        except (BrokenPipeError, OSError):
            break
        finally:
            job_id_var.reset(token)


class MessageOut(Protocol):
    """Where a worker's messages go: its pipe here, the task's stream in a Ray actor (``service.ray_executor``)."""

    def send(self, obj: Any) -> None: ...


class ThrottledEvents:
    """The progress sink of one task: sends every event to the server, except that OCP iterations (dozens per
    second) are coalesced to at most one per ``ITERATION_PERIOD_S``, the latest; a pending iteration is sent
    before the next event of another kind, so the order is kept."""

    ITERATION_PERIOD_S = 0.1

    def __init__(self, out: MessageOut, task_id: str) -> None:
        self.out, self.task_id = out, task_id
        self.pending: dict[str, Any] | None = None
        self.last_sent = 0.0

    def __call__(self, event: Any) -> None:
        ev = event.to_dict()
        now = time.monotonic()
        if ev["kind"] == "ocp_iteration":
            if now - self.last_sent < self.ITERATION_PERIOD_S:
                self.pending = ev
                return
        else:
            self.flush()
        self.pending = None
        self.last_sent = now
        self.out.send(("event", self.task_id, ev))

    def flush(self) -> None:
        if self.pending is not None:
            self.out.send(("event", self.task_id, self.pending))
            self.pending = None


# --- the pool, server side ---------------------------------------------------------------------------------
@dataclass
class _Worker:
    worker_id: int
    process: BaseProcess
    tasks: mpc.Connection
    out: mpc.Connection
    flag: SharedFlag
    ready: bool = False
    task_id: str | None = None
    started: float = 0.0
    hard_deadline: float = float("inf")
    kill_at: float = float("inf")  # set by cancel(): past it, the worker is killed
    timed_out: bool = False
    cancel_requested: bool = False
    dead: bool = False
    cache: CacheStats | None = None  # its NLP cache as last reported


class LocalProcessExecutor:
    """:class:`Executor` on spawned local processes (spawn: workers share no threads or locks with the
    server's event loop; each imports CasADi and FCL once and keeps its NLP cache between tasks)."""

    def __init__(self, workers: int, cancel_grace_s: float = 0.1, config: WorkerConfig | None = None) -> None:
        self._n = workers
        self._grace = cancel_grace_s
        self.config = config or WorkerConfig()
        self._ctx = multiprocessing.get_context("spawn")
        self._lock = threading.Lock()
        self._workers: list[_Worker] = []
        self._sink: TaskSink | None = None
        self._closing = False
        self._thread: threading.Thread | None = None
        self._wake_r, self._wake_w = self._ctx.Pipe(duplex=False)
        self._next_id = 0
        # Counts of the workers' caches and of crashes since the pool started: what a worker adds is kept when
        # it is replaced (a fresh process starts from zero), so these only grow.
        self._cache_totals = CacheTotals()
        self._crashes = 0

    @property
    def workers(self) -> int:
        return self._n

    def start(self, sink: TaskSink) -> None:
        self._sink = sink
        with self._lock:
            self._workers = [self._spawn() for _ in range(self._n)]
        self._thread = threading.Thread(target=self._loop, name="executor-io", daemon=True)
        self._thread.start()

    def _spawn(self) -> _Worker:
        task_r, task_w = self._ctx.Pipe(duplex=False)
        out_r, out_w = self._ctx.Pipe(duplex=False)
        value = self._ctx.Value("b", 0, lock=False)
        self._next_id += 1
        proc = self._ctx.Process(
            target=worker_main,
            args=(self._next_id, task_r, out_w, value, self.config),
            name=f"kinopt-worker-{self._next_id}",
            daemon=True,
        )
        proc.start()
        task_r.close()  # the child holds its own ends now
        out_w.close()
        return _Worker(self._next_id, proc, task_w, out_r, SharedFlag(value))

    def idle(self) -> int:
        with self._lock:
            return sum(1 for w in self._workers if w.ready and not w.dead and w.task_id is None)

    def busy(self) -> int:
        with self._lock:
            return sum(1 for w in self._workers if w.task_id is not None)

    def submit(self, task_id: str, task: Task, hard_deadline_s: float, events: bool = True) -> bool:
        """Start ``task_id`` on an idle worker now (``events``: report its progress). False if none is idle
        (or the pool is closing)."""
        with self._lock:
            if self._closing:
                return False
            for w in self._workers:
                if w.ready and not w.dead and w.task_id is None:
                    w.flag.clear()
                    try:
                        w.tasks.send((task_id, task, events))
                    except OSError:
                        continue  # it just died; the I/O thread replaces it
                    w.task_id, w.started = task_id, time.monotonic()
                    w.hard_deadline = w.started + hard_deadline_s
                    w.kill_at, w.timed_out, w.cancel_requested = float("inf"), False, False
                    return True
        return False

    def cancel(self, task_id: str) -> bool:
        """Raise the task's cancel flag; the worker is killed if the planner has not stopped within the grace."""
        with self._lock:
            for w in self._workers:
                if w.task_id == task_id:
                    w.flag.set()
                    w.cancel_requested = True
                    w.kill_at = min(w.kill_at, time.monotonic() + self._grace)
                    self._wake()
                    return True
        return False

    def _wake(self) -> None:
        with contextlib.suppress(OSError):
            self._wake_w.send(None)

    # --- I/O thread --------------------------------------------------------------------------------------
    def _loop(self) -> None:
        while True:
            with self._lock:
                if self._closing and all(w.task_id is None for w in self._workers):
                    return
                live = [w for w in self._workers if not w.dead]
                waitables: list[Any] = [self._wake_r]
                for w in live:
                    waitables += [w.out, w.process.sentinel]
                horizon = min([float("inf")] + [min(w.kill_at, w.hard_deadline) for w in live])
            timeout = max(0.0, min(0.5, horizon - time.monotonic()))
            try:
                ready = mpc.wait(waitables, timeout=timeout)
            except OSError:
                ready = []
            calls: list[tuple[str, Any]] = []
            with self._lock:
                if self._wake_r in ready:
                    while self._wake_r.poll():
                        self._wake_r.recv()
                for i, w in enumerate(list(self._workers)):
                    if w.dead:
                        continue
                    if w.out in ready or w.out.poll():
                        self._drain(w, calls)
                    if not w.process.is_alive():
                        self._drain(w, calls)
                        self._replace(i, w, calls, crashed=True)
                now = time.monotonic()
                for i, w in enumerate(list(self._workers)):
                    if w.dead or w.task_id is None:
                        continue
                    if now >= w.hard_deadline and not w.cancel_requested:
                        log.warning("task %s passed its hard deadline: cancelling", w.task_id)
                        w.flag.set()
                        w.cancel_requested, w.timed_out = True, True
                        w.kill_at = now + self._grace
                    if now >= w.kill_at:
                        self._drain(w, calls)
                        if w.task_id is not None:
                            log.warning(
                                "task %s did not stop within %.3f s: killing its worker",
                                w.task_id,
                                self._grace,
                            )
                            w.process.kill()  # SIGKILL: the planner runs no further instruction
                            self._replace(i, w, calls, crashed=False)
                retired = [(i, w) for i, w in enumerate(self._workers) if w.dead and not self._closing]
            # Report first (a cancel answers as soon as the worker is killed), then reap and replace the dead
            # workers outside the lock: spawning a process takes a while on a loaded machine.
            self._dispatch(calls)
            for i, w in retired:
                w.process.join(5.0)
                fresh = self._spawn()
                with self._lock:
                    if self._closing or self._workers[i] is not w:
                        fresh.process.kill()
                        fresh.process.join(5.0)
                        for conn in (fresh.tasks, fresh.out):
                            conn.close()
                    else:
                        self._workers[i] = fresh

    def _drain(self, w: _Worker, calls: list[tuple[str, Any]]) -> None:
        while True:
            try:
                if not w.out.poll():
                    return
                kind, task_id, payload = w.out.recv()
            except (EOFError, OSError):
                return
            if kind == "ready":
                w.ready = True
                calls.append(("capacity", None))
            elif kind == "event":
                calls.append(("event", (task_id, payload)))
            elif kind == "stats":
                self._count_cache(w, payload)
                calls.append(("pool", None))
            elif kind == "done":
                outcome: TaskOutcome = payload
                if w.timed_out:
                    outcome = TaskOutcome(None, _TIMED_OUT, 504, outcome.elapsed_s, cancelled=True)
                w.task_id, w.kill_at, w.hard_deadline = None, float("inf"), float("inf")
                calls.append(("done", (task_id, outcome)))
                calls.append(("capacity", None))

    def _count_cache(self, w: _Worker, stats: CacheStats) -> None:
        """Add what a worker's cache counted since its last report to the pool's totals (the lock is held)."""
        w.cache = self._cache_totals.add(w.cache, stats)

    def pool_stats(self) -> PoolStats:
        """The live workers' NLP caches and the pool's counts (see :class:`PoolStats`)."""
        with self._lock:
            live = [w.cache for w in self._workers if not w.dead and w.cache is not None]
            return self._cache_totals.pool_stats(live, self._crashes)

    def _replace(self, i: int, w: _Worker, calls: list[tuple[str, Any]], crashed: bool) -> None:
        if w.task_id is not None:
            elapsed = time.monotonic() - w.started
            if w.timed_out:
                outcome = TaskOutcome(None, _TIMED_OUT, 504, elapsed, cancelled=True, killed=True)
            elif w.cancel_requested:
                outcome = TaskOutcome(None, _CANCELLED, 499, elapsed, cancelled=True, killed=True)
            else:
                code = w.process.exitcode
                self._crashes += 1
                calls.append(("pool", None))
                log.error("worker %d died (exit code %s) running %s", w.worker_id, code, w.task_id)
                err = ErrorDetail(
                    ServiceErrorCode.WORKER_CRASHED, f"the planning worker died (exit code {code})"
                )
                outcome = TaskOutcome(None, err, 503, elapsed)
            calls.append(("done", (w.task_id, outcome)))
            w.task_id = None
        elif crashed and not self._closing:
            self._crashes += 1
            calls.append(("pool", None))
            log.error("idle worker %d died (exit code %s)", w.worker_id, w.process.exitcode)
        for conn in (w.tasks, w.out):
            conn.close()
        w.dead, w.ready = True, False  # replaced by the I/O loop once the outcome is reported

    def _dispatch(self, calls: list[tuple[str, Any]]) -> None:
        sink = self._sink
        if sink is None:
            return
        capacity = False
        batch: list[dict[str, Any]] = []
        batch_task: str | None = None
        # consecutive events of one task go to the sink together (one database transaction)
        calls = [*calls, ("flush", None)]
        for kind, payload in calls:
            if kind == "event" and payload[0] == batch_task:
                batch.append(payload[1])
                continue
            if batch_task is not None:
                try:
                    sink.on_events(batch_task, batch)
                except Exception:  # a sink bug must not kill the I/O thread
                    log.exception("executor sink failed on events")
                batch_task, batch = None, []
            if kind == "event":
                batch_task, batch = payload[0], [payload[1]]
                continue
            try:
                if kind == "flush":
                    continue
                if kind == "done":
                    sink.on_done(*payload)
                elif kind == "pool":  # in order: a task's cache report and a crash before its outcome
                    sink.on_pool(self.pool_stats())
                else:
                    capacity = True
            except Exception:  # a sink bug must not kill the I/O thread
                log.exception("executor sink failed on %s", kind)
        if capacity and not self._closing:
            try:
                sink.on_capacity()
            except Exception:
                log.exception("executor sink failed on capacity")

    # --- shutdown ----------------------------------------------------------------------------------------
    def cancel_all(self) -> list[str]:
        with self._lock:
            running = [w.task_id for w in self._workers if w.task_id is not None]
        for task_id in running:
            self.cancel(task_id)
        return running

    def shutdown(self, timeout_s: float = 10.0) -> None:
        """Cancel what runs (each stops or is killed within the grace), then stop every worker."""
        self.cancel_all()
        deadline = time.monotonic() + timeout_s
        while self.busy() and time.monotonic() < deadline:
            time.sleep(0.02)
        with self._lock:
            self._closing = True
            workers = list(self._workers)
        self._wake()
        if self._thread is not None:
            self._thread.join(max(0.1, deadline - time.monotonic()))
        for w in workers:
            if not w.dead:
                with contextlib.suppress(OSError):
                    w.tasks.send(None)
        for w in workers:
            w.process.join(max(0.1, deadline - time.monotonic()))
            if w.process.is_alive():
                w.process.kill()
                w.process.join(2.0)
            if not w.dead:
                for conn in (w.tasks, w.out):
                    conn.close()
                w.dead = True
        self._wake_r.close()
        self._wake_w.close()
