"""The job manager: joins a :class:`~service.store.JobStore` and an :class:`~service.executor.Executor`.

It owns the one queue of plans waiting for a worker: asynchronous jobs (in the store, so they survive a
restart) and synchronous plans (in memory, someone is waiting on the connection), served oldest first. It turns
the executor's reports into job state changes and event-log entries, wakes the coroutines waiting on a job
(SSE streams, cancels), applies back-pressure (:class:`~service.errors.ServiceError` 429 with Retry-After),
purges finished jobs past their retention and, on shutdown, puts interrupted jobs back in the queue for the
next start.

The store blocks (a lock held by another process, a slow disk), so the event loop never calls it: the
coroutines here run every store call in a small thread pool (:meth:`JobManager.io`), dispatching runs in that
pool too, and the executor's reports are written by a :class:`~service.store.StoreWriter` thread that retries
through store faults. A fault reaches the routes as :class:`~service.store.StoreUnavailable` (503).
"""

from __future__ import annotations

import asyncio
import collections
import contextvars
import functools
import logging
import math
import threading
import time
import uuid
from collections.abc import AsyncIterator, Callable
from concurrent.futures import ThreadPoolExecutor
from contextlib import asynccontextmanager, suppress
from dataclasses import dataclass
from typing import Any, TypeVar

from kinopt.core.errors import ErrorDetail
from kinopt.service.errors import ServiceError, ServiceErrorCode
from kinopt.service.executor import Executor, PoolStats
from kinopt.service.job import EventRecord, JobRecord, JobState
from kinopt.service.logs import job_id_var
from kinopt.service.metrics import Metrics
from kinopt.service.settings import Settings
from kinopt.service.store import BatchEntry, BatchRecord, JobStore, StoreUnavailable, StoreWriter
from kinopt.service.tasks import PlanTask, StrikeTask, Task, TaskOutcome

log = logging.getLogger(__name__)

SYNC_PREFIX = "sync-"
# Threads for the store calls of requests and dispatching: enough that a few calls waiting out a busy
# timeout do not hold up the others (SQLite readers run side by side; writers queue on the store's lock).
STORE_THREADS = 8
# A waiter re-reads its job's state at least this often [s] even without a wake-up (a safety net: every change
# on this server wakes it, and the coordination loop wakes it for the other replicas' changes).
_REREAD_S = 5.0
STARTUP_STORE_WAIT_S = 30.0  # start-up's recovery waits this long for a locked store before giving up

_R = TypeVar("_R")


@dataclass
class _SyncTask:
    task_id: str
    task: Task
    budget_s: float
    created_at: float
    future: asyncio.Future[TaskOutcome]


@dataclass(frozen=True)
class Readiness:
    """Whether the service can take work: its store answers reads and writes, a worker is up, it is not
    stopping. ``store`` / ``workers``: "ok" or what is wrong."""

    ready: bool
    store: str
    workers: str
    workers_up: int
    workers_expected: int


@dataclass(frozen=True)
class _Outcome:
    """What a finished task does to its job, decided once when the executor reports it (a retried write
    applies the same decision)."""

    requeue: bool
    state: JobState
    plan_status: str | None
    result: dict[str, Any] | None
    error: ErrorDetail | None
    cancel_requested_at: float | None
    elapsed_s: float
    crashed: bool = False  # its worker died: queued again while it has attempts left (``_retry_crash``)


def purge_interval_s(retention_s: float) -> float:
    """How often finished jobs are purged: a tenth of the retention, between 1 s and an hour."""
    return max(1.0, min(3600.0, retention_s / 10.0))


