"""The SQLite job store on its own: states, event log, pagination, recovery after a crash, persistence."""

from __future__ import annotations

import threading
from pathlib import Path

import pytest

from kinopt.service.job import JobState
from kinopt.service.store import SqliteJobStore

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
