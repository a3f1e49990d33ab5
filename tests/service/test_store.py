"""The SQLite job store on its own: states, event log, pagination, recovery after a crash, persistence,
deletion and retention, its faults (a lock held elsewhere, a damaged file) and the retrying writer."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from kinopt.service.job import JobState
from kinopt.service.store import SqliteJobStore, StoreUnavailable, StoreWriter

REQ = {"scene": {"room": {"min": [0, 0, 0], "max": [1, 1, 1]}}, "options": {"budget_s": 3.0}}


@pytest.fixture
def store(tmp_path: Path) -> SqliteJobStore:
    return SqliteJobStore(tmp_path / "sub" / "jobs.db")


def test_lifecycle_and_state_events(store: SqliteJobStore) -> None:
    job = store.create(REQ, 3.0)
    assert (job.state, job.attempts, job.started_at, job.result) == (JobState.QUEUED, 0, None, None)
    assert job.request == REQ and job.budget_s == 3.0
    running = store.mark_running(job.id)
    assert running is not None and running.state is JobState.RUNNING and running.attempts == 1
    assert store.mark_running(job.id) is None  # no longer queued
    store.append_event(job.id, "stage_started", "seed", {"planner": "rrt"}, 1.0)
    assert store.finish(
        job.id, JobState.SUCCEEDED, plan_status="optimal", result={"status": "optimal", "x": 1.5}
    )
    assert not store.finish(job.id, JobState.FAILED)  # terminal states are final
    done = store.get(job.id)
    assert done is not None
    assert done.state is JobState.SUCCEEDED and done.plan_status == "optimal"
    assert done.result == {"status": "optimal", "x": 1.5}
    assert done.finished_at is not None and done.started_at is not None
    events = store.events(job.id)
    assert [(e.seq, e.kind, e.data.get("state")) for e in events] == [
        (1, "state", "queued"),
        (2, "state", "running"),
        (3, "stage_started", None),
        (4, "state", "succeeded"),
    ]
    assert events[3].data == {"state": "succeeded", "plan_status": "optimal"}
    assert [e.seq for e in store.events(job.id, after_seq=2)] == [3, 4]
    with pytest.raises(ValueError, match="not a terminal state"):
        store.finish(job.id, JobState.RUNNING)


def test_only_from_guards_the_transition(store: SqliteJobStore) -> None:
    job = store.create(REQ, 3.0)
    store.mark_running(job.id)
    assert not store.finish(job.id, JobState.CANCELLED, only_from=JobState.QUEUED)
    assert store.get(job.id).state is JobState.RUNNING  # type: ignore[union-attr]


def test_events_are_json_safe(store: SqliteJobStore) -> None:
    import numpy as np

    job = store.create(REQ, 3.0)
    store.append_event(job.id, "ocp_iteration", "ocp", {"objective": float("nan"), "k": np.int64(3)}, 2.0)
    assert store.events(job.id)[-1].data == {"objective": None, "k": 3}


def test_pagination_newest_first_and_state_filter(store: SqliteJobStore) -> None:
    ids = [store.create(REQ, 1.0).id for _ in range(7)]
    store.finish(ids[2], JobState.CANCELLED)
    page1 = store.list_jobs(3)
    assert [j.id for j in page1] == ids[::-1][:3]
    page2 = store.list_jobs(3, before_seq=page1[-1].seq)
    page3 = store.list_jobs(3, before_seq=page2[-1].seq)
    assert [j.id for j in page1 + page2 + page3] == ids[::-1]
    assert all(j.result is None for j in page1)
    assert [j.id for j in store.list_jobs(10, state=JobState.CANCELLED)] == [ids[2]]
    assert store.count(JobState.QUEUED) == 6
    oldest = store.oldest_queued()
    assert oldest is not None and oldest.id == ids[0]


def test_recover_requeues_then_fails_interrupted(tmp_path: Path) -> None:
    path = tmp_path / "jobs.db"
    store = SqliteJobStore(path)
    a, b, q = store.create(REQ, 1.0), store.create(REQ, 1.0), store.create(REQ, 1.0)
    store.mark_running(a.id)
    store.mark_running(b.id)
    store.mark_running(b.id)  # no-op: already running
    store.close()  # "crash": both left running

    store = SqliteJobStore(path)
    rec = store.recover(max_attempts=2)
    assert sorted(rec.requeued) == sorted([a.id, b.id]) and rec.failed == []
    assert store.get(q.id).state is JobState.QUEUED  # type: ignore[union-attr]
    again = store.get(a.id)
    assert again is not None and again.state is JobState.QUEUED and again.attempts == 1
    store.mark_running(a.id)  # attempt 2, then another crash
    rec = store.recover(max_attempts=2)
    assert rec.failed == [a.id]
    failed = store.get(a.id)
    assert failed is not None and failed.state is JobState.FAILED
    assert failed.error is not None and failed.error["code"] == "interrupted"
    assert store.events(a.id)[-1].data["state"] == "failed"


def test_graceful_requeue_gives_the_attempt_back(store: SqliteJobStore) -> None:
    job = store.create(REQ, 1.0)
    store.mark_running(job.id)
    assert store.requeue(job.id, count_attempt=False)
    back = store.get(job.id)
    assert (
        back is not None and back.state is JobState.QUEUED and back.attempts == 0 and back.started_at is None
    )
    assert not store.requeue(job.id, count_attempt=False)  # only running jobs


def test_concurrent_writers_keep_event_order(store: SqliteJobStore) -> None:
    job = store.create(REQ, 1.0)

    def write(n: int) -> None:
        for i in range(50):
            store.append_event(job.id, "ocp_iteration", "ocp", {"writer": n, "i": i}, float(i))

    threads = [threading.Thread(target=write, args=(n,)) for n in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    events = store.events(job.id)
    assert [e.seq for e in events] == list(range(1, 202))
    for n in range(4):
        assert [e.data["i"] for e in events if e.data.get("writer") == n] == list(range(50))


def test_newer_schema_is_refused(tmp_path: Path) -> None:
    import sqlite3

    path = tmp_path / "jobs.db"
    SqliteJobStore(path).close()
    db = sqlite3.connect(path)
    db.execute("PRAGMA user_version=99")
    db.close()
    with pytest.raises(RuntimeError, match="newer"):
        SqliteJobStore(path)


# --- deletion, retention, faults ----------------------------------------------------------------------------
def test_delete_only_finished_jobs_with_their_events(store: SqliteJobStore) -> None:
    done, active = store.create(REQ, 1.0), store.create(REQ, 1.0)
    store.append_event(done.id, "stage_started", "seed", {}, 1.0)
    store.finish(done.id, JobState.FAILED)
    assert not store.delete(active.id)  # queued: kept
    assert store.delete(done.id)
    assert store.get(done.id) is None and store.events(done.id) == [] and store.state(done.id) is None
    assert not store.delete(done.id)
    assert store.state(active.id) is JobState.QUEUED
    assert store.append_events(done.id, [{"kind": "k", "stage": "s", "data": {}, "wall_time": 1.0}]) == 0


def test_purge_removes_finished_jobs_older_than_the_cutoff(store: SqliteJobStore, tmp_path: Path) -> None:
    import sqlite3

    old_done, new_done, old_queued = (store.create(REQ, 1.0) for _ in range(3))
    for job in (old_done, new_done):
        store.finish(job.id, JobState.SUCCEEDED, plan_status="optimal", result={"status": "optimal"})
    db = sqlite3.connect(store.path)  # age two of them by 10 days
    with db:
        db.execute("UPDATE jobs SET finished_at = ? WHERE id = ?", (time.time() - 10 * 86400, old_done.id))
        db.execute("UPDATE jobs SET created_at = ? WHERE id = ?", (time.time() - 10 * 86400, old_queued.id))
    db.close()
    assert store.purge(time.time() - 86400) == 1
    assert store.get(old_done.id) is None and store.events(old_done.id) == []
    assert store.get(new_done.id) is not None and store.get(old_queued.id) is not None  # not finished


def test_purge_in_batches_removes_every_match(store: SqliteJobStore, monkeypatch: pytest.MonkeyPatch) -> None:
    import kinopt.service.sql_store as module  # purge is the SQL stores' shared statement

    monkeypatch.setattr(module, "PURGE_BATCH", 2)
    ids = [store.create(REQ, 1.0).id for _ in range(5)]
    for job_id in ids:
        store.finish(job_id, JobState.CANCELLED)
    assert store.purge(time.time() + 1.0) == 5
    assert store.list_jobs(10) == []


@contextmanager
def _locked(path: Path) -> Iterator[None]:
    """Another connection holding the write lock (BEGIN EXCLUSIVE), as another process would."""
    import sqlite3

    other = sqlite3.connect(path, isolation_level=None)
    other.execute("BEGIN EXCLUSIVE")
    try:
        yield
    finally:
        other.execute("ROLLBACK")
        other.close()


def test_a_lock_held_elsewhere_is_store_unavailable_for_writes_only(tmp_path: Path) -> None:
    store = SqliteJobStore(tmp_path / "jobs.db", busy_timeout_s=0.05)
    job = store.create(REQ, 1.0)
    with _locked(store.path):
        with pytest.raises(StoreUnavailable) as exc:
            store.create(REQ, 1.0)
        assert exc.value.reason == "the job store is locked by another process"
        assert "locked" in str(exc.value.__cause__)  # the SQLite text, for the log
        with pytest.raises(StoreUnavailable):
            store.check()  # readiness sees it
        assert store.get(job.id) is not None  # WAL: reads go on
    store.check()
    assert store.create(REQ, 1.0).state is JobState.QUEUED  # and writes again once released


def test_a_damaged_file_is_store_unavailable(tmp_path: Path) -> None:
    store = SqliteJobStore(tmp_path / "jobs.db")
    job = store.create(REQ, 1.0)
    _damage(store.path)
    for call in (lambda: store.get(job.id), lambda: store.create(REQ, 1.0), store.check):
        with pytest.raises(StoreUnavailable) as exc:
            call()
        assert exc.value.reason == "the job store file is damaged"


def _damage(path: Path) -> None:
    """Overwrite the database file, after another connection's write (so every connection re-reads it)."""
    import os
    import sqlite3

    other = sqlite3.connect(path, isolation_level=None)
    other.execute("CREATE TABLE IF NOT EXISTS probe (x)")
    other.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    other.close()
    path.write_bytes(os.urandom(path.stat().st_size))


