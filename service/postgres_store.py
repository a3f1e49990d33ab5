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

import logging
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import psycopg
from psycopg.rows import dict_row, tuple_row

from kinopt.service.job import JobRecord, JobState
from kinopt.service.sql_store import RUN_COLUMNS, SqlJobStore, faults
from kinopt.service.store import Recovery, StoreUnavailable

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

_NOW = "EXTRACT(EPOCH FROM clock_timestamp())"  # the database's clock, the same for every replica


def _classify(exc: psycopg.Error) -> str:
    if isinstance(exc, psycopg.errors.LockNotAvailable | psycopg.errors.QueryCanceled):
        return "the job store is locked by another process"
    if isinstance(exc, psycopg.OperationalError):
        return "the job store (PostgreSQL) cannot be reached"
    return "the job store is unavailable"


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


class PostgresJobStore(SqlJobStore[psycopg.Connection[Any]]):
    """:class:`~service.store.JobStore` on PostgreSQL, shared by several replicas (see the module's text); the
    statements it shares with the SQLite store are :class:`~service.sql_store.SqlJobStore`'s.
    ``owner``: this replica's id (a fresh one by default); ``lease_s``: how long a replica may go without a
    heartbeat before its running jobs are recovered by another; ``busy_timeout_s``: the longest a statement
    waits for a lock (``lock_timeout``) before the call raises :class:`StoreUnavailable`."""

    shared = True
    _PLACEHOLDER = "%s"
    _FOR_UPDATE = " FOR UPDATE"  # the job's row: two replicas appending events never pick the same seq
    _ERROR = psycopg.Error

    def __init__(
        self,
        url: str,
        busy_timeout_s: float = 1.0,
        owner: str | None = None,
        lease_s: float = DEFAULT_LEASE_S,
    ) -> None:
        super().__init__()
        self.url = url
        self.busy_timeout_s = busy_timeout_s
        self.owner = owner or uuid.uuid4().hex[:12]
        self.lease_s = lease_s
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

    def _fault(self, exc: Exception) -> Exception | None:
        """The server's or the network's fault (lock_timeout and statement cancels are OperationalErrors too),
        not a bug of the caller: the thread's connection is dropped as well (it may be broken; the next call
        opens a new one)."""
        if not isinstance(exc, psycopg.OperationalError | psycopg.InterfaceError):
            return None
        self._drop_connection()
        return StoreUnavailable(_classify(exc))

    def _insert_event(self, conn: psycopg.Connection[Any], job_id: str, values: tuple[Any, ...]) -> int:
        """The caller holds the job's row lock (an UPDATE of it, or ``FOR UPDATE``), so two replicas never pick
        the same seq."""
        row = conn.execute(
            "INSERT INTO events (job_id, seq, kind, stage, data, wall_time) "
            "SELECT %s, COALESCE(MAX(seq), 0) + 1, %s, %s, %s, %s FROM events WHERE job_id = %s RETURNING seq",
            (job_id, *values, job_id),
        ).fetchone()
        assert row is not None
        return int(row["seq"])

    def _insert_job(
        self, conn: psycopg.Connection[Any], sql: str, args: tuple[Any, ...], job_id: str
    ) -> dict[str, Any]:
        row: dict[str, Any] | None = conn.execute(sql + " RETURNING *", args).fetchone()
        assert row is not None
        return row

    # --- JobStore (the rest is SqlJobStore's) ------------------------------------------------------------
    def _claim(self, conn: psycopg.Connection[Any], where: str, args: tuple[Any, ...]) -> JobRecord | None:
        row = conn.execute(
            "UPDATE jobs SET state = %s, started_at = %s, attempts = attempts + 1, owner = %s, "
            "cancel_requested = FALSE "
            f"WHERE seq = (SELECT seq FROM jobs WHERE state = %s {where} ORDER BY seq LIMIT 1 "
            f"FOR UPDATE SKIP LOCKED) AND state = %s RETURNING {RUN_COLUMNS}",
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

    @faults
    def mark_running(self, job_id: str) -> JobRecord | None:
        """queued -> running for this replica, one more attempt; None if the job is no longer queued (taken
        by another replica, or cancelled)."""
        with self._tx() as conn:
            return self._claim(conn, "AND id = %s", (job_id,))

    @faults
    def claim_next(self) -> JobRecord | None:
        """The oldest queued job that no other replica is claiming right now, moved to running for this one
        (``FOR UPDATE SKIP LOCKED``); None when nothing is queued."""
        with self._tx() as conn:
            return self._claim(conn, "", ())

    def _set_finished(
        self, conn: psycopg.Connection[Any], job_id: str, sources: list[JobState], values: tuple[Any, ...]
    ) -> bool:
        """A running job only if this replica owns it."""
        return self._set_finished_of(conn, job_id, sources, values, self.owner)

    def _set_finished_of(
        self,
        conn: psycopg.Connection[Any],
        job_id: str,
        sources: list[JobState],
        values: tuple[Any, ...],
        owner: str | None,
    ) -> bool:
        """:meth:`_set_finished` of a job that ``owner`` runs, if it is running."""
        cur = conn.execute(
            "UPDATE jobs SET state = %s, finished_at = %s, plan_status = %s, result = %s, error = %s, "
            "owner = NULL, cancel_requested = FALSE "
            "WHERE id = %s AND state = ANY(%s) AND (state <> %s OR owner IS NOT DISTINCT FROM %s)",
            (*values, job_id, [str(s) for s in sources], str(JobState.RUNNING), owner),
        )
        return cur.rowcount > 0

    @faults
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

    @faults
    def append_event(self, job_id: str, kind: str, stage: str, data: dict[str, Any], wall_time: float) -> int:
        with self._tx() as conn:
            if not self._lock_job(conn, job_id):
                return 0
            return self._event(conn, job_id, kind, stage, data, wall_time)

    @faults
    def check(self) -> None:
        self._read("SELECT seq FROM jobs ORDER BY seq DESC LIMIT 1")
        with self._tx() as conn:
            conn.execute("SELECT 1 FROM replicas WHERE id = %s FOR UPDATE", (self.owner,))

    # --- replicas ----------------------------------------------------------------------------------------
    @faults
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

    @faults
    def request_cancel(self, job_id: str) -> bool:
        """Ask the replica running ``job_id`` to cancel it (it sees this with its next heartbeat). False if
        the job is not running."""
        cur = self._conn().execute(
            "UPDATE jobs SET cancel_requested = TRUE WHERE id = %s AND state = %s",
            (job_id, str(JobState.RUNNING)),
        )
        return cur.rowcount > 0

    @faults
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
                    error = self._interrupted(attempts)
                    values = self._finish_values(JobState.FAILED, None, None, error)
                    if self._set_finished_of(conn, job_id, [JobState.RUNNING], values, owner):
                        self._finished_event(conn, job_id, JobState.FAILED, None, error)
                        failed.append(job_id)
                elif self._requeue(conn, job_id, True, owner, "server restart"):
                    requeued.append(job_id)
        # replicas gone for long are forgotten (their jobs were recovered above)
        self._read(
            f"DELETE FROM replicas WHERE heartbeat_at < {_NOW} - %s RETURNING id", (10 * self.lease_s,)
        )
        return Recovery(requeued, failed)
