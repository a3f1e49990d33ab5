"""Publish kinopt's ROS-shaped setpoints from a ROS 2 node (not run in CI: it needs a ROS 2 installation).

    kinopt export plan.json --format ros --out setpoints.json
    python3 examples/ros2_setpoints_node.py setpoints.json     # with ROS 2 sourced (rclpy, trajectory_msgs)

Publishes the whole ``nav_msgs/Path`` once (latched, for RViz) and the ``MultiDOFJointTrajectory`` once; a
controller (or MAVROS' ``setpoint_trajectory`` plugin) follows it from the header's stamp, which this node sets
to now. The JSON is ENU, as REP 103 and MAVROS expect (MAVROS converts to NED itself).
"""

from __future__ import annotations

import json
import sys

import rclpy  # type: ignore[import-not-found]
from geometry_msgs.msg import PoseStamped, Transform, Twist  # type: ignore[import-not-found]
from nav_msgs.msg import Path  # type: ignore[import-not-found]
from rclpy.duration import Duration  # type: ignore[import-not-found]
from rclpy.qos import DurabilityPolicy, QoSProfile  # type: ignore[import-not-found]
from rosidl_runtime_py.set_message import set_message_fields  # type: ignore[import-not-found]
from trajectory_msgs.msg import (  # type: ignore[import-not-found]
    MultiDOFJointTrajectory,
    MultiDOFJointTrajectoryPoint,
)


def main() -> None:
    doc = json.load(open(sys.argv[1]))  # noqa: SIM115
    rclpy.init()
    node = rclpy.create_node("kinopt_setpoints")
    latched = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    traj_pub = node.create_publisher(MultiDOFJointTrajectory, "kinopt/trajectory", latched)
    path_pub = node.create_publisher(Path, "kinopt/path", latched)
    now = node.get_clock().now()

    traj = MultiDOFJointTrajectory()
    src = doc["multi_dof_joint_trajectory"]
    traj.header.frame_id = src["header"]["frame_id"]
    traj.header.stamp = now.to_msg()
    traj.joint_names = src["joint_names"]
    for p in src["points"]:
        point = MultiDOFJointTrajectoryPoint()
        point.transforms = [Transform()]
        point.velocities = [Twist()]
        point.accelerations = [Twist()]
        set_message_fields(point.transforms[0], p["transforms"][0])
        set_message_fields(point.velocities[0], p["velocities"][0])
        set_message_fields(point.accelerations[0], p["accelerations"][0])
        tfs = p["time_from_start"]
        point.time_from_start = Duration(seconds=tfs["sec"], nanoseconds=tfs["nanosec"]).to_msg()
        traj.points.append(point)

    path = Path()
    path.header = traj.header
    for pose in doc["path"]["poses"]:
        stamped = PoseStamped()
        stamped.header.frame_id = pose["header"]["frame_id"]
        offset = pose["header"]["stamp"]["sec"] + 1e-9 * pose["header"]["stamp"]["nanosec"]
        stamped.header.stamp = (now + Duration(seconds=offset)).to_msg()
        set_message_fields(stamped.pose, pose["pose"])
        path.poses.append(stamped)

    traj_pub.publish(traj)
    path_pub.publish(path)
    node.get_logger().info(f"published {len(traj.points)} setpoints on kinopt/trajectory and kinopt/path")
    rclpy.spin(node)  # latched: keep them available to late subscribers


if __name__ == "__main__":
    main()
