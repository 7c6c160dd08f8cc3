"""The actor's copy of the learner's codebook and Q-table, kept current from the broadcasts.

The codebook's metric, threshold and budget come with every update, so an actor matches ACCHs
to states exactly as the learner does (and, once the codebook is full, sends no new ACCHs).
Codebook updates come in chunks, in order or not: a chunk that does not follow on waits
(``MAX_PENDING_ROWS`` at most), and a gap that the chunks held cannot fill sets
``needs_codebook``, so the owner asks the learner's queryable for the full set. The Q-table is a
``protocol.qtable.QTableReplica``: bit-equal to the learner's at every version it holds. A new
learner incarnation (a restart, perhaps from an older checkpoint) is adopted whole, from its
first chunk on; chunks of any other incarnation are never mixed in.

Only the learner it follows: with ``live_learners`` (a set, kept by the actor from the learners'
liveliness tokens, which name their incarnations) the replica takes updates only from a live
learner, and, while the one it follows is alive, from no other.
"""

from __future__ import annotations

import numpy as np

from protocol import keys
from protocol.messages import CodebookUpdate, QTableSnapshot, count, decode_counted
from protocol.qtable import QTableReplica, from_followed_learner
from services.acch import DEFAULT_STATE_METRIC, Codebook

MAX_PENDING_ROWS = 50_000


class Replica:
    def __init__(self, run_id: str, n_bins: int, harmonic: int = 1):
        self.run_id = run_id
        self.codebook = Codebook(n_bins, DEFAULT_STATE_METRIC, harmonic=harmonic)   # its object's; the learner's rule from its first update on
        self.table = QTableReplica()
        self.learner_incarnation: str | None = None   # whose codebook this is
        self.codebook_total = 0                       # the learner's size, as its last update said
        self._pending: dict[int, np.ndarray] = {}     # first_id -> rows that do not follow on yet
        self.rejected: dict[str, int] = {}
        self.received_bytes = 0
        self.live_learners: set[str] | None = None   # None: trust every sender (in-process use)

    @property
    def q(self) -> np.ndarray:
        return self.table.q

    @property
    def version(self) -> int:
        return self.table.version

    @property
    def needs_codebook(self) -> bool:
        return self.codebook.size < self.codebook_total and not self._pending_fills_gap() \
            or self.learner_incarnation is None

    @property
    def needs_qtable(self) -> bool:
        return self.table.behind or self.table.incarnation != self.learner_incarnation

    @property
    def in_step(self) -> bool:
        """Holds all of its learner's codebook (as last announced) and a table of the same learner."""
        return not self.needs_codebook and not self.needs_qtable

    def _count(self, reason: str) -> None:
        count(self.rejected, reason)

    def from_our_learner(self, incarnation: str) -> bool:
        """Is ``incarnation`` the learner this replica follows (or may follow)?"""
        return self.live_learners is None or from_followed_learner(incarnation, self.learner_incarnation,
                                                                   self.live_learners)

    def on_learner_alive(self, key: str, kind: str) -> None:
        """A learner's liveliness token came or went."""
        parsed = keys.parse_alive(key)
        if parsed is not None and parsed[0] == "learner" and self.live_learners is not None:
            (self.live_learners.add if kind == "put" else self.live_learners.discard)(parsed[1])

    def _pending_fills_gap(self) -> bool:
        return bool(self._pending) and min(self._pending) <= self.codebook.size

    def _from_our_learner(self, payload: bytes, cls):
        """The message, decoded, when it is well formed and from the learner this replica
        follows; None (counted) otherwise."""
        self.received_bytes += len(payload)
        message = decode_counted(payload, cls, self.run_id, self.rejected)
        if message is not None and not self.from_our_learner(message.learner_incarnation):
            self._count("not_the_learner")
            return None
        return message

    def on_codebook(self, payload: bytes) -> None:
        update = self._from_our_learner(payload, CodebookUpdate)
        if update is None:
            return
        if update.acchs.shape[0] and update.acchs.shape[1] != self.codebook.n_bins:
            self._count("bins")
            return
        if update.learner_incarnation != self.learner_incarnation:
            if update.first_id != 0:
                return     # another learner's chunk, and not its first: ask for its full set
            # a learner (re)started, perhaps from an older checkpoint: take its codebook whole
            self.codebook = Codebook(self.codebook.n_bins, update.metric, harmonic=update.harmonic,
                                     elevations=update.elevations)
            self.learner_incarnation, self.codebook_total, self._pending = update.learner_incarnation, 0, {}
        try:
            self.codebook.set_rule(update.metric, update.threshold, update.budget, update.harmonic, update.elevations)
        except ValueError:
            self._count("invalid")
            return
        self.codebook_total = max(self.codebook_total, update.total)
        end = update.first_id + update.acchs.shape[0]
        if end > self.codebook.size and sum(len(r) for r in self._pending.values()) < MAX_PENDING_ROWS:
            self._pending[update.first_id] = update.acchs
        while self._pending_fills_gap():
            first = min(self._pending)
            self.codebook.extend(first, self._pending.pop(first))

    def on_qtable(self, payload: bytes) -> None:
        snapshot = self._from_our_learner(payload, QTableSnapshot)
        if snapshot is not None and self.table.offer(snapshot) is None:
            self._count(self.table.refusal)

    def state_id(self, acch: np.ndarray) -> tuple[int, int]:
        """(state, nearest): the state id or -1 for a new state, and the nearest stored state."""
        return self.codebook.classify(acch)

    def q_values(self, row: int) -> np.ndarray | None:
        """The Q-values of a table row (``codebook.row``: a state at a commanded elevation)."""
        return self.q[row] if 0 <= row < min(self.q.shape[0], self.codebook.n_rows) else None
