"""The shared job store on a real PostgreSQL server (tests/service/pgserver.py): migrations, the job life
cycle, claiming with SKIP LOCKED from two replicas at once, ownership and leases, cancels forwarded between
replicas, and connection faults as StoreUnavailable."""

from __future__ import annotations

import threading
import time
from collections import Counter
from typing import Any

import psycopg
import pytest

from kinopt.service.errors import ServiceErrorCode
from kinopt.service.job import JobState
from kinopt.service.postgres_store import MIGRATIONS, SCHEMA_VERSION, PostgresJobStore, migrate
from kinopt.service.store import StoreUnavailable, open_store

REQUEST = {"scene": {"room": {"min": [0, 0, 0], "max": [1, 1, 1]}}}


def _store(url: str, owner: str, **kw: Any) -> PostgresJobStore:
    return PostgresJobStore(url, owner=owner, **kw)


def _lapse(url: str, owner: str) -> None:
    """Age the replica's last heartbeat by an hour (no waiting for a lease in a test)."""
    with psycopg.connect(url, autocommit=True) as conn:
        conn.execute("UPDATE replicas SET heartbeat_at = heartbeat_at - 3600 WHERE id = %s", (owner,))


def test_migrations_apply_once_and_refuse_a_newer_schema(pg_url: str) -> None:
    with psycopg.connect(pg_url, autocommit=True) as conn:
        assert migrate(conn) == [v for v, _ in MIGRATIONS]
        assert migrate(conn) == []  # re-run: a no-op
        versions = [r[0] for r in conn.execute("SELECT version FROM schema_version ORDER BY version")]
        assert versions == [v for v, _ in MIGRATIONS] and versions[-1] == SCHEMA_VERSION
        columns = {
            r[0]
            for r in conn.execute(
                "SELECT column_name FROM information_schema.columns WHERE table_name = 'jobs'"
            )
        }
        assert {"owner", "cancel_requested", "attempts", "result"} <= columns
        conn.execute("INSERT INTO schema_version (version) VALUES (%s)", (SCHEMA_VERSION + 1,))
        with pytest.raises(RuntimeError, match="newer"):
            migrate(conn)


def test_open_store_by_url(pg_url: str, tmp_path: Any) -> None:
    store = open_store(pg_url)
    assert isinstance(store, PostgresJobStore) and store.shared
    store.close()
    sqlite = open_store(f"sqlite:///{tmp_path / 'jobs.db'}")
    assert not sqlite.shared and (tmp_path / "jobs.db").exists()
    sqlite.close()
    with pytest.raises(ValueError, match="KINOPT_DB_URL"):
        open_store("mysql://x")


def test_lifecycle_and_state_events(pg_url: str) -> None:
    store = _store(pg_url, "a")
    rec = store.create(REQUEST, 5.0)
    assert rec.state is JobState.QUEUED and rec.request == REQUEST and rec.attempts == 0
    assert store.oldest_queued() is not None and store.count(JobState.QUEUED) == 1
    running = store.claim_next()
    assert running is not None and running.id == rec.id and running.attempts == 1
    assert store.claim_next() is None  # nothing else queued
    assert (
        store.append_events(
            rec.id, [{"kind": "k", "stage": "s", "data": {"x": float("nan")}, "wall_time": 1.0}]
        )
        == 3
    )
    assert store.finish(rec.id, JobState.SUCCEEDED, plan_status="optimal", result={"ok": 1})
    assert not store.finish(rec.id, JobState.FAILED)  # already terminal
    done = store.get(rec.id)
    assert done is not None and done.state is JobState.SUCCEEDED and done.result == {"ok": 1}
    kinds = [(e.seq, e.kind, e.data.get("state")) for e in store.events(rec.id)]
    assert kinds == [
        (1, "state", "queued"),
        (2, "state", "running"),
        (3, "k", None),
        (4, "state", "succeeded"),
    ]
    assert store.events(rec.id)[2].data == {"x": None}  # JSON has no NaN
    assert [j.id for j in store.list_jobs(10)] == [rec.id]
    assert store.delete(rec.id) and store.get(rec.id) is None and store.events(rec.id) == []
    store.check()
    store.close()


