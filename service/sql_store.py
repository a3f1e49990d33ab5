"""What the two SQL job stores share: :class:`SqlJobStore`, the base of ``service.store.SqliteJobStore`` and
``service.postgres_store.PostgresJobStore``.

Both keep the same tables (``jobs``, ``events``, ``batch_jobs``) and most of their statements are the same SQL;
those are written here once, with ``?`` for a parameter (:meth:`SqlJobStore._sql` turns it into the driver's
placeholder: a shared statement may hold no other ``?``, nor a ``%``, which psycopg would read as one). A
subclass supplies the connections and transactions (:meth:`~SqlJobStore._conn`, :meth:`~SqlJobStore._tx`), which
of its driver's errors are store faults (:meth:`~SqlJobStore._fault`, applied by :func:`faults`) and what really
differs: how an event takes its ``seq``, how a new job's row is read back, the owner guard of ``finish``,
claiming, requeueing, leases, cancels, recovery, readiness and the schema.

Both drivers' connections and rows fit here: ``execute(sql, args)`` returns a cursor (``fetchone``,
``fetchall``, ``rowcount``), and a row is read by column name (``sqlite3.Row``, psycopg's ``dict_row``).
"""

from __future__ import annotations

import abc
import contextlib
import functools
import json
import logging
import math
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager
from typing import Any, ClassVar, Concatenate, Generic, ParamSpec, Protocol, TypeVar

from kinopt.core.errors import ErrorDetail
from kinopt.service.errors import ServiceErrorCode
from kinopt.service.job import STATE_EVENT, BatchEntry, BatchRecord, EventRecord, JobRecord, JobState

# How long close() waits for the operations under way [s] (a busy store's lock wait is shorter).
CLOSE_WAIT_S = 5.0
PURGE_BATCH = 500  # jobs deleted per transaction: a large purge never holds the write lock for long
# A job's summary (``GET /v1/jobs``, a batch's counts and ids): never its request, which may be large (an inline
# mesh) and which no summary shows; RUN_COLUMNS add it for a job about to run.
SUMMARY_COLUMNS = (
    "seq, id, state, budget_s, created_at, started_at, finished_at, attempts, plan_status, error"
)
RUN_COLUMNS = SUMMARY_COLUMNS + ", request"
_TERMINAL = tuple(str(s) for s in JobState if s.terminal)


class Cursor(Protocol):
    @property
    def rowcount(self) -> int: ...
    def fetchone(self) -> Any: ...
    def fetchall(self) -> list[Any]: ...


class Connection(Protocol):
    """A ``sqlite3.Connection`` or a ``psycopg.Connection``, as the shared statements use them."""

    def execute(self, sql: str, args: tuple[Any, ...], /) -> Cursor: ...


def _clean(value: Any) -> Any:
    """JSON-safe copy: numpy scalars to Python, non-finite floats to None (JSON has no NaN)."""
    if isinstance(value, dict):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_clean(v) for v in value]
    if hasattr(value, "item") and callable(value.item):  # numpy scalar
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def dumps(value: Any) -> str:
    """The JSON text a store keeps in a column (requests, results, errors, event data, batch params)."""
    return json.dumps(_clean(value), separators=(",", ":"), allow_nan=False)


def _marks(n: int) -> str:
    """``n`` parameters for an ``IN (...)`` list."""
    return ", ".join("?" * n)


_C = TypeVar("_C", bound=Connection)
_S = TypeVar("_S", bound="SqlJobStore[Any]")
_P = ParamSpec("_P")
_R = TypeVar("_R")


def faults(fn: Callable[Concatenate[_S, _P], _R]) -> Callable[Concatenate[_S, _P], _R]:
    """Raise the store's faults as ``service.store.StoreUnavailable`` (what the store's :meth:`_fault` makes
    of them); any other exception (a bug: bad SQL, a constraint) goes through unchanged."""

    @functools.wraps(fn)
    def wrapper(self: _S, /, *args: _P.args, **kwargs: _P.kwargs) -> _R:
        try:
            with self._in_use():
                return fn(self, *args, **kwargs)
        except Exception as exc:
            fault = self._fault(exc)
            if fault is None:
                raise
            raise fault from exc

    return wrapper


