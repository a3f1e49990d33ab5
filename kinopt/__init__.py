"""kinopt: minimum-time, verified kinodynamic trajectories for a drone in a known indoor lab.

The front door of the library::

    import kinopt

    problem, options = kinopt.load_request("examples/lab.json")
    result = kinopt.plan(problem, options)          # or kinopt.plan("examples/lab.json")
    print(result.status, result.duration_s, result.certificate.min_clearance_m)
    answer = kinopt.dump_result(result)              # the JSON the HTTP service answers
    sp = kinopt.setpoints(result, rate_hz=50, frame="ned")  # what a flight stack consumes (kinopt export)

Every name is imported on first use (module ``__getattr__``), so ``import kinopt`` and the SDK
(``kinopt.service.client``) stay light: casadi and FCL load only when something plans.
"""

from __future__ import annotations

from importlib import import_module
from typing import TYPE_CHECKING, Any

# name -> module that defines it
_EXPORTS: dict[str, str] = {
    # entry points
    "plan": "kinopt._api",
    "replan": "kinopt._api",
    "simulate": "kinopt._api",
    "load_request": "kinopt.planning.format",
    "dump_result": "kinopt.planning.format",
    "setpoints": "kinopt.planning.export",
    # the problem
    "PlanningProblem": "kinopt.core.problem",
    "GoalRegion": "kinopt.core.problem",
    "Objective": "kinopt.core.problem",
    "Scene": "kinopt.core.geometry.scene",
    "Room": "kinopt.core.geometry.scene",
    "Box": "kinopt.core.geometry.scene",
    "Sphere": "kinopt.core.geometry.scene",
    "Cylinder": "kinopt.core.geometry.scene",
    "RopePlane": "kinopt.core.geometry.scene",
    "MeshObstacle": "kinopt.core.geometry.mesh",
    "posed_mesh": "kinopt.core.geometry.mesh",
    "PointCloudObstacle": "kinopt.core.geometry.pointcloud",
    "posed_cloud": "kinopt.core.geometry.pointcloud",
    "MovingObstacle": "kinopt.core.geometry.moving",
    "Vehicle": "kinopt.core.vehicle",
    "Bounds": "kinopt.core.vehicle",
    "Body": "kinopt.core.vehicle",
    "BrokenMotor": "kinopt.core.vehicle",
    # the method
    "PlanOptions": "kinopt.planning.options",
    "PlannerKind": "kinopt.planning.options",
    "OCPOptions": "kinopt.ocp.options",
    "ContingencyMode": "kinopt.ocp.options",
    "ContingencyOptions": "kinopt.ocp.options",
    "CancelFlag": "kinopt.core.termination",
    # the solution
    "PlanResult": "kinopt.planning.result",
    "PlanStatus": "kinopt.core.status",
    "Trajectory": "kinopt.core.trajectory",
    "Certificate": "kinopt.core.certificate",
    # flying it: setpoints for a flight stack
    "Setpoints": "kinopt.core.setpoints",
    "Frame": "kinopt.core.frames",
    "FrameTransform": "kinopt.core.frames",
    "ExportFormat": "kinopt.planning.export",
    # replanning and simulation
    "CurrentPlan": "kinopt.planning.replan",
    "ReplanRequest": "kinopt.planning.replan",
    "ReplanResult": "kinopt.planning.replan",
    "Deviation": "kinopt.planning.simulation",
    "SimulationOptions": "kinopt.planning.simulation",
    "SimulationResult": "kinopt.planning.simulation",
    # after a rope strike
    "recover": "kinopt.planning.recovery",
    "resolve_branch": "kinopt.planning.recovery",
    "Recovery": "kinopt.planning.recovery",
    # errors
    "KinoptError": "kinopt.core.errors",
    "InvalidRequestError": "kinopt.core.errors",
    "ErrorDetail": "kinopt.core.errors",
}

# Literal, so that linters and IDEs see it; a test keeps it equal to _EXPORTS.
__all__ = [
    "__version__",
    "plan",
    "replan",
    "simulate",
    "load_request",
    "dump_result",
    "setpoints",
    "PlanningProblem",
    "GoalRegion",
    "Objective",
    "Scene",
    "Room",
    "Box",
    "Sphere",
    "Cylinder",
    "RopePlane",
    "MeshObstacle",
    "posed_mesh",
    "PointCloudObstacle",
    "posed_cloud",
    "MovingObstacle",
    "Vehicle",
    "Bounds",
    "Body",
    "BrokenMotor",
    "PlanOptions",
    "PlannerKind",
    "OCPOptions",
    "ContingencyMode",
    "ContingencyOptions",
    "CancelFlag",
    "PlanResult",
    "PlanStatus",
    "Trajectory",
    "Certificate",
    "Setpoints",
    "Frame",
    "FrameTransform",
    "ExportFormat",
    "CurrentPlan",
    "ReplanRequest",
    "ReplanResult",
    "Deviation",
    "SimulationOptions",
    "SimulationResult",
    "recover",
    "resolve_branch",
    "Recovery",
    "KinoptError",
    "InvalidRequestError",
    "ErrorDetail",
]


def _version() -> str:
    """The installed distribution's version: pyproject.toml is its only source."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("kinopt")
    except PackageNotFoundError:  # a source tree that was never installed
        return "0+unknown"


def __getattr__(name: str) -> Any:
    if name == "__version__":  # looked up on demand: reading package metadata costs ~20 ms
        value: Any = _version()
        globals()[name] = value
        return value
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'kinopt' has no attribute {name!r}")
    value = getattr(import_module(module), name)
    globals()[name] = value  # later lookups skip this function
    return value


def __dir__() -> list[str]:
    return sorted(__all__)


if TYPE_CHECKING:
    __version__: str
    from kinopt._api import plan, replan, simulate
    from kinopt.core.certificate import Certificate
    from kinopt.core.errors import ErrorDetail, InvalidRequestError, KinoptError
    from kinopt.core.frames import Frame, FrameTransform
    from kinopt.core.geometry.mesh import MeshObstacle, posed_mesh
    from kinopt.core.geometry.moving import MovingObstacle
    from kinopt.core.geometry.pointcloud import PointCloudObstacle, posed_cloud
    from kinopt.core.geometry.scene import Box, Cylinder, Room, RopePlane, Scene, Sphere
    from kinopt.core.problem import GoalRegion, Objective, PlanningProblem
    from kinopt.core.setpoints import Setpoints
    from kinopt.core.status import PlanStatus
    from kinopt.core.termination import CancelFlag
    from kinopt.core.trajectory import Trajectory
    from kinopt.core.vehicle import Body, Bounds, BrokenMotor, Vehicle
    from kinopt.ocp.options import ContingencyMode, ContingencyOptions, OCPOptions
    from kinopt.planning.export import ExportFormat, setpoints
    from kinopt.planning.format import dump_result, load_request
    from kinopt.planning.options import PlannerKind, PlanOptions
    from kinopt.planning.recovery import Recovery, recover, resolve_branch
    from kinopt.planning.replan import CurrentPlan, ReplanRequest, ReplanResult
    from kinopt.planning.result import PlanResult
    from kinopt.planning.simulation import Deviation, SimulationOptions, SimulationResult
