"""The ROS 2 names a cell uses, as flags ``servo`` and ``sim-robot`` share (defaults: what a
ros2_control cell of a 5-DOF arm with a joint-trajectory controller and a camera publishes)."""

from __future__ import annotations

import argparse
import os
import re

from services.errors import UsageError
from services.world.arm_limits import JOINT_NAMES

TOPICS = {  # flag -> (default, what it carries)
    "image": ("/camera/image_raw", "the gripper camera's images (sensor_msgs/msg/Image or CompressedImage)"),
    "joint_states": ("/joint_states", "the arm's sensor_msgs/msg/JointState"),
    "trajectory": ("/arm_controller/joint_trajectory", "the commands, trajectory_msgs/msg/JointTrajectory"),
    "stop": ("/acch_servo/stop", "std_msgs/msg/Empty: hold the arm and end the run"),
    "reset": ("/acch_servo/sim/reset", "std_msgs/msg/Empty: the simulated cell places its object anew"),
    "truth": ("/acch_servo/sim/truth", "the simulated cell's truth (object roll, roll error, position error)"),
}
_NAME = re.compile(r"^(/[A-Za-z_][A-Za-z0-9_]*)+$")
_JOINT = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def add_topic_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("ROS 2 (rmw_zenoh's conventions)")
    group.add_argument("--domain-id", type=int, default=int(os.environ.get("ROS_DOMAIN_ID", "0") or 0),
                       help="ROS domain id (default $ROS_DOMAIN_ID or 0)")
    for name, (default, what) in TOPICS.items():
        group.add_argument(f"--{name.replace('_', '-')}-topic", default=default, metavar="NAME",
                           help=f"{what} (default {default})")
    group.add_argument("--joint-names", default=",".join(JOINT_NAMES), metavar="A,B,C,D,E",
                       help="the arm's five joints, base to wrist roll, as its JointState names them "
                            f"(default {','.join(JOINT_NAMES)})")


def topics_of(args: argparse.Namespace) -> dict:
    topics = {name: getattr(args, f"{name}_topic") for name in TOPICS}
    topics["joint_names"] = tuple(n.strip() for n in args.joint_names.split(","))
    topics["domain_id"] = args.domain_id
    return topics


def check_topics(topics: dict) -> None:
    """One sentence for a name ROS 2 would refuse, a domain id outside 0..232, or joints that are
    not five."""
    if not 0 <= topics["domain_id"] <= 232:
        raise UsageError(f"--domain-id must lie in 0..232 (ROS 2's domains), got {topics['domain_id']}")
    for name in TOPICS:
        if not _NAME.match(topics[name]):
            raise UsageError(f"--{name.replace('_', '-')}-topic {topics[name]!r} is not a ROS 2 topic name "
                             "(/words/of/letters_digits_and_underscores)")
    joints = topics["joint_names"]
    if len(joints) != len(JOINT_NAMES) or not all(_JOINT.match(j) for j in joints) or len(set(joints)) != len(joints):
        raise UsageError(f"--joint-names must name the arm's {len(JOINT_NAMES)} joints, base to wrist roll, "
                         f"comma-separated (e.g. {','.join(JOINT_NAMES)}), got {','.join(joints)!r}")
