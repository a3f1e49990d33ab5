"""Plans on a Ray cluster: :class:`RayExecutor`, the :class:`~service.executor.Executor` whose workers are
long-lived planner actors (:class:`PlannerActor`) that Ray places across the cluster's nodes (``SPREAD``, one
CPU each). ``KINOPT_EXECUTOR=ray``, ``KINOPT_RAY_ADDRESS``; ``pip install 'kinopt[ray]'``.

Why actors and not a Ray task per plan: an actor is one process that imports CasADi and FCL once and keeps its
NLP cache between plans, as a local worker does (a cold NLP build costs seconds; a task per plan would pay it
every time). Requests that share a scene go preferably to an idle actor that has planned in it (its cache
holds the scene's NLPs): the affinity only chooses among idle actors, it never makes a plan wait.

One channel per task, in order: :meth:`PlannerActor.run` is a Ray streaming generator that yields the task's
progress events (OCP iterations coalesced as by the local workers) and ends with its outcome; one thread of
the executor consumes each running task's stream and reports to the sink, so a task's events always come
before its outcome.

Cancel and deadlines as in the local pool: a cancel raises the actor's flag for the task (the actor serves a
few calls at once, so the cancel reaches it while it plans); a task that has not stopped within
``cancel_grace_s`` has its actor killed (``ray.kill``) and replaced; a task that outlives its hard deadline is
cancelled the same way and reported as ``timeout``. An actor (or its node) that dies on its own ends its task
as ``worker_crashed`` (the job manager retries the job per ``KINOPT_MAX_ATTEMPTS``) and is replaced.
"""

from __future__ import annotations

import collections
import contextlib
import hashlib
import json
import logging
import os
import queue
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import ray

from kinopt.core.errors import ErrorCode, ErrorDetail
from kinopt.ocp.cache import CacheStats
from kinopt.service.errors import ServiceErrorCode
from kinopt.service.executor import CacheTotals, PoolStats, TaskSink, ThrottledEvents, WorkerConfig
from kinopt.service.tasks import PlanTask, Task, TaskOutcome

log = logging.getLogger(__name__)

_TIMED_OUT = ErrorDetail(ErrorCode.TIMEOUT, "the plan outlived its budget and was stopped")
_CANCELLED = ErrorDetail(ErrorCode.CANCELLED, "cancelled")
SCENES_REMEMBERED = 8  # scene fingerprints kept per actor for the affinity
RESPAWN_DELAY_S = 1.0  # before retrying an actor that failed to start (the cluster may lack CPUs for a while)
ACTOR_CONCURRENCY = 4  # a plan, its cancel, the readiness call, and one spare


