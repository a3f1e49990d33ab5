"""Progress events: what a running plan reports as it goes (stage started/finished, seed found, OCP iterations).

Algorithms call a :data:`ProgressSink` if they were given one; the service turns the events into server-sent
events. Sinks must be cheap and must not raise.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any


class EventKind(StrEnum):
    STAGE_STARTED = "stage_started"
    STAGE_FINISHED = "stage_finished"
    SEED_FOUND = "seed_found"
    OCP_ITERATION = "ocp_iteration"
    FINAL = "final"


@dataclass(frozen=True)
class ProgressEvent:
    """kind; stage (``lower_bound``, ``seed``, ``ocp``, ``verify`` or ``plan``); wall time (``time.time()``);
    data: small JSON-able details (durations [s], iteration counts, objective values, status)."""

    kind: EventKind
    stage: str
    data: dict[str, Any] = field(default_factory=dict)
    wall_time: float = field(default_factory=time.time)

    def to_dict(self) -> dict[str, Any]:
        return {"kind": str(self.kind), "stage": self.stage, "data": self.data, "wall_time": self.wall_time}


ProgressSink = Callable[[ProgressEvent], None]


def emit(sink: ProgressSink | None, kind: EventKind, stage: str, **data: Any) -> None:
    if sink is not None:
        sink(ProgressEvent(kind, stage, data))
