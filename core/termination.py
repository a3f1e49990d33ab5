"""Termination: a deadline and a cancel flag passed down to every stage so that each stops on time."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Protocol


class CancelFlag(Protocol):
    def is_set(self) -> bool: ...


class _NeverCancelled:
    def is_set(self) -> bool:
        return False


@dataclass
class Termination:
    """Stop condition shared by all stages.

    ``deadline`` is a ``time.monotonic()`` instant (s); ``cancel`` is anything with ``is_set()`` (a
    ``threading.Event`` or ``multiprocessing.Event``).
    """

    deadline: float = float("inf")
    cancel: CancelFlag = field(default_factory=_NeverCancelled)

    @classmethod
    def after(cls, seconds: float, cancel: CancelFlag | None = None) -> Termination:
        return cls(time.monotonic() + seconds, cancel if cancel is not None else _NeverCancelled())

    def remaining(self) -> float:
        """Seconds left before the deadline (may be negative)."""
        return self.deadline - time.monotonic()

    @property
    def cancelled(self) -> bool:
        return self.cancel.is_set()

    def should_stop(self) -> bool:
        return self.cancelled or time.monotonic() >= self.deadline

    def sub(self, seconds: float) -> Termination:
        """A termination that ends after ``seconds`` or at this one's deadline, whichever is first."""
        return Termination(min(self.deadline, time.monotonic() + seconds), self.cancel)
