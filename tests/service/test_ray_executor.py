"""The Ray executor on a real local Ray cluster (a head with 2 CPUs started here, tests/service/rayhead.py):
plans end to end with their events in order, the NLP cache kept warm between plans and the scene affinity,
cancel, the hard deadline, and an actor killed mid-plan (worker_crashed, then replaced)."""

from __future__ import annotations

import os
import signal
import threading
from collections.abc import Iterator
from typing import Any

import pytest

from kinopt.core.errors import ErrorCode
from kinopt.service.errors import ServiceErrorCode
from kinopt.service.executor import PoolStats, WorkerConfig
from kinopt.service.tasks import PlanTask, TaskOutcome
from tests.conftest import lab_request, lab_request_with
from tests.service.conftest import walled_request
from tests.service.rayhead import RayHead

ray = pytest.importorskip("ray")
pytestmark = [pytest.mark.slow, pytest.mark.live]
WAIT_S = 120.0


class Recorder:
    """A TaskSink that keeps everything, and lets a test wait for it."""

    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.events: dict[str, list[dict[str, Any]]] = {}
        self.done: dict[str, TaskOutcome] = {}
        self.pool: list[PoolStats] = []

    def on_events(self, task_id: str, events: list[dict[str, Any]]) -> None:
        with self.cond:
            assert task_id not in self.done, "an event after the outcome"
            self.events.setdefault(task_id, []).extend(events)
            self.cond.notify_all()

    def on_done(self, task_id: str, outcome: TaskOutcome) -> None:
        with self.cond:
            self.done[task_id] = outcome
            self.cond.notify_all()

    def on_capacity(self) -> None:
        with self.cond:
            self.cond.notify_all()

    def on_pool(self, stats: PoolStats) -> None:
        with self.cond:
            self.pool.append(stats)

    def wait(self, predicate: Any, what: str) -> None:
        with self.cond:
            if not self.cond.wait_for(predicate, WAIT_S):
                pytest.fail(f"timed out waiting for {what}")


@pytest.fixture(scope="module")
def cluster() -> Iterator[RayHead]:
    head = RayHead(num_cpus=2).start()
    ray.init(address=head.address, logging_level="ERROR", log_to_driver=False, namespace="kinopt")
    yield head
    ray.shutdown()
    head.stop()


@pytest.fixture
def executor(cluster: RayHead) -> Iterator[tuple[Any, Recorder]]:
    from kinopt.service.ray_executor import RayExecutor

    ex = RayExecutor(
        2, cancel_grace_s=0.1, config=WorkerConfig(replan_warm_up=False), address=cluster.address
    )
    rec = Recorder()
    ex.start(rec)
    rec.wait(lambda: ex.idle() == 2, "two planner actors")
    yield ex, rec
    ex.shutdown()


def test_plans_with_events_in_order_warm_cache_and_affinity(executor: tuple[Any, Recorder]) -> None:
    ex, rec = executor
    assert ex.submit(
        "a",
        PlanTask(lab_request_with(options__seed_skip_gap=None, options__refine_homotopic_seed=True)),
        120.0,
    )
    rec.wait(lambda: "a" in rec.done, "the first plan")
    first = rec.done["a"]
    assert first.http_status == 200 and first.response is not None
    assert first.response["status"] == "optimal"
    events = rec.events["a"]
    stages = [(e["kind"], e["stage"]) for e in events if e["kind"] in ("stage_started", "stage_finished")]
    started = [stage for kind, stage in stages if kind == "stage_started"]
    assert started[0] == "lower_bound" and "seed" in started and started[-1] == "ocp"
    for kind, stage in stages:  # each stage finishes after it started
        if kind == "stage_finished":
            assert stages.index(("stage_started", stage)) < stages.index((kind, stage))
    assert [e["wall_time"] for e in events] == sorted(e["wall_time"] for e in events)  # in order
    rec.wait(lambda: ex.idle() == 2, "the actor free again")
    misses = rec.pool[-1].nlp_misses
    assert misses > 0
    # the same scene again: the actor that planned in it takes it, and its cache answers (no new build)
    assert ex.submit(
        "b",
        PlanTask(lab_request_with(options__seed_skip_gap=None, options__refine_homotopic_seed=True)),
        120.0,
    )
    rec.wait(lambda: "b" in rec.done, "the second plan")
    assert ex.affinity_hits == 1
    second = rec.done["b"]
    assert second.response is not None and second.response["status"] == "optimal"
    assert second.response["duration_s"] == pytest.approx(first.response["duration_s"], rel=1e-9)
    rec.wait(lambda: ex.idle() == 2, "the actor free again")
    stats = rec.pool[-1]
    assert stats.nlp_misses == misses and stats.nlp_hits > 0


