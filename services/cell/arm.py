"""An arm without ROS: implement ``ArmDriver`` (one class), and ``acch-servo servo --arm
module:Class --camera /dev/video0`` drives it. The class is made with no arguments, or with
``--arm-arg`` strings given to its constructor.

    class MyKatana(ArmDriver):
        joint_names = ("pan", "lift1", "lift2", "lift3", "wrist_roll")   # the order positions come in

        def joints(self):                      # measured joint angles, rad, in joint_names' order
            return self.katana.read_angles()

        def command(self, positions, duration_s):   # reach them duration_s from now, at rest;
            self.katana.move_to(positions, duration_s)   # return once there (or at once: joints() tells)

        def hold(self):                         # stop where it stands
            self.katana.freeze()

The servo never commands a position beyond the limits (``services/world/arm_limits.py``; a real
arm's with ``--joint-limits``) nor faster than their velocities, and holds the arm (``hold``) when
its camera falls silent, a command would leave the limits, or a stop is asked for.
"""

from __future__ import annotations

import abc
import importlib

import numpy as np

from services.errors import UsageError
from services.world.arm_limits import JOINT_NAMES


class ArmDriver(abc.ABC):
    joint_names: tuple[str, ...] = JOINT_NAMES

    @abc.abstractmethod
    def joints(self) -> np.ndarray:
        """The measured joint angles (rad), in ``joint_names``' order."""

    @abc.abstractmethod
    def command(self, positions: np.ndarray, duration_s: float) -> None:
        """Move to ``positions`` (rad), arriving ``duration_s`` from now, at rest."""

    def hold(self) -> None:
        """Stop where the arm stands (by default: command the measured angles, at once)."""
        self.command(self.joints(), 0.0)

    def close(self) -> None:
        """Release the arm (by default nothing)."""


def load_driver(spec: str, args: list[str]) -> ArmDriver:
    """``module:Class`` made with ``args``; UsageError (one sentence) when it cannot be."""
    module_name, _, class_name = spec.partition(":")
    if not module_name or not class_name:
        raise UsageError(f"--arm {spec!r} must be module:Class (a class implementing services.cell.arm.ArmDriver)")
    try:
        cls = getattr(importlib.import_module(module_name), class_name)
    except (ImportError, AttributeError) as exc:
        raise UsageError(f"--arm {spec}: {exc}; put the module on PYTHONPATH") from None
    if not (isinstance(cls, type) and issubclass(cls, ArmDriver)):
        raise UsageError(f"--arm {spec} is not a subclass of services.cell.arm.ArmDriver")
    try:
        return cls(*args)
    except Exception as exc:  # noqa: BLE001 - the user's class: one sentence
        raise UsageError(f"--arm {spec} could not be made ({type(exc).__name__}: {exc})") from None
