"""The ROS 2 messages a cell speaks, serialized as CDR by ``rosbags`` (its Jazzy type store also
gives each type's RIHS01 hash), and what they mean here.

In: ``sensor_msgs/msg/Image`` (rgb8, bgr8, rgba8, bgra8, mono8) or ``sensor_msgs/msg/CompressedImage``
(jpeg, png) from the gripper camera; ``sensor_msgs/msg/JointState`` of the arm. Out:
``trajectory_msgs/msg/JointTrajectory`` (one point, what a ros2_control joint-trajectory
controller takes). Recorded beside them, each step's decision: ``acch_servo_msgs/msg/ServoStep``
(its definition below; MCAP files carry it, so any reader can decode it).
"""

from __future__ import annotations

import functools
import math
import time

import cv2
import numpy as np

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
JOINT_STATE = "sensor_msgs/msg/JointState"
JOINT_TRAJECTORY = "trajectory_msgs/msg/JointTrajectory"
EMPTY = "std_msgs/msg/Empty"
SERVO_STEP = "acch_servo_msgs/msg/ServoStep"
IMAGE_TYPES = (IMAGE, COMPRESSED_IMAGE)

SERVO_STEP_MSG = """\
# one closed-loop step of acch-servo's controller (services/cell/controller.py)
std_msgs/Header header
int64 step
string phase
int64 state
int64 row
float64[] q_values
int8 action
float64 commanded_elevation_deg
float64 commanded_roll_deg
float64[] aim_mm
float64 roll_error_deg
float64 position_error_mm
"""
_CHANNELS = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1}


class CellError(ValueError):
    """A message this cell cannot use: ``reason`` (a word, counted) and one sentence."""

    def __init__(self, reason: str, sentence: str):
        super().__init__(sentence)
        self.reason = reason


@functools.lru_cache(maxsize=1)
def typestore():
    """ROS 2 Jazzy's types, and the project's own ServoStep."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore
    store = get_typestore(Stores.ROS2_JAZZY)
    store.register(get_types_from_msg(SERVO_STEP_MSG, SERVO_STEP))
    return store


def type_hash(typename: str) -> str:
    """The type's RIHS01 hash, as rmw_zenoh puts it in key expressions and tokens."""
    return typestore().hash_rihs01(typename)


def msgdef(typename: str) -> str:
    """The type's definition in ROS 2's .msg text with its dependencies (an MCAP schema)."""
    return typestore().generate_msgdef(typename, ros_version=2)[0]


def serialize(message, typename: str) -> bytes:
    return bytes(typestore().serialize_cdr(message, typename))


def deserialize(raw: bytes, typename: str):
    """A CDR payload as a message of ``typename``; CellError("malformed") when it is not one."""
    try:
        return typestore().deserialize_cdr(raw, typename)
    except Exception as exc:  # noqa: BLE001 - rosbags raises several kinds for a bad payload
        raise CellError("malformed", f"a payload that is no {typename} ({type(exc).__name__}: "
                        f"{str(exc)[:80] or 'cut short'})") from None


def new(typename: str, **fields):
    return typestore().types[typename](**fields)


