"""The job store: jobs, their event logs and results, behind the :class:`JobStore` interface.

:class:`SqliteJobStore` is the default (one file, WAL journal, stdlib ``sqlite3``). Every state change and the
``state`` event announcing it are written in one transaction, so the event log never disagrees with the job.
A job is committed before ``POST /v1/jobs`` answers 202: once accepted, a restart cannot lose it.

Store faults (another process holding a lock past the busy timeout, a damaged file, an I/O error) are raised as
:class:`StoreUnavailable`, which the service answers 503 ``store_unavailable``; the SQLite text goes to the log
only. Calls block (up to the busy timeout): the service makes them from threads, never on its event loop.
"""

from __future__ import annotations

import collections
import functools
import json
import logging
import math
import sqlite3
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ParamSpec, Protocol, TypeVar

from kinopt.core.errors import ErrorDetail
from kinopt.service.errors import ServiceErrorCode
from kinopt.service.job import STATE_EVENT, EventRecord, JobRecord, JobState

log = logging.getLogger(__name__)

SCHEMA_VERSION = 1
DEFAULT_BUSY_TIMEOUT_S = 1.0
# Opening the file (schema, WAL switch) happens once at start-up, before anything is served: a lock held by a
# backup or a previous process shutting down may be waited for much longer than one request would be.
OPEN_TIMEOUT_S = 30.0
PURGE_BATCH = 500  # jobs deleted per transaction: a large purge never holds the write lock for long


class StoreUnavailable(Exception):
    """The job store cannot answer now (locked past the busy timeout, damaged, I/O error). ``reason`` is safe
    to show a client; the underlying exception (``__cause__``) is for the log."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


def _classify(exc: sqlite3.Error) -> str:
    text = str(exc).lower()
    if "locked" in text or "busy" in text:
        return "the job store is locked by another process"
    if "not a database" in text or "malformed" in text or "corrupt" in text:
        return "the job store file is damaged"
    if "i/o" in text or "disk" in text or "readonly" in text or "unable to open" in text:
        return "the job store cannot be read or written (I/O)"
    return "the job store is unavailable"


def _is_fault(exc: sqlite3.Error) -> bool:
    """A fault of the store (locks, the file, the disk), not a bug of the caller (bad SQL, a constraint)."""
    if isinstance(exc, sqlite3.IntegrityError | sqlite3.ProgrammingError | sqlite3.NotSupportedError):
        return False
    return isinstance(exc, sqlite3.DatabaseError)


_P = ParamSpec("_P")
_R = TypeVar("_R")


def _faults(fn: Callable[_P, _R]) -> Callable[_P, _R]:
    """Raise the store's faults as :class:`StoreUnavailable`."""

    @functools.wraps(fn)
    def wrapper(*args: _P.args, **kwargs: _P.kwargs) -> _R:
        try:
            return fn(*args, **kwargs)
        except sqlite3.Error as exc:
            if not _is_fault(exc):
                raise
            raise StoreUnavailable(_classify(exc)) from exc

    return wrapper


@dataclass(frozen=True)
class BatchEntry:
    """One request of a batch to store: the sweep's values for it, the request, its budget [s]."""

    params: dict[str, Any]
    request: dict[str, Any]
    budget_s: float


@dataclass(frozen=True)
class BatchRecord:
    """A stored batch: its jobs in the batch's order, each with its sweep values (``params``)."""

    id: str
    created_at: float
    params: list[dict[str, Any]]
    jobs: list[JobRecord]


@dataclass(frozen=True)
class Recovery:
    """What start-up did with the jobs a previous process left unfinished."""

    requeued: list[str]
    failed: list[str]


