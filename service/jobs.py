"""The job manager: joins a :class:`~service.store.JobStore` and an :class:`~service.executor.Executor`.

It owns the one queue of plans waiting for a worker: asynchronous jobs (in the store, so they survive a
restart) and synchronous plans (in memory, someone is waiting on the connection), served oldest first. It turns
the executor's reports into job state changes and event-log entries, wakes the coroutines waiting on a job
(SSE streams, ``DELETE``), applies back-pressure (:class:`~service.errors.ServiceError` 429 with Retry-After)
and, on shutdown, puts interrupted jobs back in the queue for the next start.
"""

from __future__ import annotations

import asyncio
import collections
import logging
import math
import threading
import time
import uuid
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager, suppress
from dataclasses import dataclass
from typing import Any

from kinopt.core.errors import ErrorDetail
from kinopt.service.errors import ServiceError, ServiceErrorCode
from kinopt.service.executor import Executor
from kinopt.service.job import JobRecord, JobState
from kinopt.service.logs import job_id_var
from kinopt.service.metrics import Metrics
from kinopt.service.settings import Settings
from kinopt.service.store import JobStore
from kinopt.service.tasks import PlanTask, StrikeTask, Task, TaskOutcome

log = logging.getLogger(__name__)

SYNC_PREFIX = "sync-"


@dataclass
class _SyncTask:
    task_id: str
    task: Task
    budget_s: float
    created_at: float
    future: asyncio.Future[TaskOutcome]


