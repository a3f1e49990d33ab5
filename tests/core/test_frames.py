"""Frames: hand-worked lab -> ENU/NED cases, with and without an origin and rotation, and back."""

from __future__ import annotations

import math

import numpy as np
import pytest

from kinopt.core.errors import InvalidRequestError
from kinopt.core.frames import Frame, FrameTransform


def test_default_ned_is_the_ros_to_px4_conversion() -> None:
    ned = FrameTransform(Frame.NED)
    # lab (1, 2, 3), taken as ENU (east 1, north 2, up 3): north 2, east 1, down -3
    np.testing.assert_allclose(ned.position([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0])
    # flying east at 1 m/s, climbing 0.5 m/s
    np.testing.assert_allclose(ned.vector([1.0, 0.0, 0.5]), [0.0, 1.0, -0.5])
    # facing +x (east) is yaw pi/2 in NED; facing +y (north) is 0; facing -x (west) is -pi/2
    np.testing.assert_allclose(ned.yaw([0.0, math.pi / 2, math.pi]), [math.pi / 2, 0.0, -math.pi / 2])
    # turning left (counter-clockwise) is a negative yaw rate in NED
    np.testing.assert_allclose(ned.yaw_rate([0.1, -0.2]), [-0.1, 0.2])


def test_ned_with_origin_and_rotation() -> None:
    # The autopilot's origin at lab (1, 1, 0); the lab's x axis points north (90 deg from east).
    t = FrameTransform(Frame.NED, (1.0, 1.0, 0.0), math.pi / 2)
    # lab (2, 1, 0.5) is 1 m along lab x from the origin: 1 m north, 0.5 m up
    np.testing.assert_allclose(t.position([2.0, 1.0, 0.5]), [1.0, 0.0, -0.5], atol=1e-12)
    # lab (1, 3, 0) is 2 m along lab y = west: east -2
    np.testing.assert_allclose(t.position([1.0, 3.0, 0.0]), [0.0, -2.0, 0.0], atol=1e-12)
    # facing lab +x = north: NED yaw 0; facing lab +y = west: -pi/2
    np.testing.assert_allclose(t.yaw([0.0, math.pi / 2]), [0.0, -math.pi / 2], atol=1e-12)
    # a velocity is rotated, not shifted
    np.testing.assert_allclose(t.vector([1.0, 0.0, 0.0]), [1.0, 0.0, 0.0], atol=1e-12)


def test_enu_with_origin_and_rotation() -> None:
    # Lab x axis 30 deg counter-clockwise from east, origin at lab (0, 0, 1).
    t = FrameTransform(Frame.ENU, (0.0, 0.0, 1.0), math.radians(30))
    c, s = math.cos(math.radians(30)), math.sin(math.radians(30))
    np.testing.assert_allclose(t.position([2.0, 0.0, 1.0]), [2 * c, 2 * s, 0.0], atol=1e-12)
    np.testing.assert_allclose(t.yaw(0.0), math.radians(30))
    np.testing.assert_allclose(t.yaw_rate(0.3), 0.3)


def test_back_to_lab_by_hand() -> None:
    ned = FrameTransform(Frame.NED)
    np.testing.assert_allclose(ned.position_to_lab([2.0, 1.0, -3.0]), [1.0, 2.0, 3.0])
    np.testing.assert_allclose(ned.yaw_to_lab(0.0), math.pi / 2)  # north in NED is lab +y
    t = FrameTransform(Frame.NED, (1.0, 1.0, 0.0), math.pi / 2)
    np.testing.assert_allclose(t.position_to_lab([1.0, 0.0, -0.5]), [2.0, 1.0, 0.5], atol=1e-12)
    np.testing.assert_allclose(t.yaw_to_lab(-math.pi / 2), math.pi / 2, atol=1e-12)


@pytest.mark.parametrize("frame", list(Frame))
def test_round_trip(frame: Frame, rng: np.random.Generator) -> None:
    t = FrameTransform(frame, (0.3, -1.2, 0.7), 2.1)
    p = rng.uniform(-5, 5, (20, 3))
    yaw = rng.uniform(-math.pi, math.pi, 20)
    np.testing.assert_allclose(t.position_to_lab(t.position(p)), p, atol=1e-12)
    np.testing.assert_allclose(t.vector_to_lab(t.vector(p)), p, atol=1e-12)
    back = t.yaw_to_lab(t.yaw(yaw))
    np.testing.assert_allclose(np.cos(back - yaw), 1.0, atol=1e-12)
    np.testing.assert_allclose(t.yaw_rate_to_lab(t.yaw_rate(yaw)), yaw)
    # distances are kept: the transform is rigid
    np.testing.assert_allclose(np.linalg.norm(t.vector(p), axis=1), np.linalg.norm(p, axis=1))


def test_bad_origin_names_the_field() -> None:
    with pytest.raises(InvalidRequestError) as e:
        FrameTransform(Frame.NED, (0.0, math.nan, 0.0))
    assert e.value.field == "origin_m"
