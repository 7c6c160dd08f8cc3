"""Transitions waiting to be published, as the columns of one ``TransitionBatch``."""

from __future__ import annotations

import time

import numpy as np

from protocol.messages import MAX_FINAL_VIEWS, MAX_NEW_ACCHS, TransitionBatch

FLUSH_SECONDS = 0.05   # a service's actor publishes within this of a batch's first row


class BatchBuilder:
    def __init__(self, run_id: str, actor_id: str, incarnation: str, palette: str, step_cost: float,
                 flush_seconds: float | None = FLUSH_SECONDS, task_object: dict | None = None):
        """``flush_seconds`` None: batches end on counts alone (in process, so that a seed gives the
        same batches, the same planning points and so the same Q-table every time)."""
        self.flush_seconds = flush_seconds
        self.run_id, self.actor_id, self.incarnation = run_id, actor_id, incarnation
        self.palette, self.step_cost = palette, step_cost
        self.task_object = task_object or {}   # object_digest, object_name, symmetry_deg, state_harmonic of the batches
        self.next_seq = 0
        self.rows: list[tuple] = []
        self.new_acchs: list[np.ndarray] = []
        self.final_views: list[np.ndarray] = []   # one per terminated row, when given
        self._new_ref: dict[int, int] = {}
        self.stored: dict[int, np.ndarray] = {}   # the codebook rows of the batch's states by id
        self.taken_stored: dict[int, np.ndarray] = {}   # ... of the batch take() returned last
        self.first_time = 0.0

    def ref(self, state_id: int, acch: np.ndarray) -> int:
        """A state as the batch refers to it: its id, or -(k + 1) for row k of new_acchs.

        ``acch``: for a new state (``state_id`` < 0) the view; for a stored one its codebook row,
        exactly, kept (``stored``) so that a restarted learner, which may hold other states under
        that id, can be sent the state itself (outbox.py) and match it to the same state."""
        if state_id >= 0:
            if state_id not in self.stored:        # once a batch: this runs on every step
                self.stored[state_id] = np.array(acch, np.float32)
            return state_id
        key = id(acch)
        if key not in self._new_ref:
            self.new_acchs.append(acch)
            self._new_ref[key] = -len(self.new_acchs)
        return self._new_ref[key]

    def add(self, episode_id, step, state, action, reward, next_state, terminated, truncated, version,
            final_view: np.ndarray | None = None, elevations: tuple[float, float] | None = None):
        """One transition; ``final_view``: the finer ACCH of a terminated row's final image;
        ``elevations``: the arm's commanded elevation (deg) at the state and at the next state
        (rows without: the learner follows the episode's rises itself)."""
        if not self.rows:
            self.first_time = time.monotonic()
        here, after = (-1, -1) if elevations is None else (int(round(elevations[0])), int(round(elevations[1])))
        self.rows.append((episode_id, step, state, action, reward, next_state, terminated, truncated, version,
                          here, after))
        if terminated and final_view is not None:
            self.final_views.append(final_view)

    def due(self, batch_size: int) -> bool:
        """Time to publish: enough rows, ``flush_seconds`` since the first, or as many new ACCHs as
        a batch may carry less the two that one more step can bring."""
        return bool(self.rows) and (len(self.rows) >= batch_size or len(self.new_acchs) >= MAX_NEW_ACCHS - 2
                                    or len(self.final_views) >= MAX_FINAL_VIEWS
                                    or (self.flush_seconds is not None
                                        and time.monotonic() - self.first_time >= self.flush_seconds))

    @staticmethod
    def _elevations(cols: list) -> dict:
        """The batch's elevation columns: one per row when every row has them, else none."""
        here, after = np.array(cols[9], np.int16), np.array(cols[10], np.int16)
        if here.size and int(min(here.min(), after.min())) >= 0:
            return {"elevation_deg": here, "next_elevation_deg": after}
        return {}

    def take(self) -> TransitionBatch | None:
        if not self.rows:
            return None
        cols = list(zip(*self.rows))
        n_bins = self.new_acchs[0].shape[0] if self.new_acchs else 0
        n_terminated = sum(bool(row[6]) for row in self.rows)
        views = self.final_views if len(self.final_views) == n_terminated else []   # all or none
        batch = TransitionBatch(
            run_id=self.run_id, actor_id=self.actor_id, incarnation=self.incarnation,
            palette=self.palette, step_cost=self.step_cost, **self.task_object, first_seq=self.next_seq,
            episode_id=np.array(cols[0], np.int64), step=np.array(cols[1], np.int32),
            state=np.array(cols[2], np.int32), action=np.array(cols[3], np.int8),
            reward=np.array(cols[4], np.float32), next_state=np.array(cols[5], np.int32),
            terminated=np.array(cols[6], bool), truncated=np.array(cols[7], bool),
            policy_version=np.array(cols[8], np.int64),
            new_acchs=np.array(self.new_acchs, np.float32).reshape(len(self.new_acchs), n_bins),
            final_views=np.array(views, np.float32).reshape(len(views), views[0].shape[0] if views else 0),
            **self._elevations(cols))
        self.next_seq += len(self.rows)
        self.taken_stored, self.stored = self.stored, {}
        self.rows, self.new_acchs, self.final_views, self._new_ref = [], [], [], {}
        return batch
