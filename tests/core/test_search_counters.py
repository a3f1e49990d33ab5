"""A seed search that ends without a solution reports the tree nodes and iterations it really used."""

from __future__ import annotations

import numpy as np
import pytest

from kinopt.core.errors import ErrorCode, NoSolutionFound, PlanningStopped
from kinopt.core.planners.birrt import BiRRTPlanner
from kinopt.core.planners.est import ESTPlanner
from kinopt.core.planners.options import TreeOptions
from kinopt.core.planners.rrt import RRTPlanner
from kinopt.core.planners.seed import SearchExhausted, SearchStopped
from kinopt.core.termination import Termination
from tests.conftest import sealed_goal_problem

PLANNERS = [RRTPlanner, BiRRTPlanner, ESTPlanner]


class _After:
    """A cancel flag that comes up after ``n`` looks (a stop after a fixed amount of work, not of time)."""

    def __init__(self, n: int) -> None:
        self.n = n

    def is_set(self) -> bool:
        self.n -= 1
        return self.n < 0


@pytest.mark.parametrize("planner", PLANNERS, ids=lambda p: p.name)
def test_a_stopped_search_reports_its_nodes_and_iterations(planner) -> None:
    pb = sealed_goal_problem()
    with pytest.raises(SearchStopped) as err:
        planner().solve(pb, Termination(cancel=_After(300)), np.random.default_rng(0))
    exc = err.value
    assert isinstance(exc, PlanningStopped) and exc.code is ErrorCode.CANCELLED
    assert exc.iterations > 10 and exc.nodes > 10


@pytest.mark.parametrize("planner", PLANNERS, ids=lambda p: p.name)
def test_an_exhausted_search_reports_its_nodes_and_iterations(planner) -> None:
    pb = sealed_goal_problem()
    with pytest.raises(SearchExhausted) as err:
        planner(TreeOptions(max_nodes=60)).solve(pb, Termination.after(60.0), np.random.default_rng(0))
    exc = err.value
    assert isinstance(exc, NoSolutionFound)
    assert exc.nodes >= 60 and exc.iterations > 0


def test_a_search_the_guide_grid_cuts_off_still_grows() -> None:
    """The guide's grid separates the start from the goal (cost-to-go inf at the start): the tree must still
    grow (it pruned every node against no bound at all)."""
    pb = sealed_goal_problem()
    with pytest.raises(SearchStopped) as err:
        RRTPlanner().solve(pb, Termination(cancel=_After(200)), np.random.default_rng(1))
    assert err.value.nodes > 20
