"""Distributed parts, measured on this machine: (1) the job store's cost per job (the writes and reads one
lab job makes: create, claim, its event batches, finish, the SSE reads) on SQLite and on PostgreSQL; (2) plans
per second and the added latency per plan (p50) through the local pool and through Ray actors, 1 and 2
workers; (3) a batch through the batch runner against the same requests planned one by one (per-plan
overhead, identical results). Run on demand:

    python -m bench.distributed --pg-url postgresql://kinopt@127.0.0.1:5432/postgres --ray-address 127.0.0.1:6379

Prints tables; quotes medians.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from kinopt.service.batch import BatchRunner, expand
from kinopt.service.executor import Executor, LocalProcessExecutor, PoolStats, WorkerConfig
from kinopt.service.job import JobState
from kinopt.service.store import JobStore, SqliteJobStore
from kinopt.service.tasks import PlanTask, TaskOutcome

LAB = json.loads((Path(__file__).resolve().parent.parent / "examples" / "lab.json").read_text())
EVENT_BATCHES = 30  # a lab job's event batches as the service writes them (measured: see docs/distributed.md)


def say(line: str) -> None:
    sys.stdout.write(line + "\n")
    sys.stdout.flush()


def store_cost(store: JobStore, jobs: int) -> float:
    """Median seconds of store work per job."""
    times = []
    ev = [
        {"kind": "ocp_iteration", "stage": "ocp", "data": {"iter": 1, "obj": 1.0}, "wall_time": time.time()}
    ]
    for _ in range(jobs):
        t0 = time.perf_counter()
        rec = store.create(LAB, 10.0)
        store.claim_next()
        for _ in range(EVENT_BATCHES):
            store.append_events(rec.id, ev)
        store.finish(rec.id, JobState.SUCCEEDED, plan_status="optimal", result={"x": 1})
        store.events(rec.id, 0)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


class _Sink:
    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.done: dict[str, tuple[float, TaskOutcome]] = {}

    def on_events(self, task_id: str, events: list[dict[str, Any]]) -> None:
        pass

    def on_done(self, task_id: str, outcome: TaskOutcome) -> None:
        with self.cond:
            self.done[task_id] = (time.perf_counter(), outcome)
            self.cond.notify_all()

    def on_capacity(self) -> None:
        with self.cond:
            self.cond.notify_all()

    def on_pool(self, stats: PoolStats) -> None:
        pass


def throughput(executor: Executor, plans: int) -> tuple[float, float]:
    """(plans per second with every worker busy, p50 of answer time minus the worker's own elapsed [s])."""
    sink = _Sink()
    executor.start(sink)
    with sink.cond:
        sink.cond.wait_for(lambda: executor.idle() == executor.workers, 300)
    # warm every worker (its first plan builds the NLPs)
    for i in range(executor.workers):
        assert executor.submit(f"w{i}", PlanTask(LAB), 300)
    with sink.cond:
        sink.cond.wait_for(
            lambda: len(sink.done) == executor.workers and executor.idle() == executor.workers, 300
        )
    sink.done.clear()
    sent: dict[str, float] = {}
    t0 = time.perf_counter()
    next_i = 0
    with sink.cond:
        while len(sink.done) < plans:
            while next_i < plans and executor.idle() > 0:
                tid = f"p{next_i}"
                sent[tid] = time.perf_counter()
                if not executor.submit(tid, PlanTask(LAB), 300):
                    break
                next_i += 1
            sink.cond.wait(0.5)
    wall = time.perf_counter() - t0
    executor.shutdown()
    overhead = [sink.done[t][0] - sent[t] - sink.done[t][1].elapsed_s for t in sent]
    return plans / wall, statistics.median(overhead)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--pg-url", default=None)
    ap.add_argument("--ray-address", default=None)
    ap.add_argument("--plans", type=int, default=12)
    ap.add_argument("--batch", type=int, default=200)
    ap.add_argument("--store-jobs", type=int, default=50)
    args = ap.parse_args()
    config = WorkerConfig(log_level="WARNING", replan_warm_up=False)

    say(f"## job store per job (create, claim, {EVENT_BATCHES} event batches, finish, read events)")
    with tempfile.TemporaryDirectory() as d:
        s = SqliteJobStore(Path(d) / "jobs.db")
        say(f"sqlite      {1000 * store_cost(s, args.store_jobs):7.2f} ms")
        s.close()
    if args.pg_url:
        from kinopt.service.postgres_store import PostgresJobStore

        p = PostgresJobStore(args.pg_url)
        say(f"postgresql  {1000 * store_cost(p, args.store_jobs):7.2f} ms")
        p.close()

    say(f"\n## executors, {args.plans} lab plans, warm workers")
    say("executor  workers  plans/s  added p50 [ms]")
    for n in (1, 2):
        rate, over = throughput(LocalProcessExecutor(n, 0.1, config), args.plans)
        say(f"local     {n:7d}  {rate:7.3f}  {1000 * over:8.1f}")
        if args.ray_address:
            from kinopt.service.ray_executor import RayExecutor

            rate, over = throughput(RayExecutor(n, 0.1, config, args.ray_address), args.plans)
            say(f"ray       {n:7d}  {rate:7.3f}  {1000 * over:8.1f}")

    if args.batch:
        from kinopt.service.ray_executor import RayExecutor

        items = expand(LAB, {"seeds": list(range(args.batch))})

        def make() -> Executor:
            if args.ray_address:
                return RayExecutor(2, 0.1, config, args.ray_address)
            return LocalProcessExecutor(2, 0.1, config)

        rows: list[dict[str, Any]] = []
        took = BatchRunner(make(), rows.append).run(items)
        # the first requests again, one by one in this process: the same answers (same seeds)?
        from kinopt.planning.format import PlanRequestModel, response_model, to_problem
        from kinopt.planning.pipeline import plan

        by_index = {int(r["index"]): r for r in rows}
        same = 0
        checked = min(20, len(items))
        t0 = time.perf_counter()
        for item in items[:checked]:
            problem, options = to_problem(PlanRequestModel.model_validate(item.request))
            answer = response_model(plan(problem, options)).model_dump(mode="json")
            same += answer["duration_s"] == by_index[item.index]["result"]["duration_s"]
        loop_per = (time.perf_counter() - t0) / checked
        elapsed = [float(r["elapsed_s"]) for r in rows]
        say(f"\n## batch of {len(items)} ({'ray' if args.ray_address else 'local'}, 2 workers)")
        say(
            f"wall {took:.1f} s, {len(items) / took:.3f} plans/s; median plan {statistics.median(elapsed):.3f} s"
        )
        say(
            f"per-plan overhead vs the worker's own time: {1000 * (2 * took / len(items) - statistics.median(elapsed)):.1f} ms"
        )
        say(
            f"in-process loop: {loop_per:.3f} s per plan; identical durations (same seeds): {same} of {checked}"
        )


if __name__ == "__main__":
    main()