def stamp(ns: int | None = None):
    ns = time.time_ns() if ns is None else int(ns)
    return new("builtin_interfaces/msg/Time", sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def nanoseconds(time_msg) -> int:
    return int(time_msg.sec) * 1_000_000_000 + int(time_msg.nanosec)


def header(ns: int | None = None, frame_id: str = ""):
    return new("std_msgs/msg/Header", stamp=stamp(ns), frame_id=frame_id)


# -- images ---------------------------------------------------------------------------------
def image_message(rgb: np.ndarray, ns: int | None = None, frame_id: str = "gripper_camera"):
    rgb = np.ascontiguousarray(rgb, np.uint8)
    h, w = rgb.shape[:2]
    return new(IMAGE, header=header(ns, frame_id), height=h, width=w, encoding="rgb8", is_bigendian=0,
               step=w * 3, data=rgb.reshape(-1))


def compressed_message(rgb: np.ndarray, ns: int | None = None, image_format: str = "jpeg", quality: int = 95,
                       frame_id: str = "gripper_camera"):
    ext, params = (".jpg", [cv2.IMWRITE_JPEG_QUALITY, quality]) if image_format == "jpeg" else (".png", [])
    ok, data = cv2.imencode(ext, np.ascontiguousarray(rgb[..., ::-1]), params)
    return new(COMPRESSED_IMAGE, header=header(ns, frame_id), format=image_format, data=data.reshape(-1))


def image_of(message, typename: str, size: int) -> np.ndarray:
    """The RGB image (``size`` x ``size``, uint8) an Image or CompressedImage holds; CellError
    ("encoding" or "size") naming what it holds instead."""
    if typename == COMPRESSED_IMAGE:
        rgb = cv2.imdecode(np.asarray(message.data, np.uint8), cv2.IMREAD_COLOR)
        if rgb is None:
            raise CellError("encoding", f"a CompressedImage of format {message.format!r} that OpenCV cannot "
                            "decode; send jpeg or png")
        rgb = rgb[..., ::-1]
    else:
        channels = _CHANNELS.get(message.encoding)
        if channels is None:
            raise CellError("encoding", f"an Image of encoding {message.encoding!r}; send one of "
                            f"{', '.join(_CHANNELS)}")
        h, w, row = int(message.height), int(message.width), int(message.step)
        data = np.asarray(message.data, np.uint8)
        if row < w * channels or data.size < h * row:
            raise CellError("malformed", f"an Image of {h}x{w} {message.encoding} with step {row} and "
                            f"{data.size} bytes of data")
        pixels = data[:h * row].reshape(h, row)[:, :w * channels].reshape(h, w, channels)
        rgb = {"rgb8": lambda p: p, "bgr8": lambda p: p[..., ::-1], "rgba8": lambda p: p[..., :3],
               "bgra8": lambda p: p[..., 2::-1], "mono8": lambda p: np.repeat(p, 3, axis=2)}[message.encoding](pixels)
    if rgb.shape[:2] != (size, size):
        raise CellError("size", f"an image of {rgb.shape[1]}x{rgb.shape[0]} pixels; the controller was trained "
                        f"on {size}x{size} (crop or scale the camera's stream to it)")
    return np.ascontiguousarray(rgb, np.uint8)


# -- the arm --------------------------------------------------------------------------------
def joint_state_message(names, positions, velocities=None, ns: int | None = None):
    positions = np.asarray(positions, np.float64)
    velocities = np.zeros_like(positions) if velocities is None else np.asarray(velocities, np.float64)
    return new(JOINT_STATE, header=header(ns), name=list(names), position=positions, velocity=velocities,
               effort=np.zeros(0, np.float64))


def joints_of(message, names) -> np.ndarray:
    """The positions (rad) of ``names`` in a JointState; CellError("joints") when one is missing."""
    have = list(message.name)
    missing = [n for n in names if n not in have]
    if missing or len(message.position) != len(have):
        raise CellError("joints", f"a JointState without the arm's joint(s) {', '.join(missing)} (it names "
                        f"{', '.join(have) or 'none'}); publish {', '.join(names)}" if missing else
                        f"a JointState of {len(have)} names and {len(message.position)} positions")
    positions = np.array([message.position[have.index(n)] for n in names], np.float64)
    if not np.isfinite(positions).all():
        raise CellError("malformed", "a JointState with a position that is not a number")
    return positions


def trajectory_message(names, positions, duration_s: float, ns: int | None = None):
    """One point: reach ``positions`` (rad) ``duration_s`` from now, at rest."""
    whole = int(math.floor(duration_s))
    point = new("trajectory_msgs/msg/JointTrajectoryPoint", positions=np.asarray(positions, np.float64),
                velocities=np.zeros(len(names)), accelerations=np.zeros(0), effort=np.zeros(0),
                time_from_start=new("builtin_interfaces/msg/Duration", sec=whole,
                                    nanosec=int(round((duration_s - whole) * 1e9)) % 1_000_000_000))
    return new(JOINT_TRAJECTORY, header=header(ns), joint_names=list(names), points=[point])


def trajectory_target(message, names) -> tuple[np.ndarray, float]:
    """(positions, seconds from start) of a JointTrajectory's last point, in ``names``' order;
    CellError("joints") when it names other joints or holds no point."""
    have = list(message.joint_names)
    if sorted(have) != sorted(names):
        raise CellError("joints", f"a JointTrajectory for joints {', '.join(have) or 'none'}; this arm's are "
                        f"{', '.join(names)}")
    if not message.points:
        raise CellError("malformed", "a JointTrajectory without a point")
    last = message.points[-1]
    if len(last.positions) != len(have):
        raise CellError("malformed", f"a trajectory point of {len(last.positions)} positions for {len(have)} joints")
    positions = np.array([last.positions[have.index(n)] for n in names], np.float64)
    if not np.isfinite(positions).all():
        raise CellError("malformed", "a trajectory point with a position that is not a number")
    return positions, nanoseconds(last.time_from_start) / 1e9


def servo_step_message(step: dict, ns: int | None = None):
    """A step of the controller (services/cell/controller.py's record) as a ServoStep."""
    return new(SERVO_STEP, header=header(ns), step=int(step["step"]), phase=str(step["phase"]),
               state=int(step["state"]), row=int(step["row"]), q_values=np.asarray(step["q_values"], np.float64),
               action=int(step["action"]), commanded_elevation_deg=float(step["elevation_deg"]),
               commanded_roll_deg=float(step["roll_deg"]), aim_mm=np.asarray(step["aim_mm"], np.float64),
               roll_error_deg=float(step.get("roll_error_deg", math.nan)),
               position_error_mm=float(step.get("position_error_mm", math.nan)))