def test_bugs_are_not_store_faults(store: SqliteJobStore) -> None:
    import sqlite3

    job = store.create(REQ, 1.0)
    with pytest.raises(sqlite3.IntegrityError):  # an event for a job that does not exist
        store.append_event("no-such-job", "k", "s", {}, 1.0)
    assert store.get(job.id) is not None


def test_writer_retries_through_store_faults_in_order() -> None:
    written: list[tuple[str, bool]] = []
    failures = {"a": 2}
    applied: list[str] = []

    def write(name: str) -> None:
        if failures.get(name, 0) > 0:
            failures[name] -= 1
            raise StoreUnavailable("the job store is locked by another process")
        applied.append(name)

    writer = StoreWriter(lambda job_id, events_only: written.append((job_id, events_only)), 0.001, 0.002)
    writer.start()
    for name, events_only in (("a", True), ("b", False)):
        writer.put(f"job-{name}", name, lambda name=name: write(name), events_only=events_only)
    writer.stop(timeout_s=30.0)
    assert applied == ["a", "b"]  # "b" waited for "a": the order of a job's events and outcome is kept
    # each reported once written, saying whether it stored only events (long polls are not woken by those)
    assert written == [("job-a", True), ("job-b", False)] and writer.retries == 2


def test_writer_logs_what_it_could_not_write(caplog: pytest.LogCaptureFixture) -> None:
    def locked() -> None:
        raise StoreUnavailable("the job store is locked by another process")

    writer = StoreWriter(lambda job_id, events_only: None, backoff_s=0.001, max_backoff_s=0.002)
    writer.start()
    writer.put("job-1", "the job's outcome", locked)
    writer.put("job-2", "3 events", locked)
    deadline = time.monotonic() + 30.0
    while writer.retries == 0:  # the first write has failed at least once (and is being retried)
        assert time.monotonic() < deadline
        time.sleep(0.001)
    with caplog.at_level(logging.WARNING, logger="kinopt.service.store"):
        writer.stop(timeout_s=0.05)
    errors = [(r.job_id, r.getMessage()) for r in caplog.records if r.levelno == logging.ERROR]  # type: ignore[attr-defined]
    assert ("job-1", "the job's outcome not written: the server stopped first") in errors
    assert ("job-2", "3 events not written: the server stopped first") in errors


