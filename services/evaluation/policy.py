"""The greedy controller of a trained codebook and Q-table: nearest stored ACCH, then argmax Q.

Training teaches only some rows: a state that knows the arm's elevation has a row for each of the
19 commanded elevations, and only those of the elevations it was seen at are taught (an action
taken there or a hindsight label: the checkpoint records both); the rest hold what the learner
filled in (the same view's values at its nearest seen elevation, or its nearest state's when it
was made). Where the nearest state's row at the arm's elevation was never learned, the
controller acts on the nearest state whose row there was, when that lies at most a state's width
(the codebook's threshold) farther from the view: views seen at this height rather than values
carried from another. Farther, it is another view, and the nearest state's row stands; so it
does where the view lies more than ``KNOWN_VIEW`` state widths from every state, a view training
never saw, which no state describes better than its nearest (docs/objects.md, "The nearest
learned row"). A checkpoint that records neither counts every row as learned."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from services.learner import Trained, load_trained
from services.records import sim
from services.task import GOAL_ELEVATION_DEG
from services.task.actions import RISE_DEG, InPlace, greedy_action, must_rise

KNOWN_VIEW = 1.5   # state widths (codebook thresholds): a view farther from every state is unknown


def _last_rise(elevation_deg: float | None) -> bool:
    """The arm's commanded elevation is one rise below the top (None: the states do not know it)."""
    return elevation_deg is not None and elevation_deg + RISE_DEG >= GOAL_ELEVATION_DEG


class GreedyPolicy:
    def __init__(self, trained: Trained):
        self.trained = trained
        self.codebook, self.q, self.meta = trained.codebook, np.asarray(trained.q), trained.meta
        learned = trained.learned
        self._learned = None if learned is None or learned.all() else np.asarray(learned, bool)
        self._among: dict[tuple[int, int], np.ndarray | None] = {}   # per (band, states): those learned there

    @classmethod
    def load(cls, path: Path) -> "GreedyPolicy":
        """From a checkpoint; ``services.learner.CheckpointError`` when it cannot be used."""
        return cls(load_trained(path))

    def state(self, acch: np.ndarray, elevation_deg: float | None = None) -> int:
        """The closest stored ACCH, however far (the paper's rule for acting); where training never
        learned its row at the arm's commanded ``elevation_deg``, the closest state whose row there
        it learned, when that lies at most a state's width (the codebook's threshold) farther from
        the view and the view itself at most ``KNOWN_VIEW`` widths from the nearest. One search."""
        codebook = self.codebook
        among = self._learned_at(codebook.row(0, elevation_deg))
        if among is None:
            return codebook.match(acch)[0]
        state, dist, learned, learned_dist = codebook.match_among(acch, among)
        width = codebook.threshold
        if learned < 0 or dist > KNOWN_VIEW * width or learned_dist > dist + width:
            return state
        return learned

    def _learned_at(self, band: int) -> np.ndarray | None:
        """The states whose row at elevation ``band`` (0 for states without one) training
        learned; None for every state."""
        if self._learned is None:
            return None
        size = len(self.codebook)
        if (band, size) not in self._among:     # states stored after the record (none learned) count as not
            among = np.zeros(size, bool)
            rows = self._learned[band::self.codebook.elevations][:size]
            among[:len(rows)] = rows
            self._among[band, size] = among if among.any() else None
        return self._among[band, size]

    def action(self, acch: np.ndarray, in_place: InPlace = InPlace(), rise: bool = False,
               elevation_deg: float | None = None) -> int:
        """argmax Q of the nearest state (at the arm's commanded ``elevation_deg``, when the
        states know it) over the allowed actions (actions.greedy_action, with the trained
        controller's rule against a rise its table expects to crash)."""
        return self.decide(acch, in_place, rise, elevation_deg)["action"]

    def decide(self, acch: np.ndarray, in_place: InPlace = InPlace(), rise: bool = False,
               elevation_deg: float | None = None) -> dict:
        """``action`` and what it came from: the state, its Q-table row, the Q-values."""
        state = self.state(acch, elevation_deg)
        row = self.codebook.row(state, elevation_deg)
        q = self.q[row]
        last_rise = _last_rise(elevation_deg)
        return {"state": state, "row": row, "q_values": q,
                "action": greedy_action(q, in_place, rise, no_rise_into_crash=True, last_rise=last_rise)}

    @staticmethod
    def next_in_place(in_place: InPlace, decided: dict, elevation_deg: float | None) -> InPlace:
        """The controller's record of its turns after the action it ``decided`` (``decide``'s),
        with the rises its table valued at the pose it leaves (the loop rule's way back)."""
        return in_place.after(decided["action"], decided["q_values"], _last_rise(elevation_deg))

    def q_values(self, acch: np.ndarray, elevation_deg: float | None = None) -> np.ndarray:
        return self.q[self.codebook.row(self.state(acch, elevation_deg), elevation_deg)]


def rollout(env, policy: GreedyPolicy, roll: float, seed: int, placement_offset_mm=None, listeners=(),
            episode: int = 0) -> dict:
    """One greedy episode from elevation 0, roll 0 (the object at ``placement_offset_mm``, when
    given); its end as a dict (eval.json's rows). ``listeners``: recorders and live views
    (services/records) that hear every step."""
    options = {"object_roll_deg": roll}
    if placement_offset_mm is not None:
        options["placement_offset_mm"] = placement_offset_mm
    obs, info = env.reset(seed=seed, options=options)
    steps, in_place = 0, InPlace()
    while True:
        rise = must_rise(steps, env.max_steps, info["commanded_elevation_deg"])
        decided = policy.decide(obs, in_place, rise, info["commanded_elevation_deg"])
        action = decided["action"]
        if listeners:
            sim.before_step(listeners, env, {**decided, "acch": obs}, steps, episode, info)
        in_place = policy.next_in_place(in_place, decided, info["commanded_elevation_deg"])
        obs, _, terminated, truncated, info = env.step(action)
        if listeners:
            sim.after_step(listeners, env)
        steps += 1
        if terminated or truncated:
            break
    fine = info.get("fine_steps", 0)
    return {"object_roll_deg": roll, "final_roll_deg": info["gripper_roll_deg"],
            "final_elevation_deg": info["gripper_elevation_deg"], "error_deg": info["roll_error_deg"],
            "error_360_deg": info["roll_error_360_deg"], "outcome": info["outcome"], "steps": steps + fine,
            "turning_deg": env.roll_error(0.0, roll)[0],   # how far the goal is from the start's roll
            # where the gripper's axis passes the grasp centre (either task: the paper's aims at the place)
            "position_error_mm": env.physics.grasp_offset_m() * 1000.0, "fine_steps": fine,
            "placement_offset_mm": list(env.physics.placement_offset_mm)}