class JobStore(Protocol):
    """Persistence of jobs (thread-safe; calls block, so the service makes them off its event loop). Faults
    of the storage raise :class:`StoreUnavailable`. A distributed deployment swaps this for a shared
    database."""

    @property
    def shared(self) -> bool:
        """Whether other processes (replicas) serve the same jobs: the job manager then heartbeats, recovers
        the jobs of replicas that died and forwards cancels (``service.postgres_store``)."""
        ...

    def create(self, request: dict[str, Any], budget_s: float) -> JobRecord: ...
    def create_finished(
        self, request: dict[str, Any], budget_s: float, plan_status: str, result: dict[str, Any]
    ) -> JobRecord: ...
    def get(self, job_id: str) -> JobRecord | None: ...
    def list_jobs(
        self, limit: int, before_seq: int | None = None, state: JobState | None = None
    ) -> list[JobRecord]: ...
    def count(self, state: JobState) -> int: ...
    def oldest_queued(self) -> JobRecord | None: ...
    def mark_running(self, job_id: str) -> JobRecord | None: ...
    def claim_next(self) -> JobRecord | None: ...
    def finish(
        self,
        job_id: str,
        state: JobState,
        plan_status: str | None = None,
        result: dict[str, Any] | None = None,
        error: ErrorDetail | None = None,
        only_from: JobState | None = None,
    ) -> bool: ...
    def requeue(self, job_id: str, count_attempt: bool) -> bool: ...
    def append_event(
        self, job_id: str, kind: str, stage: str, data: dict[str, Any], wall_time: float
    ) -> int: ...
    def append_events(self, job_id: str, events: list[dict[str, Any]]) -> int: ...
    def events(self, job_id: str, after_seq: int = 0) -> list[EventRecord]: ...
    def recover(self, max_attempts: int) -> Recovery: ...
    def heartbeat(self) -> list[str]: ...
    def create_batch(self, items: list[BatchEntry]) -> BatchRecord: ...
    def batch(self, batch_id: str, with_results: bool) -> BatchRecord | None: ...
    def request_cancel(self, job_id: str) -> bool: ...
    def state(self, job_id: str) -> JobState | None: ...
    def delete(self, job_id: str) -> bool: ...
    def purge(self, finished_before: float) -> int: ...
    def check(self) -> None: ...
    def close(self) -> None: ...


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
    return json.dumps(_clean(value), separators=(",", ":"), allow_nan=False)


_SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    seq          INTEGER PRIMARY KEY AUTOINCREMENT,
    id           TEXT NOT NULL UNIQUE,
    state        TEXT NOT NULL,
    request      TEXT NOT NULL,
    budget_s     REAL NOT NULL,
    created_at   REAL NOT NULL,
    started_at   REAL,
    finished_at  REAL,
    attempts     INTEGER NOT NULL DEFAULT 0,
    plan_status  TEXT,
    error        TEXT,
    result       TEXT
);
CREATE INDEX IF NOT EXISTS jobs_by_state ON jobs (state, seq);
CREATE TABLE IF NOT EXISTS events (
    job_id     TEXT NOT NULL REFERENCES jobs (id) ON DELETE CASCADE,
    seq        INTEGER NOT NULL,
    kind       TEXT NOT NULL,
    stage      TEXT NOT NULL,
    data       TEXT NOT NULL,
    wall_time  REAL NOT NULL,
    PRIMARY KEY (job_id, seq)
);
CREATE TABLE IF NOT EXISTS batch_jobs (
    batch_id    TEXT NOT NULL,
    idx         INTEGER NOT NULL,
    job_id      TEXT NOT NULL REFERENCES jobs (id) ON DELETE CASCADE,
    params      TEXT NOT NULL,
    created_at  REAL NOT NULL,
    PRIMARY KEY (batch_id, idx)
);
CREATE INDEX IF NOT EXISTS batch_jobs_by_job ON batch_jobs (job_id);
"""

_SUMMARY_COLUMNS = (
    "seq, id, state, request, budget_s, created_at, started_at, finished_at, attempts, plan_status, error"
)


class SqliteJobStore:
    """:class:`JobStore` in one SQLite file (WAL journal, ``synchronous=NORMAL``: a commit survives a process
    crash; an OS crash may lose the last commits, never corrupt the file).

    One connection per thread, so reads run side by side (WAL readers do not wait for a writer) and a read
    answers even while another process holds the write lock. Writes are serialised by a lock in this process
    and by SQLite's own across processes; each waits at most ``busy_timeout_s`` for either, then raises
    :class:`StoreUnavailable` (the service answers 503 rather than hold a request for the whole lock).

    One server process owns the file's jobs (``shared`` is false): start-up recovery takes over every job
    left running, and there is no other replica to heartbeat to or forward a cancel to."""

    shared = False

    def __init__(self, path: str | Path, busy_timeout_s: float = DEFAULT_BUSY_TIMEOUT_S) -> None:
        if str(path) == ":memory:":
            raise ValueError("the job store needs a file (each thread opens its own connection)")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.busy_timeout_s = busy_timeout_s
        self._write_lock = threading.Lock()
        self._local = threading.local()
        self._connections: list[sqlite3.Connection] = []
        self._connections_lock = threading.Lock()
        self._closed = False
        db = sqlite3.connect(str(self.path), isolation_level=None, timeout=OPEN_TIMEOUT_S)
        try:
            db.execute("PRAGMA journal_mode=WAL")  # persistent: stored in the file
            version = int(db.execute("PRAGMA user_version").fetchone()[0])
            if version > SCHEMA_VERSION:
                raise RuntimeError(f"{path}: job database schema {version} is newer than this kinopt's")
            db.executescript(_SCHEMA)
            db.execute(f"PRAGMA user_version={SCHEMA_VERSION}")
        finally:
            db.close()

    # --- connections and transactions --------------------------------------------------------------------
    def _conn(self) -> sqlite3.Connection:
        if self._closed:
            raise StoreUnavailable("the job store is closed")
        db: sqlite3.Connection | None = getattr(self._local, "db", None)
        if db is None:
            db = sqlite3.connect(
                str(self.path), check_same_thread=False, isolation_level=None, timeout=self.busy_timeout_s
            )
            db.row_factory = sqlite3.Row
            try:
                db.execute("PRAGMA synchronous=NORMAL")
                db.execute("PRAGMA foreign_keys=ON")  # per connection: the events of a deleted job go with it
            except sqlite3.Error:
                db.close()
                raise
            with self._connections_lock:
                self._connections.append(db)
            self._local.db = db
        return db

    def _tx(self) -> _Transaction:
        return _Transaction(self._conn(), self._write_lock, self.busy_timeout_s)

    def _read(self, sql: str, args: tuple[Any, ...] = ()) -> list[sqlite3.Row]:
        return list(self._conn().execute(sql, args).fetchall())

    @staticmethod
    def _record(row: sqlite3.Row, with_result: bool) -> JobRecord:
        return JobRecord(
            seq=int(row["seq"]),
            id=str(row["id"]),
            state=JobState(row["state"]),
            request=json.loads(row["request"]),
            budget_s=float(row["budget_s"]),
            created_at=float(row["created_at"]),
            started_at=row["started_at"],
            finished_at=row["finished_at"],
            attempts=int(row["attempts"]),
            plan_status=row["plan_status"],
            error=json.loads(row["error"]) if row["error"] else None,
            result=json.loads(row["result"]) if with_result and row["result"] else None,
        )

    @staticmethod
    def _event(
        db: sqlite3.Connection,
        job_id: str,
        kind: str,
        stage: str,
        data: dict[str, Any],
        wall_time: float | None = None,
    ) -> int:
        seq = int(
            db.execute("SELECT COALESCE(MAX(seq), 0) + 1 FROM events WHERE job_id = ?", (job_id,)).fetchone()[
                0
            ]
        )
        db.execute(
            "INSERT INTO events (job_id, seq, kind, stage, data, wall_time) VALUES (?, ?, ?, ?, ?, ?)",
            (job_id, seq, kind, stage, dumps(data), time.time() if wall_time is None else wall_time),
        )
        return seq

    def _state_event(self, db: sqlite3.Connection, job_id: str, state: JobState, **data: Any) -> None:
        self._event(db, job_id, STATE_EVENT, "job", {"state": str(state), **data})

    # --- JobStore ----------------------------------------------------------------------------------------
    @_faults
    def create(self, request: dict[str, Any], budget_s: float) -> JobRecord:
        job_id = uuid.uuid4().hex
        now = time.time()
        with self._tx() as db:
            db.execute(
                "INSERT INTO jobs (id, state, request, budget_s, created_at) VALUES (?, ?, ?, ?, ?)",
                (job_id, str(JobState.QUEUED), dumps(request), budget_s, now),
            )
            self._state_event(db, job_id, JobState.QUEUED)
            row = db.execute("SELECT * FROM jobs WHERE id = ?", (job_id,)).fetchone()
        return self._record(row, with_result=True)

    @_faults
    def create_finished(
        self, request: dict[str, Any], budget_s: float, plan_status: str, result: dict[str, Any]
    ) -> JobRecord:
        """Record work done outside the queue (a replan) as a succeeded job, in one transaction, so the
        dispatcher never sees it queued."""
        job_id = uuid.uuid4().hex
        now = time.time()
        state = JobState.SUCCEEDED
        with self._tx() as db:
            db.execute(
                "INSERT INTO jobs (id, state, request, budget_s, created_at, started_at, finished_at, attempts, "
                "plan_status, result) VALUES (?, ?, ?, ?, ?, ?, ?, 1, ?, ?)",
                (job_id, str(state), dumps(request), budget_s, now, now, now, plan_status, dumps(result)),
            )
            self._state_event(db, job_id, state, plan_status=plan_status)
            row = db.execute("SELECT * FROM jobs WHERE id = ?", (job_id,)).fetchone()
        return self._record(row, with_result=True)

    @_faults
    def get(self, job_id: str) -> JobRecord | None:
        rows = self._read("SELECT * FROM jobs WHERE id = ?", (job_id,))
        return self._record(rows[0], with_result=True) if rows else None

    @_faults
    def state(self, job_id: str) -> JobState | None:
        """The job's state alone (None: no such job): what an event stream checks between events."""
        rows = self._read("SELECT state FROM jobs WHERE id = ?", (job_id,))
        return JobState(rows[0][0]) if rows else None

    @_faults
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
        sql = f"SELECT {_SUMMARY_COLUMNS} FROM jobs"
        if where:
            sql += " WHERE " + " AND ".join(where)
        sql += " ORDER BY seq DESC LIMIT ?"
        rows = self._read(sql, (*args, limit))
        return [self._record(r, with_result=False) for r in rows]

    @_faults
    def count(self, state: JobState) -> int:
        return int(self._read("SELECT COUNT(*) FROM jobs WHERE state = ?", (str(state),))[0][0])

    @_faults
    def oldest_queued(self) -> JobRecord | None:
        rows = self._read(
            f"SELECT {_SUMMARY_COLUMNS} FROM jobs WHERE state = ? ORDER BY seq LIMIT 1",
            (str(JobState.QUEUED),),
        )
        return self._record(rows[0], with_result=False) if rows else None

    @_faults
    def mark_running(self, job_id: str) -> JobRecord | None:
        """queued -> running, one more attempt. None if the job is no longer queued (cancelled meanwhile)."""
        with self._tx() as db:
            cur = db.execute(
                "UPDATE jobs SET state = ?, started_at = ?, attempts = attempts + 1 WHERE id = ? AND state = ?",
                (str(JobState.RUNNING), time.time(), job_id, str(JobState.QUEUED)),
            )
            if cur.rowcount == 0:
                return None
            row = db.execute(f"SELECT {_SUMMARY_COLUMNS} FROM jobs WHERE id = ?", (job_id,)).fetchone()
            self._state_event(db, job_id, JobState.RUNNING, attempt=int(row["attempts"]))
        return self._record(row, with_result=False)

    @_faults
    def claim_next(self) -> JobRecord | None:
        """The oldest queued job, moved to running (one transaction); None when nothing is queued."""
        with self._tx() as db:
            row = db.execute(
                "SELECT id FROM jobs WHERE state = ? ORDER BY seq LIMIT 1", (str(JobState.QUEUED),)
            ).fetchone()
            if row is None:
                return None
            job_id = str(row[0])
            db.execute(
                "UPDATE jobs SET state = ?, started_at = ?, attempts = attempts + 1 WHERE id = ?",
                (str(JobState.RUNNING), time.time(), job_id),
            )
            row = db.execute(f"SELECT {_SUMMARY_COLUMNS} FROM jobs WHERE id = ?", (job_id,)).fetchone()
            self._state_event(db, job_id, JobState.RUNNING, attempt=int(row["attempts"]))
        return self._record(row, with_result=False)

    @_faults
    def create_batch(self, items: list[BatchEntry]) -> BatchRecord:
        """Every request of a batch as a queued job, in one transaction (all or none), grouped by a new batch
        id."""
        batch_id = uuid.uuid4().hex
        now = time.time()
        with self._tx() as db:
            for idx, item in enumerate(items):
                job_id = uuid.uuid4().hex
                db.execute(
                    "INSERT INTO jobs (id, state, request, budget_s, created_at) VALUES (?, ?, ?, ?, ?)",
                    (job_id, str(JobState.QUEUED), dumps(item.request), item.budget_s, now),
                )
                self._state_event(db, job_id, JobState.QUEUED)
                db.execute(
                    "INSERT INTO batch_jobs (batch_id, idx, job_id, params, created_at) VALUES (?, ?, ?, ?, ?)",
                    (batch_id, idx, job_id, dumps(item.params), now),
                )
        record = self.batch(batch_id, with_results=False)
        assert record is not None
        return record

    @_faults
    def batch(self, batch_id: str, with_results: bool) -> BatchRecord | None:
        """The batch's jobs in order (None: no such batch, or all its jobs were purged)."""
        columns = "j.*" if with_results else ", ".join(f"j.{c.strip()}" for c in _SUMMARY_COLUMNS.split(","))
        rows = self._read(
            f"SELECT b.params AS batch_params, b.created_at AS batch_created, {columns} FROM batch_jobs b "
            "JOIN jobs j ON j.id = b.job_id WHERE b.batch_id = ? ORDER BY b.idx",
            (batch_id,),
        )
        if not rows:
            return None
        return BatchRecord(
            batch_id,
            float(rows[0]["batch_created"]),
            [json.loads(r["batch_params"]) for r in rows],
            [self._record(r, with_result=with_results) for r in rows],
        )

    def heartbeat(self) -> list[str]:
        """Nothing to do: no other process serves these jobs (no cancel can come from elsewhere)."""
        return []

    def request_cancel(self, job_id: str) -> bool:
        """No other process runs this store's jobs: nothing to forward."""
        return False

    @_faults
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
            cur = db.execute(
                "UPDATE jobs SET state = ?, finished_at = ?, plan_status = ?, result = ?, error = ? "
                f"WHERE id = ? AND state IN ({', '.join('?' * len(sources))})",
                (
                    str(state),
                    time.time(),
                    plan_status,
                    dumps(result) if result is not None else None,
                    dumps(error.to_dict()) if error is not None else None,
                    job_id,
                    *map(str, sources),
                ),
            )
            if cur.rowcount == 0:
                return False
            extra: dict[str, Any] = {}
            if plan_status is not None:
                extra["plan_status"] = plan_status
            if error is not None:
                extra["error"] = error.to_dict()
            self._state_event(db, job_id, state, **extra)
        return True

    @_faults
    def requeue(self, job_id: str, count_attempt: bool) -> bool:
        """running -> queued (the server stops). ``count_attempt=False`` gives the attempt back: a graceful
        shutdown is not the job's fault; a crash found at start-up is counted."""
        with self._tx() as db:
            cur = db.execute(
                "UPDATE jobs SET state = ?, started_at = NULL, attempts = attempts - ? WHERE id = ? AND state = ?",
                (str(JobState.QUEUED), 0 if count_attempt else 1, job_id, str(JobState.RUNNING)),
            )
            if cur.rowcount == 0:
                return False
            self._state_event(db, job_id, JobState.QUEUED, reason="server restart")
        return True

    @_faults
    def append_event(self, job_id: str, kind: str, stage: str, data: dict[str, Any], wall_time: float) -> int:
        with self._tx() as db:
            return self._event(db, job_id, kind, stage, data, wall_time)

    @_faults
    def append_events(self, job_id: str, events: list[dict[str, Any]]) -> int:
        """Several ``{kind, stage, data, wall_time}`` events in one transaction; returns the last seq (0 when
        the job no longer exists: its events are not kept)."""
        seq = 0
        with self._tx() as db:
            if db.execute("SELECT 1 FROM jobs WHERE id = ?", (job_id,)).fetchone() is None:
                return 0
            for ev in events:
                seq = self._event(
                    db, job_id, str(ev["kind"]), str(ev["stage"]), dict(ev["data"]), float(ev["wall_time"])
                )
        return seq

    @_faults
    def events(self, job_id: str, after_seq: int = 0) -> list[EventRecord]:
        rows = self._read(
            "SELECT seq, kind, stage, data, wall_time FROM events WHERE job_id = ? AND seq > ? ORDER BY seq",
            (job_id, after_seq),
        )
        return [EventRecord(int(r[0]), r[1], r[2], json.loads(r[3]), float(r[4])) for r in rows]

    @_faults
    def delete(self, job_id: str) -> bool:
        """Remove a finished job and its events. False if there is no such job or it is not finished."""
        terminal = [str(s) for s in JobState if s.terminal]
        with self._tx() as db:
            cur = db.execute(
                f"DELETE FROM jobs WHERE id = ? AND state IN ({', '.join('?' * len(terminal))})",
                (job_id, *terminal),
            )
            return cur.rowcount > 0

    @_faults
    def purge(self, finished_before: float) -> int:
        """Remove the jobs (and their events) that finished before ``finished_before`` (``time.time()``);
        returns how many. In batches, so that other writers wait for one batch at most."""
        terminal = [str(s) for s in JobState if s.terminal]
        total = 0
        while True:
            with self._tx() as db:
                cur = db.execute(
                    "DELETE FROM jobs WHERE seq IN (SELECT seq FROM jobs WHERE finished_at < ? AND state IN "
                    f"({', '.join('?' * len(terminal))}) ORDER BY seq LIMIT ?)",
                    (finished_before, *terminal, PURGE_BATCH),
                )
                removed = cur.rowcount
            total += removed
            if removed < PURGE_BATCH:
                return total

    @_faults
    def check(self) -> None:
        """Raise :class:`StoreUnavailable` unless the store can be read and written now (readiness): reads the
        schema and opens (then rolls back) a write transaction, each within the busy timeout."""
        self._read("SELECT COUNT(*) FROM sqlite_master")
        self._read("SELECT seq FROM jobs ORDER BY seq DESC LIMIT 1")
        with self._tx():
            pass

    @_faults
    def recover(self, max_attempts: int) -> Recovery:
        """At start-up: jobs found running were interrupted by a crash. Re-queue those with attempts left;
        fail the others with reason ``interrupted``. Queued jobs simply stay queued."""
        requeued, failed = [], []
        rows = self._read(
            "SELECT id, attempts FROM jobs WHERE state = ? ORDER BY seq", (str(JobState.RUNNING),)
        )
        for row in rows:
            job_id, attempts = str(row[0]), int(row[1])
            if attempts >= max_attempts:
                error = ErrorDetail(
                    ServiceErrorCode.INTERRUPTED, f"the server stopped while the job ran, {attempts} times"
                )
                if self.finish(job_id, JobState.FAILED, error=error):
                    failed.append(job_id)
            elif self.requeue(job_id, count_attempt=True):
                requeued.append(job_id)
        return Recovery(requeued, failed)

    def close(self) -> None:
        self._closed = True
        with self._connections_lock:
            connections, self._connections = self._connections, []
        for db in connections:
            try:
                db.close()
            except sqlite3.Error:  # closing a connection another thread is using: it fails on its own
                log.debug("job store connection did not close cleanly", exc_info=True)


