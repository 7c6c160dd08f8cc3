"""``acch-servo sim-robot``: the simulated cell as a ROS 2 robot over Zenoh.

It publishes the gripper camera's images (``sensor_msgs/msg/Image``, or ``CompressedImage`` with
``--image-format jpeg|png``) and the arm's ``sensor_msgs/msg/JointState`` at ``--rate`` Hz, and
follows the ``trajectory_msgs/msg/JointTrajectory`` commands it is sent: each command's last
point, reached after its ``time_from_start`` (times ``--time-scale``; 0: at once), with the joint
noise of the simulator drawn anew (``--noise-deg``), then an image of the new pose through the
camera model (the camera flags, as ``acch-servo render``'s) and the joint state. A command beyond
the arm model's limits is refused (counted, said once) and the arm holds. On
``/acch_servo/sim/reset`` (``std_msgs/msg/Empty``) the object takes a new roll and placement
(``--object-roll``, ``--placement-offset-mm``, else drawn from ``--seed``); after every move it
publishes the truth a real cell never has on ``/acch_servo/sim/truth`` (``std_msgs/msg/
Float64MultiArray``: object roll, roll error deg, position error mm), for recordings and tests.

    acch-servo router -l tcp/127.0.0.1:7447 --open &
    acch-servo sim-robot -e tcp/127.0.0.1:7447 --object milk-pack
"""

from __future__ import annotations

import argparse
import math
import queue
import sys
import time

import numpy as np

from services.errors import UsageError
from services.ros2 import msgs
from services.ros2.msgs import CellError

from .topics import add_topic_arguments, check_topics, topics_of

START_POSE = (0.0, 0.0)          # elevation, gripper roll: where an episode starts


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from services.env.tasks import TASKS
    from services.recipes import DEFAULT_ALGO, RECIPES
    from services.session import add_session_arguments
    from services.world.camera import add_arguments as camera_flags

    parser.add_argument("--object", default=None, metavar="NAME|FOLDER", help="the object on the turntable "
                        "(default milk-pack)")
    parser.add_argument("--task", choices=TASKS, default=RECIPES[DEFAULT_ALGO].task,
                        help=f"whose cell: the paper's or the precise task's (default {RECIPES[DEFAULT_ALGO].task})")
    parser.add_argument("--object-roll", type=float, default=None, metavar="DEG",
                        help="the object's roll (default: drawn at start and at every reset)")
    parser.add_argument("--placement-radius-mm", type=float, default=0.0, metavar="MM",
                        help="the precise task's cell: the object anywhere this near its place, drawn at every "
                             "reset (default 0: at its place, or --placement-offset-mm)")
    parser.add_argument("--empty", action="store_true",
                        help="the object taken away: the empty cell, for acch-servo servo --record-empty")
    parser.add_argument("--noise-deg", type=float, default=0.5, help="joint noise sigma per command (default 0.5)")
    parser.add_argument("--rate", type=float, default=30.0, help="images and joint states per second (default 30)")
    parser.add_argument("--time-scale", type=float, default=1.0,
                        help="a command takes its time_from_start times this (default 1; 0: at once)")
    parser.add_argument("--image-format", choices=("raw", "jpeg", "png"), default="raw",
                        help="raw: sensor_msgs/msg/Image rgb8; jpeg or png: CompressedImage (default raw)")
    parser.add_argument("--start-pose", choices=("start", "grasp"), default="start",
                        help="where the arm stands at start: an episode's start (elevation 0, roll 0), or the "
                             "grasp pose of the object at its place and roll 0 (to record the goal image at)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the noise and of the drawn placements")
    add_topic_arguments(parser)
    camera_flags(parser)
    add_session_arguments(parser)


