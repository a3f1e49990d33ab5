"""The shared job store: :class:`PostgresJobStore`, the :class:`~service.store.JobStore` on PostgreSQL
(psycopg 3), so that several API processes on several machines serve the same jobs.

What differs from the embedded SQLite store, and why:

- **Claiming.** :meth:`PostgresJobStore.claim_next` takes the oldest queued job with ``SELECT ... FOR UPDATE
  SKIP LOCKED``: two replicas claiming at once get two different jobs, never the same one, and neither waits.
- **Ownership.** A running job records the replica (``owner``) that runs it. Every replica heartbeats into
  ``replicas`` (the database's clock, so the machines' clocks do not matter); a running job whose owner has
  not heartbeated for ``lease_s`` is recovered by any replica as start-up recovery does it for SQLite
  (re-queued with the attempt counted, or failed as ``interrupted`` after ``max_attempts``). A job running on
  a live replica is never touched by another's start-up.
- **Cancel across replicas.** A cancel that reaches a replica not running the job sets ``cancel_requested``;
  the owner sees it with its next heartbeat and cancels its planner.
- **Writes of a job's outcome** (finish, requeue) from a replica apply only while it still owns the job: a
  replica whose lease lapsed (its job was taken over) cannot overwrite the new run's result.
- **Migrations** are a versioned list (:data:`MIGRATIONS`), applied at start under an advisory lock (two
  replicas starting at once apply each step once); ``schema_version`` records what is applied.

Connections are one per thread (as the SQLite store's), autocommit outside explicit transactions; a broken
connection is dropped and the call raises :class:`~service.store.StoreUnavailable` (503), the next call
reconnects.
"""

from __future__ import annotations

import functools
import json
import logging
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any, ParamSpec, TypeVar

import psycopg
from psycopg.rows import dict_row, tuple_row

from kinopt.core.errors import ErrorDetail
from kinopt.service.errors import ServiceErrorCode
from kinopt.service.job import STATE_EVENT, EventRecord, JobRecord, JobState
from kinopt.service.store import (
    PURGE_BATCH,
    BatchEntry,
    BatchRecord,
    Recovery,
    StoreUnavailable,
    dumps,
)

log = logging.getLogger(__name__)

DEFAULT_LEASE_S = 10.0
CONNECT_TIMEOUT_S = 5
# An arbitrary constant: the advisory lock under which migrations run (one replica at a time).
_MIGRATION_LOCK = 0x6B696E6F7074

# (version, statements). Append only: a released step is never edited, a change is a new step.
MIGRATIONS: list[tuple[int, str]] = [
    (
        1,
        """
        CREATE TABLE jobs (
            seq          BIGSERIAL PRIMARY KEY,
            id           TEXT NOT NULL UNIQUE,
            state        TEXT NOT NULL,
            request      TEXT NOT NULL,
            budget_s     DOUBLE PRECISION NOT NULL,
            created_at   DOUBLE PRECISION NOT NULL,
            started_at   DOUBLE PRECISION,
            finished_at  DOUBLE PRECISION,
            attempts     INTEGER NOT NULL DEFAULT 0,
            plan_status  TEXT,
            error        TEXT,
            result       TEXT
        );
        CREATE INDEX jobs_by_state ON jobs (state, seq);
        CREATE TABLE events (
            job_id     TEXT NOT NULL REFERENCES jobs (id) ON DELETE CASCADE,
            seq        INTEGER NOT NULL,
            kind       TEXT NOT NULL,
            stage      TEXT NOT NULL,
            data       TEXT NOT NULL,
            wall_time  DOUBLE PRECISION NOT NULL,
            PRIMARY KEY (job_id, seq)
        );
        """,
    ),
    (
        2,
        """
        ALTER TABLE jobs ADD COLUMN owner TEXT;
        ALTER TABLE jobs ADD COLUMN cancel_requested BOOLEAN NOT NULL DEFAULT FALSE;
        CREATE TABLE replicas (
            id            TEXT PRIMARY KEY,
            heartbeat_at  DOUBLE PRECISION NOT NULL
        );
        """,
    ),
    (
        3,
        """
        CREATE TABLE batch_jobs (
            batch_id    TEXT NOT NULL,
            idx         INTEGER NOT NULL,
            job_id      TEXT NOT NULL REFERENCES jobs (id) ON DELETE CASCADE,
            params      TEXT NOT NULL,
            created_at  DOUBLE PRECISION NOT NULL,
            PRIMARY KEY (batch_id, idx)
        );
        CREATE INDEX batch_jobs_by_job ON batch_jobs (job_id);
        """,
    ),
]
SCHEMA_VERSION = MIGRATIONS[-1][0]

