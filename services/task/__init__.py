"""The visual-servoing task (paper sections 3 and 6.1), apart from the physics: what counts as
the goal, the rewards, the error measures and the defaults; the action table and the
controller's rules are in ``actions.py``. The simulation actor (which acts on the task) and the
learner (which reasons about it) both import this package, and it imports no service: no MuJoCo
here; ``services/env/acch_servo.py`` puts the task and the physics (``services/world/physics.py``) together as the
Gymnasium environment.

Defaults, with the reasons in docs/calibration.md and docs/system.md:

* joint noise sigma 0.5 deg on each joint (the paper adds noise but gives no figure);
* at most 100 steps an episode;
* goal: the final image turned by at most 2.5 deg (half a roll step) against the goal image;
* rewards +1 goal, -1 crash, 0 otherwise (the paper's), minus a step cost of 0.03 on every
  step, which makes turning in place for ever (-0.03 / (1 - 0.98) = -1.5 at gamma 0.98) worse
  than a crash. ``PAPER_REWARDS`` has no step cost: what the paper's own methods learn from.
"""

from __future__ import annotations

from dataclasses import dataclass

GOAL_ELEVATION_DEG = 90.0
DEFAULT_JOINT_NOISE_DEG = 0.5
DEFAULT_MAX_STEPS = 100
DEFAULT_GOAL_TOLERANCE_DEG = 2.5
DEFAULT_STEP_COST = 0.03


@dataclass(frozen=True)
class Rewards:
    goal: float = 1.0
    crash: float = -1.0
    intermediate: float = 0.0
    step_cost: float = DEFAULT_STEP_COST  # subtracted from every step's reward

    def __post_init__(self):
        if not 0.0 <= self.step_cost <= 1.0:
            raise ValueError(f"step_cost must lie in 0..1, got {self.step_cost!r}")


PAPER_REWARDS = Rewards(step_cost=0.0)


def default_step_cost(algo: str) -> float:
    """The step cost each learning rule is trained with: the paper's rewards for its own methods."""
    return DEFAULT_STEP_COST if algo in ("dyna", "hindsight") else PAPER_REWARDS.step_cost


@dataclass(frozen=True)
class GoalCheck:
    """How the final image is compared with the goal image (docs/calibration.md).

    A finer ACCH than the state's (36 angle bins of 5 deg, radius 12 px) over the camera's
    disk. Goal: the rotation read from the two ACCHs' angular harmonics
    (``services.acch.rotation_deg``) is at most ``tolerance_deg``, and their coherence
    (``services.acch.coherence``: how alike they are up to a rotation) at least
    ``min_coherence`` (the same view, not another face turned into line). A tolerance of 2.5
    deg, half a roll step, makes exactly one reachable gripper roll a goal for almost every
    object roll: the nearest one.

    (Why coherence and not an L1 distance: docs/calibration.md.)
    """
    radius: float = 12.0
    n_angle_bins: int = 36
    tolerance_deg: float = DEFAULT_GOAL_TOLERANCE_DEG
    min_coherence: float = 0.5

    def is_goal(self, rotation_deg: float, coherence: float) -> bool:
        return abs(rotation_deg) <= self.tolerance_deg and coherence >= self.min_coherence


def roll_error_deg(gripper_roll_deg: float, object_roll_deg: float, period: float = 180.0) -> float:
    """Distance between two rolls modulo ``period`` (180: grasp error in [0, 90])."""
    d = (gripper_roll_deg - object_roll_deg) % period
    return float(min(d, period - d))
