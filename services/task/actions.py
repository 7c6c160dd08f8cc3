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
    many, the last one's direction (+1, -1; 0 for none) and whether they turned back already;
    and, for the trained controller (``after`` given the Q-values it acted on), where it stands
    against the elevation's first pose (``offset``, in turns), the best rise the table valued at
    the poses it left (``best``: value, offset, action) and whether it is going back there
    (``returning``)."""
    turns: int = 0
    last: int = 0
    turned_back: bool = False
    rose_turning: int = 0     # the last action rose and turned: which way (+1, -1; 0 otherwise)
    offset: int = 0
    best: tuple | None = None
    returning: bool = False

    def after(self, action: int, q_values=None, last_rise: bool = False) -> "InPlace":
        direction = TURN_DIRECTION.get(int(action), 0)
        if direction == 0:
            # a rise: a new elevation, a new count
            return InPlace(rose_turning=RISE_TURN_DIRECTION.get(int(action), 0))
        back = self.last != 0 and direction != self.last
        # only the way back to the best rise turns back a second time (``greedy_action``); on it,
        # the rise it goes back to stays the one it set out for
        returning = self.returning or self.turns_back_again(action)
        best = self.best
        if q_values is not None and not returning:
            value, rise = self.best_rise(q_values, last_rise)
            if best is None or value > best[0]:
                best = (value, self.offset, rise)
        return InPlace(self.turns + 1, direction, self.turned_back or back, 0, self.offset + direction, best, returning)

    def way_back(self, rise: bool = False) -> int:
        """The next action back to the best rise (``best``): a turn towards its pose, or the rise
        there (at once when ``rise``: the steps left are all needed for rising)."""
        _, offset, best_rise = self.best
        if rise or self.offset == offset:
            return best_rise
        return 0 if offset > self.offset else 1

    def best_rise(self, q_values, last_rise: bool = False) -> tuple[float, int]:
        """(Q-value, action) of the best rise allowed here."""
        allowed = [a for a in RISE_ACTIONS if last_rise or not self.undoes_the_last_rise(a)]
        action = max(allowed, key=lambda a: q_values[a])
        return float(q_values[action]), action

    def undoes_the_last_rise(self, action: int) -> bool:
        """True when ``action`` rises turning back the way the last rise turned."""
        return self.rose_turning != 0 and RISE_TURN_DIRECTION.get(int(action), 0) == -self.rose_turning

    def turns_back_again(self, action: int) -> bool:
        """True when ``action`` would turn back a second time at this elevation."""
        return self.turned_back and TURN_DIRECTION.get(int(action), 0) == -self.last


TURN_DIRECTION = {0: +1, 1: -1}    # the actions that turn in place, and which way
RISE_TURN_DIRECTION = {3: +1, 4: -1}   # the actions that rise and turn, and which way
RISE_ACTIONS = tuple(a for a, (d_elevation, _) in enumerate(ACTIONS_DEG) if d_elevation > 0)   # 2, 3, 4


def greedy_action(q_values: np.ndarray, in_place: InPlace = InPlace(), rise: bool = False,
                  no_rise_into_crash: bool = False, last_rise: bool = False) -> int:
    """argmax Q over the actions the greedy controller allows.

    Three rules about turning in place (actions 0 and 1), from the arm's own commanded poses:

    * at most ``MAX_TURNS_IN_PLACE`` (8, 40 deg) in a row, then rise (a tabular learner over
      aliased views believes that turning again draws a fresh view; the views follow the pose);
    * turning back is allowed once at each elevation (an overshoot's correction); wanting to
      turn back a second time means two views disagree about which way the goal lies, and the
      controller rises there instead, so no pose is visited more than twice: it cannot loop.
      The trained controller (``no_rise_into_crash``, its record kept with the Q-values it acted
      on: ``InPlace.after``) goes back instead to the pose of this elevation whose best rise its
      table valued above every rise here, and takes that rise: no turn is decided on the way, so
      a pose is visited at most three times and the elevation still ends (the tea box's seed 4,
      the paper's task, at elevation 85: rise+5 valued 0.57 at the first pose, turned on to
      views that valued rising less, rose from the last one 10.3 deg off; now 0.65);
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
    if in_place.returning and in_place.best is not None:
        return in_place.way_back(rise)
    q = np.array(q_values, dtype=np.float64)
    if rise or in_place.turns >= MAX_TURNS_IN_PLACE:
        q[0] = q[1] = -np.inf
    action = int(np.argmax(q))
    if not last_rise and in_place.undoes_the_last_rise(action):
        q[action] = -np.inf
        action = int(np.argmax(q))
    if in_place.turns_back_again(action):
        if no_rise_into_crash and in_place.best is not None and \
                in_place.best[0] > in_place.best_rise(q_values, last_rise)[0]:
            return in_place.way_back()     # back to the best rise this elevation showed
        q[0] = q[1] = -np.inf
        action = int(np.argmax(q))
    if no_rise_into_crash and action not in TURN_DIRECTION and q[action] < 0.0:
        turns = [a for a in TURN_DIRECTION if np.isfinite(q[a]) and not in_place.turns_back_again(a)]
        if turns:
            action = max(turns, key=lambda a: q[a])
    return action