def test_cancel_and_hard_deadline(executor: tuple[Any, Recorder]) -> None:
    ex, rec = executor
    assert ex.submit("long", PlanTask(walled_request(30.0)), 120.0)
    rec.wait(lambda: bool(rec.events.get("long")), "the first event")
    assert ex.cancel("long")
    rec.wait(lambda: "long" in rec.done, "the cancelled outcome")
    out = rec.done["long"]
    assert out.cancelled and out.elapsed_s < 10.0  # the wall keeps it sampling for 30 s otherwise
    assert not ex.cancel("long")  # finished: nothing to cancel
    # the hard deadline (1 s here, the plan's budget 30 s): stopped and reported as timeout
    assert ex.submit("late", PlanTask(walled_request(30.0)), 1.0)
    rec.wait(lambda: "late" in rec.done, "the timed-out outcome")
    late = rec.done["late"]
    assert late.http_status == 504 and late.error is not None and late.error.code == ErrorCode.TIMEOUT
    assert late.elapsed_s < 10.0


def test_an_actor_killed_mid_plan_is_worker_crashed_and_replaced(executor: tuple[Any, Recorder]) -> None:
    ex, rec = executor
    before = set(ex.actor_pids())
    assert ex.submit("doomed", PlanTask(walled_request(30.0)), 120.0)
    rec.wait(lambda: bool(rec.events.get("doomed")), "the first event")
    slot = next(s for s in ex._slots if s.task_id == "doomed")
    assert slot.pid is not None
    os.kill(slot.pid, signal.SIGKILL)  # as the OOM killer or a lost node would
    rec.wait(lambda: "doomed" in rec.done, "the crash outcome")
    out = rec.done["doomed"]
    assert out.http_status == 503 and out.error is not None
    assert out.error.code == ServiceErrorCode.WORKER_CRASHED
    rec.wait(lambda: ex.idle() == 2, "a replacement actor")
    assert slot.pid not in ex.actor_pids() and len(set(ex.actor_pids()) - before) == 1
    assert ex.pool_stats().worker_crashes == 1
    assert ex.submit("after", PlanTask(lab_request()), 120.0)
    rec.wait(lambda: "after" in rec.done, "a plan on the replacement")
    assert rec.done["after"].response is not None


def test_jobs_through_ray_on_a_live_server(cluster: RayHead, make_server: Any) -> None:
    """kinopt serve with KINOPT_EXECUTOR=ray: a job end to end with its events, a cancel, and a job whose
    actor is killed mid-plan is retried (KINOPT_MAX_ATTEMPTS) and succeeds on the replacement."""
    import httpx
    import psutil

    from tests.service.conftest import wait_event, wait_state

    srv = make_server(workers=2, KINOPT_EXECUTOR="ray", KINOPT_RAY_ADDRESS=cluster.address).start()
    r = httpx.post(f"{srv.url}/v1/jobs", json=lab_request(), timeout=10.0)
    assert r.status_code == 202
    job = wait_state(srv.url, r.json()["id"], {"succeeded", "failed"}, timeout_s=WAIT_S)
    assert job["state"] == "succeeded" and job["plan_status"] == "optimal"
    text = httpx.get(f"{srv.url}/v1/jobs/{job['id']}/events", timeout=30.0).text
    assert "event: stage_started" in text and "event: ocp_iteration" in text

    long_id = httpx.post(f"{srv.url}/v1/jobs", json=walled_request(30.0), timeout=10.0).json()["id"]
    wait_event(srv.url, long_id, "stage_started", "seed")
    cancelled = httpx.post(f"{srv.url}/v1/jobs/{long_id}/cancel", timeout=30.0).json()
    assert cancelled["state"] == "cancelled"

    crash_id = httpx.post(f"{srv.url}/v1/jobs", json=walled_request(4.0), timeout=10.0).json()["id"]
    wait_event(srv.url, crash_id, "stage_started", "seed")
    planning = [
        p
        for p in psutil.process_iter(["cmdline"])
        if "ray::PlannerActor.run" in " ".join(p.info["cmdline"] or [])
    ]
    assert len(planning) == 1  # the one actor planning now
    planning[0].kill()
    job = wait_state(srv.url, crash_id, {"succeeded", "failed"}, timeout_s=WAIT_S)
    assert job["state"] == "succeeded" and job["plan_status"] == "no_solution" and job["attempts"] == 2
    metrics = httpx.get(f"{srv.url}/metrics", timeout=10.0).text
    assert "kinopt_jobs_retried_total" in metrics


def test_a_batch_of_50_through_ray(cluster: RayHead) -> None:
    """50 plans (a sweep of seeds) through the batch runner on two planner actors: every one answered, in
    the batch's order once sorted, each with its own seed, all verified."""
    from kinopt.service.batch import BatchRunner, expand
    from kinopt.service.ray_executor import RayExecutor

    items = expand(lab_request(), {"seeds": list(range(50))})
    rows: list[dict[str, Any]] = []
    progress: list[tuple[int, int]] = []
    ex = RayExecutor(
        2, config=WorkerConfig(replan_warm_up=False, log_level="WARNING"), address=cluster.address
    )
    BatchRunner(ex, rows.append, lambda d, t: progress.append((d, t))).run(items, timeout_s=600)
    assert len(rows) == 50 and progress[-1] == (50, 50)
    rows.sort(key=lambda r: int(r["index"]))
    assert [r["params"]["seed"] for r in rows] == list(range(50))
    assert all(r["state"] == "succeeded" and r["plan_status"] == "optimal" for r in rows)
    assert all(r["result"]["certificate"]["passed"] for r in rows)
    assert ex.affinity_hits in (48, 49)  # one scene: after each actor's first plan (one or two cold), warm