class JobManager:
    """Implements :class:`~service.executor.TaskSink`; called from the event loop (coroutines), the store
    threads and the executor's I/O thread."""

    def __init__(self, store: JobStore, executor: Executor, settings: Settings, metrics: Metrics) -> None:
        self.store, self.executor, self.settings, self.metrics = store, executor, settings, metrics
        self._lock = (
            threading.RLock()
        )  # dispatch: queue -> worker, and cancel of a running task (store threads)
        self._sync_lock = threading.Lock()  # the sync deques only; never held across a store call
        self._sync: collections.deque[_SyncTask] = collections.deque()
        # Every synchronous task not yet answered (queued or running), by id: what an asset's delete checks.
        self._open_sync: dict[str, Task] = {}
        self._sync_running: dict[str, _SyncTask] = {}
        self._cancel_requested: dict[str, float] = {}  # job id -> monotonic time of the request
        # job id -> its waiters, each with whether it wants every event (a stream) or only state changes
        self._waiters: dict[str, dict[asyncio.Event, bool]] = {}
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stopping = False
        self._draining = False  # stopping soon: long polls answer at once (begin_drain)
        self._stopped = asyncio.Event()
        self._mean_task_s = 2.0  # running mean of task durations, for Retry-After
        self._queued_seen = 0  # the last queued-job count read, for when the store cannot be read
        self._pool = ThreadPoolExecutor(max_workers=STORE_THREADS, thread_name_prefix="kinopt-store")
        self._writer = StoreWriter(self._notify)
        self._maintenance: asyncio.Task[None] | None = None
        self._coordination: asyncio.Task[None] | None = None

    # --- life cycle --------------------------------------------------------------------------------------
    async def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._writer.start()
        if self.store.shared:  # alive before it claims anything: no other replica takes its jobs for lost
            await self._startup_call(self.store.heartbeat)
        recovery = await self._startup_call(self.store.recover, self.settings.max_attempts)
        self._log_recovery(recovery.requeued, recovery.failed)
        if self.settings.job_retention_s > 0:
            await self._startup_call(self.purge)
        self.metrics.bind(self.pending, lambda: float(self.executor.busy()), self.executor.workers)
        self.executor.start(self)
        self.request_kick()
        self._maintenance = asyncio.create_task(self._maintain(), name="kinopt-maintenance")
        if self.store.shared:
            self._coordination = asyncio.create_task(self._coordinate(), name="kinopt-coordination")

    @staticmethod
    def _log_recovery(requeued: list[str], failed: list[str]) -> None:
        if requeued or failed:
            log.warning(
                "recovered jobs left by the previous run: %d re-queued, %d failed as interrupted",
                len(requeued),
                len(failed),
                extra={"requeued": requeued, "failed": failed},
            )

    async def _coordinate(self) -> None:
        """With a shared store (several replicas): every ``dispatch_poll_s``, look for jobs submitted to
        another replica while a worker here is idle and wake the event streams and cancels waiting here (the
        other replicas' writes are not announced to this one); every quarter of ``replica_lease_s`` (every
        poll while a job runs here), heartbeat and cancel the jobs here whose cancel another replica asked
        for; every quarter of the lease, recover the running jobs of replicas whose lease lapsed."""
        poll = self.settings.dispatch_poll_s
        beat = self.settings.replica_lease_s / 4
        next_beat = time.monotonic() + beat
        while not self._stopping:
            with suppress(TimeoutError):
                await asyncio.wait_for(self._stopped.wait(), poll)
            if self._stopping:
                return
            # while a job runs here, every poll: a cancel sent to another replica then waits one poll
            due = time.monotonic() >= next_beat
            if due or self.executor.busy() > 0:
                if due:
                    next_beat = time.monotonic() + beat
                try:
                    await self.io(self._beat, due)
                except StoreUnavailable as exc:
                    log.warning("heartbeat skipped: %s", exc.reason)
                except Exception:  # a bug must not end the coordination for good
                    log.exception("heartbeat failed")
            if self.executor.idle() > 0:
                self.request_kick()
            for events in list(self._waiters.values()):
                for ev in events:
                    ev.set()

    def _beat(self, recover: bool) -> None:
        """One heartbeat (store thread): cancels asked for elsewhere, then recovery of lapsed replicas."""
        for job_id in self.store.heartbeat():
            with self._lock:
                if job_id in self._cancel_requested:
                    continue
                if self.executor.cancel(job_id):
                    self._cancel_requested[job_id] = time.monotonic()
                    log.info("job cancelled through another replica", extra={"job_id": job_id})
        if not recover:
            return
        recovery = self.store.recover(self.settings.max_attempts)
        self._log_recovery(recovery.requeued, recovery.failed)
        if recovery.requeued:
            self.request_kick()

    async def _startup_call(self, fn: Callable[..., _R], *args: Any) -> _R:
        """A store call at start-up, retried while the store is unavailable (nothing is served yet)."""
        deadline = time.monotonic() + STARTUP_STORE_WAIT_S
        while True:
            try:
                return await self.io(fn, *args)
            except StoreUnavailable as exc:
                if time.monotonic() >= deadline:
                    raise
                log.warning("job store unavailable at start-up (%s): retrying", exc.reason)
                await asyncio.sleep(self.settings.store_busy_timeout_s)

    async def stop(self) -> None:
        """Stop taking work; running jobs are cancelled and re-queued (attempt not counted), waiting sync plans
        get 503; then the workers stop and the pending store writes are flushed."""
        self._stopping = True
        self._stopped.set()
        self.begin_drain()  # while the store threads still run
        with self._sync_lock:
            waiting = list(self._sync)
            self._sync.clear()
        for task in waiting:
            self._resolve(task, _shutting_down())
        for loop_task in (self._maintenance, self._coordination):
            if loop_task is not None:
                loop_task.cancel()
                with suppress(asyncio.CancelledError):
                    await loop_task
        await asyncio.to_thread(self.executor.shutdown)
        # the executor's last reports (jobs re-queued) are in the writer's queue: write them before closing
        await asyncio.to_thread(self._writer.stop, max(5.0, 3 * self.settings.store_busy_timeout_s))
        self._pool.shutdown(wait=False, cancel_futures=True)
        for events in self._waiters.values():
            for ev in events:
                ev.set()

    @property
    def stopping(self) -> bool:
        return self._stopping

    @property
    def draining(self) -> bool:
        """The server has begun to stop (:meth:`begin_drain`): waiting requests answer now."""
        return self._draining

    async def io(self, fn: Callable[..., _R], *args: Any) -> _R:
        """Run a blocking (store) call in the store threads, with the caller's context (request and job ids
        in the log lines)."""
        loop = asyncio.get_running_loop()
        ctx = contextvars.copy_context()
        return await loop.run_in_executor(self._pool, functools.partial(ctx.run, fn, *args))

    async def _maintain(self) -> None:
        """Purge finished jobs past their retention, every :func:`purge_interval_s` (also run at start-up)."""
        retention = self.settings.job_retention_s
        if retention <= 0:
            return
        while not self._stopping:
            with suppress(TimeoutError):
                await asyncio.wait_for(self._stopped.wait(), purge_interval_s(retention))
            if self._stopping:
                return
            try:
                await self.io(self.purge)
            except StoreUnavailable as exc:
                log.warning("retention purge skipped: %s", exc.reason)

    def purge(self) -> int:
        """Remove the jobs that finished more than ``job_retention_s`` ago, with their events (store thread)."""
        removed = self.store.purge(time.time() - self.settings.job_retention_s)
        if removed:
            log.info("purged %d finished jobs older than %.0f s", removed, self.settings.job_retention_s)
        return removed

    async def readiness(self) -> Readiness:
        """The store (a read and a write transaction, within the busy timeout) and the workers."""
        store = "ok"
        try:
            await self.io(self.store.check)
        except StoreUnavailable as exc:
            log.warning("not ready: %s (%s)", exc.reason, exc.__cause__)
            store = exc.reason
        expected = self.executor.workers
        up = await asyncio.to_thread(lambda: self.executor.idle() + self.executor.busy())
        workers = "ok" if up > 0 else f"no planning worker is up (0 of {expected})"
        if self._stopping:
            workers = "the server is shutting down"
        return Readiness(store == "ok" and workers == "ok", store, workers, up, expected)

    # --- queue -------------------------------------------------------------------------------------------
    def pending(self) -> float:
        """Plans waiting for a worker (store thread). When the store cannot be read, the last count read."""
        with suppress(StoreUnavailable):
            self._queued_seen = self.store.count(JobState.QUEUED)
        with self._sync_lock:
            waiting = len(self._sync)
        return float(self._queued_seen + waiting)

    def _admit(self) -> None:
        """429 when the queue is full, 503 while stopping (store thread: it counts the queued jobs)."""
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

    def request_kick(self) -> None:
        """Dispatch waiting plans soon, in a store thread (callable from any thread; never blocks)."""
        if self._stopping:
            return
        with suppress(RuntimeError):  # the pool is shut down: the server is stopping
            self._pool.submit(self._kick_or_retry)

    def _kick_or_retry(self) -> None:
        try:
            self.kick()
        except StoreUnavailable as exc:
            log.warning("dispatch waits for the job store: %s", exc.reason)
            self._kick_later(self.settings.store_busy_timeout_s)
        except Exception:  # a bug must not leave the queue stalled for good
            log.exception("dispatch failed")
            self._kick_later(1.0)

    def _kick_later(self, delay_s: float) -> None:
        loop = self._loop
        if loop is None or self._stopping:
            return
        with suppress(RuntimeError):  # the loop closed meanwhile
            loop.call_soon_threadsafe(loop.call_later, delay_s, self.request_kick)

    def kick(self) -> None:
        """Hand waiting plans to idle workers, oldest first (store thread). Synchronous plans go on even when
        the store cannot be read; the jobs then wait (StoreUnavailable, and the caller retries)."""
        if self._stopping:
            return
        store_fault: StoreUnavailable | None = None
        with self._lock:
            while self.executor.idle() > 0:
                job: JobRecord | None = None
                if store_fault is None:
                    try:
                        job = self.store.oldest_queued()
                    except StoreUnavailable as exc:
                        store_fault = exc
                with self._sync_lock:
                    sync = self._sync[0] if self._sync else None
                if job is None and sync is None:
                    break
                if sync is not None and (job is None or sync.created_at <= job.created_at):
                    if not self._start_sync(sync):
                        break
                    continue
                if not self._start_next_job():
                    break
        if store_fault is not None:
            raise store_fault

    def _start_sync(self, sync: _SyncTask) -> bool:
        with self._sync_lock:
            if not self._sync or self._sync[0] is not sync:
                return True  # given up meanwhile: look again
            self._sync.popleft()
        if sync.future.done():  # its client gave up
            return True
        hard = sync.budget_s + self.settings.sync_timeout_grace_s
        with self._sync_lock:
            self._sync_running[sync.task_id] = sync
        if not self.executor.submit(sync.task_id, sync.task, hard, events=False):
            with self._sync_lock:
                self._sync_running.pop(sync.task_id, None)
                self._sync.appendleft(sync)
            return False
        return True

    def _start_next_job(self) -> bool:
        """Claim the oldest queued job (with a shared store: one no other replica is claiming) and start it.
        False if there was none left to claim or no worker took it (it is queued again)."""
        running = self.store.claim_next()
        if running is None:
            return False
        hard = running.budget_s + self.settings.sync_timeout_grace_s
        if not self.executor.submit(running.id, PlanTask(running.full_request()), hard):
            self.store.requeue(running.id, count_attempt=False)
            return False
        log.info("job started (attempt %d)", running.attempts, extra={"job_id": running.id})
        self._notify(running.id)
        return True

    # --- jobs --------------------------------------------------------------------------------------------
    async def job(self, job_id: str) -> JobRecord:
        """The stored job (a plan id is a job id), or 404."""
        rec = await self.io(self.store.get, job_id)
        if rec is None:
            raise not_found(job_id)
        return rec

    async def list_jobs(self, limit: int, before_seq: int | None, state: JobState | None) -> list[JobRecord]:
        return await self.io(self.store.list_jobs, limit, before_seq, state)

    async def events(self, job_id: str, after_seq: int) -> list[EventRecord]:
        return await self.io(self.store.events, job_id, after_seq)

    async def state(self, job_id: str) -> JobState | None:
        return await self.io(self.store.state, job_id)

    async def create_finished(
        self, request: dict[str, Any], budget_s: float, plan_status: str, result: dict[str, Any]
    ) -> JobRecord:
        return await self.io(self.store.create_finished, request, budget_s, plan_status, result)

    async def submit_job(self, request: dict[str, Any], budget_s: float) -> JobRecord:
        return await self.io(self._submit_job, request, budget_s)

    def _submit_job(self, request: dict[str, Any], budget_s: float) -> JobRecord:
        self._admit()
        rec = self.store.create(request, budget_s)
        token = job_id_var.set(rec.id)
        try:
            log.info("job accepted (budget %.1f s)", budget_s)
        finally:
            job_id_var.reset(token)
        self.request_kick()
        return rec

    async def submit_batch(self, items: list[BatchEntry]) -> BatchRecord:
        """Store a batch's requests as queued jobs (all before this returns), behind the jobs queued before
        them. Not limited by ``max_queue`` (a batch is meant to wait): by the batch size only."""
        return await self.io(self._submit_batch, items)

    def _submit_batch(self, items: list[BatchEntry]) -> BatchRecord:
        if self._stopping:
            raise ServiceError(503, _SHUTTING_DOWN, {"Retry-After": "5"})
        rec = self.store.create_batch(items)
        log.info("batch %s accepted: %d jobs", rec.id, len(items))
        self.request_kick()
        return rec

    async def batch(self, batch_id: str, with_results: bool) -> BatchRecord:
        rec = await self.io(self.store.batch, batch_id, with_results)
        if rec is None:
            raise ServiceError(
                404, ErrorDetail(ServiceErrorCode.NOT_FOUND, f"no batch {batch_id}", "batch_id")
            )
        return rec

    async def cancel_batch(self, batch_id: str) -> BatchRecord:
        """Cancel every job of the batch that has not finished, and return the batch once their planners have
        stopped (each within the cancel grace); finished jobs keep their answers. 404 for no such batch."""
        rec = await self.batch(batch_id, with_results=False)
        active = [job.id for job in rec.jobs if not job.state.terminal]
        waiting = await self.io(self._cancel_many, active)
        grace = self.settings.cancel_grace_s + 5.0
        await asyncio.gather(*(self.wait_terminal(job_id, timeout_s=grace) for job_id in waiting))
        log.info("batch %s cancelled: %d jobs not finished", batch_id, len(active))
        return await self.batch(batch_id, with_results=False)

    def _cancel_many(self, job_ids: list[str]) -> list[str]:
        """Cancel each job (store thread): the ones whose planner has to be waited for."""
        waiting = []
        for job_id in job_ids:
            try:
                wait = self._cancel_only(job_id)
            except ServiceError:  # finished or deleted since the batch was read: nothing to cancel
                continue
            if wait:
                waiting.append(job_id)
        return waiting

    async def cancel_job(self, job_id: str) -> JobRecord:
        """Cancel a queued or running job and return it once the planner has stopped (within the executor's
        cancel grace). Cancelling a cancelled job is a no-op; a succeeded or failed one is a 409; one deleted
        while the planner stopped is a 404 (never the record from before the cancel)."""
        rec, waiting = await self.io(self._cancel, job_id)
        if not waiting:
            return rec
        done = await self.wait_terminal(job_id, timeout_s=self.settings.cancel_grace_s + 5.0)
        if done is None:  # deleted meanwhile (a DELETE once the planner stopped): no job to answer with
            raise ServiceError(
                404,
                ErrorDetail(
                    ServiceErrorCode.NOT_FOUND,
                    f"job {job_id} was deleted while it was being cancelled",
                    "job_id",
                ),
            )
        return done

    def _cancel(self, job_id: str) -> tuple[JobRecord, bool]:
        """(the job, whether the planner has to be waited for) (store thread)."""
        waiting = self._cancel_only(job_id)
        rec = self.store.get(job_id)
        if rec is None:  # deleted since
            raise not_found(job_id)
        return rec, waiting

    def _cancel_only(self, job_id: str) -> bool:
        """Cancel a job; whether its planner has to be waited for (store thread). Reads the job's state only,
        not its record (which parses its request: 0.45 s a job for a batch of 388 KB requests)."""
        state = self.store.state(job_id)
        if state is None:
            raise not_found(job_id)
        if state is JobState.CANCELLED:
            return False
        if state.terminal:
            raise ServiceError(
                409, ErrorDetail(ServiceErrorCode.JOB_FINISHED, f"job {job_id} already {state}")
            )
        t0 = time.monotonic()
        with self._lock:
            if self.store.finish(job_id, JobState.CANCELLED, only_from=JobState.QUEUED):
                self.metrics.jobs.labels(str(JobState.CANCELLED)).inc()
                self.metrics.cancel_latency.observe(time.monotonic() - t0)
                log.info("job cancelled while queued", extra={"job_id": job_id})
                self._notify(job_id)
                return False
            self._cancel_requested[job_id] = t0
            if not self.executor.cancel(job_id) and self.store.request_cancel(job_id):
                # running on another replica: it cancels with its next heartbeat; this one only waits
                self._cancel_requested.pop(job_id, None)
        return True

    async def delete_job(self, job_id: str) -> JobRecord | None:
        """Remove a finished job and its events (None). A queued or running job: the record as it is (the
        caller decides: 409, or the deprecated cancel). 404 if there is no such job."""
        return await self.io(self._delete, job_id)

    def _delete(self, job_id: str) -> JobRecord | None:
        if self.store.delete(job_id):
            log.info("job deleted", extra={"job_id": job_id})
            self._notify(job_id)
            return None
        rec = self.store.get(job_id)
        if rec is None:
            raise not_found(job_id)
        if rec.state.terminal:  # it finished between the two calls
            return self._delete(job_id)
        return rec

    async def wait_terminal(
        self, job_id: str, timeout_s: float, until_stop: bool = False
    ) -> JobRecord | None:
        """The job once it is finished, or as it is after ``timeout_s`` (with ``until_stop``, also once the
        server begins to stop: a long poll answers then rather than be cut off); None if there is no such job
        (or it was deleted meanwhile). Woken by the job's state changes on this server, and with a shared store
        by the coordination loop every ``dispatch_poll_s`` (another replica's changes are not announced here);
        re-read every ``_REREAD_S`` besides, for safety. Only the state is read until then: the whole record
        (its result) once, at the end."""
        deadline = time.monotonic() + timeout_s
        async with self.subscribe(job_id, events=False) as ev:
            while True:
                state = await self.state(job_id)
                if state is None:
                    return None
                left = deadline - time.monotonic()
                if state.terminal or left <= 0 or (until_stop and self._draining):
                    return await self.io(self.store.get, job_id)
                await self.wait_for(ev, min(_REREAD_S, left))

    def begin_drain(self) -> None:
        """The server is about to stop (uvicorn got SIGTERM or SIGINT; event-loop thread): answer the long
        polls now, with the jobs as they are, while the store threads still run (uvicorn cuts off what is
        still open after its graceful timeout, before the app's own shutdown)."""
        self._draining = True
        for waiters in list(self._waiters.values()):
            for ev in waiters:
                ev.set()

    # --- sync plans --------------------------------------------------------------------------------------
    async def run_sync(self, work: Task, budget_s: float) -> TaskOutcome:
        """Run a task now (queued with the jobs: 429 when the queue is full); 504 if no answer within budget +
        grace (the task is then cancelled)."""
        await self.io(self._admit)
        assert self._loop is not None
        task = _SyncTask(
            SYNC_PREFIX + uuid.uuid4().hex, work, budget_s, time.time(), self._loop.create_future()
        )
        with self._sync_lock:
            self._sync.append(task)
            self._open_sync[task.task_id] = work
        self.request_kick()
        timeout = budget_s + self.settings.sync_timeout_grace_s
        try:
            return await asyncio.wait_for(asyncio.shield(task.future), timeout)
        except TimeoutError:
            await self.io(self._abandon_sync, task)
            error = ErrorDetail(
                ServiceErrorCode.REQUEST_TIMEOUT, f"no answer within {timeout:.0f} s", "options.budget_s"
            )
            raise ServiceError(504, error) from None
        finally:
            with self._sync_lock:
                self._open_sync.pop(task.task_id, None)
            if not task.future.done():
                task.future.cancel()

    def open_sync_requests(self) -> list[tuple[str, dict[str, Any]]]:
        """(task id, plan request) of every synchronous plan, replan and strike not yet answered."""
        with self._sync_lock:
            tasks = list(self._open_sync.items())
        return [(tid, w.request if isinstance(w, PlanTask) else w.plan_request) for tid, w in tasks]

    def _abandon_sync(self, task: _SyncTask) -> None:
        """A synchronous plan's client gave up: out of the queue, or stopped (store thread: under the dispatch
        lock, so it is not being handed to a worker meanwhile)."""
        with self._lock:
            with self._sync_lock:
                if task in self._sync:
                    self._sync.remove(task)
            self.executor.cancel(task.task_id)

    def _resolve(self, task: _SyncTask, outcome: TaskOutcome) -> None:
        def set_result() -> None:
            if not task.future.done():
                task.future.set_result(outcome)

        if self._loop is not None:
            with suppress(RuntimeError):  # the loop closed meanwhile
                self._loop.call_soon_threadsafe(set_result)

    # --- TaskSink (executor I/O thread: must not wait for the store) -------------------------------------
    def on_events(self, task_id: str, events: list[dict[str, Any]]) -> None:
        if task_id.startswith(SYNC_PREFIX) or not events:
            return
        if self._stopping and task_id not in self._cancel_requested:
            # Stopped by the shutdown, not by a cancel: the job is re-queued (``_decide``), so the planner's
            # "final: cancelled" is not the job's end and would read as one in its log.
            events = [ev for ev in events if not _shutdown_final(ev)]
            if not events:
                return
        self._writer.put(
            task_id,
            f"{len(events)} events",
            lambda: self.store.append_events(task_id, events),
            events_only=True,
        )

    def on_done(self, task_id: str, outcome: TaskOutcome) -> None:
        self._mean_task_s += 0.2 * (max(0.05, outcome.elapsed_s) - self._mean_task_s)
        if task_id.startswith(SYNC_PREFIX):
            with self._sync_lock:
                task = self._sync_running.pop(task_id, None)
            self._observe("strike" if task and isinstance(task.task, StrikeTask) else "sync", outcome)
            if task is not None:
                self._resolve(task, _shutting_down() if self._stopping and outcome.cancelled else outcome)
            return
        self._observe("job", outcome)
        decided = self._decide(task_id, outcome)
        self._writer.put(task_id, "the job's outcome", lambda: self._record(task_id, decided))

    def _observe(self, kind: str, outcome: TaskOutcome) -> None:
        """``kinopt_plans_total`` by kind (job, sync, strike) and outcome: the plan status (a strike's solver
        status) or the error code."""
        if outcome.error is not None:
            self.metrics.plans.labels(kind, str(outcome.error.code)).inc()
        elif outcome.response is not None and kind == "strike":
            self.metrics.plans.labels(kind, str(outcome.response.get("solver_status"))).inc()
        elif outcome.response is not None:
            self.metrics.observe_result(kind, outcome.response)

    def _decide(self, job_id: str, outcome: TaskOutcome) -> _Outcome:
        requested = self._cancel_requested.pop(job_id, None)
        response = outcome.response
        plan_status = str(response["status"]) if response is not None else None
        requeue = False
        if requested is not None and (outcome.cancelled or response is None):
            state, error = JobState.CANCELLED, None
        elif self._stopping and outcome.cancelled:
            state, error, requeue = JobState.QUEUED, None, True
        elif response is not None:  # also when a cancel came too late: the plan had finished
            state, error = JobState.SUCCEEDED, None
        else:
            state, error = JobState.FAILED, outcome.error
        crashed = error is not None and error.code == ServiceErrorCode.WORKER_CRASHED and not self._stopping
        return _Outcome(requeue, state, plan_status, response, error, requested, outcome.elapsed_s, crashed)

    def _record(self, job_id: str, out: _Outcome) -> None:
        """Apply a decided outcome to the store (writer thread; retried as a whole on a store fault)."""
        token = job_id_var.set(job_id)
        try:
            if out.requeue:
                if self.store.requeue(job_id, count_attempt=False):
                    log.info("job interrupted by shutdown: re-queued for the next start")
                return
            if out.crashed and self._retry_crash(job_id, out):
                return
            if self.store.finish(
                job_id, out.state, plan_status=out.plan_status, result=out.result, error=out.error
            ):
                self.metrics.jobs.labels(str(out.state)).inc()
                if out.cancel_requested_at is not None:
                    self.metrics.cancel_latency.observe(time.monotonic() - out.cancel_requested_at)
                detail = out.plan_status or (out.error.code if out.error else "")
                log.info("job %s in %.3f s%s", out.state, out.elapsed_s, f" ({detail})" if detail else "")
        finally:
            job_id_var.reset(token)

    def _retry_crash(self, job_id: str, out: _Outcome) -> bool:
        """A job whose worker died is queued again (the attempt counts) until it has been started
        ``max_attempts`` times; then it fails with ``worker_crashed``, so a request that kills every worker
        that takes it is not retried for ever. (A crash may be the machine's, the kernel's OOM killer, as well
        as the request's: hence the retries.) Writer thread."""
        rec = self.store.get(job_id)
        if rec is None or rec.attempts >= self.settings.max_attempts:
            return False
        if not self.store.requeue(job_id, count_attempt=True):
            return False
        self.metrics.jobs_retried.labels(str(ServiceErrorCode.WORKER_CRASHED)).inc()
        message = out.error.message if out.error else ""
        log.warning(
            "job's worker died on attempt %d of %d (%s): queued again",
            rec.attempts,
            self.settings.max_attempts,
            message,
        )
        self.request_kick()
        return True

    def on_capacity(self) -> None:
        self.request_kick()

    def on_pool(self, stats: PoolStats) -> None:
        self.metrics.observe_pool(stats)

    # --- waking waiters ----------------------------------------------------------------------------------
    def _notify(self, job_id: str, events_only: bool = False) -> None:
        """Wake the job's waiters (any thread); ``events_only``: only events were stored, so only the
        waiters that follow them (event streams, not long polls)."""
        loop = self._loop
        if loop is None or loop.is_closed():
            return

        def wake() -> None:
            for ev, wants_events in self._waiters.get(job_id, {}).items():
                if wants_events or not events_only:
                    ev.set()

        with suppress(RuntimeError):  # the loop closed meanwhile
            loop.call_soon_threadsafe(wake)

    @asynccontextmanager
    async def subscribe(self, job_id: str, events: bool = True) -> AsyncIterator[asyncio.Event]:
        """An event set whenever the job changes (register before reading, so no change is missed); with
        ``events`` False, not when only events of the job were stored (a state change is stored with its own
        event, so it still wakes it)."""
        ev = asyncio.Event()
        self._waiters.setdefault(job_id, {})[ev] = events
        try:
            yield ev
        finally:
            waiters = self._waiters.get(job_id)
            if waiters is not None:
                waiters.pop(ev, None)
                if not waiters:
                    self._waiters.pop(job_id, None)

    @staticmethod
    async def wait_for(ev: asyncio.Event, timeout_s: float) -> None:
        with suppress(TimeoutError):
            await asyncio.wait_for(ev.wait(), timeout_s)
        ev.clear()


def _shutdown_final(ev: dict[str, Any]) -> bool:
    """Whether a planner's event is its ``final`` after a cancel (what a shutdown's stop looks like)."""
    data = ev.get("data") or {}
    return bool(ev.get("kind") == "final" and data.get("status") == "cancelled")


_SHUTTING_DOWN = ErrorDetail(ServiceErrorCode.SHUTTING_DOWN, "the server is shutting down")


def _shutting_down() -> TaskOutcome:
    return TaskOutcome(None, _SHUTTING_DOWN, 503, 0.0, cancelled=True)


def not_found(job_id: str) -> ServiceError:
    """404 for an unknown job (or plan: a plan id is a job id)."""
    return ServiceError(404, ErrorDetail(ServiceErrorCode.NOT_FOUND, f"no job {job_id}", "job_id"))