class SimRobot:
    """The cell (its physics and camera), the node, and the commands waiting to be followed."""

    def __init__(self, args, env, camera, node, topics: dict):
        from services.world.arm_limits import MODEL_LIMITS
        self.args, self.env, self.physics, self.camera, self.node = args, env, env.physics, camera, node
        self.rng = np.random.default_rng(args.seed)
        self.limits = MODEL_LIMITS
        self.names = topics["joint_names"]
        self.commands: queue.SimpleQueue = queue.SimpleQueue()
        image_type = msgs.IMAGE if args.image_format == "raw" else msgs.COMPRESSED_IMAGE
        self.image_pub = node.publisher(topics["image"], image_type)
        self.joints_pub = node.publisher(topics["joint_states"], msgs.JOINT_STATE)
        self.truth_pub = node.publisher(topics["truth"], "std_msgs/msg/Float64MultiArray")
        node.subscription(topics["trajectory"], msgs.JOINT_TRAJECTORY, self._on_trajectory)
        node.subscription(topics["reset"], msgs.EMPTY, lambda *_: self.commands.put(("reset", None, 0.0)))
        self.moves = 0

    def _on_trajectory(self, _typename, message, _source_ns) -> None:
        try:
            positions, seconds = msgs.trajectory_target(message, self.names)
        except CellError as exc:
            self.node.refuse(exc)
            return
        beyond = self.limits.outside(positions)
        if beyond:
            self.node.refuse(CellError("limits", f"a trajectory beyond the arm's limits ({', '.join(beyond)})"))
            return
        self.commands.put(("move", positions, seconds))

    def reset(self) -> None:
        args, physics = self.args, self.physics
        roll = float(self.rng.uniform(0.0, 360.0)) if args.object_roll is None else args.object_roll
        physics.set_object_roll(roll)
        self.object_roll = roll
        if args.placement_radius_mm > 0:
            r, a = args.placement_radius_mm * math.sqrt(self.rng.random()), self.rng.uniform(0, 2 * math.pi)
            physics.set_placement((r * math.cos(a), r * math.sin(a)))

    def move(self, positions: np.ndarray, seconds: float) -> None:
        if seconds > 0 and self.args.time_scale > 0:
            time.sleep(seconds * self.args.time_scale)
        noise = self.rng.normal(0.0, math.radians(self.args.noise_deg), positions.shape) if self.args.noise_deg else 0.0
        self.physics.set_joints(positions + noise)
        self.moves += 1

    def publish(self) -> None:
        from services.world.camera import apply
        physics = self.physics
        joints = physics.joints()
        self.joints_pub.put(msgs.joint_state_message(self.names, joints))
        rgb = apply(physics.render_empty() if self.args.empty else physics.render(), self.camera, self.rng)
        self.image_pub.put(msgs.image_message(rgb) if self.args.image_format == "raw" else
                           msgs.compressed_message(rgb, image_format=self.args.image_format))
        error = self.env.roll_error(physics.achieved_pose().gripper_roll_deg, self.object_roll)[0]
        truth = msgs.new("std_msgs/msg/Float64MultiArray",
                         layout=msgs.new("std_msgs/msg/MultiArrayLayout", dim=[], data_offset=0),
                         data=np.array([self.object_roll, error, physics.grasp_offset_m() * 1000.0]))
        self.truth_pub.put(truth)

    def run(self) -> None:
        period = 1.0 / self.args.rate
        next_beat = time.monotonic()
        while True:
            try:
                kind, positions, seconds = self.commands.get(timeout=max(0.0, next_beat - time.monotonic()))
            except queue.Empty:
                self.publish()
                next_beat = time.monotonic() + period
                continue
            if kind == "reset":
                self.reset()
            else:
                self.move(positions, seconds)
            self.publish()
            next_beat = time.monotonic() + period


def _check(args) -> None:
    for name in ("rate", "noise_deg", "time_scale", "placement_radius_mm"):
        value = getattr(args, name)
        if not math.isfinite(value) or value < 0 or (name == "rate" and not 0 < value <= 1000):
            raise UsageError(f"--{name.replace('_', '-')} must be a number >= 0 (--rate in 0..1000), got {value:g}")
    if args.object_roll is not None and not math.isfinite(args.object_roll):
        raise UsageError("--object-roll must be a finite number of degrees")


def run(args: argparse.Namespace) -> int:
    from services.session import open_session
    from services.world.camera import from_args
    from services.env.acch_servo import AcchServoEnv
    from services.world.physics import checked_object
    from services.ros2.rmw_zenoh import RosNode

    _check(args)
    topics = topics_of(args)
    check_topics(topics)
    camera, placement = from_args(args)
    task_object = checked_object(args.object)
    env = AcchServoEnv(object=task_object, task=args.task, joint_noise_deg=0.0)   # the cell, and its truth
    physics = env.physics
    physics.set_mount(camera.mount_tilt_deg, camera.mount_offset_mm)
    physics.set_placement(placement)
    session = open_session(args, "sim-robot")
    node = RosNode(session, "acch_sim_robot", args.domain_id)
    robot = SimRobot(args, env, camera, node, topics)
    robot.reset()
    if args.start_pose == "grasp":
        physics.set_object_roll(0.0)
        robot.object_roll = 0.0
        physics.set_placement((0.0, 0.0))
        physics.set_joints(physics.inverse_kinematics(90.0, env.goal_rolls(0.0)[0]))
    else:
        physics.set_joints(physics.inverse_kinematics(*START_POSE))
    print(f"sim-robot: {task_object.name} ({args.task} cell), publishing {topics['image']} and "
          f"{topics['joint_states']}, following {topics['trajectory']} on ROS domain {args.domain_id}", flush=True)
    try:
        robot.run()
    except KeyboardInterrupt:
        pass
    finally:
        print(f"sim-robot: stopped after {robot.moves} moves; refused {node.refused or 'nothing'}",
              file=sys.stderr, flush=True)
        node.close()
        session.close()
        env.close()
    return 0
