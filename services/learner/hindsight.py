"""What an episode that reached the goal says about every view it passed (``--algo hindsight``).

The arm knows its own pose: it starts every episode at elevation 0, roll 0, and each action
moves the commanded pose by the steps of the action table (``services/task/actions.py``), so the pose at
every step is the sum of the actions before it. The pack does not move during an episode. So
an episode that ends in the goal at gripper roll ``g_f`` tells, in hindsight, where the goal
was for each of its views: the goal roll is ``g_f`` modulo a half turn (modulo the grasp's
symmetry, for an object with more than one grasp in a half turn: ``services/world/objects.py``). From a view's pose
(e, g) the value of *every* action, tried or not, then follows from the action table alone:

    after action a the pose is (e', g');  n = (90 - e') / 5 rises are left and
    k = |g_f - g'| / 5 turns (the shorter way round, modulo 180 deg);
    the fewest steps to the goal is m = max(n, k) (turns ride along with the rises; the rest
    are turns in place, at most ``MAX_TURNS_IN_PLACE`` before each rise);
    Q*(view, a) = r_step + gamma * V(e', g'),  V = -c (1 - gamma^m) / (1 - gamma) + gamma^(m-1)
    (a goal m steps away), or the crash's -1 when the goal cannot be reached any more;
    a rise to 90 ends the episode: +1 - c at the goal roll, -1 - c elsewhere.

With time to spare, rising straight now and turning later costs no more steps than turning
now, so ``V`` takes off ``TURN_EARLY`` (0.002, far below a step's cost) per turn still to make:
the tie goes to turning early, and a low view's label says which way to turn (without it the
controller rises straight and turns near the top: docs/few-trials.md has the measurement).

The views themselves carry no pose: what is learned is still a Q-table over the codebook's
ACCH states, acted on greedily from the camera's ACCH alone. A state's label is the mean of
the labels of the views that fell into it. This is the goal-conditioned relabelling of
hindsight experience replay with the goal read from the episode's own success; it uses no
object roll, no goal image and no true error, only the reward the episode received and the
arm's own commands.
"""

from __future__ import annotations

import math

import numpy as np

from services.acch.rotation import rotation_deg, turn_bins
from services.task.actions import ACTIONS_DEG, MAX_TURNS_IN_PLACE, RISE_DEG, ROLL_STEP_DEG
from services.task import GOAL_ELEVATION_DEG

TURN_EARLY = 0.002   # of value per turn still to make: breaks the ties between turning now and later
HALF_TURN = 180.0


def poses(actions: np.ndarray) -> np.ndarray:
    """Commanded (elevation, roll) in deg before each action of an episode from (0, 0)."""
    out = np.zeros((len(actions), 2))
    e = g = 0.0
    for t, a in enumerate(np.asarray(actions).tolist()):
        out[t] = e, g
        d_e, d_g = ACTIONS_DEG[a]
        e, g = min(GOAL_ELEVATION_DEG, e + d_e), (g + d_g) % 360.0
    return out


def final_roll(actions: np.ndarray) -> float:
    """The commanded gripper roll in deg after all of an episode's actions, from roll 0."""
    return float(sum(ACTIONS_DEG[a][1] for a in np.asarray(actions).tolist()) % 360.0)


def _turns(goal_roll: float, roll: float, period: float = HALF_TURN) -> int:
    """Roll steps between two rolls, the shorter way modulo the grasp's symmetry ``period``."""
    d = (goal_roll - roll) % period
    return int(round(min(d, period - d) / ROLL_STEP_DEG))


def _value(elevation: float, roll: float, goal_roll: float, step_cost: float, gamma: float,
           period: float = HALF_TURN) -> float:
    """V* of a pose below the top, for a goal at ``goal_roll``."""
    n = int(round((GOAL_ELEVATION_DEG - elevation) / RISE_DEG))
    k = _turns(goal_roll, roll, period)
    geometric = (lambda m: m) if gamma == 1.0 else (lambda m: (1.0 - gamma ** m) / (1.0 - gamma))
    if k <= n * (1 + MAX_TURNS_IN_PLACE):
        m = max(n, k)
        return -step_cost * geometric(m) + gamma ** (m - 1) - TURN_EARLY * k
    return -step_cost * geometric(n) - gamma ** (n - 1)


