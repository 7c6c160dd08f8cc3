"""Where the servo's images come from and its commands go: a ROS 2 robot over Zenoh
(``RosCell``), or a plain camera and an arm driver (``DriverCell``). Both are what the env calls
to move (``AcchServoEnv.set_cell``): ``move_and_see(joints, physics)`` commands the pose within
the arm's limits, waits for the arm to arrive and for the first image after it, sets ``physics``
to the joints measured and returns the image.

Safety, the same for both (``services/world/arm_limits.py``): a target beyond a position limit is
refused and the arm holds; a command's duration keeps every joint under its velocity limit; no
fresh image within ``WATCHDOG_S`` of the arm's arrival: hold, say so, and wait on (the run stops
after ``--image-timeout``); a stop (the stop topic, a signal) holds the arm and ends the run.
"""

from __future__ import annotations

import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np

from services.errors import ServiceError, UsageError
from services.world.arm_limits import JointLimits, nearest_turn

from services.ros2 import msgs as ros_types
from services.ros2.msgs import CellError

WATCHDOG_S = 0.2              # no fresh image this long after the arm arrived: hold
ARRIVAL_RAD = np.radians(3.0)  # a joint this near its target has arrived (the sim's joint noise is 0.5 deg)
GOAL_FRAMES = 9               # the goal image: the median of this many frames at the grasp pose


class Stopped(ServiceError):
    """The run was stopped (a stop message or a signal); the arm holds."""


