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
import logging
import sqlite3
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from kinopt.core.errors import ErrorDetail
from kinopt.service.job import BatchEntry, BatchRecord, EventRecord, JobRecord, JobState
from kinopt.service.sql_store import RUN_COLUMNS, SqlJobStore, faults

log = logging.getLogger(__name__)

SCHEMA_VERSION = 1
DEFAULT_BUSY_TIMEOUT_S = 1.0
# Opening the file (schema, WAL switch) happens once at start-up, before anything is served: a lock held by a
# backup or a previous process shutting down may be waited for much longer than one request would be.
OPEN_TIMEOUT_S = 30.0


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


class SqliteJobStore(SqlJobStore[sqlite3.Connection]):
    """:class:`JobStore` in one SQLite file (WAL journal, ``synchronous=NORMAL``: a commit survives a process
    crash; an OS crash may lose the last commits, never corrupt the file). The statements it shares with the
    PostgreSQL store are :class:`~service.sql_store.SqlJobStore`'s.

    One connection per thread, so reads run side by side (WAL readers do not wait for a writer) and a read
    answers even while another process holds the write lock. Writes are serialised by a lock in this process
    and by SQLite's own across processes; each waits at most ``busy_timeout_s`` for either, then raises
    :class:`StoreUnavailable` (the service answers 503 rather than hold a request for the whole lock).

    One server process owns the file's jobs (``shared`` is false): start-up recovery takes over every job
    left running, and there is no other replica to heartbeat to or forward a cancel to."""

    shared = False
    _PLACEHOLDER = "?"
    _FOR_UPDATE = ""  # a write transaction holds the whole file (BEGIN IMMEDIATE)
    _ERROR = sqlite3.Error

    def __init__(self, path: str | Path, busy_timeout_s: float = DEFAULT_BUSY_TIMEOUT_S) -> None:
        if str(path) == ":memory:":
            raise ValueError("the job store needs a file (each thread opens its own connection)")
        super().__init__()
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.busy_timeout_s = busy_timeout_s
        self._write_lock = threading.Lock()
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

    def _fault(self, exc: Exception) -> Exception | None:
        if isinstance(exc, sqlite3.Error) and _is_fault(exc):
            return StoreUnavailable(_classify(exc))
        return None

    def _insert_event(self, db: sqlite3.Connection, job_id: str, values: tuple[Any, ...]) -> int:
        # two statements: the write transaction holds the whole file, nobody else takes a seq meanwhile
        row = db.execute(
            "SELECT COALESCE(MAX(seq), 0) + 1 FROM events WHERE job_id = ?", (job_id,)
        ).fetchone()
        seq = int(row[0])
        db.execute(
            "INSERT INTO events (job_id, seq, kind, stage, data, wall_time) VALUES (?, ?, ?, ?, ?, ?)",
            (job_id, seq, *values),
        )
        return seq

    def _insert_job(
        self, db: sqlite3.Connection, sql: str, args: tuple[Any, ...], job_id: str
    ) -> sqlite3.Row:
        # No RETURNING: SQLite has it only from 3.35, older than some systems' Python builds
        db.execute(sql, args)
        row: sqlite3.Row = db.execute("SELECT * FROM jobs WHERE id = ?", (job_id,)).fetchone()
        return row

    # --- JobStore (the rest is SqlJobStore's) ------------------------------------------------------------
    @faults
    def mark_running(self, job_id: str) -> JobRecord | None:
        """queued -> running, one more attempt. None if the job is no longer queued (cancelled meanwhile)."""
        with self._tx() as db:
            cur = db.execute(
                "UPDATE jobs SET state = ?, started_at = ?, attempts = attempts + 1 WHERE id = ? AND state = ?",
                (str(JobState.RUNNING), time.time(), job_id, str(JobState.QUEUED)),
            )
            if cur.rowcount == 0:
                return None
            row = db.execute(f"SELECT {RUN_COLUMNS} FROM jobs WHERE id = ?", (job_id,)).fetchone()
            self._state_event(db, job_id, JobState.RUNNING, attempt=int(row["attempts"]))
        return self._record(row, with_result=False)

    @faults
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
            row = db.execute(f"SELECT {RUN_COLUMNS} FROM jobs WHERE id = ?", (job_id,)).fetchone()
            self._state_event(db, job_id, JobState.RUNNING, attempt=int(row["attempts"]))
        return self._record(row, with_result=False)

    def heartbeat(self) -> list[str]:
        """Nothing to do: no other process serves these jobs (no cancel can come from elsewhere)."""
        return []

    def request_cancel(self, job_id: str) -> bool:
        """No other process runs this store's jobs: nothing to forward."""
        return False

    def _set_finished(
        self, db: sqlite3.Connection, job_id: str, sources: list[JobState], values: tuple[Any, ...]
    ) -> bool:
        cur = db.execute(
            "UPDATE jobs SET state = ?, finished_at = ?, plan_status = ?, result = ?, error = ? "
            f"WHERE id = ? AND state IN ({', '.join('?' * len(sources))})",
            (*values, job_id, *map(str, sources)),
        )
        return cur.rowcount > 0

    @faults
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

    @faults
    def append_event(self, job_id: str, kind: str, stage: str, data: dict[str, Any], wall_time: float) -> int:
        with self._tx() as db:
            return self._event(db, job_id, kind, stage, data, wall_time)

    @faults
    def check(self) -> None:
        """Raise :class:`StoreUnavailable` unless the store can be read and written now (readiness): reads the
        schema and opens (then rolls back) a write transaction, each within the busy timeout."""
        self._read("SELECT COUNT(*) FROM sqlite_master")
        self._read("SELECT seq FROM jobs ORDER BY seq DESC LIMIT 1")
        with self._tx():
            pass

    @faults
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
                if self.finish(job_id, JobState.FAILED, error=self._interrupted(attempts)):
                    failed.append(job_id)
            elif self.requeue(job_id, count_attempt=True):
                requeued.append(job_id)
        return Recovery(requeued, failed)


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