def test_finished_work_delete_and_purge_in_batches(pg_url: str, monkeypatch: pytest.MonkeyPatch) -> None:
    import kinopt.service.sql_store as module

    monkeypatch.setattr(module, "PURGE_BATCH", 2)
    store = _store(pg_url, "a")
    done = store.create_finished(REQUEST, 5.0, "optimal", {"ok": 1})
    assert done.state is JobState.SUCCEEDED and done.attempts == 1 and done.result == {"ok": 1}
    assert done.started_at == done.finished_at == done.created_at
    assert [(e.kind, e.data) for e in store.events(done.id)] == [
        ("state", {"state": "succeeded", "plan_status": "optimal"})
    ]
    queued = store.create(REQUEST, 1.0)
    assert not store.delete(queued.id)  # not finished: kept
    assert store.delete(done.id) and store.get(done.id) is None and not store.delete(done.id)
    ids = [store.create(REQUEST, 1.0).id for _ in range(5)]
    for job_id in ids:
        assert store.finish(job_id, JobState.CANCELLED)
    with psycopg.connect(pg_url, autocommit=True) as conn:  # one finished job is newer than the cutoff
        conn.execute("UPDATE jobs SET finished_at = finished_at + 3600 WHERE id = %s", (ids[0],))
    assert store.purge(time.time() + 60.0) == 4  # in three batches of at most 2
    assert [j.id for j in store.list_jobs(10)] == [ids[0], queued.id]
    assert store.events(ids[1]) == []  # the events go with the job
    store.close()


