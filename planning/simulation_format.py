"""The simulation events format (``kinopt simulate --events``): obstacle deviations and replanning settings, and
their conversion to the core :class:`~kinopt.planning.simulation.Deviation`."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import ConfigDict, Field, Strict, model_validator

from kinopt.core.errors import InvalidRequestError
from kinopt.core.geometry.moving import AfterLast
from kinopt.core.geometry.scene import Scene
from kinopt.planning.format import (
    MAX_MAGNITUDE,
    MAX_WAYPOINTS,
    NAME_MAX_LENGTH,
    Num,
    Vec3,
    WaypointModel,
    _beyond_schema,
    _increasing,
    _Model,
    _one_of,
)
from kinopt.planning.simulation import Deviation

MAX_EVENTS = 100


class DeviationModel(_Model):
    """At ``time_s`` the moving obstacle named ``obstacle`` leaves its prediction: from where it truly is it
    moves at ``velocity`` [m/s] (until ``until_s``, then holds; without, until it has left the room), or along
    ``waypoints`` (all later than ``time_s``) and then ``after``."""

    # Exactly one of velocity and waypoints: the JSON Schema says so too (oneOf).
    model_config = ConfigDict(json_schema_extra=_one_of("velocity", "waypoints"))

    time_s: Annotated[float, Strict(), Field(ge=0, le=MAX_MAGNITUDE)]
    obstacle: str = Field(
        min_length=1,
        max_length=NAME_MAX_LENGTH,
        description="name of a moving obstacle of the request (not expressible in JSON Schema: an unknown name "
        "is an error naming the event)",
    )
    velocity: Vec3 | None = None
    until_s: Num | None = Field(
        default=None, description="when it stops [s]: later than time_s (not expressible in JSON Schema)"
    )
    waypoints: list[WaypointModel] | None = Field(
        default=None,
        min_length=1,
        max_length=MAX_WAYPOINTS,
        description="times strictly increasing and all later than time_s (not expressible in JSON Schema)",
    )
    after: Literal["hold", "leave"] = "hold"

    @model_validator(mode="after")
    def _one_motion(self) -> DeviationModel:
        if (self.velocity is None) == (self.waypoints is None):
            raise ValueError("give exactly one of velocity or waypoints")
        if self.waypoints is not None:
            ts = [w.t for w in self.waypoints]
            if ts[0] <= self.time_s or not _increasing(ts):
                raise _beyond_schema("waypoint_order", "waypoint times must increase and follow time_s")
        if self.until_s is not None and self.until_s <= self.time_s:
            raise _beyond_schema("until_order", "until_s must follow time_s")
        return self


class EventsModel(_Model):
    """What happens during a simulated flight: obstacle deviations, and the replanning settings."""

    events: list[DeviationModel] = Field(default_factory=list, max_length=MAX_EVENTS)
    start_delay_s: Annotated[float, Strict(), Field(ge=0, le=10)] = 0.4
    deadline_s: Annotated[float, Strict(), Field(gt=0, le=60)] | None = None
    retry_s: Annotated[float, Strict(), Field(gt=0, le=60)] = 1.0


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