class _Transaction:
    """``BEGIN IMMEDIATE`` ... ``COMMIT`` (``ROLLBACK`` on an exception) under the process's write lock; the
    lock is waited for at most ``timeout_s``, SQLite's own lock for at most the connection's busy timeout."""

    def __init__(self, db: sqlite3.Connection, lock: threading.Lock, timeout_s: float) -> None:
        self._db, self._lock, self._timeout_s = db, lock, timeout_s

    def __enter__(self) -> sqlite3.Connection:
        if not self._lock.acquire(timeout=self._timeout_s):
            raise StoreUnavailable("the job store is busy")
        try:
            self._db.execute("BEGIN IMMEDIATE")
        except BaseException:
            self._lock.release()
            raise
        return self._db

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        try:
            if exc_type is not None:
                self._rollback()
                return
            try:
                self._db.execute("COMMIT")
            except BaseException:
                self._rollback()  # a failed COMMIT (busy, I/O) leaves the transaction open
                raise
        finally:
            self._lock.release()

    def _rollback(self) -> None:
        if self._db.in_transaction:
            try:
                self._db.execute("ROLLBACK")
            except sqlite3.Error:
                log.warning("job store rollback failed", exc_info=True)


def open_store(
    url: str, busy_timeout_s: float = DEFAULT_BUSY_TIMEOUT_S, lease_s: float = 10.0, owner: str | None = None
) -> JobStore:
    """The store a URL names: ``sqlite:///path/jobs.db`` (the embedded default) or ``postgresql://...`` (the
    shared one, ``service.postgres_store``; ``lease_s`` and ``owner`` as there). Anything else is a
    ``ValueError``."""
    if url.startswith("sqlite:///"):
        return SqliteJobStore(url.removeprefix("sqlite:///") or "jobs.db", busy_timeout_s)
    if url.startswith(("postgresql://", "postgres://")):
        from kinopt.service.postgres_store import PostgresJobStore  # psycopg: only for the shared store

        return PostgresJobStore(url, busy_timeout_s, owner=owner, lease_s=lease_s)
    raise ValueError(f"KINOPT_DB_URL must start with sqlite:/// or postgresql:// (got {url.split(':')[0]!r})")