_Write = tuple[str, str, Callable[[], object], bool]  # job id, what (for the log), the write, events only


class StoreWriter:
    """One thread that applies writes to the store in the order they were put, retrying each through store
    faults with exponential back-off (``backoff_s`` doubling up to ``max_backoff_s``), so that a store locked
    for a while delays a finished job's result instead of losing it. The executor's I/O thread hands its
    reports here: it must never wait for the store itself (it enforces the cancel grace of every worker).

    A write that fails with anything but :class:`StoreUnavailable` (a bug) is logged and skipped; writes still
    pending when :meth:`stop` gives up are logged one by one (a job left ``running`` is re-queued by the next
    start-up's recovery)."""

    def __init__(
        self,
        on_written: Callable[[str, bool], None],
        backoff_s: float = 0.05,
        max_backoff_s: float = 2.0,
    ) -> None:
        self._on_written = on_written
        self.backoff_s, self.max_backoff_s = backoff_s, max_backoff_s
        self._pending: collections.deque[_Write] = collections.deque()
        self._current: _Write | None = None
        self._cond = threading.Condition()
        self._stopping = False
        self._abandon = False
        self._thread = threading.Thread(target=self._run, name="kinopt-store-writer", daemon=True)
        self.retries = 0  # writes retried after a store fault (for tests and logs)

    def start(self) -> None:
        self._thread.start()

    def put(self, job_id: str, what: str, write: Callable[[], object], events_only: bool = False) -> None:
        """Queue ``write`` (about job ``job_id``; ``what`` names it in the log; ``events_only``: it stores only
        events, no state change, and is reported so to ``on_written``). Never blocks."""
        with self._cond:
            self._pending.append((job_id, what, write, events_only))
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
            job_id, what, write, events_only = self._current
            if self._apply(job_id, what, write):
                self._on_written(job_id, events_only)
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
        for job_id, what, _, _ in left:
            log.error("%s not written: the server stopped first", what, extra={"job_id": job_id})
        if self._thread.is_alive():
            self._thread.join(max(0.1, deadline - time.monotonic()) + 1.0)
