"""Batch planning: many plan requests at once, listed or swept from a base request (:func:`expand`), and the
:class:`BatchRunner` that plans them on an executor (the local pool or Ray) without a server, for
``kinopt batch``. Served batches (``POST /v1/batches``) are jobs in the store grouped by a batch id
(``service.routers.batches``); both write their results as JSON lines or CSV (:func:`result_row`,
:data:`CSV_COLUMNS`).

A sweep is ``{"seeds": [...], "starts": [...], "goals": [...], "grid": {"dotted.path": [values]}}``, every key
optional: the requests are the product of the lists, in that order (seeds vary fastest but for the grid,
whose last key varies fastest), each the base request with the values put in. ``params`` records what each
request got (``seed``, ``start`` and ``goal`` as indices into the lists, grid values by path).
"""

from __future__ import annotations

import copy
import csv
import io
import itertools
import json
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

from kinopt.core.errors import InvalidRequestError, KinoptError, ResourceLimitError
from kinopt.service.executor import Executor, PoolStats
from kinopt.service.tasks import PlanTask, TaskOutcome

MAX_BATCH = 10_000  # requests in one batch (a sweep's product included)
SWEEP_KEYS = frozenset({"seeds", "starts", "goals", "grid"})


@dataclass(frozen=True)
class BatchItem:
    """One request of a batch: its index, the values the sweep put in (empty for a listed request) and the
    request (``PlanRequestModel`` JSON)."""

    index: int
    params: dict[str, Any]
    request: dict[str, Any]


def _bad(message: str, field: str) -> KinoptError:
    return InvalidRequestError(message, field)


def _put(body: dict[str, Any], path: str, value: Any) -> None:
    node = body
    keys = path.split(".")
    for k in keys[:-1]:
        nxt = node.setdefault(k, {})
        if not isinstance(nxt, dict):
            raise _bad(f"{path}: {k} is not an object in the base request", f"sweep.grid.{path}")
        node = nxt
    node[keys[-1]] = copy.deepcopy(value)


def _json_bytes(value: Any) -> int:
    return len(json.dumps(value, separators=(",", ":")).encode())


def sweep_bytes(base: dict[str, Any], axes: list[tuple[str, list[Any]]], copies: int) -> int:
    """What a sweep's expansion holds [bytes of compact JSON]: ``copies`` x (the base request + the largest
    value of each axis, which a copy may carry on top of the base): an upper bound, from the base and the
    sweep's values alone (their JSON is at most the request body), before any copy is made."""
    per_copy = _json_bytes(base) + sum(max(_json_bytes(v) for v in values) for _, values in axes)
    return copies * per_copy


def expand(
    base: dict[str, Any], sweep: dict[str, Any], limit: int = MAX_BATCH, max_bytes: int | None = None
) -> list[BatchItem]:
    """The requests of a sweep over ``base`` (see the module's text). A malformed sweep or one larger than
    ``limit`` raises :class:`KinoptError` naming the field (``sweep.<key>``); one whose copies would hold more
    than ``max_bytes`` of JSON (:func:`sweep_bytes`; None: no such bound) raises :class:`ResourceLimitError`
    naming ``sweep``, both before any copy is made."""
    unknown = set(sweep) - SWEEP_KEYS
    if unknown:
        raise _bad(
            f"unknown sweep keys {sorted(unknown)} (allowed: {sorted(SWEEP_KEYS)})", f"sweep.{min(unknown)}"
        )
    axes: list[tuple[str, list[Any]]] = []
    for key in ("starts", "goals", "seeds"):
        if key in sweep:
            values = sweep[key]
            if not isinstance(values, list) or not values:
                raise _bad(f"{key} must be a non-empty list", f"sweep.{key}")
            if key == "seeds" and not all(isinstance(v, int) and not isinstance(v, bool) for v in values):
                raise _bad("seeds must be whole numbers", "sweep.seeds")
            axes.append((key, values))
    grid = sweep.get("grid", {})
    if not isinstance(grid, dict):
        raise _bad("grid must map dotted paths to lists of values", "sweep.grid")
    for path, values in grid.items():
        if not isinstance(values, list) or not values:
            raise _bad(f"grid.{path} must be a non-empty list", f"sweep.grid.{path}")
        axes.append((f"grid:{path}", values))
    total = 1
    for _, values in axes:
        total *= len(values)
    if total > limit:
        raise _bad(f"the sweep makes {total} requests; at most {limit} per batch", "sweep")
    if max_bytes is not None:
        cost = sweep_bytes(base, axes, total)
        if cost > max_bytes:
            raise ResourceLimitError(
                f"the sweep makes {total} requests of up to {cost // total} bytes each: {cost} bytes of "
                f"requests; at most {max_bytes} per batch (fewer values, or a smaller base request)",
                "sweep",
            )
    items: list[BatchItem] = []
    for index, combo in enumerate(itertools.product(*(range(len(v)) for _, v in axes))):
        body = copy.deepcopy(base)
        params: dict[str, Any] = {}
        for (key, values), i in zip(axes, combo, strict=True):
            value = values[i]
            if key == "seeds":
                _put(body, "options.seed", value)
                params["seed"] = value
            elif key == "starts":
                body["start"] = copy.deepcopy(value)
                params["start"] = i
            elif key == "goals":
                body["goal"] = copy.deepcopy(value)
                params["goal"] = i
            else:
                path = key.removeprefix("grid:")
                _put(body, path, value)
                params[path] = value
        items.append(BatchItem(index, params, body))
    return items


