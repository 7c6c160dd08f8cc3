"""The greedy controller of a checkpoint: nearest stored ACCH, then argmax Q."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from services.learner import checkpoint
from services.learner.codebook import Codebook
from services.sim_actor.actions import greedy_action, must_rise, turns_after


class GreedyPolicy:
    def __init__(self, acchs: np.ndarray, q: np.ndarray, settings: dict, meta: dict | None = None):
        self.meta = meta or {}
        self.q = np.asarray(q)
        self.codebook = Codebook(acchs.shape[1], settings.get("state_metric", "cross_l1"),
                                 settings.get("state_threshold", 0.12), acchs,
                                 budget=max(len(acchs), settings.get("state_budget", 1)))

    @classmethod
    def load(cls, path: Path) -> "GreedyPolicy":
        arrays, meta = checkpoint.load(path)
        if len(arrays["codebook"]) == 0:
            raise checkpoint.CheckpointError(f"checkpoint {path} has no states yet; train longer")
        return cls(arrays["codebook"], arrays["q"], meta.get("settings", {}), meta)

    def state(self, acch: np.ndarray) -> int:
        """The closest stored ACCH, however far (the paper's rule for acting)."""
        return self.codebook.match(acch)[0]

    def action(self, acch: np.ndarray, turns_in_place: int = 0, rise: bool = False) -> int:
        """argmax Q of the nearest state over the allowed actions (actions.greedy_action)."""
        return greedy_action(self.q[self.state(acch)], turns_in_place, rise)

    def q_values(self, acch: np.ndarray) -> np.ndarray:
        return self.q[self.state(acch)]


def rollout(env, policy: GreedyPolicy, roll: float, seed: int) -> dict:
    """One greedy episode from elevation 0, roll 0; its end as a dict (eval.json's rows)."""
    obs, info = env.reset(seed=seed, options={"object_roll_deg": roll})
    steps, turns = 0, 0
    while True:
        rise = must_rise(steps, env.max_steps, info["commanded_elevation_deg"])
        action = policy.action(obs, turns, rise)
        turns = turns_after(turns, action)
        obs, _, terminated, truncated, info = env.step(action)
        steps += 1
        if terminated or truncated:
            break
    return {"object_roll_deg": roll, "final_roll_deg": info["gripper_roll_deg"],
            "final_elevation_deg": info["gripper_elevation_deg"], "error_deg": info["roll_error_deg"],
            "error_360_deg": info["roll_error_360_deg"], "outcome": info["outcome"], "steps": steps}