class Latest:
    """The latest value of a stream and its stamp, for one waiter at a time."""

    def __init__(self):
        self._cond = threading.Condition()
        self.value, self.stamp_ns, self.count = None, 0, 0

    def put(self, value, stamp_ns: int) -> None:
        with self._cond:
            self.value, self.stamp_ns, self.count = value, int(stamp_ns), self.count + 1
            self._cond.notify_all()

    def wait_after(self, after_ns: int, timeout_s: float, stop=lambda: False):
        """The latest value stamped after ``after_ns``, waiting at most ``timeout_s``; None if none."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self.stamp_ns <= after_ns and not stop():
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(min(left, 0.05))
            return None if stop() else self.value


class Cell:
    """What both cells share: the limits, the arrival, the watchdog, the goal image."""

    def __init__(self, names, limits: JointLimits, image_timeout_s: float = 10.0, say=print):
        self.names, self.limits = tuple(names), limits
        self.image_timeout_s = image_timeout_s
        self.say = say
        self.goal_image: np.ndarray | None = None
        self.empty_images: list[np.ndarray] = []      # the empty cell's views (the precise task's centring)
        self.stop_requested = False
        self.holds = 0
        self.last_command: tuple[np.ndarray, float, int] | None = None   # (positions, duration, stamp ns)
        self.image_source_ns = 0      # when the camera sent the latest image taken (its clock)
        self.counting = True          # each command's latency from the image it came from is kept
        self.latencies_ms: list[float] = []
        self.command_times: list[float] = []
        self.listeners: list = []     # recorders and viewers: on_command(names, positions, duration, ns), on_image(rgb, ns)

    # what a cell provides
    def joints(self) -> np.ndarray: raise NotImplementedError
    def command(self, positions: np.ndarray, duration_s: float) -> int: raise NotImplementedError
    def image_after(self, after_ns: int, timeout_s: float): raise NotImplementedError

    def hold(self, why: str) -> None:
        self.holds += 1
        self.say(f"servo: {why}: holding the arm")
        self.command(self.joints(), 0.0)

    def move_and_see(self, joints_target: np.ndarray, physics) -> np.ndarray:
        if self.stop_requested:
            raise Stopped("a stop was asked for; the arm holds")
        current = self.joints()
        target = nearest_turn(joints_target, current)
        beyond = self.limits.outside(target)
        if beyond:
            self.hold(f"the next pose would put {', '.join(beyond)} beyond the arm's limits")
            raise Stopped(f"the next pose lies beyond the arm's limits ({', '.join(beyond)}); the arm holds")
        duration = self.limits.command_duration(current, target)
        sent = self.command(target, duration)
        self.last_command = (target, duration, sent)
        if self.counting and self.image_source_ns:
            self.latencies_ms.append((sent - self.image_source_ns) / 1e6)
            self.command_times.append(time.perf_counter())
        for listener in self.listeners:
            listener.on_command(self.names, target, duration, sent)
        arrived = self.wait_arrival(target, sent, duration)
        image = self.fresh_image(arrived)
        joints = self.joints()
        physics.set_joints(joints)
        for listener in self.listeners:
            listener.on_joints(self.names, joints, time.time_ns())
            listener.on_image(image, time.time_ns())
        return image

    def wait_arrival(self, target: np.ndarray, sent_ns: int, duration_s: float) -> int:
        """When the arm reached ``target`` (ns): its joints within ``ARRIVAL_RAD``, or the
        command's duration and the watchdog's grace over, whichever first."""
        deadline = time.monotonic() + duration_s + WATCHDOG_S
        while time.monotonic() < deadline and not self.stop_requested:
            if np.all(np.abs(self.joints() - target) <= ARRIVAL_RAD):
                return time.time_ns()
            time.sleep(0.001)
        return time.time_ns()

    def fresh_image(self, after_ns: int) -> np.ndarray:
        waited = 0.0
        while True:
            image = self.image_after(after_ns, WATCHDOG_S)
            if image is not None:
                return image
            if self.stop_requested:
                raise Stopped("a stop was asked for; the arm holds")
            waited += WATCHDOG_S
            if waited == WATCHDOG_S:
                self.hold(f"no fresh image within {WATCHDOG_S * 1000:.0f} ms of the arm's arrival")
            if waited >= self.image_timeout_s:
                raise ServiceError(f"no image for {self.image_timeout_s:g} s: is the camera publishing "
                                   "(and on the topic given)? The arm holds")

    def median_frame(self) -> np.ndarray:
        """The median of ``GOAL_FRAMES`` fresh frames at the pose the arm stands in."""
        frames = []
        after = time.time_ns()
        while len(frames) < GOAL_FRAMES:
            image = self.image_after(after, max(1.0, self.image_timeout_s))
            if image is None:
                raise ServiceError("no image to record from: is the camera publishing?")
            frames.append(image)
            after = time.time_ns()
        return np.median(np.stack(frames), axis=0).astype(np.uint8)

    def record_goal(self, folder: Path) -> Path:
        """The goal image at the pose the arm stands in, with the joints, into ``folder``."""
        folder.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(folder / "goal.png"), self.median_frame()[..., ::-1])
        np.save(folder / "joints.npy", self.joints())
        return folder / "goal.png"

    def record_empty(self, folder: Path, name: str) -> Path:
        """One view of the empty cell at the pose the arm stands in: ``folder/name``."""
        folder.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(folder / name), self.median_frame()[..., ::-1])
        return folder / name

    def load_goal(self, folder: Path, size: int, empty_names=()) -> None:
        """The goal image (``folder/goal.png``) and the empty cell's views (``empty_names`` in
        ``folder``: the precise task's centring tells the object from them); UsageError naming
        what is missing and how to record it."""
        path = folder / "goal.png" if folder.is_dir() else folder
        self.goal_image = self._image_file(path, size, f"--goal {folder}: no goal image (goal.png) there; record it "
                                           f"once at the cell with acch-servo servo --record-goal {folder} (docs/real-arm.md)")
        missing = [name for name in empty_names if not (path.parent / name).is_file()]
        if missing:
            raise UsageError(f"--goal {folder}: no view of the empty cell ({', '.join(missing)}); take the object away "
                             f"and record them once with acch-servo servo --record-empty {path.parent} (docs/real-arm.md)")
        self.empty_images = [self._image_file(path.parent / name, size, "") for name in empty_names]

    @staticmethod
    def _image_file(path: Path, size: int, missing: str) -> np.ndarray:
        image = cv2.imread(str(path), cv2.IMREAD_COLOR) if path.is_file() else None
        if image is None:
            raise UsageError(missing or f"{path} is no image OpenCV can read; record it again")
        if image.shape[:2] != (size, size):
            raise UsageError(f"{path} is {image.shape[1]}x{image.shape[0]} pixels; the controller's camera gives "
                             f"{size}x{size}: record it again at this cell")
        return np.ascontiguousarray(image[..., ::-1])


class RosCell(Cell):
    """A ROS 2 robot: images and joint states in, JointTrajectory out, a stop topic."""

    def __init__(self, node, topics: dict, names, limits: JointLimits, size: int, **kw):
        super().__init__(names, limits, **kw)
        self.node, self.size = node, size
        self.images, self.states, self.truth = Latest(), Latest(), Latest()
        node.subscription(topics["image"], ros_types.IMAGE_TYPES, self._on_image)
        node.subscription(topics["joint_states"], ros_types.JOINT_STATE, self._on_joints)
        node.subscription(topics["stop"], ros_types.EMPTY, self._on_stop)
        if topics.get("truth"):
            node.subscription(topics["truth"], "std_msgs/msg/Float64MultiArray",
                              lambda _t, m, ns: self.truth.put(np.asarray(m.data, np.float64), ns))
        self.trajectory = node.publisher(topics["trajectory"], ros_types.JOINT_TRAJECTORY)

    def _on_image(self, typename, message, source_ns) -> None:
        try:
            rgb = ros_types.image_of(message, typename, self.size)
        except CellError as exc:
            self.node.refuse(exc)
            return
        self.images.put((rgb, source_ns), time.time_ns())    # fresh: received after the arm arrived

    def _on_joints(self, _typename, message, source_ns) -> None:
        try:
            self.states.put(ros_types.joints_of(message, self.names), source_ns)
        except CellError as exc:
            self.node.refuse(exc)

    def _on_stop(self, *_):
        self.stop_requested = True
        self.images.put(self.images.value, self.images.stamp_ns)      # wake a waiter

    def wait_for_arm(self, timeout_s: float) -> None:
        if self.states.wait_after(0, timeout_s) is None:
            raise ServiceError(f"no JointState of the arm's joints ({', '.join(self.names)}) within {timeout_s:g} s: "
                               "is the robot publishing (and on the topic given)?")

    def joints(self) -> np.ndarray:
        return self.states.value

    def command(self, positions: np.ndarray, duration_s: float) -> int:
        return self.trajectory.put(ros_types.trajectory_message(self.names, positions, duration_s))

    def image_after(self, after_ns: int, timeout_s: float):
        found = self.images.wait_after(after_ns, timeout_s, lambda: self.stop_requested)
        if found is None:
            return None
        rgb, self.image_source_ns = found
        return rgb


class OpenCvCamera:
    """A camera device (``/dev/video0``, ``0``) or a video file, through OpenCV: each frame the
    middle square, scaled to the controller's size, RGB."""

    def __init__(self, spec: str, size: int):
        source = int(spec) if spec.isdigit() else spec
        if isinstance(source, str) and not source.startswith("/dev/") and not Path(source).is_file():
            raise UsageError(f"--camera {spec}: no such device or video file")
        self.capture = cv2.VideoCapture(source)
        if not self.capture.isOpened():
            raise UsageError(f"--camera {spec}: OpenCV cannot open it (a camera device such as /dev/video0, or a video file)")
        self.size = size

    def read(self) -> np.ndarray | None:
        ok, frame = self.capture.read()
        if not ok:
            return None
        h, w = frame.shape[:2]
        side = min(h, w)
        square = frame[(h - side) // 2:(h - side) // 2 + side, (w - side) // 2:(w - side) // 2 + side]
        return np.ascontiguousarray(cv2.resize(square, (self.size, self.size), interpolation=cv2.INTER_AREA)[..., ::-1])

    def close(self) -> None:
        self.capture.release()


class DriverCell(Cell):
    """A plain camera and an ``ArmDriver``: each image read after the arm's command returned."""

    def __init__(self, camera: OpenCvCamera, driver, limits: JointLimits, **kw):
        super().__init__(driver.joint_names, limits, **kw)
        self.camera, self.driver = camera, driver

    def joints(self) -> np.ndarray:
        return np.asarray(self.driver.joints(), np.float64)

    def command(self, positions: np.ndarray, duration_s: float) -> int:
        now = time.time_ns()
        self.driver.command(positions, duration_s)
        return now

    def hold(self, why: str) -> None:
        self.holds += 1
        self.say(f"servo: {why}: holding the arm")
        self.driver.hold()

    def image_after(self, after_ns: int, timeout_s: float):
        image = self.camera.read()
        self.image_source_ns = time.time_ns()
        if image is None:
            print("servo: the camera gives no more frames", file=sys.stderr, flush=True)
            self.stop_requested = True
        return image
