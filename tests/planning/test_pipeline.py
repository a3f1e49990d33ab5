"""The pipeline end to end on small problems: what its answer reports about the stages."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest

from kinopt.core.geometry.scene import Box, Cylinder, Sphere
from kinopt.core.problem import PlanningProblem
from kinopt.core.status import PlanStatus
from kinopt.ocp.options import OCPOptions, OCPSolver
from kinopt.planning.options import PlanOptions, WarmStart
from kinopt.planning.pipeline import plan
from tests.conftest import assert_verified, open_room_problem


@pytest.mark.parametrize("solver", [OCPSolver.FATROP, OCPSolver.IPOPT])
def test_the_ocp_stage_names_the_solver_that_answered(solver: OCPSolver) -> None:
    d, r = 6.0, 0.3
    pb = open_room_problem(distance=d, radius=r)
    res = plan(pb, PlanOptions(seed=0, budget_s=30, ocp=OCPOptions(solver=solver)))
    assert res.status is PlanStatus.OPTIMAL, res.reason
    assert res.ocp_stage is not None and res.ocp_stage.solver == str(solver)
    assert res.trajectory is not None and res.duration_s == pytest.approx((d - r) + 1.0, rel=0.005, abs=0.011)
    assert_verified(pb, res.trajectory)


@pytest.mark.slow
def test_a_contingency_plan_sends_one_final_event_last_with_the_answer_status() -> None:
    from kinopt.core.progress import EventKind, ProgressEvent
    from kinopt.planning.format import load_request
    from tests.conftest import ROOT

    problem, options = load_request(ROOT / "examples" / "rope_lab.json")
    events: list[ProgressEvent] = []
    res = plan(problem, options, progress=events.append)
    kinds = [e.kind for e in events]
    assert kinds.count(EventKind.FINAL) == 1 and kinds[-1] is EventKind.FINAL
    assert "contingency" in {e.stage for e in events}
    assert events[-1].data["status"] == str(res.status) and res.contingency is not None


# --- no seed search once the guide's answer is near the bound ----------------------------------------------------
def _lab(**options: Any) -> tuple[PlanningProblem, PlanOptions]:
    import dataclasses

    from kinopt.planning.format import load_request
    from tests.conftest import ROOT

    problem, base = load_request(ROOT / "examples" / "lab.json")
    return problem, dataclasses.replace(base, **options)


def test_no_seed_search_once_a_verified_answer_is_within_the_gap_of_the_bound() -> None:
    problem, options = _lab()
    assert options.seed_skip_gap == 0.02
    res = plan(problem, options)
    assert res.status is PlanStatus.OPTIMAL and res.duration_s is not None
    # The lab's guide answer is 0.46 % above its bound: no other start can gain more than that.
    assert res.duration_s <= 1.02 * res.lower_bound.time_s
    assert res.seed is None and res.seed_stage.attempts == 0 and res.seed_stage.nodes == 0
    assert "within 2.0% of the lower bound" in res.seed_stage.skipped
    assert [t.stage for t in res.timeline] == ["lower_bound", "ocp"]
    assert res.ocp_stage is not None and res.ocp_stage.start == "guide"


@pytest.mark.parametrize("gap", [None, 0.001])
def test_the_seed_is_searched_for_when_asked_or_when_the_answer_may_be_improved(gap: float | None) -> None:
    problem, options = _lab(seed_skip_gap=gap)
    res = plan(problem, options)
    assert res.status is PlanStatus.OPTIMAL
    # 0.1 % is below the lab's 0.46 % gap: the answer may still be improved, so the search runs.
    assert res.seed is not None and res.seed_stage.attempts >= 1 and res.seed_stage.skipped == ""
    assert "seed" in [t.stage for t in res.timeline]


@pytest.mark.slow
def test_out_of_a_u_around_the_start_the_guide_backs_out() -> None:
    """A U of walls around the start, open behind it (bench scene ``trap``): from rest the guide flies its path
    backwards (a 39 degree turn onto it instead of 141) and the OCP from it alone reaches the fast class, within
    0.3 % of the careful reference (13.605 s, bench/reference.json); forwards it ended at 14.12 s (+3.8 %)."""
    from bench.scenes import trap
    from kinopt.planning.format import PlanRequestModel, to_problem

    problem, options = to_problem(PlanRequestModel.model_validate(trap()))
    opts = dataclasses.replace(options, starts=(WarmStart.GUIDE,), seed_budget_after_ocp_s=0.0)
    res = plan(problem, opts)
    assert res.status is PlanStatus.OPTIMAL and res.ocp_stage is not None
    assert res.ocp_stage.start == "guide"
    assert res.trajectory.duration < 13.605 * 1.003
    assert np.min(res.trajectory.states[:, 5]) < -0.9  # out of the U backwards, at speed


def _bench_scene(name: str, **options: Any) -> tuple[PlanningProblem, PlanOptions]:
    from bench.scenes import ALL_SCENES
    from kinopt.planning.format import PlanRequestModel, to_problem

    raw = ALL_SCENES[name]()
    raw.setdefault("options", {}).update(options)
    return to_problem(PlanRequestModel.model_validate(raw))


@pytest.mark.parametrize("refine_homotopic", [False, True])
def test_no_seed_search_where_every_path_is_in_the_answers_class(refine_homotopic: bool) -> None:
    """The wall with one window (bench scene ``wall_window``): the guide's answer is 5 % above the bound, but the
    free space has no loop and no floating obstacle, so every seed would go through the one window and no seed
    is searched for (its OCP ended within 0.02 % of the guide's, for 0.3 - 0.9 s), unless asked for."""
    problem, options = _bench_scene("wall_window", seed=0, refine_homotopic_seed=refine_homotopic)
    res = plan(problem, options)
    assert res.status is PlanStatus.OPTIMAL and res.ocp_stage is not None
    starts = [s.start for s in res.ocp_stage.starts]
    if refine_homotopic:
        assert starts == ["guide", "seed"] and res.seed is not None and res.seed_stage.not_refined == ""
    else:
        assert starts == ["guide"] and res.seed is None
        assert "no loop around an obstacle" in res.seed_stage.skipped
    assert_verified(problem, res.trajectory)


def test_out_of_a_trap_both_ways_round_are_refined_and_no_seed_is_searched_for() -> None:
    """Out of the U (bench scene ``trap``: one loop, around the U, and the guide's answer 24 % above the bound)
    the grid's path of the other class is refined after the guide's; the two answers go either way round the
    U (the scene is symmetric: the same duration to 0.1 %), so every other seed would wind round it once more,
    and none is searched for."""
    problem, options = _bench_scene("trap", seed=0)
    res = plan(problem, options)
    assert res.status is PlanStatus.OPTIMAL and res.ocp_stage is not None and res.seed is None
    starts = res.ocp_stage.starts
    assert [s.start for s in starts] == ["guide", "guide2"] and all(s.verified for s in starts)
    assert starts[1].duration_s == pytest.approx(starts[0].duration_s, rel=1e-3)
    assert "one loop around an obstacle" in res.seed_stage.skipped and "guide2" in res.seed_stage.skipped
    assert "guide_classes" in [t.stage for t in res.timeline]
    assert_verified(problem, res.trajectory)


def test_a_seed_in_the_guide_answers_class_is_not_refined() -> None:
    """Out of the U (bench scene ``trap``), with the guide's path alone (``guide_classes`` 1), the seed search
    runs; this seed leaves by the U's opening as the guide's answer does, so its OCP is skipped and the seed stays
    the fallback."""
    problem, options = _bench_scene("trap", seed=1, guide_classes=1)
    res = plan(problem, options)
    assert res.status is PlanStatus.OPTIMAL and res.ocp_stage is not None and res.seed is not None
    assert [s.start for s in res.ocp_stage.starts] == ["guide"]
    assert "homotopic to the verified guide refinement" in res.seed_stage.not_refined


def test_a_seed_in_another_class_is_refined() -> None:
    """The pillar forest (bench scene ``pillar_forest``), the seed search forced: the seed threads other pillars
    than the guide's answer, so its OCP runs."""
    problem, options = _bench_scene("pillar_forest", seed=0, seed_skip_gap=None, guide_classes=1)
    res = plan(problem, options)
    assert res.ocp_stage is not None and res.seed is not None
    assert [s.start for s in res.ocp_stage.starts] == ["guide", "seed"]
    assert res.seed_stage.not_refined == ""


@pytest.mark.parametrize(
    ("obstacles", "changes", "one_class"),
    [
        ((), {}, True),
        ((Box((5.0, 3.0, 1.5), (0.6, 0.6, 0.6)),), {}, False),  # floating: over or under, two optima
        ((Cylinder((5.0, 3.0), 0.5, 0.0, 3.0),), {}, False),  # floor to ceiling: a loop around it
        ((Cylinder((5.0, 3.0), 0.5, 0.0, 1.0),), {}, True),  # on the floor: one class
        ((), {"seed_skip_gap": None}, False),  # asked for a seed
        ((), {"refine_homotopic_seed": True}, False),
        ((), {"lower_bound": "straight"}, False),  # no grid, no topology
        # A 2 cm pole and a 5 cm body: grown by the body the pole holds no whole cell, the grid shows no loop, but
        # the pole is not in it.
        ((Cylinder((5.0, 3.0), 0.02, 0.0, 3.0),), {"body_m": 0.05}, False),
    ],
)
def test_the_seed_search_is_skipped_only_in_a_one_class_free_space(obstacles, changes, one_class) -> None:
    from types import SimpleNamespace

    from kinopt.core.geometry.scene import Room, Scene
    from kinopt.core.problem import GoalRegion
    from kinopt.core.termination import Termination
    from kinopt.core.vehicle import Body, Vehicle
    from kinopt.core.verify import Verifier
    from kinopt.planning.pipeline import _Stages
    from kinopt.planning.records import Clock
    from kinopt.planning.stages import bound_stage

    changes = dict(changes)
    vehicle = Vehicle(body=Body(radii=(changes.pop("body_m", 0.2),)))
    problem = PlanningProblem(
        Scene(Room((0, 0, 0), (10, 6, 3)), tuple(obstacles)),
        (1.0, 3.0, 1.5, 0, 0, 0),
        GoalRegion((9, 3, 1.5), 0.3),
        vehicle,
    )
    options = PlanOptions(**changes)
    clock = Clock.start()
    stages = _Stages(
        problem,
        options,
        Verifier(problem),
        Termination.after(10.0),
        None,
        clock,
        bound_stage(problem, options, None),
    )
    verified = (SimpleNamespace(verified=True, start="guide"),)
    assert bool(stages._classes_refined(verified)) is one_class  # type: ignore[arg-type]
    assert stages._classes_refined(()) == ""  # no verified refinement: the seed is the fallback


def test_with_one_loop_the_seed_search_is_skipped_only_when_both_ways_round_it_are_refined() -> None:
    """One floor-to-ceiling pillar (one loop): the search is skipped when two verified guide refinements cross
    the other class's cut an odd and an even number of times (either side of the pillar), not when both pass
    on one side, nor when one is not verified or has no cut, nor with a second loop."""
    from types import SimpleNamespace

    from kinopt.core.geometry.scene import Room, Scene
    from kinopt.core.problem import GoalRegion
    from kinopt.core.termination import Termination
    from kinopt.core.verify import Verifier
    from kinopt.planning.pipeline import _Stages
    from kinopt.planning.records import Clock
    from kinopt.planning.stages import bound_stage

    def stages_for(*obstacles: Any) -> Any:
        problem = PlanningProblem(
            Scene(Room((0, 0, 0), (10, 6, 3)), obstacles),
            (1.0, 3.0, 1.5, 0, 0, 0),
            GoalRegion((9, 3, 1.5), 0.3),
        )
        options = PlanOptions()
        bound = bound_stage(problem, options, None)
        return _Stages(
            problem, options, Verifier(problem), Termination.after(10.0), None, Clock.start(), bound
        )

    def rec(start: str, traj: Any, verified: bool = True) -> Any:
        return SimpleNamespace(verified=verified, start=start, result=SimpleNamespace(trajectory=traj))

    left = _line([(1, 3, 1.5), (5, 4.4, 1.5), (9, 3, 1.5)], 10.0)
    left2 = _line([(1, 3, 1.5), (3, 3.9, 1.5), (5, 4.3, 1.5), (9, 3, 1.5)], 10.2)
    right = _line([(1, 3, 1.5), (5, 1.6, 1.5), (9, 3, 1.5)], 10.0)
    one = stages_for(Cylinder((5.0, 3.0), 0.6, 0.0, 3.0))
    grid = one.bound.occupancy
    (other,) = grid.other_class_paths(np.array([1.0, 3.0, 1.5]), np.array([9.0, 3.0, 1.5]), 1)
    cuts = (("guide2", other.cut),)
    shortest_left = _side_at_5(grid.shortest_path(np.array([1.0, 3.0, 1.5]), np.array([9.0, 3.0, 1.5]))) > 3.0
    mine, theirs = (left, right) if shortest_left else (right, left)
    mine2 = left2 if shortest_left else _line([(1, 3, 1.5), (3, 2.1, 1.5), (5, 1.7, 1.5), (9, 3, 1.5)], 10.2)
    refined = (rec("guide", mine), rec("guide2", theirs))
    assert "either way around it" in one._classes_refined(refined, cuts)
    assert one._classes_refined(refined, ()) == ""  # no cut: no proof
    assert one._classes_refined((rec("guide", mine), rec("guide2", mine2)), cuts) == ""  # one side twice
    assert one._classes_refined((rec("guide", mine), rec("guide2", theirs, verified=False)), cuts) == ""
    assert one._classes_refined((rec("guide", mine),), cuts) == ""
    two = stages_for(Cylinder((5.0, 3.0), 0.6, 0.0, 3.0), Cylinder((7.5, 1.5), 0.4, 0.0, 3.0))
    assert two._classes_refined(refined, cuts) == ""  # a third way: between the pillars


def _side_at_5(path: Any) -> float:
    """The path's y where it crosses x = 5 [m]."""
    i = int(np.flatnonzero(np.diff(np.sign(path[:, 0] - 5.0)) != 0)[0])
    a, b = path[i], path[i + 1]
    return float(a[1] + (5.0 - a[0]) / (b[0] - a[0]) * (b[1] - a[1]))


def _line(points: list[tuple[float, float, float]], duration: float) -> Any:
    from kinopt.core.trajectory import ControlHold, Trajectory

    pts = np.asarray(points, dtype=float)
    states = np.zeros((len(pts), 6))
    states[:, :3] = pts
    return Trajectory(
        np.linspace(0.0, duration, len(pts)), states, np.zeros((len(pts), 3)), ControlHold.LINEAR
    )


def test_a_seed_is_refined_unless_a_no_slower_verified_refinement_shares_its_class() -> None:
    from types import SimpleNamespace

    from kinopt.core.geometry.grid import OccupancyGrid
    from kinopt.core.geometry.scene import Room, Scene
    from kinopt.core.problem import GoalRegion
    from kinopt.core.termination import Termination
    from kinopt.planning.pipeline import _refined_class

    pillar = Cylinder((5.0, 3.0), 0.6, 0.0, 3.0)
    problem = PlanningProblem(
        Scene(Room((0, 0, 0), (10, 6, 3)), (pillar,)), (1.0, 3.0, 1.5, 0, 0, 0), GoalRegion((9, 3, 1.5), 0.3)
    )
    grid = OccupancyGrid.shared(problem.scene, problem.vehicle.body.inner_radius)
    bound = SimpleNamespace(occupancy=grid)
    left = _line([(1, 3, 1.5), (5, 4.4, 1.5), (9, 3, 1.5)], 10.0)
    right = _line([(1, 3, 1.5), (5, 1.6, 1.5), (9, 3, 1.5)], 10.0)

    def why(seed: Any, ref: Any, verified: bool = True, **bound_changes: Any) -> str:
        rec = SimpleNamespace(verified=verified, start="guide", result=SimpleNamespace(trajectory=ref))
        b = SimpleNamespace(**{**vars(bound), **bound_changes})
        return _refined_class(
            problem, b, SimpleNamespace(trajectory=seed, flight=None), (rec,), Termination.after(9)
        )

    slow_left = _line([(1, 3, 1.5), (3, 3.9, 1.5), (5, 4.3, 1.5), (9, 3, 1.5)], 14.0)
    assert "homotopic to the verified guide refinement" in why(slow_left, left)
    assert why(slow_left, right) == ""  # the other side of the pillar: refined
    assert (
        why(_line([(1, 3, 1.5), (5, 4.4, 1.5), (9, 3, 1.5)], 9.0), left) == ""
    )  # faster than the refinement
    assert why(slow_left, left, verified=False) == ""
    assert why(slow_left, left, occupancy=None) == ""  # no grid bound, no test


def test_a_grid_that_lost_an_obstacle_is_not_trusted_with_the_classes() -> None:
    from kinopt.core.geometry.grid import OccupancyGrid
    from kinopt.core.geometry.scene import Room, Scene
    from kinopt.core.problem import GoalRegion
    from kinopt.planning.pipeline import _every_obstacle_in

    def problem(*obstacles: Any) -> PlanningProblem:
        scene = Scene(Room((0, 0, 0), (10, 6, 3)), tuple(obstacles))
        return PlanningProblem(scene, (1.0, 3.0, 1.5, 0, 0, 0), GoalRegion((9, 3, 1.5), 0.3))

    thin = problem(Cylinder((5.0, 3.0), 0.03, 0.0, 3.0))
    # Grown by 2 cm the pole holds no whole cell: it is not in the grid, nor is the loop around it.
    small = OccupancyGrid(thin.scene, 0.02)
    assert small.betti_numbers(np.array([1.0, 3.0, 1.5])) == (0, 0)
    assert not _every_obstacle_in(thin, small)
    assert _every_obstacle_in(thin, OccupancyGrid(thin.scene, 0.2))  # grown by 0.2 m it is, loop and all
    assert OccupancyGrid(thin.scene, 0.2).betti_numbers(np.array([1.0, 3.0, 1.5])) == (1, 0)
    boxes = problem(Box((5.0, 3.0, 0.5), (1.0, 1.0, 1.0)), Sphere((3.0, 3.0, 2.0), 0.3))
    assert _every_obstacle_in(boxes, OccupancyGrid(boxes.scene, 0.2))


def test_the_guide_covers_at_least_its_own_class() -> None:
    with pytest.raises(ValueError, match="guide_classes"):
        PlanOptions(guide_classes=0)
    assert PlanOptions(guide_classes=1).guide_classes == 1


def test_with_guide_classes_one_no_other_class_is_searched_for() -> None:
    """The same trap with the shortest path's class only: no ``guide_classes`` stage and no ``guide2`` start."""
    problem, options = _bench_scene("trap", seed=0, guide_classes=1)
    res = plan(problem, options)
    assert res.ocp_stage is not None and "guide2" not in [s.start for s in res.ocp_stage.starts]
    assert "guide_classes" not in [t.stage for t in res.timeline]
    assert not res.seed_stage.skipped  # the seed search covers the other class


def test_no_other_class_is_searched_for_before_a_verified_answer_or_when_time_is_up() -> None:
    """Without a verified refinement the time is the fallback seed search's; with none left, nothing runs."""
    from types import SimpleNamespace

    from kinopt.core.termination import Termination
    from kinopt.core.verify import Verifier
    from kinopt.planning.pipeline import _Stages
    from kinopt.planning.records import Clock
    from kinopt.planning.stages import bound_stage

    problem, options = _bench_scene("trap", seed=0)
    bound = bound_stage(problem, options, None)

    def stages(seconds: float) -> Any:
        return _Stages(
            problem, options, Verifier(problem), Termination.after(seconds), None, Clock.start(), bound
        )

    far = SimpleNamespace(
        verified=True, start="guide", result=SimpleNamespace(trajectory=_line([(0, 0, 0)] * 2, 99.0))
    )
    failed = SimpleNamespace(
        verified=False, start="guide", result=SimpleNamespace(trajectory=_line([(0, 0, 0)] * 2, 99.0))
    )
    assert stages(10.0).other_classes((failed,)) == ((), None, ())
    assert stages(0.0).other_classes((far,)) == ((), None, ())


def test_a_budget_that_cannot_pay_for_the_meshes_distance_structures_is_refused_before_any_work(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A 327 680-triangle mesh's BVH and FCL model (5 - 10 s, not stoppable) were built inside a 3 s budget:
    the answer came after 14.8 s. They are priced first; at a price over what is left, the plan is refused
    naming the budget, with nothing started; once built (cached per process) they cost nothing."""
    import trimesh

    from kinopt.core.errors import ResourceLimitError
    from kinopt.core.geometry import collision, meshquery
    from kinopt.core.geometry.mesh import posed_mesh
    from kinopt.core.geometry.scene import Room, Scene
    from kinopt.core.problem import GoalRegion
    from kinopt.planning.pipeline import check_mesh_preparation

    m = trimesh.creation.icosphere(subdivisions=2, radius=0.5)
    mesh = posed_mesh(m.vertices, m.faces, position=(4.0, 1.0, 1.7654321), mode="solid")  # uncached pose
    problem = PlanningProblem(
        Scene(Room((0, 0, 0), (8, 3, 3)), (mesh,)), (1.0, 1.0, 1.0, 0, 0, 0), GoalRegion((7.0, 1.0, 1.0), 0.3)
    )
    # At 10 ms a triangle (its rate learned on a slow machine), 320 triangles cost 3.2 s of each kind.
    monkeypatch.setattr(meshquery, "_BUILD_S_PER_TRIANGLE", [1e-2])
    monkeypatch.setattr(collision, "_BUILD_S_PER_TRIANGLE", [1e-2])
    events: list[Any] = []
    with pytest.raises(ResourceLimitError) as info:
        plan(problem, PlanOptions(budget_s=5.0), progress=events.append)
    assert info.value.field == "options.budget_s" and events == []
    assert "320 triangles" in info.value.message and "about 6.4 s" in info.value.message
    check_mesh_preparation(problem, 6.5)  # affordable
    meshquery.mesh_query(mesh)
    collision.CollisionWorld(problem.scene)
    check_mesh_preparation(problem, 0.0)  # built: free