def action_values(elevation: float, roll: float, goal_roll: float, step_cost: float, gamma: float,
                  period: float = HALF_TURN) -> np.ndarray:
    """Q* of all actions at a pose, for a goal at ``goal_roll`` (the module docstring)."""
    q = np.empty(len(ACTIONS_DEG))
    for a, (d_e, d_g) in enumerate(ACTIONS_DEG):
        e2, g2 = min(GOAL_ELEVATION_DEG, elevation + d_e), (roll + d_g) % 360.0
        if e2 >= GOAL_ELEVATION_DEG:
            q[a] = (1.0 if _turns(goal_roll, g2, period) == 0 else -1.0) - step_cost
        else:
            q[a] = -step_cost + gamma * _value(e2, g2, goal_roll, step_cost, gamma, period)
    return q


def episode_labels(actions: np.ndarray, step_cost: float, gamma: float,
                   goal_roll: float | None, period: float = HALF_TURN) -> np.ndarray:
    """Q* of every action at every view of an episode (rows: steps) whose goal was at
    ``goal_roll`` (modulo ``period``, the grasp's symmetry); by default the roll it ended at (an
    episode that reached the goal)."""
    goal_roll = final_roll(actions) if goal_roll is None else goal_roll
    return np.stack([action_values(e, g, goal_roll, step_cost, gamma, period) for e, g in poses(actions)])


GOAL_VIEW_BINS = 36          # the goal check's angle bins: what an actor's final views hold
FREEZE_AFTER_GOALS = 16      # goal views averaged into the reference before it stops changing
MAX_PENDING = 1000           # crashes kept for reading (30 KB each); past it the oldest unread go


def _n_colors(view_length: int) -> int:
    pairs = view_length // GOAL_VIEW_BINS
    n = int(round((math.sqrt(8 * pairs + 1) - 1) / 2))
    if n * (n + 1) // 2 * GOAL_VIEW_BINS != view_length:
        raise ValueError(f"a final view of {view_length} bins is no ACCH of {GOAL_VIEW_BINS} angle bins")
    return n


