"""Recordings in MCAP with ROS 2 schemas: what a run saw and did, step by step, readable by the
``mcap`` library's reader (and Foxglove, ``ros2 bag``) and by ``rosbags``.

Topics (``TOPICS``): the camera's images (``sensor_msgs/msg/Image``), the arm's joint states
(``sensor_msgs/msg/JointState``), the commands (``trajectory_msgs/msg/JointTrajectory``), and
each step's decision (``acch_servo_msgs/msg/ServoStep``: the state id, its Q-table row and
Q-values, the action, the commanded pose, and the errors where they are known: in simulation).
Each message is the same CDR that goes on the wire (``services/ros2/msgs.py``); each schema its
type's .msg text (ros2msg), so a reader needs nothing of this project to decode them.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from services.errors import UsageError
from services.ros2 import msgs

TOPICS = {"/camera/image_raw": msgs.IMAGE, "/joint_states": msgs.JOINT_STATE,
          "/arm_controller/joint_trajectory": msgs.JOINT_TRAJECTORY, "/acch_servo/step": msgs.SERVO_STEP}
IMAGE_TOPIC, JOINTS_TOPIC, COMMAND_TOPIC, STEP_TOPIC = TOPICS


class Recorder:
    """An MCAP file being written; also a cell's listener (``on_command``, ``on_joints``,
    ``on_image``) and the controller's (``on_step``)."""

    def __init__(self, path: Path):
        from mcap.writer import CompressionType, Writer
        path = Path(path)
        if path.suffix != ".mcap":
            raise UsageError(f"--record {path}: give a file name ending in .mcap")
        if not path.parent.is_dir():
            raise UsageError(f"--record {path}: folder {path.parent} does not exist")
        self.path = path
        self._file = open(path, "wb")
        self._writer = Writer(self._file, compression=CompressionType.ZSTD)
        self._writer.start(profile="ros2", library="acch-servo")
        self._channels: dict[str, int] = {}
        self.counts = {topic: 0 for topic in TOPICS}

    def _channel(self, topic: str) -> int:
        if topic not in self._channels:
            typename = TOPICS[topic]
            schema = self._writer.register_schema(name=typename, encoding="ros2msg",
                                                  data=msgs.msgdef(typename).encode())
            self._channels[topic] = self._writer.register_channel(topic=topic, message_encoding="cdr",
                                                                  schema_id=schema)
        return self._channels[topic]

    def write(self, topic: str, message, ns: int) -> None:
        self._writer.add_message(self._channel(topic), log_time=int(ns), publish_time=int(ns),
                                 data=msgs.serialize(message, TOPICS[topic]), sequence=self.counts[topic])
        self.counts[topic] += 1

    # -- listeners --------------------------------------------------------------------------
    def on_image(self, rgb: np.ndarray, ns: int) -> None:
        self.write(IMAGE_TOPIC, msgs.image_message(rgb, ns), ns)

    def on_joints(self, names, positions, ns: int) -> None:
        self.write(JOINTS_TOPIC, msgs.joint_state_message(names, positions, ns=ns), ns)

    def on_command(self, names, positions, duration_s: float, ns: int) -> None:
        self.write(COMMAND_TOPIC, msgs.trajectory_message(names, positions, duration_s, ns), ns)

    def on_step(self, step: dict, ns: int) -> None:
        self.write(STEP_TOPIC, msgs.servo_step_message(step, ns), ns)

    def close(self) -> None:
        self._writer.finish()
        self._file.close()


def read(path: Path) -> list[tuple[str, int, object]]:
    """Every message of an acch-servo recording in log order: (topic, log time ns, message);
    UsageError (one sentence naming it) for a file that is not one."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    path = Path(path)
    if not path.is_file():
        raise UsageError(f"recording {path} does not exist")
    out = []
    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            for schema, channel, message in reader.iter_messages(log_time_order=True):
                expected = TOPICS.get(channel.topic)
                if expected is None or schema is None or schema.name != expected or channel.message_encoding != "cdr":
                    raise UsageError(f"recording {path} holds topic {channel.topic} of "
                                     f"{schema.name if schema else 'no schema'} ({channel.message_encoding}); an "
                                     f"acch-servo recording holds {', '.join(f'{t} ({n})' for t, n in TOPICS.items())}")
                out.append((channel.topic, message.log_time, msgs.deserialize(message.data, expected)))
    except (McapError, ValueError, OSError) as exc:
        if isinstance(exc, UsageError):
            raise
        raise UsageError(f"recording {path} is not an MCAP file this can read ({type(exc).__name__}: "
                         f"{str(exc)[:100]})") from None
    return out
