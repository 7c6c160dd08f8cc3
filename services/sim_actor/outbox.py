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

On disk (``Outbox.open``, the actor's ``--outbox-dir``): every batch is also a file of its own in
the actor's folder, written before it is published and removed once a checkpoint holds it, beside
``state.json`` (the actor's incarnation and how far it got). An actor restarted with the same id
takes the folder over: the same incarnation, numbering on where the last one stopped, and what
was not yet in a checkpoint sent again, so a killed actor loses nothing it had published (rows of
the batch it was filling, never sent, are not counted as generated). It survives a killed
process, not a power cut (nothing is fsynced). One process holds a folder at a time (a lock).
"""

from __future__ import annotations

import fcntl
import json
import os
from dataclasses import dataclass
from pathlib import Path

import msgpack
import numpy as np

from protocol.messages import MAX_NEW_ACCHS, TransitionBatch, decode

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


class OutboxError(ValueError):
    """An outbox folder this actor cannot take over (one sentence: the file and the fix)."""


@dataclass
class TakenOver:
    incarnation: str
    next_seq: int          # the first row number the new process sends
    next_episode: int      # the first episode id it uses (its predecessor's last one may be unfinished)
    rows: int              # rows kept, not yet in a learner checkpoint


class Outbox:
    def __init__(self, max_bytes: int = DEFAULT_MAX_BYTES):
        self.max_bytes = int(max_bytes)
        self.kept: list[Kept] = []
        self.bytes = 0
        self.resent = 0        # transitions sent again
        self.waits = 0         # times the actor paused on a full outbox
        self.folder: Path | None = None
        self._lock = None
        self._state: dict = {}

    @classmethod
    def open(cls, folder: Path, run_id: str, incarnation: str, max_bytes: int = DEFAULT_MAX_BYTES
             ) -> tuple["Outbox", TakenOver | None]:
        """The outbox kept in ``folder``, and what it took over from a previous process of this
        actor (None: a new folder, for ``incarnation``). Raises OutboxError."""
        folder = Path(folder)
        box = cls(max_bytes)
        box.folder, box._lock = folder, _locked(folder)
        for tmp in folder.glob("*.tmp"):
            tmp.unlink()         # a write the process was killed in: that batch was never published
        state_file = folder / "state.json"
        files = sorted(folder.glob("*.batch"))
        if not state_file.is_file():
            if files:
                raise OutboxError(f"{folder} holds batches but no state.json; move the folder away to start "
                                  "without them (their rows then count as lost)")
            box._state = {"run_id": run_id, "incarnation": incarnation, "sent": 0, "next_episode": 0}
            box._write_state()
            return box, None
        try:
            state = json.loads(state_file.read_text())
            state = {"run_id": str(state["run_id"]), "incarnation": str(state["incarnation"]),
                     "sent": int(state["sent"]), "next_episode": int(state["next_episode"])}
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise OutboxError(f"{state_file} is damaged ({exc}); move the folder away to start without it "
                              "(its rows then count as lost)") from None
        if state["run_id"] != run_id:
            raise OutboxError(f"the outbox {folder} holds run {state['run_id']}'s transitions, not run "
                              f"{run_id}'s; give each run its own --outbox-dir")
        for path in files:
            kept = _load_kept(path)
            if kept.batch.incarnation != state["incarnation"] or kept.batch.run_id != run_id:
                raise OutboxError(f"{path} is of another actor or run than {state_file} says; move the folder "
                                  "away to start without it")
            box.kept.append(kept)
            box.bytes += kept.nbytes
            state["sent"] = max(state["sent"], kept.end)
            if len(kept.batch):
                state["next_episode"] = max(state["next_episode"], int(kept.batch.episode_id.max()) + 1)
        box._state = state
        box._write_state()
        return box, TakenOver(state["incarnation"], state["sent"], state["next_episode"],
                              sum(len(k.batch) for k in box.kept))

    def close(self) -> None:
        if self._lock is not None:
            self._write_state()
            self._lock.close()
            self._lock = None

    @property
    def full(self) -> bool:
        return self.bytes >= self.max_bytes

    @property
    def oldest(self) -> int | None:
        return self.kept[0].batch.first_seq if self.kept else None

    def add(self, batch: TransitionBatch, stored, floor: int, learner: str, payload: bytes) -> Kept:
        """Keep a batch (``payload``: as encoded) whose state ids are ``learner``'s, with the codebook
        row (``stored[id]``) of each state at or above ``floor`` that it refers to; on disk too
        when the outbox has a folder (before the caller publishes it)."""
        refs = np.concatenate([batch.state, batch.next_state])
        rows = {i: np.asarray(stored[i], np.float32) for i in np.unique(refs[refs >= floor]).tolist()}
        kept = Kept(batch, rows, floor, learner, len(payload) + sum(r.nbytes for r in rows.values()))
        if self.folder is not None:
            path = self._path(batch.first_seq)
            tmp = path.with_suffix(".tmp")
            tmp.write_bytes(msgpack.packb({"payload": payload, "floor": floor, "learner": learner,
                                           "rows": [[i, r.tobytes()] for i, r in rows.items()]}))
            os.replace(tmp, path)
            self._state["sent"] = kept.end
            if len(batch):
                self._state["next_episode"] = max(self._state["next_episode"], int(batch.episode_id.max()) + 1)
        self.kept.append(kept)
        self.bytes += kept.nbytes
        return kept

    def ack(self, next_seq: int) -> None:
        """A learner checkpoint holds every row before ``next_seq``."""
        dropped = False
        while self.kept and self.kept[0].end <= next_seq:
            kept = self.kept.pop(0)
            self.bytes -= kept.nbytes
            if self.folder is not None:
                if not dropped:
                    self._write_state()     # how far it got, before the files that said so go
                    dropped = True
                self._path(kept.batch.first_seq).unlink(missing_ok=True)

    def _path(self, first_seq: int) -> Path:
        return self.folder / f"{first_seq:015d}.batch"

    def _write_state(self) -> None:
        tmp = self.folder / "state.json.tmp"
        tmp.write_text(json.dumps(self._state))
        os.replace(tmp, self.folder / "state.json")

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
    if batch.elevation_deg.shape[0]:
        columns.update(elevation_deg=batch.elevation_deg[sl], next_elevation_deg=batch.next_elevation_deg[sl])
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


def _load_kept(path: Path) -> Kept:
    try:
        record = msgpack.unpackb(path.read_bytes())
        batch = decode(record["payload"], TransitionBatch)
        n_bins = batch.new_acchs.shape[1] if batch.new_acchs.shape[0] else None
        rows = {}
        for i, raw in record["rows"]:
            row = np.frombuffer(raw, np.float32).copy()
            if n_bins is not None and row.shape[0] != n_bins:
                raise ValueError(f"a state of {row.shape[0]} bins, the batch's have {n_bins}")
            rows[int(i)] = row
        return Kept(batch, rows, int(record["floor"]), str(record["learner"]),
                    len(record["payload"]) + sum(r.nbytes for r in rows.values()))
    except Exception as exc:  # noqa: BLE001 - whatever is wrong with the file, one sentence names it
        raise OutboxError(f"{path} is damaged ({type(exc).__name__}: {exc}); move it away to start without it "
                          "(its rows then count as lost)") from None


def _locked(folder: Path):
    """``folder``'s lock file, held by this process (its pid in it) until closed; OutboxError when
    the folder cannot be written or another process holds it."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
        lock = open(folder / "lock", "a+")
    except OSError as exc:
        raise OutboxError(f"cannot keep an outbox in {folder}: {exc.strerror or exc}; give --outbox-dir "
                          "a folder this user may write") from None
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        lock.seek(0)
        holder = lock.read().strip() or "?"
        lock.close()
        raise OutboxError(f"another process (pid {holder}) keeps the outbox {folder}; give this actor "
                          "another --actor-id, or stop that one first") from None
    lock.seek(0)
    lock.truncate()
    lock.write(str(os.getpid()))
    lock.flush()
    return lock