class SqlJobStore(abc.ABC, Generic[_C]):
    """The statements both SQL stores run alike; the connections, the transactions and what differs are the
    subclass's (see the module's text). One connection per thread, tracked here so that :meth:`close` closes
    them all."""

    _PLACEHOLDER: ClassVar[str]  # the driver's parameter marker: "?" (sqlite3) or "%s" (psycopg)
    # appended to a SELECT of a job's row to lock it for the rest of the transaction ("" where the write
    # transaction holds the whole database, as SQLite's does)
    _FOR_UPDATE: ClassVar[str]
    _ERROR: ClassVar[type[Exception]]  # the driver's base exception

    def __init__(self) -> None:
        self._local = threading.local()
        self._connections: list[Any] = []
        self._connections_lock = threading.Lock()
        self._closed = False
        # The operations under way (every @faults method): close() waits for them, since closing a connection
        # while another thread runs a statement on it crashed the sqlite3 module (a segfault in a COMMIT).
        self._active = 0
        self._idle = threading.Condition()

    # --- what a subclass supplies --------------------------------------------------------------------------
    @abc.abstractmethod
    def _conn(self) -> _C:
        """This thread's connection (opened on first use; ``StoreUnavailable`` once the store is closed)."""

    @abc.abstractmethod
    def _tx(self) -> AbstractContextManager[_C]:
        """A write transaction on this thread's connection: committed on leaving, rolled back on an exception."""

    @abc.abstractmethod
    def _fault(self, exc: Exception) -> Exception | None:
        """The ``StoreUnavailable`` to raise for ``exc`` if it is a fault of the store (locks, the server, the
        disk), else None (a bug: it is raised as it is)."""

    @abc.abstractmethod
    def _insert_event(self, db: _C, job_id: str, values: tuple[Any, ...]) -> int:
        """Append an event (``values``: kind, stage, data as JSON, wall time) to the job's log with the next
        seq, in the open transaction; returns the seq."""

    @abc.abstractmethod
    def _set_finished(self, db: _C, job_id: str, sources: list[JobState], values: tuple[Any, ...]) -> bool:
        """Set the job's :meth:`_finish_values` if it is in one of ``sources``; False if it was not."""

    @abc.abstractmethod
    def _insert_job(self, db: _C, sql: str, args: tuple[Any, ...], job_id: str) -> Any:
        """Run ``sql``, an ``INSERT INTO jobs`` of ``job_id``, and return the new row (every column)."""

    # --- helpers -------------------------------------------------------------------------------------------
    def _sql(self, sql: str) -> str:
        return sql if self._PLACEHOLDER == "?" else sql.replace("?", self._PLACEHOLDER)

    def _read(self, sql: str, args: tuple[Any, ...] = ()) -> list[Any]:
        return list(self._conn().execute(sql, args).fetchall())

    @staticmethod
    def _record(row: Any, with_result: bool, with_request: bool = True) -> JobRecord:
        return JobRecord(
            seq=int(row["seq"]),
            id=str(row["id"]),
            state=JobState(row["state"]),
            request=json.loads(row["request"]) if with_request else None,
            budget_s=float(row["budget_s"]),
            created_at=float(row["created_at"]),
            started_at=row["started_at"],
            finished_at=row["finished_at"],
            attempts=int(row["attempts"]),
            plan_status=row["plan_status"],
            error=json.loads(row["error"]) if row["error"] else None,
            result=json.loads(row["result"]) if with_result and row["result"] else None,
        )

    def _event(
        self,
        db: _C,
        job_id: str,
        kind: str,
        stage: str,
        data: dict[str, Any],
        wall_time: float | None = None,
    ) -> int:
        """Append one event to the job's log in the open transaction; returns its seq."""
        return self._insert_event(
            db, job_id, (kind, stage, dumps(data), time.time() if wall_time is None else wall_time)
        )

    def _state_event(self, db: _C, job_id: str, state: JobState, **data: Any) -> None:
        self._event(db, job_id, STATE_EVENT, "job", {"state": str(state), **data})

    def _lock_job(self, db: _C, job_id: str) -> bool:
        """Whether the job exists, its row locked for the rest of the transaction (see ``_FOR_UPDATE``)."""
        found = db.execute(
            self._sql(f"SELECT 1 FROM jobs WHERE id = ?{self._FOR_UPDATE}"), (job_id,)
        ).fetchone()
        return found is not None

    @staticmethod
    def _finish_values(
        state: JobState, plan_status: str | None, result: dict[str, Any] | None, error: ErrorDetail | None
    ) -> tuple[Any, ...]:
        """What :meth:`finish` sets: ``state, finished_at, plan_status, result, error`` (in that order)."""
        return (
            str(state),
            time.time(),
            plan_status,
            dumps(result) if result is not None else None,
            dumps(error.to_dict()) if error is not None else None,
        )

    def _finished_event(
        self, db: _C, job_id: str, state: JobState, plan_status: str | None, error: ErrorDetail | None
    ) -> None:
        """The state event of a job just finished."""
        extra: dict[str, Any] = {}
        if plan_status is not None:
            extra["plan_status"] = plan_status
        if error is not None:
            extra["error"] = error.to_dict()
        self._state_event(db, job_id, state, **extra)

    @staticmethod
    def _interrupted(attempts: int) -> ErrorDetail:
        """Why recovery fails a job whose runs were all cut short (out of attempts)."""
        return ErrorDetail(
            ServiceErrorCode.INTERRUPTED, f"the server stopped while the job ran, {attempts} times"
        )

    # --- JobStore ------------------------------------------------------------------------------------------
    @faults
    def create(self, request: dict[str, Any], budget_s: float) -> JobRecord:
        job_id = uuid.uuid4().hex
        with self._tx() as db:
            row = self._insert_job(
                db,
                self._sql(
                    "INSERT INTO jobs (id, state, request, budget_s, created_at) VALUES (?, ?, ?, ?, ?)"
                ),
                (job_id, str(JobState.QUEUED), dumps(request), budget_s, time.time()),
                job_id,
            )
            self._state_event(db, job_id, JobState.QUEUED)
        return self._record(row, with_result=True)

    @faults
    def create_finished(
        self, request: dict[str, Any], budget_s: float, plan_status: str, result: dict[str, Any]
    ) -> JobRecord:
        """Record work done outside the queue (a replan) as a succeeded job, in one transaction, so the
        dispatcher never sees it queued."""
        job_id = uuid.uuid4().hex
        now = time.time()
        state = JobState.SUCCEEDED
        with self._tx() as db:
            row = self._insert_job(
                db,
                self._sql(
                    "INSERT INTO jobs (id, state, request, budget_s, created_at, started_at, finished_at, "
                    "attempts, plan_status, result) VALUES (?, ?, ?, ?, ?, ?, ?, 1, ?, ?)"
                ),
                (job_id, str(state), dumps(request), budget_s, now, now, now, plan_status, dumps(result)),
                job_id,
            )
            self._state_event(db, job_id, state, plan_status=plan_status)
        return self._record(row, with_result=True)

    @faults
    def get(self, job_id: str) -> JobRecord | None:
        rows = self._read(self._sql("SELECT * FROM jobs WHERE id = ?"), (job_id,))
        return self._record(rows[0], with_result=True) if rows else None

    @faults
    def state(self, job_id: str) -> JobState | None:
        """The job's state alone (None: no such job): what an event stream checks between events."""
        rows = self._read(self._sql("SELECT state FROM jobs WHERE id = ?"), (job_id,))
        return JobState(rows[0]["state"]) if rows else None

    @faults
    def list_jobs(
        self, limit: int, before_seq: int | None = None, state: JobState | None = None
    ) -> list[JobRecord]:
        """Newest first; ``before_seq`` continues a page (the ``seq`` of its last job)."""
        where: list[str] = []
        args: list[Any] = []
        if before_seq is not None:
            where.append("seq < ?")
            args.append(before_seq)
        if state is not None:
            where.append("state = ?")
            args.append(str(state))
        sql = f"SELECT {SUMMARY_COLUMNS} FROM jobs"
        if where:
            sql += " WHERE " + " AND ".join(where)
        sql += " ORDER BY seq DESC LIMIT ?"
        rows = self._read(self._sql(sql), (*args, limit))
        return [self._record(r, with_result=False, with_request=False) for r in rows]

    @faults
    def count(self, state: JobState) -> int:
        return int(
            self._read(self._sql("SELECT COUNT(*) AS n FROM jobs WHERE state = ?"), (str(state),))[0]["n"]
        )

    @faults
    def oldest_queued(self) -> JobRecord | None:
        rows = self._read(
            self._sql(f"SELECT {RUN_COLUMNS} FROM jobs WHERE state = ? ORDER BY seq LIMIT 1"),
            (str(JobState.QUEUED),),
        )
        return self._record(rows[0], with_result=False) if rows else None

    @faults
    def finish(
        self,
        job_id: str,
        state: JobState,
        plan_status: str | None = None,
        result: dict[str, Any] | None = None,
        error: ErrorDetail | None = None,
        only_from: JobState | None = None,
    ) -> bool:
        """Move a job that is not yet finished (and is in ``only_from``, if given) to a terminal state.
        False if it was not in such a state. ``error`` is stored as ``ErrorDetail.to_dict()``."""
        if not state.terminal:
            raise ValueError(f"{state} is not a terminal state")
        sources = [only_from] if only_from is not None else [JobState.QUEUED, JobState.RUNNING]
        with self._tx() as db:
            if not self._set_finished(
                db, job_id, sources, self._finish_values(state, plan_status, result, error)
            ):
                return False
            self._finished_event(db, job_id, state, plan_status, error)
        return True

    @faults
    def append_events(self, job_id: str, events: list[dict[str, Any]]) -> int:
        """Several ``{kind, stage, data, wall_time}`` events in one transaction; returns the last seq (0 when
        the job no longer exists: its events are not kept)."""
        seq = 0
        with self._tx() as db:
            if not self._lock_job(db, job_id):
                return 0
            for ev in events:
                seq = self._event(
                    db, job_id, str(ev["kind"]), str(ev["stage"]), dict(ev["data"]), float(ev["wall_time"])
                )
        return seq

    @faults
    def events(self, job_id: str, after_seq: int = 0) -> list[EventRecord]:
        rows = self._read(
            self._sql(
                "SELECT seq, kind, stage, data, wall_time FROM events WHERE job_id = ? AND seq > ? ORDER BY seq"
            ),
            (job_id, after_seq),
        )
        return [
            EventRecord(int(r["seq"]), r["kind"], r["stage"], json.loads(r["data"]), float(r["wall_time"]))
            for r in rows
        ]

    @faults
    def delete(self, job_id: str) -> bool:
        """Remove a finished job and its events. False if there is no such job or it is not finished."""
        with self._tx() as db:
            cur = db.execute(
                self._sql(f"DELETE FROM jobs WHERE id = ? AND state IN ({_marks(len(_TERMINAL))})"),
                (job_id, *_TERMINAL),
            )
            return cur.rowcount > 0

    @faults
    def purge(self, finished_before: float) -> int:
        """Remove the jobs (and their events) that finished before ``finished_before`` (``time.time()``);
        returns how many. In batches, so that other writers wait for one batch at most."""
        total = 0
        while True:
            with self._tx() as db:
                cur = db.execute(
                    self._sql(
                        "DELETE FROM jobs WHERE seq IN (SELECT seq FROM jobs WHERE finished_at < ? AND state IN "
                        f"({_marks(len(_TERMINAL))}) ORDER BY seq LIMIT ?)"
                    ),
                    (finished_before, *_TERMINAL, PURGE_BATCH),
                )
                removed = cur.rowcount
            total += removed
            if removed < PURGE_BATCH:
                return total

    @faults
    def create_batch(self, items: list[BatchEntry]) -> BatchRecord:
        """Every request of a batch as a queued job, in one transaction (all or none), grouped by a new batch
        id."""
        batch_id = uuid.uuid4().hex
        now = time.time()
        with self._tx() as db:
            for idx, item in enumerate(items):
                job_id = uuid.uuid4().hex
                db.execute(
                    self._sql(
                        "INSERT INTO jobs (id, state, request, budget_s, created_at) VALUES (?, ?, ?, ?, ?)"
                    ),
                    (job_id, str(JobState.QUEUED), dumps(item.request), item.budget_s, now),
                )
                self._state_event(db, job_id, JobState.QUEUED)
                db.execute(
                    self._sql(
                        "INSERT INTO batch_jobs (batch_id, idx, job_id, params, created_at) VALUES (?, ?, ?, ?, ?)"
                    ),
                    (batch_id, idx, job_id, dumps(item.params), now),
                )
        record = self.batch(batch_id, with_results=False)
        assert record is not None
        return record

    @faults
    def batch(self, batch_id: str, with_results: bool) -> BatchRecord | None:
        """The batch's jobs in order (None: no such batch, or all its jobs were purged)."""
        columns = "j.*" if with_results else ", ".join(f"j.{c.strip()}" for c in SUMMARY_COLUMNS.split(","))
        rows = self._read(
            self._sql(
                f"SELECT b.idx AS batch_idx, b.params AS batch_params, b.created_at AS batch_created, {columns} "
                "FROM batch_jobs b "
                "JOIN jobs j ON j.id = b.job_id WHERE b.batch_id = ? ORDER BY b.idx"
            ),
            (batch_id,),
        )
        if not rows:
            return None
        return BatchRecord(
            batch_id,
            float(rows[0]["batch_created"]),
            [json.loads(r["batch_params"]) for r in rows],
            [self._record(r, with_result=with_results, with_request=with_results) for r in rows],
            [int(r["batch_idx"]) for r in rows],
        )

    @contextlib.contextmanager
    def _in_use(self) -> Iterator[None]:
        """One operation under way (nested ones count once each); :meth:`close` waits until none is."""
        with self._idle:
            self._active += 1
        try:
            yield
        finally:
            with self._idle:
                self._active -= 1
                if self._active == 0:
                    self._idle.notify_all()

    def close(self) -> None:
        """Refuse new operations, wait up to :data:`CLOSE_WAIT_S` for those under way, then close every
        connection; connections still in use after the wait are left to their threads (and the collector):
        closing one under a running statement can crash the process."""
        self._closed = True
        with self._idle:
            idle = self._idle.wait_for(lambda: self._active == 0, timeout=CLOSE_WAIT_S)
        if not idle:
            logging.getLogger(type(self).__module__).warning(
                "job store closed with %d operations still under way: their connections stay open",
                self._active,
            )
            return
        with self._connections_lock:
            connections, self._connections = self._connections, []
        log = logging.getLogger(type(self).__module__)  # the store's own module names it in the log
        for db in connections:
            try:
                db.close()
            except self._ERROR:  # closing a connection another thread is using: it fails on its own
                log.debug("job store connection did not close cleanly", exc_info=True)
