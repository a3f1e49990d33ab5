"""A planning executor without processes, for tests of the app before and around the queue (routing, limits,
settings): the real executor and its worker processes are tested with live servers."""

from __future__ import annotations

import threading
from typing import Any

from kinopt.service.tasks import Task, TaskOutcome

# What the fake executor answers: returned as is by POST /v1/plan; a job records its status (every real answer
# carries one; without it the job's outcome raised KeyError in the executor's thread).
CANNED = {"canned": True, "status": "optimal"}


class AnsweringExecutor:
    """An :class:`~kinopt.service.executor.Executor` without processes: records each task and answers it
    with ``CANNED`` from another thread (as the real one answers from its I/O thread)."""

    workers = 1

    def __init__(self) -> None:
        self.tasks: list[Task] = []
        self.sink: Any = None

    def start(self, sink: Any) -> None:
        self.sink = sink
        sink.on_capacity()

    def idle(self) -> int:
        return 1

    def busy(self) -> int:
        return 0

    def submit(self, task_id: str, task: Task, hard_deadline_s: float, events: bool = True) -> bool:
        self.tasks.append(task)
        outcome = TaskOutcome(dict(CANNED), None, 200, 0.01)
        threading.Thread(target=self.sink.on_done, args=(task_id, outcome)).start()
        return True

    def cancel(self, task_id: str) -> bool:
        return False

    def shutdown(self, timeout_s: float = 10.0) -> None:
        pass