def scene_key(task: Task) -> str | None:
    """A fingerprint of the scene a plan request flies in (None for other tasks): what the affinity uses."""
    if not isinstance(task, PlanTask):
        return None
    scene = task.request.get("scene")
    blob = json.dumps(scene, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha1(blob.encode(), usedforsecurity=False).hexdigest()[:16]


# --- the actor ---------------------------------------------------------------------------------------------
class _Flag:
    def __init__(self) -> None:
        self._event = threading.Event()

    def is_set(self) -> bool:
        return self._event.is_set()

    def set(self) -> None:
        self._event.set()


class _QueueOut:
    """What :class:`~service.executor.ThrottledEvents` sends to: the task's stream (a queue)."""

    def __init__(self, q: queue.Queue[tuple[str, str | None, Any]]) -> None:
        self.q = q

    def send(self, msg: tuple[str, str | None, Any]) -> None:
        self.q.put(msg)


class PlannerActor:
    """One planner process on the cluster (``ray.remote`` is applied by :class:`RayExecutor`): warmed up
    once, it runs one plan at a time; its other concurrent calls are cancels and readiness checks."""

    def __init__(self, config: WorkerConfig) -> None:
        for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
            os.environ.setdefault(var, "1")
        from kinopt.service.logs import configure_logging
        from kinopt.service.worker import warm_up

        configure_logging(config.log_level, config.log_format)
        self.config = config
        self._flags: dict[str, _Flag] = {}
        warm_up(config.nlp_cache_entries, config.nlp_cache_bytes)

    def ready(self) -> tuple[int, str]:
        """(process id, node address): the executor's record of where the actor runs."""
        return os.getpid(), ray.util.get_node_ip_address()

    def cancel(self, task_id: str) -> bool:
        flag = self._flags.get(task_id)
        if flag is None:
            return False
        flag.set()
        return True

    def run(self, task_id: str, task: Task, want_events: bool) -> Any:
        """Plan ``task``: yields ``("event", task_id, event)`` while it plans, then ``("stats", ...)`` and
        ``("done", task_id, outcome)``; after its idle-time work (replan warm-up), one last ``("stats", ...)``."""
        from kinopt.service.logs import job_id_var
        from kinopt.service.worker import after_task, cache_stats, run_task

        flag = _Flag()
        self._flags[task_id] = flag
        q: queue.Queue[tuple[str, str | None, Any]] = queue.Queue()
        sink = ThrottledEvents(_QueueOut(q), task_id) if want_events else None

        def work() -> None:
            token = job_id_var.set(task_id)
            try:
                outcome = run_task(task, flag, sink, self.config.resources)
                if sink is not None:
                    sink.flush()
                q.put(("stats", task_id, cache_stats()))
                q.put(("done", task_id, outcome))
            finally:
                job_id_var.reset(token)

        # the plan runs in its own thread so that this generator can yield its events as they come
        thread = threading.Thread(target=work, name=f"plan-{task_id[:8]}", daemon=True)
        thread.start()
        outcome: TaskOutcome | None = None
        while True:
            msg = q.get()
            yield msg
            if msg[0] == "done":
                outcome = msg[2]
                break
        thread.join()
        self._flags.pop(task_id, None)
        if after_task(task, outcome, replan_warm_up=self.config.replan_warm_up) is not None:
            yield ("stats", None, cache_stats())


# --- the executor, server side -----------------------------------------------------------------------------
@dataclass
class _Slot:
    index: int
    actor: Any
    ready: bool = False
    dead: bool = False
    pid: int | None = None
    node: str | None = None
    task_id: str | None = None
    started: float = 0.0
    hard_deadline: float = float("inf")
    kill_at: float = float("inf")
    timed_out: bool = False
    cancel_requested: bool = False
    killed: bool = False  # by this executor, on purpose (cancel grace or deadline passed)
    reported: bool = False  # the task's outcome went to the sink
    scenes: collections.OrderedDict[str, None] = field(default_factory=collections.OrderedDict)
    cache: CacheStats | None = None


class RayExecutor:
    """:class:`~service.executor.Executor` on ``workers`` planner actors of the Ray cluster at ``address``
    (``auto``: the cluster started on this machine; ``local``: a private one-machine cluster in this process,
    for trying it out). ``actor_cpus``: the CPUs Ray reserves per actor."""

    def __init__(
        self,
        workers: int,
        cancel_grace_s: float = 0.1,
        config: WorkerConfig | None = None,
        address: str = "auto",
        actor_cpus: float = 1.0,
    ) -> None:
        self._n = workers
        self._grace = cancel_grace_s
        self.config = config or WorkerConfig()
        self.address = address
        self.actor_cpus = actor_cpus
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._slots: list[_Slot] = []
        self._sink: TaskSink | None = None
        self._closing = False
        self._actor_cls: Any = None
        self._monitor: threading.Thread | None = None
        self._cache_totals = CacheTotals()
        self._crashes = 0
        self.affinity_hits = (
            0  # plans sent to an actor that had planned in their scene (for tests, the bench)
        )

    @property
    def workers(self) -> int:
        return self._n

    def start(self, sink: TaskSink) -> None:
        self._sink = sink
        if not ray.is_initialized():
            kwargs: dict[str, Any] = {
                "namespace": "kinopt",
                "log_to_driver": False,
                "logging_level": logging.WARNING,
            }
            if self.address == "local":
                ray.init(**kwargs, include_dashboard=False)
            else:
                ray.init(address=self.address, **kwargs)
        remote: Any = ray.remote  # its stubs know functions' options only, not actors' (max_concurrency)
        self._actor_cls = remote(
            num_cpus=self.actor_cpus,
            max_concurrency=ACTOR_CONCURRENCY,
            max_restarts=0,
            scheduling_strategy="SPREAD",
        )(PlannerActor)
        with self._lock:
            self._slots = [self._new_slot(i) for i in range(self._n)]
        self._monitor = threading.Thread(target=self._watch, name="ray-executor-monitor", daemon=True)
        self._monitor.start()

    def _new_slot(self, index: int) -> _Slot:
        slot = _Slot(index, self._actor_cls.remote(self.config))
        threading.Thread(
            target=self._await_ready, args=(slot,), name=f"ray-actor-{index}", daemon=True
        ).start()
        return slot

    def _await_ready(self, slot: _Slot) -> None:
        try:
            pid, node = ray.get(slot.actor.ready.remote())
        except Exception as exc:  # it died while warming up (or the cluster refused it): try again
            log.error("planner actor %d failed to start: %s", slot.index, exc)
            time.sleep(RESPAWN_DELAY_S)
            self._replace(slot)
            return
        with self._lock:
            if slot.dead or self._closing:
                return
            slot.ready, slot.pid, slot.node = True, int(pid), str(node)
        log.info("planner actor %d ready (pid %s on %s)", slot.index, pid, node)
        self._report("capacity")

    def _replace(self, slot: _Slot) -> None:
        with self._lock:
            if self._closing or self._slots[slot.index] is not slot:
                return
            slot.dead, slot.ready = True, False
            fresh = self._new_slot(slot.index)
            fresh.scenes = collections.OrderedDict()  # a fresh process: its cache is empty
            self._slots[slot.index] = fresh
        with contextlib.suppress(Exception):
            ray.kill(slot.actor, no_restart=True)

    def idle(self) -> int:
        with self._lock:
            return sum(1 for s in self._slots if s.ready and not s.dead and s.task_id is None)

    def busy(self) -> int:
        with self._lock:
            return sum(1 for s in self._slots if s.task_id is not None)

    def actor_pids(self) -> list[int | None]:
        """The actors' process ids (None while one starts), by slot."""
        with self._lock:
            return [s.pid for s in self._slots]

    def submit(self, task_id: str, task: Task, hard_deadline_s: float, events: bool = True) -> bool:
        """Start ``task_id`` on an idle actor now, one that has planned in its scene if any. False if none is
        idle (or the executor is closing)."""
        key = scene_key(task)
        with self._lock:
            if self._closing:
                return False
            idle = [s for s in self._slots if s.ready and not s.dead and s.task_id is None]
            if not idle:
                return False
            warm = [s for s in idle if key is not None and key in s.scenes]
            slot = warm[0] if warm else min(idle, key=lambda s: len(s.scenes))
            if warm:
                self.affinity_hits += 1
            if key is not None:
                slot.scenes[key] = None
                slot.scenes.move_to_end(key)
                while len(slot.scenes) > SCENES_REMEMBERED:
                    slot.scenes.popitem(last=False)
            stream = slot.actor.run.remote(task_id, task, events)
            slot.task_id, slot.started = task_id, time.monotonic()
            slot.hard_deadline = slot.started + hard_deadline_s
            slot.kill_at, slot.timed_out, slot.cancel_requested = float("inf"), False, False
            slot.killed, slot.reported = False, False
            self._wake.notify_all()
        threading.Thread(
            target=self._consume, args=(slot, task_id, stream), name=f"ray-task-{task_id[:8]}", daemon=True
        ).start()
        return True

    def cancel(self, task_id: str) -> bool:
        """Raise the task's cancel flag in its actor; the actor is killed if the planner has not stopped
        within the grace."""
        with self._lock:
            for s in self._slots:
                if s.task_id == task_id and not s.reported:
                    self._request_stop(s, time.monotonic())
                    return True
        return False

    def _request_stop(self, s: _Slot, now: float) -> None:
        """(lock held)"""
        s.cancel_requested = True
        s.kill_at = min(s.kill_at, now + self._grace)
        if s.task_id is not None:
            s.actor.cancel.remote(s.task_id)
        self._wake.notify_all()

    # --- the task's stream (one thread per running task) -------------------------------------------------
    def _consume(self, slot: _Slot, task_id: str, stream: Any) -> None:
        try:
            for ref in stream:
                kind, _, payload = ray.get(ref)
                if kind == "event":
                    self._report("events", task_id, [payload])
                elif kind == "stats":
                    with self._lock:
                        self._count_cache(slot, payload)
                    self._report("pool")
                elif kind == "done":
                    outcome: TaskOutcome = payload
                    with self._lock:
                        if slot.timed_out:
                            outcome = TaskOutcome(None, _TIMED_OUT, 504, outcome.elapsed_s, cancelled=True)
                        slot.reported = True
                        slot.kill_at, slot.hard_deadline = float("inf"), float("inf")
                    self._report("done", task_id, outcome)
        except Exception as exc:  # the actor died: killed here on purpose, or on its own (or its node)
            self._actor_died(slot, task_id, exc)
            return
        with self._lock:
            slot.task_id = None
        self._report("capacity")

    def _actor_died(self, slot: _Slot, task_id: str, exc: Exception) -> None:
        with self._lock:
            elapsed = time.monotonic() - slot.started
            outcome: TaskOutcome | None = None
            if not slot.reported:
                if slot.timed_out:
                    outcome = TaskOutcome(None, _TIMED_OUT, 504, elapsed, cancelled=True, killed=True)
                elif slot.killed or slot.cancel_requested:
                    outcome = TaskOutcome(None, _CANCELLED, 499, elapsed, cancelled=True, killed=True)
                else:
                    self._crashes += 1
                    log.error("planner actor %d died running %s: %s", slot.index, task_id, exc)
                    err = ErrorDetail(
                        ServiceErrorCode.WORKER_CRASHED, f"the planner actor died ({type(exc).__name__})"
                    )
                    outcome = TaskOutcome(None, err, 503, elapsed)
                slot.reported = True
            slot.task_id = None
        if outcome is not None:
            self._report("pool")
            self._report("done", task_id, outcome)
        self._replace(slot)

    def _report(self, kind: str, task_id: str = "", payload: Any = None) -> None:
        sink = self._sink
        if sink is None:
            return
        try:
            if kind == "events":
                sink.on_events(task_id, payload)
            elif kind == "done":
                sink.on_done(task_id, payload)
            elif kind == "pool":
                sink.on_pool(self.pool_stats())
            elif kind == "capacity" and not self._closing:
                sink.on_capacity()
        except Exception:  # a sink bug must not kill the stream's thread
            log.exception("executor sink failed on %s", kind)

    def _count_cache(self, slot: _Slot, stats: CacheStats) -> None:
        slot.cache = self._cache_totals.add(slot.cache, stats)

    def pool_stats(self) -> PoolStats:
        with self._lock:
            live = [s.cache for s in self._slots if not s.dead and s.cache is not None]
            return self._cache_totals.pool_stats(live, self._crashes)

    # --- deadlines ---------------------------------------------------------------------------------------
    def _watch(self) -> None:
        """Enforce the cancel grace and the hard deadlines (one thread)."""
        while True:
            to_kill: list[_Slot] = []
            with self._lock:
                if self._closing and all(s.task_id is None for s in self._slots):
                    return
                now = time.monotonic()
                for s in self._slots:
                    if s.task_id is None or s.reported:
                        continue
                    if now >= s.hard_deadline and not s.cancel_requested:
                        log.warning("task %s passed its hard deadline: cancelling", s.task_id)
                        s.timed_out = True
                        self._request_stop(s, now)
                    if now >= s.kill_at and not s.killed:
                        log.warning(
                            "task %s did not stop within %.3f s: killing its actor", s.task_id, self._grace
                        )
                        s.killed = True
                        to_kill.append(s)
                busy = [s for s in self._slots if s.task_id is not None and not s.reported and not s.killed]
                horizon = min([now + 0.5] + [min(s.kill_at, s.hard_deadline) for s in busy])
                if not to_kill:
                    self._wake.wait(max(0.005, horizon - now))
            for s in to_kill:
                with contextlib.suppress(Exception):
                    ray.kill(
                        s.actor, no_restart=True
                    )  # its stream then fails: _actor_died reports and replaces

    # --- shutdown ----------------------------------------------------------------------------------------
    def shutdown(self, timeout_s: float = 10.0) -> None:
        """Cancel what runs (each stops or its actor is killed within the grace), then end every actor."""
        with self._lock:
            for s in self._slots:
                if s.task_id is not None and not s.reported:
                    self._request_stop(s, time.monotonic())
        deadline = time.monotonic() + timeout_s
        while self.busy() and time.monotonic() < deadline:
            time.sleep(0.02)
        with self._lock:
            self._closing = True
            slots = list(self._slots)
            self._wake.notify_all()
        for s in slots:
            with contextlib.suppress(Exception):
                ray.kill(s.actor, no_restart=True)
        if self._monitor is not None:
            self._monitor.join(max(0.1, deadline - time.monotonic()))