_SUMMARY_COLUMNS = (
    "seq, id, state, request, budget_s, created_at, started_at, finished_at, attempts, plan_status, error"
)
_NOW = "EXTRACT(EPOCH FROM clock_timestamp())"  # the database's clock, the same for every replica


def _classify(exc: psycopg.Error) -> str:
    if isinstance(exc, psycopg.errors.LockNotAvailable | psycopg.errors.QueryCanceled):
        return "the job store is locked by another process"
    if isinstance(exc, psycopg.OperationalError):
        return "the job store (PostgreSQL) cannot be reached"
    return "the job store is unavailable"


def _is_fault(exc: psycopg.Error) -> bool:
    """The server's or the network's fault, not a bug of the caller (bad SQL, a constraint)."""
    # lock_timeout (LockNotAvailable) and statement cancels are OperationalErrors too
    return isinstance(exc, psycopg.OperationalError | psycopg.InterfaceError)


_P = ParamSpec("_P")
_R = TypeVar("_R")


def _faults(fn: Callable[_P, _R]) -> Callable[_P, _R]:
    """Raise the store's faults as :class:`StoreUnavailable` (and drop the thread's connection: it may be
    broken; the next call opens a new one)."""

    @functools.wraps(fn)
    def wrapper(*args: _P.args, **kwargs: _P.kwargs) -> _R:
        try:
            return fn(*args, **kwargs)
        except psycopg.Error as exc:
            if not _is_fault(exc):
                raise
            store = args[0]
            assert isinstance(store, PostgresJobStore)
            store._drop_connection()
            raise StoreUnavailable(_classify(exc)) from exc

    return wrapper


def migrate(conn: psycopg.Connection[Any]) -> list[int]:
    """Apply the missing :data:`MIGRATIONS` (in one transaction, under an advisory lock); returns the versions
    applied (empty: the schema was current). Raises if the database's schema is newer than this kinopt's."""
    applied: list[int] = []
    with conn.transaction():
        conn.execute("SELECT pg_advisory_xact_lock(%s)", (_MIGRATION_LOCK,))
        conn.execute(
            "CREATE TABLE IF NOT EXISTS schema_version (version INTEGER PRIMARY KEY, applied_at TEXT)"
        )
        cur = conn.cursor(row_factory=tuple_row)
        row = cur.execute("SELECT COALESCE(MAX(version), 0) FROM schema_version").fetchone()
        current = int(row[0]) if row else 0
        if current > SCHEMA_VERSION:
            raise RuntimeError(
                f"job database schema {current} is newer than this kinopt's ({SCHEMA_VERSION})"
            )
        for version, sql in MIGRATIONS:
            if version <= current:
                continue
            conn.execute(sql)  # several statements: psycopg sends them as one simple query
            conn.execute(
                "INSERT INTO schema_version (version, applied_at) VALUES (%s, now()::text)", (version,)
            )
            applied.append(version)
    return applied


