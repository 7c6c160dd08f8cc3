"""What an actor keeps of what it sent, until a learner checkpoint holds it: exactly once across
a learner crash.

Every batch the actor publishes stays here, with the ACCHs of the states it refers to by id that
a restarted learner might not hold (ids at or above ``floor``, the states of the learner's latest
checkpoint as it announced them: ids below stay the same states in every learner resumed from
it). The learner's status announces, per actor incarnation, the next sequence number it expects
(what it applied) and the one its latest checkpoint holds:

* what a checkpoint holds is dropped (``ack``);
* when the learner expects rows the actor sent long enough ago (a learner restarted from its
  checkpoint, or messages lost while a router restarted), the actor sends everything from there
  again, in order (``resend``); a learner refuses rows ahead of what it expects (``ahead``), so
  nothing is applied out of order, and skips rows it holds (duplicates), so nothing twice. Sent
  to another learner incarnation, ids at or above the batch's floor go as their ACCHs.

Bounded in bytes (``max_bytes``, 256 MiB by default): when full the actor pauses (it steps no
more until a checkpoint makes room: ``full``; counted in its summaries as ``outbox_waits``), so
nothing is dropped. Each batch says the oldest row the actor still keeps (``oldest_kept``): rows
before it that the learner never applied are lost (an actor restarted with another incarnation
begins again at 0), and the learner counts them as gaps.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from protocol.messages import MAX_NEW_ACCHS, TransitionBatch

DEFAULT_MAX_BYTES = 256 * 1024 * 1024
RESEND_AFTER_S = 2.0     # the learner's expected row has not moved for this long: send again from it


@dataclass
class Kept:
    batch: TransitionBatch
    rows: dict[int, np.ndarray]    # ACCHs of the states at or above floor that it refers to by id
    floor: int
    learner: str                   # the learner incarnation it was sent to
    nbytes: int

    @property
    def end(self) -> int:
        return self.batch.first_seq + len(self.batch)


class Outbox:
    def __init__(self, max_bytes: int = DEFAULT_MAX_BYTES):
        self.max_bytes = int(max_bytes)
        self.kept: list[Kept] = []
        self.bytes = 0
        self.resent = 0        # transitions sent again
        self.waits = 0         # times the actor paused on a full outbox

    @property
    def full(self) -> bool:
        return self.bytes >= self.max_bytes

    @property
    def oldest(self) -> int | None:
        return self.kept[0].batch.first_seq if self.kept else None

    def add(self, batch: TransitionBatch, stored, floor: int, learner: str, payload_bytes: int) -> Kept:
        """Keep a batch whose state ids are ``learner``'s, with the codebook row (``stored[id]``)
        of each state at or above ``floor`` that it refers to."""
        refs = np.concatenate([batch.state, batch.next_state])
        rows = {i: np.asarray(stored[i], np.float32) for i in np.unique(refs[refs >= floor]).tolist()}
        kept = Kept(batch, rows, floor, learner, payload_bytes + sum(r.nbytes for r in rows.values()))
        self.kept.append(kept)
        self.bytes += kept.nbytes
        return kept

    def ack(self, next_seq: int) -> None:
        """A learner checkpoint holds every row before ``next_seq``."""
        while self.kept and self.kept[0].end <= next_seq:
            self.bytes -= self.kept.pop(0).nbytes

    def pending(self, next_seq: int) -> list[Kept]:
        """What must go again for a learner that expects ``next_seq`` next."""
        return [k for k in self.kept if k.end > next_seq]

    @staticmethod
    def for_learner(kept: Kept, learner: str) -> list[TransitionBatch]:
        """The batch as it goes to ``learner``: as sent when it is the same incarnation, else with
        every state at or above its floor as an ACCH (a restarted learner may hold other states
        under those ids), split in two where that would be more new ACCHs than a batch carries."""
        if learner == kept.learner or not kept.rows:
            return [kept.batch]
        return _self_contained(kept.batch, kept.rows, kept.floor)


def _rows(batch: TransitionBatch, lo: int, hi: int) -> TransitionBatch:
    """Rows lo..hi-1 of a batch, with the new ACCHs and final views they use."""
    sl = slice(lo, hi)
    refs = np.concatenate([batch.state[sl], batch.next_state[sl]])
    used = sorted({-int(r) - 1 for r in refs.tolist() if r < 0})
    remap = {-(k + 1): -(j + 1) for j, k in enumerate(used)}
    move = lambda col: np.array([remap.get(int(v), int(v)) for v in col[sl].tolist()], col.dtype)  # noqa: E731
    views = batch.final_views
    if views.shape[0]:
        before = int(np.count_nonzero(batch.terminated[:lo]))
        views = views[before:before + int(np.count_nonzero(batch.terminated[sl]))]
    columns = {name: getattr(batch, name)[sl] for name in ("episode_id", "step", "action", "reward", "terminated",
                                                         "truncated", "policy_version")}
    return batch.model_copy(update={**columns, "state": move(batch.state), "next_state": move(batch.next_state),
                                    "new_acchs": batch.new_acchs[used].reshape(len(used), batch.new_acchs.shape[1]),
                                    "final_views": views, "first_seq": batch.first_seq + lo})


def _self_contained(batch: TransitionBatch, rows: dict[int, np.ndarray], floor: int) -> list[TransitionBatch]:
    refs = np.concatenate([batch.state, batch.next_state])
    converted = sorted({int(r) for r in refs.tolist() if r >= floor and int(r) in rows})
    if batch.new_acchs.shape[0] + len(converted) > MAX_NEW_ACCHS and len(batch) > 1:
        half = len(batch) // 2
        return _self_contained(_rows(batch, 0, half), rows, floor) + _self_contained(_rows(batch, half, len(batch)),
                                                                                    rows, floor)
    new = list(batch.new_acchs)
    index = {}
    for state_id in converted:
        new.append(rows[state_id])
        index[state_id] = -len(new)
    ref = lambda col: np.array([index.get(int(v), int(v)) for v in col.tolist()], col.dtype)  # noqa: E731
    n_bins = batch.new_acchs.shape[1] if batch.new_acchs.shape[0] else (new[0].shape[0] if new else 0)
    return [batch.model_copy(update={"state": ref(batch.state), "next_state": ref(batch.next_state),
                                     "new_acchs": np.array(new, np.float32).reshape(len(new), n_bins)})]
