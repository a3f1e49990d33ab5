"""Prometheus metrics (prometheus-client), one registry per app so that several apps in one process (tests)
do not collide. Served at ``GET /metrics``."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from prometheus_client.exposition import CONTENT_TYPE_LATEST

LATENCY_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2, 4, 8, 15, 30, 60, 120, 300, 600)
STAGE_BUCKETS = (0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2, 4, 8, 15, 30, 60, 120, 300, 600)


class Metrics:
    content_type = CONTENT_TYPE_LATEST

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        self.requests = Counter(
            "kinopt_http_requests",
            "HTTP requests by route template, method and status",
            ["route", "method", "status"],
            registry=r,
        )
        self.latency = Histogram(
            "kinopt_http_request_duration_seconds",
            "HTTP request latency by route template and method",
            ["route", "method"],
            buckets=LATENCY_BUCKETS,
            registry=r,
        )
        self.plans = Counter(
            "kinopt_plans",
            "Finished plans by kind (sync or job) and outcome (plan status or error code)",
            ["kind", "outcome"],
            registry=r,
        )
        self.jobs = Counter(
            "kinopt_jobs_finished", "Jobs that reached a terminal state, by state", ["state"], registry=r
        )
        self.stage = Histogram(
            "kinopt_stage_duration_seconds",
            "Planner stage durations: lower_bound, seed, ocp_build, ocp_solve, total",
            ["stage"],
            buckets=STAGE_BUCKETS,
            registry=r,
        )
        self.cancel_latency = Histogram(
            "kinopt_cancel_latency_seconds",
            "From a cancel request to the planner having stopped",
            buckets=(0.001, 0.005, 0.01, 0.025, 0.05, 0.1, 0.15, 0.2, 0.3, 0.5, 1),
            registry=r,
        )
        self.rejected = Counter(
            "kinopt_rejected", "Requests refused for back-pressure or limits, by code", ["code"], registry=r
        )
        self.queue_depth = Gauge(
            "kinopt_queue_depth", "Plans waiting for a worker (jobs and sync plans)", registry=r
        )
        self.busy = Gauge("kinopt_workers_busy", "Planning workers running a plan", registry=r)
        self.in_progress = Gauge(
            "kinopt_http_requests_in_progress",
            "HTTP requests being answered (long polls and event streams included)",
            registry=r,
        )
        self.workers = Gauge("kinopt_workers", "Planning worker processes", registry=r)
        self.worker_crashes = Counter(
            "kinopt_worker_crashes",
            "Planning worker processes that died on their own (not killed)",
            registry=r,
        )
        self.jobs_retried = Counter(
            "kinopt_jobs_retried",
            "Jobs queued again after their worker died, by reason",
            ["reason"],
            registry=r,
        )
        self.nlp_cache_entries = Gauge(
            "kinopt_nlp_cache_entries",
            "Built NLPs held by the workers' caches (sum over workers)",
            registry=r,
        )
        self.nlp_cache_bytes = Gauge(
            "kinopt_nlp_cache_bytes", "Estimated memory of the workers' NLP caches (sum) [bytes]", registry=r
        )
        self.nlp_cache_events = Counter(
            "kinopt_nlp_cache",
            "NLP cache events in the workers: hit, miss (a build), eviction (least recently used dropped), "
            "rejected (larger than the cache alone)",
            ["event"],
            registry=r,
        )
        self._pool_seen: dict[str, int] = {}

    def bind(self, queue_depth: Callable[[], float], busy: Callable[[], float], workers: int) -> None:
        self.queue_depth.set_function(queue_depth)
        self.busy.set_function(busy)
        self.workers.set(workers)

    def observe_result(self, kind: str, response: dict[str, Any]) -> None:
        """Outcome and stage durations of a plan answer (PlanResponseModel JSON)."""
        self.plans.labels(kind, str(response.get("status"))).inc()
        stages = response.get("stages") or {}
        lb = (stages.get("lower_bound") or {}).get("time_s")
        seed = (stages.get("seed") or {}).get("time_s")
        ocp = stages.get("ocp") or {}
        for name, value in (
            ("lower_bound", lb),
            ("seed", seed),
            ("ocp_build", ocp.get("build_time_s")),
            ("ocp_solve", ocp.get("solve_time_s")),
            ("total", response.get("total_time_s")),
        ):
            if isinstance(value, int | float):
                self.stage.labels(name).observe(float(value))

    def observe_pool(self, stats: Any) -> None:
        """The worker pool's report (``service.executor.PoolStats``): cache gauges set, counters advanced by
        what grew since the last report (the pool's counts only grow)."""
        self.nlp_cache_entries.set(stats.nlp_entries)
        self.nlp_cache_bytes.set(stats.nlp_bytes)
        counts = {
            "hit": stats.nlp_hits,
            "miss": stats.nlp_misses,
            "eviction": stats.nlp_evictions,
            "rejected": stats.nlp_rejected,
            "crash": stats.worker_crashes,
        }
        for name, total in counts.items():
            grown = total - self._pool_seen.get(name, 0)
            if grown > 0:
                (self.worker_crashes if name == "crash" else self.nlp_cache_events.labels(name)).inc(grown)
                self._pool_seen[name] = total

    def render(self) -> bytes:
        return generate_latest(self.registry)
