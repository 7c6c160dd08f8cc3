"""The actor's copy of the learner's codebook and Q-table, kept current from the broadcasts.

The codebook's metric, threshold and budget come with every update, so an actor matches ACCHs
to states exactly as the learner does (and, once the codebook is full, sends no new ACCHs). A
new learner incarnation (a restart, perhaps from an older checkpoint) is adopted whole.
"""

from __future__ import annotations

import numpy as np

from protocol.messages import N_ACTIONS, CodebookUpdate, QTableSnapshot, decode_counted
from services.acch import DEFAULT_STATE_METRIC, Codebook


class Replica:
    def __init__(self, run_id: str, n_bins: int):
        self.run_id = run_id
        self.codebook = Codebook(n_bins, DEFAULT_STATE_METRIC)
        self.q = np.zeros((0, N_ACTIONS), dtype=np.float32)
        self.version = 0
        self.learner_incarnation: str | None = None
        self.rejected: dict[str, int] = {}
        self.needs_codebook = False

    def _count(self, reason: str) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1

    def on_codebook(self, payload: bytes) -> None:
        update = decode_counted(payload, CodebookUpdate, self.run_id, self.rejected)
        if update is None:
            return
        if update.acchs.shape[0] and update.acchs.shape[1] != self.codebook.n_bins:
            self._count("bins")
            return
        if update.learner_incarnation != self.learner_incarnation:
            # a learner (re)started, perhaps from an older checkpoint: take its codebook whole
            if update.first_id != 0:
                self.needs_codebook = True
                return
            self.codebook = Codebook(self.codebook.n_bins, update.metric)
            self.learner_incarnation, self.version = update.learner_incarnation, 0
            self.q = np.zeros((0, N_ACTIONS), dtype=np.float32)
        try:
            self.codebook.set_rule(update.metric, update.threshold, update.budget)
        except ValueError:
            self._count("invalid")
            return
        if not self.codebook.extend(update.first_id, update.acchs):
            self.needs_codebook = True   # missed a delta: ask for the full set

    def on_qtable(self, payload: bytes) -> None:
        snapshot = decode_counted(payload, QTableSnapshot, self.run_id, self.rejected)
        if snapshot is None:
            return
        if snapshot.learner_incarnation != self.learner_incarnation:
            self.needs_codebook = True   # a new learner: its codebook first, then its table
        elif snapshot.version > self.version and snapshot.n_states <= self.codebook.size:
            self.q, self.version = snapshot.q, snapshot.version

    def state_id(self, acch: np.ndarray) -> tuple[int, int]:
        """(state, nearest): the state id or -1 for a new state, and the nearest stored state."""
        return self.codebook.classify(acch)

    def q_values(self, state: int) -> np.ndarray | None:
        return self.q[state] if 0 <= state < self.q.shape[0] else None