class StoreWriter:
    """One thread that applies writes to the store in the order they were put, retrying each through store
    faults with exponential back-off (``backoff_s`` doubling up to ``max_backoff_s``), so that a store locked
    for a while delays a finished job's result instead of losing it. The executor's I/O thread hands its
    reports here: it must never wait for the store itself (it enforces the cancel grace of every worker).

    A write that fails with anything but :class:`StoreUnavailable` (a bug) is logged and skipped; writes still
    pending when :meth:`stop` gives up are logged one by one (a job left ``running`` is re-queued by the next
    start-up's recovery)."""

    def __init__(
        self, on_written: Callable[[str], None], backoff_s: float = 0.05, max_backoff_s: float = 2.0
    ) -> None:
        self._on_written = on_written
        self.backoff_s, self.max_backoff_s = backoff_s, max_backoff_s
        self._pending: collections.deque[tuple[str, str, Callable[[], object]]] = collections.deque()
        self._current: tuple[str, str, Callable[[], object]] | None = None
        self._cond = threading.Condition()
        self._stopping = False
        self._abandon = False
        self._thread = threading.Thread(target=self._run, name="kinopt-store-writer", daemon=True)
        self.retries = 0  # writes retried after a store fault (for tests and logs)

    def start(self) -> None:
        self._thread.start()

    def put(self, job_id: str, what: str, write: Callable[[], object]) -> None:
        """Queue ``write`` (about job ``job_id``; ``what`` names it in the log). Never blocks."""
        with self._cond:
            self._pending.append((job_id, what, write))
            self._cond.notify_all()

    def backlog(self) -> int:
        with self._cond:
            return len(self._pending) + (self._current is not None)

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._pending and not self._stopping:
                    self._cond.wait()
                if not self._pending:
                    return
                self._current = self._pending.popleft()
            job_id, what, write = self._current
            if self._apply(job_id, what, write):
                self._on_written(job_id)
            with self._cond:
                self._current = None
                self._cond.notify_all()

    def _apply(self, job_id: str, what: str, write: Callable[[], object]) -> bool:
        failures = 0
        while True:
            try:
                write()
                if failures:
                    log.info("%s written after %d retries", what, failures, extra={"job_id": job_id})
                return True
            except StoreUnavailable as exc:
                failures += 1
                self.retries += 1
                delay = min(self.max_backoff_s, self.backoff_s * 2 ** (failures - 1))
                if failures == 1 or failures % 10 == 0:
                    log.warning(
                        "%s not written yet (%s; cause: %s): retry %d in %.2f s",
                        what,
                        exc.reason,
                        exc.__cause__,
                        failures,
                        delay,
                        extra={"job_id": job_id},
                    )
                with self._cond:
                    if self._abandon:
                        log.error("%s not written: the server stopped first", what, extra={"job_id": job_id})
                        return False
                    self._cond.wait(delay)
            except Exception:
                log.exception("%s could not be written (a bug): skipped", what, extra={"job_id": job_id})
                return False

    def stop(self, timeout_s: float) -> None:
        """Write what is pending, for at most ``timeout_s``; then log what is left and stop."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            self._stopping = True
            self._cond.notify_all()
            while (self._pending or self._current is not None) and time.monotonic() < deadline:
                self._cond.wait(max(0.0, deadline - time.monotonic()))
            left = list(self._pending)
            self._pending.clear()
            self._abandon = True
            self._cond.notify_all()
        for job_id, what, _ in left:
            log.error("%s not written: the server stopped first", what, extra={"job_id": job_id})
        if self._thread.is_alive():
            self._thread.join(max(0.1, deadline - time.monotonic()) + 1.0)