class JobManager:
    """Implements :class:`~service.executor.TaskSink`; called from the event loop and the executor's thread."""

    def __init__(self, store: JobStore, executor: Executor, settings: Settings, metrics: Metrics) -> None:
        self.store, self.executor, self.settings, self.metrics = store, executor, settings, metrics
        self._lock = threading.RLock()  # dispatch: queue -> worker, and cancel of a running task
        self._sync: collections.deque[_SyncTask] = collections.deque()
        self._sync_running: dict[str, _SyncTask] = {}
        self._cancel_requested: dict[str, float] = {}  # job id -> monotonic time of the request
        self._waiters: dict[str, set[asyncio.Event]] = {}
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stopping = False
        self._mean_task_s = 2.0  # running mean of task durations, for Retry-After

    # --- life cycle --------------------------------------------------------------------------------------
    async def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        recovery = self.store.recover(self.settings.max_attempts)
        if recovery.requeued or recovery.failed:
            log.warning(
                "recovered jobs left by the previous run: %d re-queued, %d failed as interrupted",
                len(recovery.requeued),
                len(recovery.failed),
                extra={"requeued": recovery.requeued, "failed": recovery.failed},
            )
        self.metrics.bind(self.pending, lambda: float(self.executor.busy()), self.executor.workers)
        self.executor.start(self)
        self.kick()

    async def stop(self) -> None:
        """Stop taking work; running jobs are cancelled and re-queued (attempt not counted), waiting sync plans
        get 503; then the workers stop."""
        self._stopping = True
        with self._lock:
            waiting = list(self._sync)
            self._sync.clear()
        for task in waiting:
            self._resolve(task, _shutting_down())
        await asyncio.to_thread(self.executor.shutdown)
        for events in self._waiters.values():
            for ev in events:
                ev.set()

    @property
    def stopping(self) -> bool:
        return self._stopping

    # --- queue -------------------------------------------------------------------------------------------
    def pending(self) -> float:
        """Plans waiting for a worker."""
        return float(self.store.count(JobState.QUEUED) + len(self._sync))

    def _admit(self) -> None:
        if self._stopping:
            raise ServiceError(503, _SHUTTING_DOWN, {"Retry-After": "5"})
        waiting = self.pending() - self.executor.idle()
        if waiting >= self.settings.max_queue:
            retry = self.retry_after_s(waiting)
            self.metrics.rejected.labels(str(ServiceErrorCode.QUEUE_FULL)).inc()
            message = (
                f"{int(waiting)} plans are waiting (limit {self.settings.max_queue}); retry in {retry} s"
            )
            raise ServiceError(
                429, ErrorDetail(ServiceErrorCode.QUEUE_FULL, message), {"Retry-After": str(retry)}
            )

    def retry_after_s(self, waiting: float) -> int:
        """Seconds until a queue slot is likely free: the queue ahead over the workers, times the mean plan."""
        est = self._mean_task_s * (waiting + 1) / max(1, self.executor.workers)
        return int(min(120, max(1, math.ceil(est))))

    def kick(self) -> None:
        """Hand waiting plans to idle workers, oldest first."""
        if self._stopping:
            return
        with self._lock:
            while self.executor.idle() > 0:
                job = self.store.oldest_queued()
                sync = self._sync[0] if self._sync else None
                if job is None and sync is None:
                    return
                if sync is not None and (job is None or sync.created_at <= job.created_at):
                    self._sync.popleft()
                    if sync.future.done():  # its client gave up
                        continue
                    hard = sync.budget_s + self.settings.sync_timeout_grace_s
                    if not self.executor.submit(sync.task_id, sync.task, hard, events=False):
                        self._sync.appendleft(sync)
                        return
                    self._sync_running[sync.task_id] = sync
                    continue
                assert job is not None
                running = self.store.mark_running(job.id)
                if running is None:
                    continue
                hard = running.budget_s + self.settings.sync_timeout_grace_s
                if not self.executor.submit(running.id, PlanTask(running.request), hard):
                    self.store.requeue(running.id, count_attempt=False)
                    return
                log.info("job started (attempt %d)", running.attempts, extra={"job_id": running.id})
                self._notify(running.id)

    # --- jobs --------------------------------------------------------------------------------------------
    def job(self, job_id: str) -> JobRecord:
        """The stored job (a plan id is a job id), or 404."""
        rec = self.store.get(job_id)
        if rec is None:
            raise not_found(job_id)
        return rec

    def submit_job(self, request: dict[str, Any], budget_s: float) -> JobRecord:
        self._admit()
        rec = self.store.create(request, budget_s)
        token = job_id_var.set(rec.id)
        try:
            log.info("job accepted (budget %.1f s)", budget_s)
        finally:
            job_id_var.reset(token)
        self.kick()
        return self.store.get(rec.id) or rec

    async def cancel_job(self, job_id: str) -> JobRecord:
        """Cancel a queued or running job and return it once the planner has stopped (within the executor's
        cancel grace). Cancelling a cancelled job is a no-op; a succeeded or failed one is a 409."""
        rec = self.store.get(job_id)
        if rec is None:
            raise not_found(job_id)
        if rec.state is JobState.CANCELLED:
            return rec
        if rec.state.terminal:
            raise ServiceError(
                409, ErrorDetail(ServiceErrorCode.JOB_FINISHED, f"job {job_id} already {rec.state}")
            )
        t0 = time.monotonic()
        with self._lock:
            if self.store.finish(job_id, JobState.CANCELLED, only_from=JobState.QUEUED):
                self.metrics.jobs.labels(str(JobState.CANCELLED)).inc()
                self.metrics.cancel_latency.observe(time.monotonic() - t0)
                log.info("job cancelled while queued", extra={"job_id": job_id})
                self._notify(job_id)
            else:
                self._cancel_requested[job_id] = t0
                self.executor.cancel(job_id)
        done = await self.wait_terminal(job_id, timeout_s=self.settings.cancel_grace_s + 5.0)
        return done or rec

    async def wait_terminal(self, job_id: str, timeout_s: float) -> JobRecord | None:
        deadline = time.monotonic() + timeout_s
        async with self.subscribe(job_id) as ev:
            while True:
                rec = self.store.get(job_id)
                if rec is None or rec.state.terminal or time.monotonic() >= deadline:
                    return rec
                await self.wait_for(ev, min(0.5, max(0.0, deadline - time.monotonic())))

    # --- sync plans --------------------------------------------------------------------------------------
    async def run_sync(self, work: Task, budget_s: float) -> TaskOutcome:
        """Run a task now (queued with the jobs: 429 when the queue is full); 504 if no answer within budget +
        grace (the task is then cancelled)."""
        self._admit()
        assert self._loop is not None
        task = _SyncTask(
            SYNC_PREFIX + uuid.uuid4().hex, work, budget_s, time.time(), self._loop.create_future()
        )
        with self._lock:
            self._sync.append(task)
        self.kick()
        timeout = budget_s + self.settings.sync_timeout_grace_s
        try:
            return await asyncio.wait_for(asyncio.shield(task.future), timeout)
        except TimeoutError:
            with self._lock:
                if task in self._sync:
                    self._sync.remove(task)
                self.executor.cancel(task.task_id)
            error = ErrorDetail(
                ServiceErrorCode.REQUEST_TIMEOUT, f"no answer within {timeout:.0f} s", "options.budget_s"
            )
            raise ServiceError(504, error) from None
        finally:
            if not task.future.done():
                task.future.cancel()

    def _resolve(self, task: _SyncTask, outcome: TaskOutcome) -> None:
        def set_result() -> None:
            if not task.future.done():
                task.future.set_result(outcome)

        if self._loop is not None:
            self._loop.call_soon_threadsafe(set_result)

    # --- TaskSink (executor I/O thread) ------------------------------------------------------------------
    def on_events(self, task_id: str, events: list[dict[str, Any]]) -> None:
        if task_id.startswith(SYNC_PREFIX) or not events:
            return
        self.store.append_events(task_id, events)
        self._notify(task_id)

    def on_done(self, task_id: str, outcome: TaskOutcome) -> None:
        self._mean_task_s += 0.2 * (max(0.05, outcome.elapsed_s) - self._mean_task_s)
        if task_id.startswith(SYNC_PREFIX):
            with self._lock:
                task = self._sync_running.pop(task_id, None)
            self._observe("strike" if task and isinstance(task.task, StrikeTask) else "sync", outcome)
            if task is not None:
                self._resolve(task, _shutting_down() if self._stopping and outcome.cancelled else outcome)
            return
        self._observe("job", outcome)
        token = job_id_var.set(task_id)
        try:
            self._finish_job(task_id, outcome)
        finally:
            job_id_var.reset(token)
        self._notify(task_id)

    def _observe(self, kind: str, outcome: TaskOutcome) -> None:
        """``kinopt_plans_total`` by kind (job, sync, strike) and outcome: the plan status (a strike's solver
        status) or the error code."""
        if outcome.error is not None:
            self.metrics.plans.labels(kind, str(outcome.error.code)).inc()
        elif outcome.response is not None and kind == "strike":
            self.metrics.plans.labels(kind, str(outcome.response.get("solver_status"))).inc()
        elif outcome.response is not None:
            self.metrics.observe_result(kind, outcome.response)

    def _finish_job(self, job_id: str, outcome: TaskOutcome) -> None:
        requested = self._cancel_requested.pop(job_id, None)
        response = outcome.response
        plan_status = str(response["status"]) if response is not None else None
        if requested is not None:
            self.metrics.cancel_latency.observe(time.monotonic() - requested)
            state = JobState.CANCELLED
            error = None
        elif self._stopping and outcome.cancelled:
            if self.store.requeue(job_id, count_attempt=False):
                log.info("job interrupted by shutdown: re-queued for the next start")
            return
        elif response is not None:
            state, error = JobState.SUCCEEDED, None
        else:
            state, error = JobState.FAILED, outcome.error
        if self.store.finish(job_id, state, plan_status=plan_status, result=response, error=error):
            self.metrics.jobs.labels(str(state)).inc()
            log.info(
                "job %s in %.3f s%s",
                state,
                outcome.elapsed_s,
                f" ({plan_status})" if plan_status else f" ({error.code})" if error else "",
            )

    def on_capacity(self) -> None:
        self.kick()

    # --- waking waiters ----------------------------------------------------------------------------------
    def _notify(self, job_id: str) -> None:
        loop = self._loop
        if loop is None or loop.is_closed():
            return

        def wake() -> None:
            for ev in self._waiters.get(job_id, ()):
                ev.set()

        with suppress(RuntimeError):  # the loop closed meanwhile
            loop.call_soon_threadsafe(wake)

    @asynccontextmanager
    async def subscribe(self, job_id: str) -> AsyncIterator[asyncio.Event]:
        """An event set whenever the job changes (register before reading, so no change is missed)."""
        ev = asyncio.Event()
        self._waiters.setdefault(job_id, set()).add(ev)
        try:
            yield ev
        finally:
            waiters = self._waiters.get(job_id)
            if waiters is not None:
                waiters.discard(ev)
                if not waiters:
                    self._waiters.pop(job_id, None)

    @staticmethod
    async def wait_for(ev: asyncio.Event, timeout_s: float) -> None:
        with suppress(TimeoutError):
            await asyncio.wait_for(ev.wait(), timeout_s)
        ev.clear()


_SHUTTING_DOWN = ErrorDetail(ServiceErrorCode.SHUTTING_DOWN, "the server is shutting down")


def _shutting_down() -> TaskOutcome:
    return TaskOutcome(None, _SHUTTING_DOWN, 503, 0.0, cancelled=True)


def not_found(job_id: str) -> ServiceError:
    """404 for an unknown job (or plan: a plan id is a job id)."""
    return ServiceError(404, ErrorDetail(ServiceErrorCode.NOT_FOUND, f"no job {job_id}", "job_id"))
