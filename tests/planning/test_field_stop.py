"""The distance field's build, the slow first step in a lab given as a mesh, obeys the plan's cancel: it is
stopped mid-build, keeps nothing, and the plan still answers."""

from __future__ import annotations

import numpy as np
import trimesh

from kinopt.core.geometry.mesh import posed_mesh
from kinopt.core.geometry.scene import Room, Scene
from kinopt.core.geometry.sdf import cached_bound
from kinopt.core.problem import GoalRegion, PlanningProblem
from kinopt.core.progress import EventKind, ProgressEvent
from kinopt.planning.options import PlanOptions
from kinopt.planning.pipeline import plan


class _ArmedCancel:
    """Not set until armed; once armed, set from its third question on (no clock). After the lower bound the
    pipeline asks once before the OCP stage; the field's build asks before each batch of points: its first
    batch passes and its second is stopped. Without a stoppable build the OCP would build the whole field
    and keep it (its first question comes only after the build)."""

    def __init__(self) -> None:
        self.armed = False
        self.asked = 0

    def is_set(self) -> bool:
        if not self.armed:
            return False
        self.asked += 1
        return self.asked >= 3


def test_a_cancel_stops_the_field_build_midway_and_nothing_is_kept():
    crate = trimesh.creation.box(extents=(0.7, 0.9, 1.3))
    mesh = posed_mesh(
        crate.vertices, crate.faces, position=(2.5, 1.6, 1.1), rpy=(0.0, 0.0, 0.37), mode="solid"
    )
    scene = Scene(Room((0.0, 0.0, 0.0), (5.0, 3.2, 2.5)), (mesh,))
    problem = PlanningProblem(scene, (0.6, 1.6, 1.2, 0.0, 0.0, 0.0), GoalRegion((4.4, 1.6, 1.2), 0.3))
    cancel = _ArmedCancel()

    def sink(event: ProgressEvent) -> None:
        # Armed once the lower bound is done: the field is the next thing built.
        if event.kind is EventKind.STAGE_FINISHED and event.stage == "lower_bound":
            cancel.armed = True

    result = plan(problem, PlanOptions(seed=0, budget_s=60.0), cancel=cancel, progress=sink)
    assert cancel.armed and cancel.asked >= 3
    assert result.status.value in {"cancelled", "no_solution", "seed_only"}
    assert result.ocp_stage is None or not result.ocp_stage.starts
    # Stopped mid-build: no field of this scene exists (an OCP from the guide would have built and kept one).
    assert cached_bound(scene) is None
    assert np.isfinite(result.total_time_s)
