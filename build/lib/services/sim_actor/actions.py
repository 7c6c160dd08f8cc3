"""The action table of ``AcchServoEnv`` and the greedy choice over it (no MuJoCo needed here).

| action | dElevation | dRoll | note                         |
| ------ | ---------- | ----- | ---------------------------- |
| 0      | 0          | +5    | turn in place                |
| 1      | 0          | -5    | turn in place                |
| 2      | +5         | 0     | the paper's "action 3": rise |
| 3      | +5         | +5    | rise and turn                |
| 4      | +5         | -5    | rise and turn                |
"""

from __future__ import annotations

import math

import numpy as np

from protocol.messages import N_ACTIONS

ACTIONS_DEG = ((0.0, 5.0), (0.0, -5.0), (5.0, 0.0), (5.0, 5.0), (5.0, -5.0))
assert len(ACTIONS_DEG) == N_ACTIONS, "the action table and the Q-table's width must agree"


MAX_TURNS_IN_PLACE = 8
RISE_DEG = 5.0


def must_rise(steps_taken: int, max_steps: int, elevation_deg: float, goal_elevation_deg: float = 90.0) -> bool:
    """True when every step left is needed to reach the goal elevation (so: no turning in place)."""
    rises_needed = math.ceil(round((goal_elevation_deg - elevation_deg) / RISE_DEG, 6))
    return max_steps - steps_taken <= rises_needed


def greedy_action(q_values: np.ndarray, turns_in_place: int = 0, rise: bool = False) -> int:
    """argmax Q over the actions the greedy controller allows.

    Two rules, both about turning in place (actions 0 and 1):

    * at most ``MAX_TURNS_IN_PLACE`` (8, 40 deg) in a row, then rise. A tabular learner over
      aliased views believes that turning again draws a fresh view, so "turn until a confident
      view shows up" looks worth any number of steps; it is not (the views follow the pose);
    * none when ``rise`` (``must_rise``: the steps left are all needed for the rises left), so
      every episode reaches elevation 90 within the step limit.

    Turning straight back is allowed: it is how an overshoot near the top is corrected. (A
    third rule that forbade it, against dithering between two aliased states, made the tail
    of the errors: at elevation 85 a controller one step past the goal roll could only turn on,
    8 times, and rose 40-45 deg off; 37 of 360 rolls in run d8.)    """
    q = np.array(q_values, dtype=np.float64)
    if rise or turns_in_place >= MAX_TURNS_IN_PLACE:
        q[0] = q[1] = -np.inf
    return int(np.argmax(q))


def turns_after(turns_in_place: int, action: int) -> int:
    """The count of in-place turns in a row after taking ``action``."""
    return turns_in_place + 1 if int(action) in (0, 1) else 0