def test_two_replicas_claim_each_job_once(pg_url: str) -> None:
    a, b = _store(pg_url, "a"), _store(pg_url, "b")
    ids = {a.create(REQUEST, 1.0).id for _ in range(40)}
    claimed: list[tuple[str, str]] = []
    lock = threading.Lock()

    def drain(store: PostgresJobStore) -> None:
        while (rec := store.claim_next()) is not None:
            with lock:
                claimed.append((store.owner, rec.id))

    threads = [threading.Thread(target=drain, args=(s,)) for s in (a, b, a, b, a, b)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    counts = Counter(job_id for _, job_id in claimed)
    assert set(counts) == ids and max(counts.values()) == 1  # every job once, none twice
    assert a.count(JobState.RUNNING) == 40 and a.count(JobState.QUEUED) == 0
    owners = {o for o, _ in claimed}
    assert owners == {"a", "b"}
    a.close()
    b.close()


def test_a_live_replicas_jobs_are_untouched_a_lapsed_ones_recovered(pg_url: str) -> None:
    a, b = _store(pg_url, "a"), _store(pg_url, "b")
    a.heartbeat()
    b.heartbeat()
    first = a.create(REQUEST, 1.0)
    assert a.claim_next() is not None
    # b is not the owner: it can neither finish nor requeue a's running job, and a's lease holds
    assert not b.finish(first.id, JobState.SUCCEEDED, plan_status="optimal", result={})
    assert not b.requeue(first.id, count_attempt=False)
    assert b.recover(max_attempts=3).requeued == []
    _lapse(pg_url, "a")
    rec = b.recover(max_attempts=3)
    assert rec.requeued == [first.id] and rec.failed == []
    job = b.get(first.id)
    assert job is not None and job.state is JobState.QUEUED and job.attempts == 1
    assert b.events(first.id)[-1].data["reason"] == "server restart"
    # b runs it now; a, back from its stall, cannot overwrite b's run with a late result
    again = b.claim_next()
    assert again is not None and again.id == first.id and again.attempts == 2
    assert not a.finish(first.id, JobState.SUCCEEDED, plan_status="optimal", result={"stale": True})
    assert b.finish(first.id, JobState.SUCCEEDED, plan_status="optimal", result={"fresh": True})
    final = b.get(first.id)
    assert final is not None and final.result == {"fresh": True}
    a.close()
    b.close()


def test_recovery_fails_a_job_out_of_attempts_as_interrupted(pg_url: str) -> None:
    a, b = _store(pg_url, "a"), _store(pg_url, "b")
    a.heartbeat()
    job = a.create(REQUEST, 1.0)
    a.claim_next()
    _lapse(pg_url, "a")
    rec = b.recover(max_attempts=1)
    assert rec.failed == [job.id]
    failed = b.get(job.id)
    assert failed is not None and failed.state is JobState.FAILED
    assert failed.error is not None and failed.error["code"] == str(ServiceErrorCode.INTERRUPTED)
    a.close()
    b.close()


def test_a_job_with_no_heartbeating_owner_is_recovered_at_once(pg_url: str) -> None:
    """An owner that never heartbeated (or was forgotten) is not alive: its running jobs are recovered."""
    a, b = _store(pg_url, "a"), _store(pg_url, "b")
    job = a.create(REQUEST, 1.0)
    a.claim_next()
    assert b.recover(max_attempts=3).requeued == [job.id]
    a.close()
    b.close()


def test_cancel_is_forwarded_to_the_owner(pg_url: str) -> None:
    a, b = _store(pg_url, "a"), _store(pg_url, "b")
    queued = a.create(REQUEST, 1.0)
    assert not b.request_cancel(queued.id)  # not running: nothing to forward (a queued job is finished)
    a.claim_next()
    assert a.heartbeat() == []
    assert b.request_cancel(queued.id)
    assert b.heartbeat() == [] and a.heartbeat() == [queued.id]
    assert a.finish(queued.id, JobState.CANCELLED)
    assert a.heartbeat() == []
    a.close()
    b.close()


def test_graceful_requeue_gives_the_attempt_back(pg_url: str) -> None:
    a = _store(pg_url, "a")
    job = a.create(REQUEST, 1.0)
    a.claim_next()
    assert a.requeue(job.id, count_attempt=False)
    rec = a.get(job.id)
    assert rec is not None and rec.state is JobState.QUEUED and rec.attempts == 0
    a.close()


def test_a_dropped_connection_is_store_unavailable_then_reconnects(pg_url: str) -> None:
    store = _store(pg_url, "a")
    job = store.create(REQUEST, 1.0)
    with psycopg.connect(pg_url, autocommit=True) as admin:
        admin.execute(
            "SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE application_name = 'kinopt-a'"
        )
    with pytest.raises(StoreUnavailable, match="cannot be reached"):
        store.get(job.id)
    got = store.get(job.id)  # a new connection
    assert got is not None and got.id == job.id
    store.close()


def test_a_lock_held_past_the_busy_timeout_is_store_unavailable(pg_url: str) -> None:
    store = _store(pg_url, "a", busy_timeout_s=0.2)
    job = store.create(REQUEST, 1.0)
    with psycopg.connect(pg_url) as other:  # a transaction holding the job's row
        other.execute("SELECT 1 FROM jobs WHERE id = %s FOR UPDATE", (job.id,))
        with pytest.raises(StoreUnavailable, match="locked"):
            store.finish(job.id, JobState.CANCELLED)
    assert store.finish(job.id, JobState.CANCELLED)  # released: it goes through
    store.close()


def test_bugs_are_not_store_faults(pg_url: str) -> None:
    store = _store(pg_url, "a")
    with pytest.raises(ValueError, match="terminal"):
        store.finish("x", JobState.RUNNING)
    with pytest.raises(psycopg.errors.UndefinedTable):
        store._read("SELECT * FROM no_such_table")
    store.close()
