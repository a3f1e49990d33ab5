"""The job store: jobs, their event logs and results, behind the :class:`JobStore` interface.

:class:`SqliteJobStore` is the default (one file, WAL journal, stdlib ``sqlite3``). Every state change and the
``state`` event announcing it are written in one transaction, so the event log never disagrees with the job.
A job is committed before ``POST /v1/jobs`` answers 202: once accepted, a restart cannot lose it.
"""

from __future__ import annotations

import json
import math
import sqlite3
import threading
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from kinopt.core.errors import ErrorDetail
from kinopt.service.errors import ServiceErrorCode
from kinopt.service.job import STATE_EVENT, EventRecord, JobRecord, JobState

SCHEMA_VERSION = 1


@dataclass(frozen=True)
class Recovery:
    """What start-up did with the jobs a previous process left unfinished."""

    requeued: list[str]
    failed: list[str]


class JobStore(Protocol):
    """Persistence of jobs (thread-safe). A distributed deployment swaps this for a shared database."""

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
"""

_SUMMARY_COLUMNS = (
    "seq, id, state, request, budget_s, created_at, started_at, finished_at, attempts, plan_status, error"
)


class SqliteJobStore:
    """:class:`JobStore` in one SQLite file. One connection shared by the event loop and the executor's I/O
    thread behind a lock; each call is a short transaction (WAL, ``synchronous=NORMAL``: a commit survives a
    process crash; an OS crash may lose the last commits, never corrupt the file)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if str(path) != ":memory:":
            self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._db = sqlite3.connect(str(path), check_same_thread=False, isolation_level=None, timeout=30.0)
        self._db.row_factory = sqlite3.Row
        with self._lock:
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=NORMAL")
            self._db.execute("PRAGMA foreign_keys=ON")
            version = int(self._db.execute("PRAGMA user_version").fetchone()[0])
            if version > SCHEMA_VERSION:
                raise RuntimeError(f"{path}: job database schema {version} is newer than this kinopt's")
            self._db.executescript(_SCHEMA)
            self._db.execute(f"PRAGMA user_version={SCHEMA_VERSION}")

    # --- helpers -----------------------------------------------------------------------------------------
    def _tx(self) -> _Transaction:
        return _Transaction(self._db, self._lock)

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

    def get(self, job_id: str) -> JobRecord | None:
        with self._lock:
            row = self._db.execute("SELECT * FROM jobs WHERE id = ?", (job_id,)).fetchone()
        return self._record(row, with_result=True) if row else None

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
        with self._lock:
            rows = self._db.execute(sql, (*args, limit)).fetchall()
        return [self._record(r, with_result=False) for r in rows]

    def count(self, state: JobState) -> int:
        with self._lock:
            return int(
                self._db.execute("SELECT COUNT(*) FROM jobs WHERE state = ?", (str(state),)).fetchone()[0]
            )

    def oldest_queued(self) -> JobRecord | None:
        with self._lock:
            row = self._db.execute(
                f"SELECT {_SUMMARY_COLUMNS} FROM jobs WHERE state = ? ORDER BY seq LIMIT 1",
                (str(JobState.QUEUED),),
            ).fetchone()
        return self._record(row, with_result=False) if row else None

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

    def append_event(self, job_id: str, kind: str, stage: str, data: dict[str, Any], wall_time: float) -> int:
        with self._tx() as db:
            return self._event(db, job_id, kind, stage, data, wall_time)

    def append_events(self, job_id: str, events: list[dict[str, Any]]) -> int:
        """Several ``{kind, stage, data, wall_time}`` events in one transaction; returns the last seq."""
        seq = 0
        with self._tx() as db:
            for ev in events:
                seq = self._event(
                    db, job_id, str(ev["kind"]), str(ev["stage"]), dict(ev["data"]), float(ev["wall_time"])
                )
        return seq

    def events(self, job_id: str, after_seq: int = 0) -> list[EventRecord]:
        with self._lock:
            rows = self._db.execute(
                "SELECT seq, kind, stage, data, wall_time FROM events WHERE job_id = ? AND seq > ? ORDER BY seq",
                (job_id, after_seq),
            ).fetchall()
        return [EventRecord(int(r[0]), r[1], r[2], json.loads(r[3]), float(r[4])) for r in rows]

    def recover(self, max_attempts: int) -> Recovery:
        """At start-up: jobs found running were interrupted by a crash. Re-queue those with attempts left;
        fail the others with reason ``interrupted``. Queued jobs simply stay queued."""
        requeued, failed = [], []
        with self._lock:
            rows = self._db.execute(
                "SELECT id, attempts FROM jobs WHERE state = ? ORDER BY seq", (str(JobState.RUNNING),)
            ).fetchall()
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
        with self._lock:
            self._db.close()


class _Transaction:
    def __init__(self, db: sqlite3.Connection, lock: threading.Lock) -> None:
        self._db, self._lock = db, lock

    def __enter__(self) -> sqlite3.Connection:
        self._lock.acquire()
        try:
            self._db.execute("BEGIN IMMEDIATE")
        except BaseException:
            self._lock.release()
            raise
        return self._db

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        try:
            self._db.execute("ROLLBACK" if exc_type is not None else "COMMIT")
        finally:
            self._lock.release()
