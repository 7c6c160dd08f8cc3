"""The arm model's joints and their limits: what a driver of the arm may command.

The scene's XML (``katana_scene.xml``, kept byte for byte: every palette and checkpoint is of its
scene) gives the joints no ranges, so the limits live here. They are the model's: its kinematics
(``KatanaPhysics.inverse_kinematics``) swings the lift joints further than a real Katana 6M's do,
and these ranges hold every built-in object's workspace (elevations 0..90, every roll, aims 40 mm
off the object's place), each joint followed continuously from the start pose, with a margin of
about 10 deg (tests/test_cell.py measures it). A real arm's own limits (its URDF's, its
ros2_control configuration's) come in with ``acch-servo servo --joint-limits FILE.json``.

Velocities: at most ``velocity`` rad/s per joint. A command's duration is chosen so that a
rest-to-rest cubic (what a joint-trajectory controller interpolates from one point at rest to the
next) peaks at most at that: 1.5x the mean speed (``command_duration``).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

JOINT_NAMES = ("pan", "lift1", "lift2", "lift3", "wrist_roll")   # the scene's, in its order
CUBIC_PEAK = 1.5          # a rest-to-rest cubic's peak speed over its mean


@dataclass(frozen=True)
class JointLimits:
    names: tuple[str, ...]
    lower: np.ndarray         # rad
    upper: np.ndarray         # rad
    velocity: np.ndarray      # rad/s

    def outside(self, positions: np.ndarray) -> list[str]:
        """The joints ``positions`` puts beyond a limit, each as "lift1 3.40 > 3.32 rad"."""
        out = []
        for name, q, lo, hi in zip(self.names, positions, self.lower, self.upper):
            if not math.isfinite(q) or q < lo or q > hi:
                out.append(f"{name} {q:.2f} {'<' if q < lo else '>'} {lo if q < lo else hi:.2f} rad")
        return out

    def command_duration(self, current: np.ndarray, target: np.ndarray, shortest_s: float = 0.0) -> float:
        """Seconds for a move from ``current`` to ``target`` whose peak speed stays within every
        joint's velocity limit (at least ``shortest_s``)."""
        need = CUBIC_PEAK * np.abs(np.asarray(target) - np.asarray(current)) / self.velocity
        return float(max(shortest_s, need.max(initial=0.0)))


def _deg(*values) -> np.ndarray:
    return np.radians(np.array(values, np.float64))


MODEL_LIMITS = JointLimits(JOINT_NAMES, lower=_deg(-30.0, -60.0, -5.0, -350.0, -200.0),
                           upper=_deg(30.0, 330.0, 185.0, 100.0, 200.0), velocity=np.full(5, 2.0))


def nearest_turn(target: np.ndarray, current: np.ndarray) -> np.ndarray:
    """Each joint's target angle (known modulo a turn, as the kinematics gives it) where it lies
    nearest the joint's current angle: a joint never turns the long way round."""
    target, current = np.asarray(target, np.float64), np.asarray(current, np.float64)
    return current + (target - current + math.pi) % (2.0 * math.pi) - math.pi


def load_limits(path: Path, names=JOINT_NAMES) -> JointLimits:
    """A real arm's limits: JSON ``{"joint": {"lower": rad, "upper": rad, "velocity": rad/s}, ...}``
    for every joint in ``names``; ValueError (one sentence naming the file) otherwise."""
    try:
        data = json.loads(Path(path).read_text())
        rows = [data[name] for name in names]
        lower, upper, velocity = (np.array([float(r[k]) for r in rows]) for k in ("lower", "upper", "velocity"))
    except OSError as exc:
        raise ValueError(f"joint limits file {path} cannot be read ({exc.strerror})") from None
    except (ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"joint limits file {path} must map each of {', '.join(names)} to its lower, upper "
                         f"(rad) and velocity (rad/s) ({type(exc).__name__}: {exc})") from None
    if not (np.isfinite(lower).all() and np.isfinite(upper).all() and (upper > lower).all() and (velocity > 0).all()):
        raise ValueError(f"joint limits file {path}: every lower must lie below its upper and every velocity be > 0")
    return JointLimits(tuple(names), lower, upper, velocity)
