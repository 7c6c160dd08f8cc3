"""Tabular Q-learning and Monte-Carlo control over the codebook's states (paper section 5).

No networking here: the service (``service.py``) feeds ``apply`` with decoded batches, and tests
feed it directly. The two update rules, beside the paper's equations:

Q-learning (5.2.2):  Q(s,a) <- Q(s,a) + alpha * [r + gamma * max_a' Q(s',a') - Q(s,a)]
    no bootstrap when the episode terminated (goal or crash), bootstrap when it was truncated.

Monte Carlo (5.2.1), every visit, from complete episodes:
    G_t = r_t + gamma * G_{t+1};  N(s,a) += 1;  Q(s,a) <- Q(s,a) + (G_t - Q(s,a)) / N(s,a)

Dyna-Q (ours, the default of ``acch-servo train``): the Q-learning update, plus a learned
tabular model of every transition seen (``model.py``) whose expected backups are swept over all
(s, a) before each broadcast; and a step cost, which makes turning in place for ever cost as
much as a crash instead of nothing. The baselines keep the paper's rewards (no step cost).
"""

from __future__ import annotations

import time
from collections import defaultdict
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from protocol.messages import N_ACTIONS, ProtocolError, TransitionBatch

from .codebook import DEFAULT_STATE_BUDGET, DEFAULT_STATE_METRIC, DEFAULT_STATE_THRESHOLD, Codebook
from .model import TransitionModel

DYNA_STEP_COST = 0.03


class LearnerSettings(BaseModel):
    """The learning rule's settings (written into every checkpoint)."""
    model_config = ConfigDict(extra="forbid")
    algo: Literal["dyna", "q", "mc"] = "dyna"
    alpha: float = Field(0.2, gt=0, le=1, description="Q-learning step size")
    gamma: float = Field(0.98, gt=0, le=1, description="discount")
    step_cost: float | None = Field(None, ge=0, le=1, description="subtracted from every reward; "
                                    f"default {DYNA_STEP_COST} for dyna, 0 (the paper's rewards) otherwise")
    q_init_scale: float = Field(0.01, ge=0, description="Q starts uniform in [-scale, scale]")
    inherit_q: bool | None = Field(None, description="a new state starts from its nearest state's "
                                   "Q-values; default on for dyna, off (the paper) otherwise")
    seed: int = 0
    state_metric: Literal["cross_l1", "cross_l1_rot", "cross_l1_rot_fine"] = DEFAULT_STATE_METRIC
    state_threshold: float = Field(DEFAULT_STATE_THRESHOLD, gt=0)
    state_budget: int = Field(DEFAULT_STATE_BUDGET, ge=1, le=1_000_000)
    plan_sweeps: int = Field(50, ge=0, description="dyna: most model sweeps per planning round")
    plan_tol: float = Field(1e-4, gt=0, description="dyna: stop sweeping when no Q moves more")
    n_bins: int = Field(2100, ge=1)

    @property
    def reward_offset(self) -> float:
        cost = self.step_cost if self.step_cost is not None else (DYNA_STEP_COST if self.algo == "dyna" else 0.0)
        return -cost