class HindsightLabels:
    """Every action's value at the views of the episodes whose goal roll is known in hindsight.

    A goal episode knows it exactly (the roll it ended at). A crash knows it from its final
    view: the top views of every object roll are one view turned by (gripper roll - goal
    roll), so the rotation read (``services.acch.rotation_deg``) between the crash's final view
    and the goal views seen so far (their mean, whose own turn averages to 0) says how far the
    arm ended from the goal, to about a degree (36 angle bins); the goal roll is the reachable
    roll (a multiple of 5 deg) that it points to, never the roll that crashed. Crashes wait
    for the first goal, and are read again while the reference still changes (its first
    ``FREEZE_AFTER_GOALS`` goal views); after that they are labelled once and dropped.
    """

    def __init__(self, capacity: int = 64, period: float = HALF_TURN):
        self.period = float(period)     # the grasp's symmetry: the goal roll is known modulo it
        self.label_sum = np.zeros((capacity, len(ACTIONS_DEG)))
        self.label_n = np.zeros(capacity, np.int64)
        self.reference: np.ndarray | None = None    # sum of the goal episodes' final views
        self.n_goals = 0
        self.pending: list[list] = []   # crashes to (re)label: [states, actions, view, goal roll | None]

    def unfit_width(self, width: int) -> str | None:
        """Why final views of ``width`` bins cannot be used here (None: they can)."""
        try:
            _n_colors(width)
        except ValueError as exc:
            return str(exc)
        known = self.reference.shape[0] if self.reference is not None else (
            self.pending[0][2].shape[0] if self.pending else width)
        return None if width == known else f"final views of {width} bins, this learner's have {known}"

    def grow(self, capacity: int) -> None:
        if capacity > self.label_n.shape[0]:
            extra = capacity - self.label_n.shape[0]
            self.label_sum = np.vstack([self.label_sum, np.zeros((extra, len(ACTIONS_DEG)))])
            self.label_n = np.concatenate([self.label_n, np.zeros(extra, np.int64)])

    @property
    def frozen(self) -> bool:
        return self.n_goals >= FREEZE_AFTER_GOALS

    def _add(self, states, actions, goal_roll: float, sign: int, step_cost: float, gamma: float) -> None:
        labels = episode_labels(actions, step_cost, gamma, goal_roll, self.period)
        np.add.at(self.label_sum, states, sign * labels)
        np.add.at(self.label_n, states, sign)

    def _aligned(self, view: np.ndarray) -> np.ndarray:
        """A goal view turned into line with the reference: an object with more than one grasp in
        a half turn ends its goals at views turned by whole symmetry periods from each other."""
        if self.reference is None or self.period >= HALF_TURN:
            return view
        turned = rotation_deg(view, self.reference / self.n_goals, _n_colors(view.shape[0]), GOAL_VIEW_BINS)
        periods = int(round(turned / self.period))
        return turn_bins(view, -periods * self.period, GOAL_VIEW_BINS) if periods else view

    def goal_roll_of_crash(self, actions, view: np.ndarray) -> float | None:
        """Where the goal was for a crash ending in ``view`` (None before any goal view)."""
        if self.reference is None:
            return None
        mean = self.reference / self.n_goals
        # ~ final - goal, to the nearest grasp: read modulo the symmetry period, from the harmonic
        # such a view carries
        turned = rotation_deg(view, mean, _n_colors(view.shape[0]), GOAL_VIEW_BINS, self.period)
        k = int(round(turned / ROLL_STEP_DEG)) or (1 if turned >= 0 else -1)   # a crash: not this roll
        return (final_roll(actions) - ROLL_STEP_DEG * k) % 360.0

    def episode(self, states, actions, goal: bool, view: np.ndarray | None, step_cost: float,
                gamma: float) -> None:
        """A whole episode that ended at the top: label it now, or keep it for later."""
        if goal:
            self._add(states, actions, None, 1, step_cost, gamma)   # the roll it ended at
            if view is not None and not self.frozen:
                view = self._aligned(view)
                self.reference = view.astype(np.float64) if self.reference is None else self.reference + view
                self.n_goals += 1
                self._relabel(step_cost, gamma)
            return
        if view is None:
            return
        entry = [states, actions, np.asarray(view, np.float32), None]
        self.pending.append(entry)
        if len(self.pending) > MAX_PENDING:     # a run that reaches no goal: keep the newest
            unread = next((i for i, e in enumerate(self.pending) if e[3] is None), 0)
            del self.pending[unread]
        self._relabel(step_cost, gamma, [entry])

    def _relabel(self, step_cost: float, gamma: float, entries=None) -> None:
        for entry in (self.pending if entries is None else entries):
            states, actions, view, old = entry
            new = self.goal_roll_of_crash(actions, view)
            if new != old:
                if old is not None:
                    self._add(states, actions, old, -1, step_cost, gamma)
                if new is not None:
                    self._add(states, actions, new, 1, step_cost, gamma)
                entry[3] = new
        if self.frozen:
            self.pending = [e for e in self.pending if e[3] is None]

    # -- checkpoints ----------------------------------------------------------------------
    def arrays(self, n_states: int) -> dict[str, np.ndarray]:
        pending = self.pending
        width = pending[0][2].shape[0] if pending else (0 if self.reference is None else self.reference.shape[0])
        return {"label_sum": self.label_sum[:n_states].copy(), "label_n": self.label_n[:n_states].copy(),
                "hindsight_reference": np.zeros(width) if self.reference is None else self.reference.copy(),
                "hindsight_goals": np.array([self.n_goals], np.int64),
                "pending_lengths": np.array([len(e[0]) for e in pending], np.int64),
                "pending_states": np.concatenate([e[0] for e in pending]).astype(np.int64) if pending else np.zeros(0, np.int64),
                "pending_actions": np.concatenate([e[1] for e in pending]).astype(np.int64) if pending else np.zeros(0, np.int64),
                "pending_views": np.array([e[2] for e in pending], np.float32).reshape(len(pending), width),
                "pending_goal": np.array([np.nan if e[3] is None else e[3] for e in pending])}

    def load(self, arrays: dict[str, np.ndarray]) -> None:
        n = arrays["label_n"].shape[0]
        self.grow(n)
        self.label_sum[:n], self.label_n[:n] = arrays["label_sum"], arrays["label_n"]
        self.n_goals = int(arrays["hindsight_goals"][0])
        self.reference = np.asarray(arrays["hindsight_reference"], np.float64) if self.n_goals else None
        bounds = np.r_[0, np.cumsum(arrays["pending_lengths"])]
        self.pending = [[arrays["pending_states"][a:b], arrays["pending_actions"][a:b], arrays["pending_views"][i],
                         None if np.isnan(g) else float(g)]
                        for i, (a, b, g) in enumerate(zip(bounds[:-1], bounds[1:], arrays["pending_goal"]))]
