"""The greedy controller of a checkpoint: nearest stored ACCH, then argmax Q."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from services.learner import checkpoint
from services.learner.codebook import Codebook


class GreedyPolicy:
    def __init__(self, path: Path):
        arrays, meta = checkpoint.load(path)
        self.meta = meta
        self.q = arrays["q"]
        acchs = arrays["codebook"]
        if len(acchs) == 0:
            raise checkpoint.CheckpointError(f"checkpoint {path} has no states yet; train longer")
        settings = meta.get("settings", {})
        self.codebook = Codebook(acchs.shape[1], settings.get("state_metric", "cross_l1"),
                                 settings.get("state_threshold", 0.12), acchs)

    def state(self, acch: np.ndarray) -> int:
        """The closest stored ACCH, however far (the paper's rule for acting)."""
        return self.codebook.match(acch)[0]

    def action(self, acch: np.ndarray) -> int:
        return int(np.argmax(self.q[self.state(acch)]))

    def q_values(self, acch: np.ndarray) -> np.ndarray:
        return self.q[self.state(acch)]