class TabularLearner:
    def __init__(self, settings: LearnerSettings):
        self.settings = settings
        self.codebook = Codebook(settings.n_bins, settings.state_metric, settings.state_threshold,
                                 budget=settings.state_budget)
        self._q = np.zeros((64, N_ACTIONS), dtype=np.float64)        # grown by doubling
        self._visits = np.zeros((64, N_ACTIONS), dtype=np.int64)
        self.model = TransitionModel() if settings.algo == "dyna" else None
        self.rng = np.random.default_rng(settings.seed)
        self.transitions_applied = 0
        self.applied_per_actor: dict[str, int] = defaultdict(int)
        self.expected_seq: dict[str, tuple[str, int]] = {}  # actor -> (incarnation, next seq)
        self.gaps = 0
        self.duplicates = 0
        self.episodes_dropped = 0
        self._episodes: dict[str, tuple[int, list]] = {}     # MC: actor -> (episode id, rows)
        self.changed = False
        self.started = time.time()

    # -- states ---------------------------------------------------------------------------
    @property
    def n_states(self) -> int:
        return self.codebook.size

    @property
    def q(self) -> np.ndarray:
        return self._q[:self.codebook.size]

    @property
    def visits(self) -> np.ndarray:
        return self._visits[:self.codebook.size]

    def load_tables(self, q: np.ndarray, visits: np.ndarray) -> None:
        """Q and visit counts from a checkpoint, for the states already in the codebook."""
        n = self.codebook.size
        if q.shape != (n, N_ACTIONS) or visits.shape != (n, N_ACTIONS):
            raise ValueError(f"Q {q.shape} and visits {visits.shape} must both be ({n}, {N_ACTIONS})")
        self._q = np.zeros((max(64, 2 * n), N_ACTIONS), np.float64)
        self._visits = np.zeros_like(self._q, dtype=np.int64)
        self._q[:n], self._visits[:n] = q, visits

    def _add_state(self, acch: np.ndarray) -> int:
        """The state of a new ACCH: a match, or a new state.

        A new state starts from the Q-values of its nearest stored state (it lies just past the
        threshold, so that is the best guess there is), plus the small random initialisation;
        the very first state starts from the initialisation alone."""
        size_before = self.codebook.size
        state, nearest = self.codebook.lookup_or_add(acch)
        if self.codebook.size > size_before:
            if state >= self._q.shape[0]:
                grow = self._q.shape[0]
                self._q = np.vstack([self._q, np.zeros((grow, N_ACTIONS))])
                self._visits = np.vstack([self._visits, np.zeros((grow, N_ACTIONS), np.int64)])
            scale = self.settings.q_init_scale
            inherit = self.settings.inherit_q if self.settings.inherit_q is not None else self.settings.algo == "dyna"
            prior = self._q[nearest] if nearest >= 0 and inherit else 0.0
            self._q[state] = prior + self.rng.uniform(-scale, scale, N_ACTIONS)
        return state

    def _check_ids(self, batch: TransitionBatch, skip: int) -> None:
        """Raise ProtocolError for a batch that refers to states the codebook does not hold."""
        limit = self.codebook.size + batch.new_acchs.shape[0]
        for refs in (batch.state[skip:], batch.next_state[skip:]):
            if refs.size and int(refs.max()) >= limit:
                raise ProtocolError("state_out_of_range", f"state id {int(refs.max())} >= {self.codebook.size} states")

    def _resolve(self, batch: TransitionBatch, refs: np.ndarray, new_ids: dict) -> np.ndarray:
        out = np.empty(refs.shape[0], dtype=np.int64)
        for i, ref in enumerate(refs.tolist()):
            if ref >= 0:
                if ref >= self.codebook.size:
                    raise ProtocolError("state_out_of_range", f"state id {ref} >= {self.codebook.size} states")
                out[i] = ref
            else:
                if ref not in new_ids:
                    new_ids[ref] = self._add_state(batch.new_acchs[-ref - 1])
                out[i] = new_ids[ref]
        return out

    # -- batches --------------------------------------------------------------------------
    def apply(self, batch: TransitionBatch) -> int:
        """Apply one actor's batch in sequence order; returns how many rows were applied.

        Raises ProtocolError (nothing applied) for a batch that refers to unknown states.
        """
        actor, incarnation = batch.actor_id, batch.incarnation
        n = len(batch)
        if batch.new_acchs.shape[0] and batch.new_acchs.shape[1] != self.codebook.n_bins:
            raise ProtocolError("bins", f"ACCHs of {batch.new_acchs.shape[1]} bins, expected {self.codebook.n_bins}")
        known = self.expected_seq.get(actor)
        expected = known[1] if known is not None and known[0] == incarnation else 0
        skip = min(n, max(0, expected - batch.first_seq))
        if skip == n:
            self.duplicates += skip
            return 0
        new_ids: dict[int, int] = {}
        self._check_ids(batch, skip)           # a bad batch changes nothing
        states = self._resolve(batch, batch.state[skip:], new_ids)
        next_states = self._resolve(batch, batch.next_state[skip:], new_ids)
        if known is not None and known[0] != incarnation:
            self.drop_actor_episode(actor)   # the actor restarted: its old episode never ends
        self.gaps += max(0, batch.first_seq - expected)
        self.duplicates += skip
        rows = slice(skip, n)
        actions = batch.action[rows].astype(np.int64)
        rewards = batch.reward[rows].astype(np.float64) + self.settings.reward_offset
        terminated = batch.terminated[rows].astype(bool)
        truncated = batch.truncated[rows].astype(bool)
        episode_ids = batch.episode_id[rows]
        if self.settings.algo in ("q", "dyna"):
            self._q_learning(states, actions, rewards, next_states, terminated)
            if self.model is not None:
                self.model.add(states, actions, rewards, next_states, terminated)
        else:
            self._monte_carlo(actor, episode_ids, states, actions, rewards, terminated | truncated)
        applied = n - skip
        self.expected_seq[actor] = (incarnation, batch.first_seq + n)
        self.transitions_applied += applied
        self.applied_per_actor[actor] += applied
        self.changed = True
        return applied

    def _q_learning(self, states, actions, rewards, next_states, terminated) -> None:
        q, visits, alpha, gamma = self._q, self._visits, self.settings.alpha, self.settings.gamma
        for s, a, r, s2, done in zip(states, actions, rewards, next_states, terminated):
            target = r if done else r + gamma * q[s2].max()   # no bootstrap on termination
            q[s, a] += alpha * (target - q[s, a])
            visits[s, a] += 1

    def _monte_carlo(self, actor, episode_ids, states, actions, rewards, ended) -> None:
        for e, s, a, r, end in zip(episode_ids.tolist(), states, actions, rewards, ended):
            current = self._episodes.get(actor)
            if current is None or current[0] != e:
                if current is not None and current[1]:
                    self.episodes_dropped += 1   # the actor moved on without ending it
                current = (e, [])
                self._episodes[actor] = current
            current[1].append((s, a, r))
            if end:
                self._mc_update(current[1])
                del self._episodes[actor]

    def _mc_update(self, episode: list) -> None:
        g, gamma, q, visits = 0.0, self.settings.gamma, self._q, self._visits
        for s, a, r in reversed(episode):          # every visit
            g = r + gamma * g
            visits[s, a] += 1
            q[s, a] += (g - q[s, a]) / visits[s, a]

    def plan(self) -> int:
        """Dyna: sweep the model's backups over Q (a no-op for q and mc); returns the sweeps run."""
        if self.model is None or not self.changed:
            return 0
        sweeps, _ = self.model.plan(self._q, self._visits, self.settings.gamma,
                                    self.settings.plan_sweeps, self.settings.plan_tol)
        return sweeps

    def drop_actor_episode(self, actor: str) -> None:
        """An actor left: its unfinished Monte-Carlo episode can never end."""
        current = self._episodes.pop(actor, None)
        if current is not None and current[1]:
            self.episodes_dropped += 1

    def greedy(self, state: int) -> int:
        return int(np.argmax(self.q[state]))