def listed(requests: list[dict[str, Any]]) -> list[BatchItem]:
    """Listed requests as batch items (no sweep values)."""
    return [BatchItem(i, {}, r) for i, r in enumerate(requests)]


# --- results ------------------------------------------------------------------------------------------------
CSV_COLUMNS = (
    "index",
    "job_id",
    "state",
    "plan_status",
    "duration_s",
    "min_clearance_m",
    "elapsed_s",
    "error_code",
    "params",
)


def result_row(
    index: int,
    params: dict[str, Any],
    state: str,
    result: dict[str, Any] | None,
    error: dict[str, Any] | None,
    job_id: str | None = None,
    elapsed_s: float | None = None,
) -> dict[str, Any]:
    """One result line: where it came from, how it ended and the plan answer (``result``: the response)."""
    return {
        "index": index,
        "job_id": job_id,
        "params": params,
        "state": state,
        "plan_status": result.get("status") if result else None,
        "elapsed_s": elapsed_s,
        "error": error,
        "result": result,
    }


def csv_line(row: dict[str, Any]) -> dict[str, Any]:
    """A result line's flat CSV columns (:data:`CSV_COLUMNS`); the full answer stays in the JSON lines."""
    result = row.get("result") or {}
    certificate = result.get("certificate") or {}
    trajectory = result.get("trajectory") or {}
    return {
        "index": row["index"],
        "job_id": row.get("job_id") or "",
        "state": row["state"],
        "plan_status": row.get("plan_status") or "",
        "duration_s": result.get("duration_s", trajectory.get("duration_s", "")),
        "min_clearance_m": certificate.get("min_clearance_m", ""),
        "elapsed_s": "" if row.get("elapsed_s") is None else f"{row['elapsed_s']:.3f}",
        "error_code": (row.get("error") or {}).get("code", ""),
        "params": json.dumps(row.get("params") or {}, sort_keys=True),
    }


def to_csv(rows: Iterable[dict[str, Any]]) -> str:
    out = io.StringIO()
    writer = csv.DictWriter(out, fieldnames=CSV_COLUMNS)
    writer.writeheader()
    for row in rows:
        writer.writerow(csv_line(row))
    return out.getvalue()


def to_jsonl(rows: Iterable[dict[str, Any]]) -> str:
    return "".join(json.dumps(r, separators=(",", ":"), allow_nan=False) + "\n" for r in rows)


# --- planning a batch without a server ----------------------------------------------------------------------
class BatchRunner:
    """Plans batch items on ``executor`` (started here, shut down at the end), keeping every worker busy;
    ``on_result`` gets each item's result line as it finishes (in finishing order, from the executor's
    thread), ``on_progress`` (done, total) after each. ``hard_deadline_s`` per plan: its budget plus this."""

    def __init__(
        self,
        executor: Executor,
        on_result: Callable[[dict[str, Any]], None],
        on_progress: Callable[[int, int], None] | None = None,
        grace_s: float = 30.0,
    ) -> None:
        self.executor, self.on_result, self.on_progress, self.grace_s = (
            executor,
            on_result,
            on_progress,
            grace_s,
        )
        self._cond = threading.Condition()
        self._pending: list[BatchItem] = []
        self._running: dict[str, BatchItem] = {}
        self._done = 0
        self._total = 0

    # TaskSink
    def on_events(self, task_id: str, events: list[dict[str, Any]]) -> None:
        pass

    def on_done(self, task_id: str, outcome: TaskOutcome) -> None:
        with self._cond:
            item = self._running.pop(task_id)
        state = "succeeded" if outcome.response is not None else "failed"
        error = outcome.error.to_dict() if outcome.error is not None else None
        self.on_result(
            result_row(item.index, item.params, state, outcome.response, error, None, outcome.elapsed_s)
        )
        with self._cond:
            self._done += 1
            done = self._done
            self._cond.notify_all()
        if self.on_progress is not None:
            self.on_progress(done, self._total)

    def on_capacity(self) -> None:
        with self._cond:
            self._cond.notify_all()

    def on_pool(self, stats: PoolStats) -> None:
        pass

    def run(self, items: list[BatchItem], timeout_s: float | None = None) -> float:
        """Plan every item; returns the wall time [s]. Raises ``TimeoutError`` past ``timeout_s``."""
        t0 = time.perf_counter()
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        self._pending, self._total, self._done = list(reversed(items)), len(items), 0
        self.executor.start(self)
        try:
            with self._cond:
                while self._done < self._total:
                    while self._pending and self.executor.idle() > 0:
                        item = self._pending[-1]
                        task_id = f"batch-{item.index}"
                        self._running[task_id] = item
                        budget = float((item.request.get("options") or {}).get("budget_s", 30.0))
                        if not self.executor.submit(
                            task_id, PlanTask(item.request), budget + self.grace_s, events=False
                        ):
                            del self._running[task_id]
                            break
                        self._pending.pop()
                    remaining = None if deadline is None else deadline - time.monotonic()
                    if remaining is not None and remaining <= 0:
                        raise TimeoutError(
                            f"{self._total - self._done} of {self._total} plans not done in time"
                        )
                    self._cond.wait(0.5 if remaining is None else min(0.5, remaining))
        finally:
            self.executor.shutdown()
        return time.perf_counter() - t0