def test_close_waits_for_a_transaction_under_way(
    store: SqliteJobStore, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A worker's claim in the middle of its transaction when the server shuts the store: close() waits for it
    to commit before closing the connections (closing one under a running statement crashed the process), and
    refuses what comes after."""
    job = store.create(REQ, 3.0)
    inside, release = threading.Event(), threading.Event()
    real = store._state_event

    def held(db, job_id, state, **data):  # type: ignore[no-untyped-def]
        inside.set()
        release.wait(10.0)
        return real(db, job_id, state, **data)

    monkeypatch.setattr(store, "_state_event", held)
    claimed: list[object] = []
    worker = threading.Thread(target=lambda: claimed.append(store.claim_next()))
    worker.start()
    assert inside.wait(10.0)
    closer = threading.Thread(target=store.close)
    closer.start()
    closer.join(1.0)  # with the claim under way it cannot finish: it waits, whatever the machine's speed
    assert closer.is_alive()
    release.set()
    worker.join(10.0)
    closer.join(10.0)
    assert not closer.is_alive() and len(claimed) == 1
    assert getattr(claimed[0], "id", None) == job.id  # committed, not cut off
    with pytest.raises(StoreUnavailable):
        store.get(job.id)


def test_summaries_never_read_the_request(store: SqliteJobStore, tmp_path: Path) -> None:
    """A job list and a batch's counts and ids do not read (nor parse) the requests: a request column that is
    not JSON at all would break them otherwise (a 300-job batch of 388 KB requests took 9 s to sum up)."""
    import json
    import sqlite3

    from kinopt.service.job import BatchEntry

    batch = store.create_batch([BatchEntry({"options.seed": s}, REQ, 1.0) for s in range(3)])
    claimed = store.claim_next()  # a job about to run has its request
    assert claimed is not None and claimed.request == REQ
    with sqlite3.connect(tmp_path / "sub" / "jobs.db") as db:
        db.execute("UPDATE jobs SET request = 'not JSON {'")
    page = store.list_jobs(10)
    assert [j.id for j in page] == [j.id for j in batch.jobs][::-1]
    assert all(j.request is None for j in page)
    summary = store.batch(batch.id, with_results=False)
    assert summary is not None and [j.state for j in summary.jobs].count(JobState.QUEUED) == 2
    assert all(j.request is None for j in summary.jobs)
    with pytest.raises(LookupError, match="summary"):
        summary.jobs[0].full_request()
    with pytest.raises(json.JSONDecodeError):  # the full record does read it
        store.get(batch.jobs[0].id)
