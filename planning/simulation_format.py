"""The simulation events format (``kinopt simulate --events``): obstacle deviations and replanning settings, and
their conversion to the core :class:`~kinopt.planning.simulation.Deviation`."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from kinopt.core.errors import InvalidRequestError
from kinopt.core.geometry.moving import AfterLast
from kinopt.core.geometry.scene import Scene
from kinopt.planning.format import MAX_WAYPOINTS, Vec3, WaypointModel, _Model
from kinopt.planning.simulation import Deviation


class DeviationModel(_Model):
    """At ``time_s`` the moving obstacle named ``obstacle`` leaves its prediction: from where it truly is it
    moves at ``velocity`` [m/s] (until ``until_s``, then holds; without, until it has left the room), or along
    ``waypoints`` (all later than ``time_s``) and then ``after``."""

    time_s: float = Field(ge=0)
    obstacle: str
    velocity: Vec3 | None = None
    until_s: float | None = None
    waypoints: list[WaypointModel] | None = Field(default=None, min_length=1, max_length=MAX_WAYPOINTS)
    after: Literal["hold", "leave"] = "hold"

    @model_validator(mode="after")
    def _one_motion(self) -> DeviationModel:
        if (self.velocity is None) == (self.waypoints is None):
            raise ValueError("give exactly one of velocity or waypoints")
        if self.waypoints is not None:
            ts = [w.t for w in self.waypoints]
            if ts[0] <= self.time_s or any(b <= a for a, b in zip(ts, ts[1:], strict=False)):
                raise ValueError("waypoint times must increase and follow time_s")
        if self.until_s is not None and self.until_s <= self.time_s:
            raise ValueError("until_s must follow time_s")
        return self


class EventsModel(_Model):
    """What happens during a simulated flight: obstacle deviations, and the replanning settings."""

    events: list[DeviationModel] = Field(default_factory=list, max_length=100)
    start_delay_s: float = Field(default=0.4, ge=0, le=10)
    deadline_s: float | None = Field(default=None, gt=0, le=60)
    retry_s: float = Field(default=1.0, gt=0, le=60)


def to_deviations(model: EventsModel, scene: Scene) -> tuple[Deviation, ...]:
    """Core deviations of a validated events file; an unknown obstacle name is an error naming the event."""
    names = {ob.name for ob in scene.moving}
    out = []
    for i, ev in enumerate(model.events):
        if ev.obstacle not in names:
            raise InvalidRequestError(
                f"no moving obstacle named {ev.obstacle!r} (names: {sorted(names)})", f"events.{i}.obstacle"
            )
        out.append(
            Deviation(
                ev.time_s,
                ev.obstacle,
                ev.velocity,
                ev.until_s,
                tuple((w.t, w.position) for w in ev.waypoints or ()),
                AfterLast(ev.after),
            )
        )
    return tuple(out)