class PostgresJobStore:
    """:class:`~service.store.JobStore` on PostgreSQL, shared by several replicas (see the module's text).
    ``owner``: this replica's id (a fresh one by default); ``lease_s``: how long a replica may go without a
    heartbeat before its running jobs are recovered by another; ``busy_timeout_s``: the longest a statement
    waits for a lock (``lock_timeout``) before the call raises :class:`StoreUnavailable`."""

    shared = True

    def __init__(
        self,
        url: str,
        busy_timeout_s: float = 1.0,
        owner: str | None = None,
        lease_s: float = DEFAULT_LEASE_S,
    ) -> None:
        self.url = url
        self.busy_timeout_s = busy_timeout_s
        self.owner = owner or uuid.uuid4().hex[:12]
        self.lease_s = lease_s
        self._local = threading.local()
        self._connections: list[psycopg.Connection[Any]] = []
        self._connections_lock = threading.Lock()
        self._closed = False
        with self._open() as conn:
            applied = migrate(conn)
        if applied:
            log.info("job database migrated to schema %d (applied %s)", SCHEMA_VERSION, applied)

    # --- connections -------------------------------------------------------------------------------------
    def _open(self) -> psycopg.Connection[Any]:
        conn = psycopg.connect(
            self.url,
            autocommit=True,
            connect_timeout=CONNECT_TIMEOUT_S,
            row_factory=dict_row,
            application_name=f"kinopt-{self.owner}",
        )
        # A lock held by another replica is waited for at most the busy timeout (then 503), as with SQLite.
        conn.execute(f"SET lock_timeout = {int(self.busy_timeout_s * 1000)}")
        return conn

    def _conn(self) -> psycopg.Connection[Any]:
        if self._closed:
            raise StoreUnavailable("the job store is closed")
        conn: psycopg.Connection[Any] | None = getattr(self._local, "conn", None)
        if conn is None or conn.closed:
            conn = self._open()
            with self._connections_lock:
                self._connections.append(conn)
            self._local.conn = conn
        return conn

    def _drop_connection(self) -> None:
        conn: psycopg.Connection[Any] | None = getattr(self._local, "conn", None)
        self._local.conn = None
        if conn is not None:
            with self._connections_lock:
                if conn in self._connections:
                    self._connections.remove(conn)
            try:
                conn.close()
            except psycopg.Error:
                log.debug("job store connection did not close cleanly", exc_info=True)

    @contextmanager
    def _tx(self) -> Iterator[psycopg.Connection[Any]]:
        conn = self._conn()
        with conn.transaction():
            yield conn

    def _read(self, sql: str, args: tuple[Any, ...] = ()) -> list[dict[str, Any]]:
        return list(self._conn().execute(sql, args).fetchall())

    @staticmethod
    def _record(row: dict[str, Any], with_result: bool) -> JobRecord:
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
            result=json.loads(row["result"]) if with_result and row.get("result") else None,
        )

    @staticmethod
    def _event(
        conn: psycopg.Connection[Any],
        job_id: str,
        kind: str,
        stage: str,
        data: dict[str, Any],
        wall_time: float | None = None,
    ) -> int:
        """Append one event; the caller holds the job's row lock (an UPDATE of it, or ``FOR UPDATE``), so
        two replicas never pick the same seq."""
        row = conn.execute(
            "INSERT INTO events (job_id, seq, kind, stage, data, wall_time) "
            "SELECT %s, COALESCE(MAX(seq), 0) + 1, %s, %s, %s, %s FROM events WHERE job_id = %s RETURNING seq",
            (job_id, kind, stage, dumps(data), time.time() if wall_time is None else wall_time, job_id),
        ).fetchone()
        assert row is not None
        return int(row["seq"])

    def _state_event(self, conn: psycopg.Connection[Any], job_id: str, state: JobState, **data: Any) -> None:
        self._event(conn, job_id, STATE_EVENT, "job", {"state": str(state), **data})

    # --- JobStore ----------------------------------------------------------------------------------------
    @_faults
    def create(self, request: dict[str, Any], budget_s: float) -> JobRecord:
        job_id = uuid.uuid4().hex
        with self._tx() as conn:
            row = conn.execute(
                "INSERT INTO jobs (id, state, request, budget_s, created_at) VALUES (%s, %s, %s, %s, %s) "
                "RETURNING *",
                (job_id, str(JobState.QUEUED), dumps(request), budget_s, time.time()),
            ).fetchone()
            self._state_event(conn, job_id, JobState.QUEUED)
        assert row is not None
        return self._record(row, with_result=True)

    @_faults
    def create_finished(
        self, request: dict[str, Any], budget_s: float, plan_status: str, result: dict[str, Any]
    ) -> JobRecord:
        job_id = uuid.uuid4().hex
        now = time.time()
        state = JobState.SUCCEEDED
        with self._tx() as conn:
            row = conn.execute(
                "INSERT INTO jobs (id, state, request, budget_s, created_at, started_at, finished_at, attempts, "
                "plan_status, result) VALUES (%s, %s, %s, %s, %s, %s, %s, 1, %s, %s) RETURNING *",
                (job_id, str(state), dumps(request), budget_s, now, now, now, plan_status, dumps(result)),
            ).fetchone()
            self._state_event(conn, job_id, state, plan_status=plan_status)
        assert row is not None
        return self._record(row, with_result=True)

    @_faults
    def get(self, job_id: str) -> JobRecord | None:
        rows = self._read("SELECT * FROM jobs WHERE id = %s", (job_id,))
        return self._record(rows[0], with_result=True) if rows else None

    @_faults
    def state(self, job_id: str) -> JobState | None:
        rows = self._read("SELECT state FROM jobs WHERE id = %s", (job_id,))
        return JobState(rows[0]["state"]) if rows else None

    @_faults
    def list_jobs(
        self, limit: int, before_seq: int | None = None, state: JobState | None = None
    ) -> list[JobRecord]:
        where: list[str] = []
        args: list[Any] = []
        if before_seq is not None:
            where.append("seq < %s")
            args.append(before_seq)
        if state is not None:
            where.append("state = %s")
            args.append(str(state))
        sql = f"SELECT {_SUMMARY_COLUMNS} FROM jobs"
        if where:
            sql += " WHERE " + " AND ".join(where)
        sql += " ORDER BY seq DESC LIMIT %s"
        return [self._record(r, with_result=False) for r in self._read(sql, (*args, limit))]

    @_faults
    def count(self, state: JobState) -> int:
        return int(self._read("SELECT COUNT(*) AS n FROM jobs WHERE state = %s", (str(state),))[0]["n"])

    @_faults
    def oldest_queued(self) -> JobRecord | None:
        rows = self._read(
            f"SELECT {_SUMMARY_COLUMNS} FROM jobs WHERE state = %s ORDER BY seq LIMIT 1",
            (str(JobState.QUEUED),),
        )
        return self._record(rows[0], with_result=False) if rows else None

    def _claim(self, conn: psycopg.Connection[Any], where: str, args: tuple[Any, ...]) -> JobRecord | None:
        row = conn.execute(
            "UPDATE jobs SET state = %s, started_at = %s, attempts = attempts + 1, owner = %s, "
            "cancel_requested = FALSE "
            f"WHERE seq = (SELECT seq FROM jobs WHERE state = %s {where} ORDER BY seq LIMIT 1 "
            f"FOR UPDATE SKIP LOCKED) AND state = %s RETURNING {_SUMMARY_COLUMNS}",
            (
                str(JobState.RUNNING),
                time.time(),
                self.owner,
                str(JobState.QUEUED),
                *args,
                str(JobState.QUEUED),
            ),
        ).fetchone()
        if row is None:
            return None
        self._state_event(conn, str(row["id"]), JobState.RUNNING, attempt=int(row["attempts"]))
        return self._record(row, with_result=False)

    @_faults
    def mark_running(self, job_id: str) -> JobRecord | None:
        """queued -> running for this replica, one more attempt; None if the job is no longer queued (taken
        by another replica, or cancelled)."""
        with self._tx() as conn:
            return self._claim(conn, "AND id = %s", (job_id,))

    @_faults
    def claim_next(self) -> JobRecord | None:
        """The oldest queued job that no other replica is claiming right now, moved to running for this one
        (``FOR UPDATE SKIP LOCKED``); None when nothing is queued."""
        with self._tx() as conn:
            return self._claim(conn, "", ())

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
        """As :meth:`SqliteJobStore.finish`; a running job only if this replica owns it."""
        if not state.terminal:
            raise ValueError(f"{state} is not a terminal state")
        sources = [only_from] if only_from is not None else [JobState.QUEUED, JobState.RUNNING]
        with self._tx() as conn:
            return self._finish(conn, job_id, state, sources, plan_status, result, error, self.owner)

    def _finish(
        self,
        conn: psycopg.Connection[Any],
        job_id: str,
        state: JobState,
        sources: list[JobState],
        plan_status: str | None,
        result: dict[str, Any] | None,
        error: ErrorDetail | None,
        owner: str | None,
    ) -> bool:
        cur = conn.execute(
            "UPDATE jobs SET state = %s, finished_at = %s, plan_status = %s, result = %s, error = %s, "
            "owner = NULL, cancel_requested = FALSE "
            "WHERE id = %s AND state = ANY(%s) AND (state <> %s OR owner IS NOT DISTINCT FROM %s)",
            (
                str(state),
                time.time(),
                plan_status,
                dumps(result) if result is not None else None,
                dumps(error.to_dict()) if error is not None else None,
                job_id,
                [str(s) for s in sources],
                str(JobState.RUNNING),
                owner,
            ),
        )
        if cur.rowcount == 0:
            return False
        extra: dict[str, Any] = {}
        if plan_status is not None:
            extra["plan_status"] = plan_status
        if error is not None:
            extra["error"] = error.to_dict()
        self._state_event(conn, job_id, state, **extra)
        return True

    @_faults
    def requeue(self, job_id: str, count_attempt: bool) -> bool:
        """running -> queued, if this replica runs it (``count_attempt``: as the SQLite store's)."""
        with self._tx() as conn:
            return self._requeue(conn, job_id, count_attempt, self.owner, "server restart")

    def _requeue(
        self, conn: psycopg.Connection[Any], job_id: str, count_attempt: bool, owner: str | None, reason: str
    ) -> bool:
        cur = conn.execute(
            "UPDATE jobs SET state = %s, started_at = NULL, attempts = attempts - %s, owner = NULL, "
            "cancel_requested = FALSE WHERE id = %s AND state = %s AND owner IS NOT DISTINCT FROM %s",
            (str(JobState.QUEUED), 0 if count_attempt else 1, job_id, str(JobState.RUNNING), owner),
        )
        if cur.rowcount == 0:
            return False
        self._state_event(conn, job_id, JobState.QUEUED, reason=reason)
        return True

    @_faults
    def append_event(self, job_id: str, kind: str, stage: str, data: dict[str, Any], wall_time: float) -> int:
        with self._tx() as conn:
            if conn.execute("SELECT 1 FROM jobs WHERE id = %s FOR UPDATE", (job_id,)).fetchone() is None:
                return 0
            return self._event(conn, job_id, kind, stage, data, wall_time)

    @_faults
    def append_events(self, job_id: str, events: list[dict[str, Any]]) -> int:
        seq = 0
        with self._tx() as conn:
            if conn.execute("SELECT 1 FROM jobs WHERE id = %s FOR UPDATE", (job_id,)).fetchone() is None:
                return 0
            for ev in events:
                seq = self._event(
                    conn, job_id, str(ev["kind"]), str(ev["stage"]), dict(ev["data"]), float(ev["wall_time"])
                )
        return seq

    @_faults
    def events(self, job_id: str, after_seq: int = 0) -> list[EventRecord]:
        rows = self._read(
            "SELECT seq, kind, stage, data, wall_time FROM events WHERE job_id = %s AND seq > %s ORDER BY seq",
            (job_id, after_seq),
        )
        return [
            EventRecord(int(r["seq"]), r["kind"], r["stage"], json.loads(r["data"]), float(r["wall_time"]))
            for r in rows
        ]

    @_faults
    def delete(self, job_id: str) -> bool:
        terminal = [str(s) for s in JobState if s.terminal]
        with self._tx() as conn:
            cur = conn.execute("DELETE FROM jobs WHERE id = %s AND state = ANY(%s)", (job_id, terminal))
            return cur.rowcount > 0

    @_faults
    def purge(self, finished_before: float) -> int:
        terminal = [str(s) for s in JobState if s.terminal]
        total = 0
        while True:
            with self._tx() as conn:
                cur = conn.execute(
                    "DELETE FROM jobs WHERE seq IN (SELECT seq FROM jobs WHERE finished_at < %s AND "
                    "state = ANY(%s) ORDER BY seq LIMIT %s)",
                    (finished_before, terminal, PURGE_BATCH),
                )
                removed = cur.rowcount
            total += removed
            if removed < PURGE_BATCH:
                return total

    @_faults
    def check(self) -> None:
        self._read("SELECT seq FROM jobs ORDER BY seq DESC LIMIT 1")
        with self._tx() as conn:
            conn.execute("SELECT 1 FROM replicas WHERE id = %s FOR UPDATE", (self.owner,))

    @_faults
    def create_batch(self, items: list[BatchEntry]) -> BatchRecord:
        batch_id = uuid.uuid4().hex
        now = time.time()
        with self._tx() as conn:
            for idx, item in enumerate(items):
                job_id = uuid.uuid4().hex
                conn.execute(
                    "INSERT INTO jobs (id, state, request, budget_s, created_at) VALUES (%s, %s, %s, %s, %s)",
                    (job_id, str(JobState.QUEUED), dumps(item.request), item.budget_s, now),
                )
                self._state_event(conn, job_id, JobState.QUEUED)
                conn.execute(
                    "INSERT INTO batch_jobs (batch_id, idx, job_id, params, created_at) "
                    "VALUES (%s, %s, %s, %s, %s)",
                    (batch_id, idx, job_id, dumps(item.params), now),
                )
        record = self.batch(batch_id, with_results=False)
        assert record is not None
        return record

    @_faults
    def batch(self, batch_id: str, with_results: bool) -> BatchRecord | None:
        columns = "j.*" if with_results else ", ".join(f"j.{c.strip()}" for c in _SUMMARY_COLUMNS.split(","))
        rows = self._read(
            f"SELECT b.params AS batch_params, b.created_at AS batch_created, {columns} FROM batch_jobs b "
            "JOIN jobs j ON j.id = b.job_id WHERE b.batch_id = %s ORDER BY b.idx",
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

    # --- replicas ----------------------------------------------------------------------------------------
    @_faults
    def heartbeat(self) -> list[str]:
        """This replica is alive (the database's clock); returns the jobs it runs whose cancel another
        replica requested."""
        self._read(
            f"INSERT INTO replicas (id, heartbeat_at) VALUES (%s, {_NOW}) "
            f"ON CONFLICT (id) DO UPDATE SET heartbeat_at = {_NOW} RETURNING id",
            (self.owner,),
        )
        rows = self._read(
            "SELECT id FROM jobs WHERE owner = %s AND state = %s AND cancel_requested",
            (self.owner, str(JobState.RUNNING)),
        )
        return [str(r["id"]) for r in rows]

    @_faults
    def request_cancel(self, job_id: str) -> bool:
        """Ask the replica running ``job_id`` to cancel it (it sees this with its next heartbeat). False if
        the job is not running."""
        cur = self._conn().execute(
            "UPDATE jobs SET cancel_requested = TRUE WHERE id = %s AND state = %s",
            (job_id, str(JobState.RUNNING)),
        )
        return cur.rowcount > 0

    @_faults
    def recover(self, max_attempts: int) -> Recovery:
        """Running jobs whose replica is gone (no heartbeat for ``lease_s``, or none ever; never this one's):
        re-queued with the attempt counted while attempts are left, else failed as ``interrupted``. Safe to
        call from every replica at any time: each job is taken over by one (its row lock)."""
        requeued, failed = [], []
        rows = self._read(
            "SELECT j.id, j.attempts, j.owner FROM jobs j LEFT JOIN replicas r ON r.id = j.owner "
            f"WHERE j.state = %s AND (j.owner IS NULL OR (j.owner <> %s AND (r.id IS NULL OR "
            f"r.heartbeat_at < {_NOW} - %s))) ORDER BY j.seq",
            (str(JobState.RUNNING), self.owner, self.lease_s),
        )
        for row in rows:
            job_id, attempts, owner = str(row["id"]), int(row["attempts"]), row["owner"]
            with self._tx() as conn:
                if attempts >= max_attempts:
                    error = ErrorDetail(
                        ServiceErrorCode.INTERRUPTED,
                        f"the server stopped while the job ran, {attempts} times",
                    )
                    if self._finish(
                        conn, job_id, JobState.FAILED, [JobState.RUNNING], None, None, error, owner
                    ):
                        failed.append(job_id)
                elif self._requeue(conn, job_id, True, owner, "server restart"):
                    requeued.append(job_id)
        # replicas gone for long are forgotten (their jobs were recovered above)
        self._read(
            f"DELETE FROM replicas WHERE heartbeat_at < {_NOW} - %s RETURNING id", (10 * self.lease_s,)
        )
        return Recovery(requeued, failed)

    def close(self) -> None:
        self._closed = True
        with self._connections_lock:
            connections, self._connections = self._connections, []
        for conn in connections:
            try:
                conn.close()
            except psycopg.Error:
                log.debug("job store connection did not close cleanly", exc_info=True)
