"""The typed outcome of a planning request (DESIGN section 3)."""

from __future__ import annotations

from enum import StrEnum


class PlanStatus(StrEnum):
    OPTIMAL = "optimal"  # OCP converged and its trajectory passed verification
    SEED_ONLY = "seed_only"  # OCP failed or did not verify; the verified seed is returned
    NO_SOLUTION = "no_solution"  # no seed found within the budget (not a proof of infeasibility)
    ESCAPE = "escape"  # no plan to the goal; a verified safe escape motion instead
    INVALID_REQUEST = "invalid_request"
    CANCELLED = "cancelled"
    TIMEOUT = "timeout"

    @property
    def has_trajectory(self) -> bool:
        return self in (PlanStatus.OPTIMAL, PlanStatus.SEED_ONLY, PlanStatus.ESCAPE)
