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
from dataclasses import dataclass

import numpy as np

from protocol.messages import N_ACTIONS

ACTIONS_DEG = ((0.0, 5.0), (0.0, -5.0), (5.0, 0.0), (5.0, 5.0), (5.0, -5.0))
assert len(ACTIONS_DEG) == N_ACTIONS, "the action table and the Q-table's width must agree"


MAX_TURNS_IN_PLACE = 8
RISE_DEG = 5.0
ROLL_STEP_DEG = 5.0     # a turn's, either way


def must_rise(steps_taken: int, max_steps: int, elevation_deg: float, goal_elevation_deg: float = 90.0) -> bool:
    """True when every step left is needed to reach the goal elevation (so: no turning in place)."""
    rises_needed = math.ceil(round((goal_elevation_deg - elevation_deg) / RISE_DEG, 6))
    return max_steps - steps_taken <= rises_needed


@dataclass(frozen=True)
class InPlace:
    """The arm's own turns in place since its last rise (its joint state's recent history): how
    many, the last one's direction (+1, -1; 0 for none) and whether they turned back already."""
    turns: int = 0
    last: int = 0
    turned_back: bool = False
    rose_turning: int = 0     # the last action rose and turned: which way (+1, -1; 0 otherwise)

    def after(self, action: int) -> "InPlace":
        direction = TURN_DIRECTION.get(int(action), 0)
        if direction == 0:
            # a rise: a new elevation, a new count
            return InPlace(rose_turning=RISE_TURN_DIRECTION.get(int(action), 0))
        back = self.last != 0 and direction != self.last
        return InPlace(self.turns + 1, direction, self.turned_back or back)

    def undoes_the_last_rise(self, action: int) -> bool:
        """True when ``action`` rises turning back the way the last rise turned."""
        return self.rose_turning != 0 and RISE_TURN_DIRECTION.get(int(action), 0) == -self.rose_turning

    def turns_back_again(self, action: int) -> bool:
        """True when ``action`` would turn back a second time at this elevation."""
        return self.turned_back and TURN_DIRECTION.get(int(action), 0) == -self.last


TURN_DIRECTION = {0: +1, 1: -1}    # the actions that turn in place, and which way
RISE_TURN_DIRECTION = {3: +1, 4: -1}   # the actions that rise and turn, and which way


def greedy_action(q_values: np.ndarray, in_place: InPlace = InPlace(), rise: bool = False,
                  no_rise_into_crash: bool = False, last_rise: bool = False) -> int:
    """argmax Q over the actions the greedy controller allows.

    Three rules about turning in place (actions 0 and 1), from the arm's own commanded poses:

    * at most ``MAX_TURNS_IN_PLACE`` (8, 40 deg) in a row, then rise (a tabular learner over
      aliased views believes that turning again draws a fresh view; the views follow the pose);
    * turning back is allowed once at each elevation (an overshoot's correction); wanting to
      turn back a second time means two views disagree about which way the goal lies, and the
      controller rises there instead, so no pose is visited more than twice: it cannot loop;
    * none when ``rise`` (``must_rise``: the steps left are all needed for the rises left), so
      every episode reaches elevation 90 within the step limit.

    And one about rising: a rise does not turn back the way the rise just before it turned (the
    next best action instead), so two aliased low views cannot alternate rise+5 and rise-5; but
    the rise that ends at the top (``last_rise``: the arm's commanded elevation one rise below it,
    the trained controller's) is the table's best, for no rise follows it to alternate with (the
    tea box's held-out roll 11.5 was refused rise+5 at elevation 85, the goal, turned about in
    place until the loop rule made it rise, and crashed 11.1 deg off).

    ``no_rise_into_crash`` (the trained controller's, ``GreedyPolicy``; not the exploring actor's):
    a rise whose Q-value is below 0 (the table expects a crash more than a goal after it) gives
    way to the best turn in place the rules above allow, if there is one: the view a turn on shows
    is the arm's one chance to find where rising is expected to reach the goal.
    Why each rule, measured: docs/default.md, "Why the tail went away".
    """
    q = np.array(q_values, dtype=np.float64)
    if rise or in_place.turns >= MAX_TURNS_IN_PLACE:
        q[0] = q[1] = -np.inf
    action = int(np.argmax(q))
    if not last_rise and in_place.undoes_the_last_rise(action):
        q[action] = -np.inf
        action = int(np.argmax(q))
    if in_place.turns_back_again(action):
        q[0] = q[1] = -np.inf
        action = int(np.argmax(q))
    if no_rise_into_crash and action not in TURN_DIRECTION and q[action] < 0.0:
        turns = [a for a in TURN_DIRECTION if np.isfinite(q[a]) and not in_place.turns_back_again(a)]
        if turns:
            action = max(turns, key=lambda a: q[a])
    return action
