"""A replica of the learner's Q-table, assembled from ``QTableSnapshot`` messages.

Full snapshots and deltas may come in parts, out of order, repeated or not at all. The replica
holds, at every version it reports, exactly the learner's table at that version (float32, bit
for bit): a full snapshot is adopted once all its parts are in; a delta once all its parts are
in and the replica is at its ``base_version``. A delta that does not follow on (a lost message,
a late joiner) sets ``behind``: the owner then asks the learner's queryable for a full snapshot.
A new learner incarnation is adopted only from a full snapshot. Versions advance by sane
steps: a full snapshot of the same incarnation more than ``MAX_VERSIONS_PER_S`` a second ahead
of the last version taken is refused (``offer`` returns None, ``refusal`` says why), as is a
delta that does not advance by exactly one, and a part that differs from one of the same
version and part already taken (``conflicting_version``: a learner never sends two). A full
snapshot older than what the learner's latest signed status announced (``announce``) is a replay
(``replayed``): a router that repeats an old table to a replica joining late cannot make it the
replica's first.
"""

from __future__ import annotations

import hashlib
import time

import numpy as np

from .messages import N_ACTIONS, QTableSnapshot, newer_incarnation

MAX_PENDING = 64           # versions of parts or deltas waiting to be usable
MAX_VERSIONS_PER_S = 1000  # the learner broadcasts at most this often (its --broadcast-hz limit)
MAX_SEEN = 4096            # parts whose digests a replica remembers


class QTableReplica:
    def __init__(self):
        self.q = np.zeros((0, N_ACTIONS), np.float32)
        self.version = 0
        self.incarnation: str | None = None
        self.behind = False
        self._parts: dict[tuple[str, int, int], dict[int, QTableSnapshot]] = {}
        self._taken_at = time.monotonic()
        self._seen: dict[tuple, bytes] = {}     # (incarnation, version, base, part) -> digest
        self.refusal: str | None = None         # why the last refused message was refused
        self._announced: dict[str, int] = {}    # learner incarnation -> the version its latest status announced

    @staticmethod
    def _digest(message: QTableSnapshot) -> bytes:
        h = hashlib.blake2b(digest_size=16)
        h.update(np.array([message.n_states, message.parts], np.int64).tobytes())
        h.update(np.ascontiguousarray(message.rows).tobytes())
        h.update(np.ascontiguousarray(message.q).tobytes())
        return h.digest()

    def sane(self, message: QTableSnapshot) -> bool:
        """Does the version advance as a learner's can?"""
        if not message.full:
            return message.base_version == message.version - 1
        if message.learner_incarnation != self.incarnation:
            return True
        return message.version - self.version <= MAX_VERSIONS_PER_S * (time.monotonic() - self._taken_at + 1.0)

    def announce(self, incarnation: str, version: int) -> None:
        """The learner ``incarnation`` has broadcast ``version`` (its signed status says so)."""
        if len(self._announced) >= MAX_PENDING and incarnation not in self._announced:
            del self._announced[next(iter(self._announced))]
        self._announced[incarnation] = max(version, self._announced.get(incarnation, 0))

    def offer(self, message: QTableSnapshot) -> bool | None:
        """Take one message; True when the table moved to a newer version, None when refused."""
        if not self.sane(message):
            self.refusal = "out_of_range"      # a version no learner could have reached yet
            return None
        if message.full and message.version < self._announced.get(message.learner_incarnation, 0):
            self.refusal = "replayed"          # that learner has broadcast a newer table since
            return None
        part = (message.learner_incarnation, message.version, message.base_version, message.part)
        digest = self._digest(message)
        if self._seen.setdefault(part, digest) != digest:
            self.refusal = "conflicting_version"
            return None
        if len(self._seen) > MAX_SEEN:
            del self._seen[next(iter(self._seen))]
        if message.learner_incarnation != self.incarnation and not message.full:
            self.behind = True      # another learner's delta: its full table first
            return False
        if message.learner_incarnation == self.incarnation and message.version <= self.version:
            return False            # old news
        key = (message.learner_incarnation, message.version, message.base_version)
        parts = self._parts.setdefault(key, {})
        parts[message.part] = message
        if len(self._parts) > MAX_PENDING:
            del self._parts[min(self._parts, key=lambda k: (k[0] == key[0], k[1]))]
        moved = False
        while True:
            ready = self._next_ready()
            if ready is None:
                break
            self._apply(ready, self._parts.pop(ready))
            moved = True
        if not moved and not message.full and message.base_version > self.version:
            self.behind = True
        return moved

    def _next_ready(self):
        """A complete full snapshot newer than the table, or the delta that follows on."""
        best = None
        for key, parts in self._parts.items():
            incarnation, version, base = key
            if len(parts) < next(iter(parts.values())).parts:
                continue
            if base < 0 and (incarnation != self.incarnation or version > self.version):
                if best is None or (incarnation, version) > (best[0], best[1]):
                    best = key
            elif base >= 0 and incarnation == self.incarnation and base == self.version and best is None:
                best = key
        return best

    def _apply(self, key, parts: dict[int, QTableSnapshot]) -> None:
        incarnation, version, base = key
        first = next(iter(parts.values()))
        n = first.n_states
        if base < 0:
            table = np.zeros((n, N_ACTIONS), np.float32)
        else:
            table = np.zeros((n, N_ACTIONS), np.float32)
            keep = min(n, self.q.shape[0])
            table[:keep] = self.q[:keep]
        for part in parts.values():
            table[part.rows] = part.q
        self.q, self.version, self.incarnation = table, version, incarnation
        self.behind = False
        self._taken_at = time.monotonic()
        for stale in [k for k in self._parts if k[0] != incarnation or k[1] <= version]:
            del self._parts[stale]


def from_followed_learner(incarnation: str, followed: str | None, live: set[str]) -> bool:
    """Whether an update from learner ``incarnation`` may be taken by a replica that follows
    ``followed``, given the live learners' incarnations (their liveliness tokens): only from a
    live learner; while the followed one lives, from no other; and never from one that started
    before it (an old learner's messages replayed)."""
    return incarnation in live and (followed in (None, incarnation) or
                                    (followed not in live and newer_incarnation(incarnation, followed)))


def table_messages(run_id: str, incarnation: str, version: int, table: np.ndarray, rows: np.ndarray,
                   base_version: int, wall_time: float, chunk_rows: int) -> list[QTableSnapshot]:
    """``rows`` of ``table`` (float32) as the parts of one full snapshot or delta."""
    rows = np.asarray(rows, np.int32)
    chunks = [rows[i:i + chunk_rows] for i in range(0, len(rows), chunk_rows)] or [rows]
    return [QTableSnapshot(run_id=run_id, learner_incarnation=incarnation, version=version,
                           base_version=base_version, n_states=table.shape[0], part=k, parts=len(chunks),
                           rows=chunk, q=table[chunk], wall_time=wall_time)
            for k, chunk in enumerate(chunks)]
