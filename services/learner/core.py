"""Tabular Q-learning and Monte-Carlo control over the codebook's states (paper section 5).

No networking here: the service (``service.py``) feeds ``apply`` with decoded batches, and tests
feed it directly. ``apply`` does the bookkeeping (per-actor sequence order, checks that refuse a
batch before anything changes, new states); the learning rules are three short functions:

Q-learning (5.2.2), ``_q_learning``:
    Q(s,a) <- Q(s,a) + alpha * [r + gamma * max_a' Q(s',a') - Q(s,a)]
    no bootstrap when the episode terminated (goal or crash), bootstrap when it was truncated.
    Online (each transition as it arrives, the default) or, with ``q_order="backward"``, the
    same update applied once to each transition of an episode when it ends, last step first.

Monte Carlo (5.2.1), every visit, from complete episodes, ``_mc_update``:
    G_t = r_t + gamma * G_{t+1};  N(s,a) += 1;  Q(s,a) <- Q(s,a) + (G_t - Q(s,a)) / N(s,a)
    (or a constant step, ``mc_alpha`` > 0, instead of 1/N: the textbook's constant-alpha MC)

Dyna-Q (ours): the Q-learning update, plus a learned
tabular model of every transition seen (``model.py``) whose expected backups are swept over all
(s, a) before each broadcast (``plan``).

The rewards are the environment's own (``AcchServoEnv``), step cost included: the learner adds
nothing. Every batch names the palette its ACCHs were labelled with and the task's step cost;
the first batch sets both, and a batch with others is refused (mixing them would mix states
or returns).
"""

from __future__ import annotations

import json
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from protocol.messages import (MAX_ACTORS, MAX_CLOCK_SKEW_S, MAX_SEQ_JUMP, N_ACTIONS, LearnerCounters, ProtocolError,
                               TransitionBatch, from_the_future, incarnation_time, newer_incarnation)
from services.acch import DEFAULT_STATE_BUDGET, DEFAULT_STATE_METRIC, DEFAULT_STATE_THRESHOLD, ELEVATION_BANDS, Codebook
from services.acch.codebook import METRICS, elevations_filed
from services.failpoints import failpoint
from services.recipes import DEFAULT_ALGO
from services.task import GOAL_ELEVATION_DEG
from services.task.actions import ACTIONS_DEG

from .checkpoint import Trained, learned_rows
from .hindsight import HindsightLabels
from .model import TransitionModel


# Each rule's defaults where they differ (the reproduction table, docs/reproduction.md, has the runs behind
# them). q and mc keep the paper's update equations and rewards; what they set is what the
# paper leaves open: the discount (q: 0.9, so that a step spent turning in place costs 10% of
# the value instead of 2%), a constant step size (mc: the textbook's constant-alpha MC, which
# forgets the returns of its first, near-random episodes), and new states' initial values
# (the nearest state's). The actors' exploration is set by algo too (sim_actor/config.py).
ALGO_DEFAULTS = {
    "dyna": {"q_order": "online", "gamma": 0.98, "mc_alpha": 0.0, "inherit_q": True, "state_elevations": False},
    "q": {"q_order": "online", "gamma": 0.9, "mc_alpha": 0.0, "inherit_q": True, "state_elevations": False},
    "mc": {"q_order": "online", "gamma": 0.98, "mc_alpha": 0.1, "inherit_q": True, "state_elevations": False},
    "hindsight": {"q_order": "online", "gamma": 0.98, "mc_alpha": 0.0, "inherit_q": True, "state_elevations": True},
}
PLANNING = ("dyna", "hindsight")   # the rules with a model to plan on


class LearnerSettings(BaseModel):
    """The learning rule's settings (written into every checkpoint)."""
    model_config = ConfigDict(extra="forbid")
    algo: Literal["dyna", "q", "mc", "hindsight"] = Field(
        DEFAULT_ALGO, description="dyna: Q-learning plus planning on a learned model; q: Q-learning, mc: Monte "
        "Carlo (the paper's); hindsight: dyna plus every action's value at each view of an episode that "
        "reached the goal, from the arm's own poses (few trials, hindsight.py; the default)")
    alpha: float = Field(0.2, gt=0, le=1, description="Q-learning step size")
    q_order: Literal["online", "backward"] | None = Field(
        None, description="q: apply each transition's update as it arrives (online), or each episode's, "
        "once, last step first, when it ends (backward: the same update, in the order that carries the "
        "final reward to the start in one pass); default by algo, ALGO_DEFAULTS")
    gamma: float | None = Field(None, gt=0, le=1, description="discount; default by algo, ALGO_DEFAULTS")
    mc_alpha: float | None = Field(None, ge=0, le=1, description="mc: a constant step size (forgets old "
                                   "returns); 0 averages every visit's return, 1/N (the paper's); "
                                   "default by algo, ALGO_DEFAULTS")
    q_init_scale: float = Field(0.01, ge=0, le=1, description="Q starts uniform in [-scale, scale]")
    inherit_q: bool | None = Field(None, description="a new state starts from its nearest state's "
                                   "Q-values (an initialisation: the paper leaves it open); default by algo")
    seed: int = Field(0, ge=0, lt=2**63, description="seed of the Q initialisation")
    state_metric: Literal[tuple(METRICS)] = Field(DEFAULT_STATE_METRIC, description="codebook metric")
    state_threshold: float = Field(DEFAULT_STATE_THRESHOLD, gt=0, description="distance beyond which an "
                                   "ACCH becomes a new state")
    state_budget: int = Field(DEFAULT_STATE_BUDGET, ge=1, le=1_000_000, description="most states; past "
                              "it every ACCH is matched to its nearest state")
    state_elevations: bool | None = Field(None, description="a state knows the arm's commanded elevation: "
                                          "its values are a stored ACCH's at one elevation (the arm knows its "
                                          "joints; services/acch/codebook.py); default by algo (hindsight: on; "
                                          "q, mc, dyna: off, the paper's state)")
    plan_sweeps: int = Field(50, ge=0, description="dyna: most model sweeps per planning round")
    plan_tol: float = Field(1e-4, gt=0, description="dyna: stop sweeping when no Q moves more")
    n_bins: int = Field(2100, ge=1)

    @model_validator(mode="after")
    def _algo_defaults(self) -> "LearnerSettings":
        """Fill what was left unset with the algorithm's own defaults (so checkpoints say them)."""
        for name, value in ALGO_DEFAULTS[self.algo].items():
            if getattr(self, name) is None:
                setattr(self, name, value)
        return self

    @property
    def inherits_q(self) -> bool:
        return bool(self.inherit_q)


class TabularLearner:
    def __init__(self, settings: LearnerSettings):
        self.settings = settings
        self.codebook = self._new_codebook()
        self._q = np.zeros((64, N_ACTIONS), dtype=np.float64)        # grown by doubling
        self._visits = np.zeros((64, N_ACTIONS), dtype=np.int64)
        self.model = TransitionModel() if settings.algo in PLANNING else None
        self.hindsight = HindsightLabels() if settings.algo == "hindsight" else None
        self.rng = np.random.default_rng(settings.seed)
        self.counters = LearnerCounters()
        self.expected_seq: dict[str, tuple[str, int]] = {}  # actor -> (incarnation, next seq)
        self.palette: str | None = None      # what the first batch named (None: no batch yet)
        self.step_cost: float | None = None
        self.task_object: dict | None = None  # the object the first batch named: digest, name, symmetry_deg, state_harmonic
        self._episodes: dict[str, tuple[int, list]] = {}     # actor -> (episode id, rows) of whole-episode rules
        self._arm: dict[str, tuple[int, int, int]] = {}   # actor -> (episode, next step, its commanded elevation)
        self.changed = False

    # -- states ---------------------------------------------------------------------------
    def _new_codebook(self) -> Codebook:
        settings = self.settings
        return Codebook(settings.n_bins, settings.state_metric, settings.state_threshold, budget=settings.state_budget,
                        elevations=ELEVATION_BANDS if settings.state_elevations else 1)

    @property
    def n_states(self) -> int:
        return self.codebook.size

    @property
    def n_rows(self) -> int:
        """Q-table rows: a state's at each commanded elevation, when states know it."""
        return self.codebook.n_rows

    @property
    def q(self) -> np.ndarray:
        return self._q[:self.n_rows]

    @property
    def visits(self) -> np.ndarray:
        return self._visits[:self.n_rows]

    def _add_state(self, acch: np.ndarray) -> int:
        """The state of a new ACCH: a match, or a new state.

        With ``inherit_q`` a new state starts from the Q-values of its nearest stored state (it
        lies just past the threshold, so that is the best guess there is), plus the small random
        initialisation; otherwise (and for the very first state) from the initialisation alone."""
        book = self.codebook
        size_before = book.size
        state, nearest = book.lookup_or_add(acch)
        if book.size > size_before:
            k = book.elevations      # its rows: one per commanded elevation, each from the nearest state's
            rows = slice(state * k, state * k + k)
            if rows.stop > self._q.shape[0]:
                grow = max(self._q.shape[0], rows.stop - self._q.shape[0])
                self._q = np.vstack([self._q, np.zeros((grow, N_ACTIONS))])
                self._visits = np.vstack([self._visits, np.zeros((grow, N_ACTIONS), np.int64)])
                if self.hindsight is not None:
                    self.hindsight.grow(self._q.shape[0])
            scale = self.settings.q_init_scale
            prior = self._q[nearest * k:nearest * k + k] if nearest >= 0 and self.settings.inherits_q else 0.0
            self._q[rows] = prior + self.rng.uniform(-scale, scale, (k, N_ACTIONS))
        return state

    # -- batches: bookkeeping -------------------------------------------------------------
    def apply(self, batch: TransitionBatch) -> int:
        """Apply one actor's batch in sequence order; returns how many rows were applied.

        Raises ProtocolError for a batch it refuses; a refused batch changes nothing but the
        rejection count (the caller counts it: ``counters.rejected``)."""
        skip, expected = self._admit(batch)
        n = len(batch)
        if skip == n:
            self.counters.duplicates += skip
            return 0
        actor = batch.actor_id
        known = self.expected_seq.get(actor)
        if known is not None and known[0] != batch.incarnation:
            self.drop_actor_episode(actor)   # the actor restarted: its old episode never ends
        self.palette, self.step_cost = batch.palette, batch.step_cost
        if self.task_object is None:
            self._take_object({"digest": batch.object_digest, "name": batch.object_name,
                               "symmetry_deg": batch.symmetry_deg, "state_harmonic": batch.state_harmonic,
                               "task": batch.task})
        new_ids: dict[int, int] = {}
        elevation, next_elevation = self._elevations(batch, skip)
        states = self.codebook.rows(self._resolve(batch, batch.state[skip:], new_ids), elevation)
        next_states = self.codebook.rows(self._resolve(batch, batch.next_state[skip:], new_ids), next_elevation)
        rows = slice(skip, n)
        self.learn(actor, batch.episode_id[rows], states, batch.action[rows].astype(np.int64),
                   batch.reward[rows].astype(np.float64), next_states,
                   batch.terminated[rows].astype(bool), batch.truncated[rows].astype(bool),
                   batch.step[rows].astype(np.int64), self._final_views(batch, skip))
        failpoint("apply")           # rows applied, their bookkeeping not yet
        applied = n - skip
        counters = self.counters
        counters.gaps += max(0, batch.first_seq - expected)
        counters.duplicates += skip
        counters.transitions_applied += applied
        counters.applied_per_actor[actor] = counters.applied_per_actor.get(actor, 0) + applied
        self.expected_seq[actor] = (batch.incarnation, batch.first_seq + n)
        self.changed = True
        return applied

    def _admit(self, batch: TransitionBatch) -> tuple[int, int]:
        """Check a batch before anything changes: (leading rows already applied, the sequence
        number expected next from this actor)."""
        if batch.new_acchs.shape[0] and batch.new_acchs.shape[1] != self.codebook.n_bins:
            raise ProtocolError("bins", f"ACCHs of {batch.new_acchs.shape[1]} bins, expected {self.codebook.n_bins}")
        theirs = (batch.object_digest, batch.symmetry_deg, batch.state_harmonic, batch.task)
        ours = self.task_object and (self.task_object["digest"], self.task_object["symmetry_deg"],
                                     self.task_object["state_harmonic"], self.task_object["task"])
        if ours and theirs != ours:
            raise ProtocolError("task_mismatch", f"transitions of object {batch.object_name or '(unnamed)'} "
                                f"({batch.object_digest or 'not said'}, symmetry {batch.symmetry_deg:g} deg, "
                                f"codebook harmonic {batch.state_harmonic}, task {batch.task}), this learner's are of "
                                f"{self.task_object['name'] or '(unnamed)'} ({self.task_object['digest'] or 'not said'}, "
                                f"symmetry {ours[1]:g} deg, codebook harmonic {ours[2]}, task {ours[3]})")
        if self.palette is not None and batch.palette != self.palette:
            raise ProtocolError("palette_mismatch", f"ACCHs labelled with palette {batch.palette!r}, "
                                f"this learner's are {self.palette!r}")
        if self.step_cost is not None and batch.step_cost != self.step_cost:
            raise ProtocolError("task_mismatch", f"rewards with step cost {batch.step_cost}, "
                                f"this learner's have {self.step_cost}")
        if self.hindsight is not None and batch.final_views.shape[0]:
            problem = self.hindsight.unfit_width(batch.final_views.shape[1])
            if problem:
                raise ProtocolError("bins", problem)
        if from_the_future(incarnation_time(batch.incarnation)):
            # an incarnation the actor cannot have started yet: following it would refuse the
            # genuine actor's every batch as older (stale_incarnation)
            raise ProtocolError("future", f"actor {batch.actor_id}'s incarnation {batch.incarnation} starts more "
                                f"than {MAX_CLOCK_SKEW_S:g} s after this learner's clock")
        known = self.expected_seq.get(batch.actor_id)
        if known is None and len(self.expected_seq) >= MAX_ACTORS:
            raise ProtocolError("too_many_actors", f"this learner keeps {MAX_ACTORS} actors apart already")
        if known is not None and known[0] != batch.incarnation and not newer_incarnation(batch.incarnation, known[0]):
            # an actor restarts with a newer incarnation; an older one's batches are replays
            raise ProtocolError("stale_incarnation", f"actor {batch.actor_id}'s incarnation {batch.incarnation} "
                                f"started before the one it follows, {known[0]}")
        expected = known[1] if known is not None and known[0] == batch.incarnation else 0
        if batch.first_seq - expected > MAX_SEQ_JUMP:
            raise ProtocolError("seq_jump", f"sequence number {batch.first_seq} is {batch.first_seq - expected} "
                                f"past the expected {expected}")
        if batch.first_seq > max(expected, batch.oldest_kept):
            # rows before it are on their way again (the actor's outbox sends from what this learner
            # announces it applied); rows the actor no longer keeps are lost, and counted as gaps
            raise ProtocolError("ahead", f"rows from {batch.first_seq} of actor {batch.actor_id}, this learner "
                                f"expects {expected} first")
        skip = min(len(batch), max(0, expected - batch.first_seq))
        for refs in (batch.state[skip:], batch.next_state[skip:]):
            if refs.size and int(refs.max()) >= self.codebook.size:
                raise ProtocolError("state_out_of_range", f"state id {int(refs.max())} >= {self.codebook.size} states")
        return skip, expected

    def _final_views(self, batch: TransitionBatch, skip: int) -> list | None:
        """The final views of the rows from ``skip`` on, one per row (None where not terminated),
        or None when the batch has none."""
        views = batch.final_views
        if not views.shape[0]:
            return None
        k = int(np.count_nonzero(batch.terminated[:skip]))
        out = []
        for done in batch.terminated[skip:].tolist():
            out.append(views[k] if done else None)
            k += done
        return out

    def _elevations(self, batch: TransitionBatch, skip: int) -> tuple[np.ndarray, np.ndarray]:
        """The arm's commanded elevation (deg) at the states and next states of a batch's rows
        from ``skip`` on: the batch's own columns, or, where it has none, each episode's rises
        followed from its first step (``self._arm``)."""
        actor = batch.actor_id
        if batch.elevation_deg.shape[0]:
            out = batch.elevation_deg[skip:].astype(np.int64), batch.next_elevation_deg[skip:].astype(np.int64)
            last = len(batch) - 1
            self._arm[actor] = (int(batch.episode_id[last]), int(batch.step[last]) + 1, int(batch.next_elevation_deg[last]))
            return out
        here, after = [], []
        for episode, step, action in zip(batch.episode_id[skip:].tolist(), batch.step[skip:].tolist(),
                                         batch.action[skip:].tolist()):
            known = self._arm.get(actor)
            elevation = known[2] if known is not None and known[:2] == (episode, step) else 0
            rise = ACTIONS_DEG[action][0]
            here.append(elevation)
            after.append(min(int(GOAL_ELEVATION_DEG), elevation + int(rise)))
            self._arm[actor] = (episode, step + 1, after[-1])
        return np.array(here, np.int64), np.array(after, np.int64)

    def _resolve(self, batch: TransitionBatch, refs: np.ndarray, new_ids: dict) -> np.ndarray:
        """State ids of a batch's references: ids as they are, new ACCHs matched or added."""
        out = np.empty(refs.shape[0], dtype=np.int64)
        for i, ref in enumerate(refs.tolist()):
            if ref < 0 and ref not in new_ids:
                new_ids[ref] = self._add_state(batch.new_acchs[-ref - 1])
            out[i] = ref if ref >= 0 else new_ids[ref]
        return out

    # -- the learning rules ---------------------------------------------------------------
    def learn(self, actor, episode_ids, states, actions, rewards, next_states, terminated, truncated,
              steps=None, final_views=None) -> None:
        """One actor's consecutive transitions, through the configured rule (hindsight also
        needs ``steps``, each row's step in its episode, and ``final_views``, the terminated
        rows' final views)."""
        episodes = []    # the episodes this batch completed, as columns, for the rules that need them
        if self.settings.algo == "mc" or self.settings.q_order == "backward" or self.hindsight is not None:
            steps = np.arange(len(states)) if steps is None else steps
            views = [None] * len(states) if final_views is None else final_views
            rows = zip(states, actions, rewards, next_states, terminated, steps, views)
            episodes = [list(zip(*e)) for e in self._complete_episodes(actor, episode_ids, rows,
                                                                       terminated | truncated)]
        if self.hindsight is not None:
            for episode in episodes:
                self._label(*episode)
        if self.settings.algo == "mc":
            for s, a, r, *_ in episodes:
                self._mc_update(s, a, r)
            return
        if self.settings.q_order == "backward":
            for episode in episodes:
                self._q_learning(*(np.array(column)[::-1] for column in episode[:5]))
        else:
            self._q_learning(states, actions, rewards, next_states, terminated)
        if self.model is not None:
            self.model.add(states, actions, rewards, next_states, terminated)

    def _q_learning(self, states, actions, rewards, next_states, terminated) -> None:
        q, visits, alpha, gamma = self._q, self._visits, self.settings.alpha, self.settings.gamma
        for s, a, r, s2, done in zip(states, actions, rewards, next_states, terminated):
            target = r if done else r + gamma * q[s2].max()   # no bootstrap on termination
            q[s, a] += alpha * (target - q[s, a])
            visits[s, a] += 1

    def _complete_episodes(self, actor, episode_ids, rows, ended) -> list[list]:
        """Collect one actor's rows per episode; the episodes this batch completed, in order
        (an episode left unfinished when the actor moves on is dropped and counted)."""
        done = []
        for e, row, end in zip(episode_ids.tolist(), rows, ended):
            current = self._episodes.get(actor)
            if current is None or current[0] != e:
                if current is not None and current[1]:
                    self.counters.episodes_dropped += 1   # the actor moved on without ending it
                current = (e, [])
                self._episodes[actor] = current
            current[1].append(row)
            if end:
                done.append(current[1])
                del self._episodes[actor]
        return done

    def _mc_update(self, states, actions, rewards) -> None:
        g, gamma, q, visits, alpha = 0.0, self.settings.gamma, self._q, self._visits, self.settings.mc_alpha
        for s, a, r in reversed(list(zip(states, actions, rewards))):          # every visit
            g = r + gamma * g
            visits[s, a] += 1
            q[s, a] += (g - q[s, a]) * (alpha if alpha > 0 else 1.0 / visits[s, a])

    def _label(self, states, actions, rewards, next_states, terminated, steps, views) -> None:
        """Hindsight: an episode seen whole from its first step that ended at the top labels
        its views (hindsight.py; a timeout, or one with rows missing, does not)."""
        if not (terminated[-1] and list(steps) == list(range(len(steps)))):
            return
        cost = self.step_cost or 0.0
        self.hindsight.episode(np.array(states), np.array(actions), rewards[-1] + cost > 0, views[-1],
                               cost, self.settings.gamma)

    def trained(self) -> Trained:
        """What the greedy controller acts on, as a checkpoint of this learner would load: the
        codebook, the Q-table and the rows training learned (no record)."""
        label_n = None if self.hindsight is None else self.hindsight.label_n[:self.n_rows]
        return Trained(self.codebook, self.q, {}, learned_rows(self.n_rows, self.visits, label_n))

    @property
    def labelled(self) -> np.ndarray:
        """hindsight: the states with labels (a boolean per state)."""
        if self.hindsight is None:
            return np.zeros(self.n_rows, bool)
        return self.hindsight.label_n[:self.n_rows] > 0

    def plan(self) -> int:
        """Dyna: sweep the model's backups over Q (a no-op for q and mc); returns the sweeps run."""
        failpoint("plan")
        if self.model is None or not self.changed:
            return 0
        fixed = None
        if self.hindsight is not None:   # labelled states hold their labels' mean; the sweeps leave them be
            labels = self.hindsight
            fixed = labels.label_n[:self._q.shape[0]] > 0
            self._q[fixed] = labels.label_sum[fixed] / labels.label_n[fixed, None]
            self._from_nearest_elevation(fixed)
        sweeps, _ = self.model.plan(self._q, self._visits, self.settings.gamma,
                                    self.settings.plan_sweeps, self.settings.plan_tol, fixed)
        return sweeps

    def _from_nearest_elevation(self, labelled: np.ndarray) -> None:
        """A state's rows at the elevations it was never seen at (no labels, no visits) take the
        values of its nearest elevation that has labels: what the state knows, not a guess."""
        k = self.codebook.elevations
        n = self.codebook.size
        if k == 1 or n == 0:
            return
        have = labelled[:n * k].reshape(n, k)
        unseen = ~have & (self._visits[:n * k].sum(1) == 0).reshape(n, k)
        if not (unseen & have.any(1)[:, None]).any():
            return
        band = np.arange(k)
        below = np.maximum.accumulate(np.where(have, band, -k), axis=1)             # nearest labelled at or below
        above = np.minimum.accumulate(np.where(have, band, 2 * k)[:, ::-1], axis=1)[:, ::-1]   # ... at or above
        source = np.where(band - below <= above - band, below, above)
        fill = unseen & have.any(1)[:, None]
        views, bands = np.nonzero(fill)
        self._q[views * k + bands] = self._q[views * k + source[views, bands]]

    def drop_actor_episode(self, actor: str) -> None:
        """An actor left: its unfinished Monte-Carlo episode can never end."""
        current = self._episodes.pop(actor, None)
        if current is not None and current[1]:
            self.counters.episodes_dropped += 1

    def _take_object(self, task_object: dict) -> None:
        """The object this learner's transitions are of; its grasp's symmetry is what the goal
        roll is known modulo (hindsight.py), and the codebook reads rotations from the angular
        harmonic its top carries (``AcchServoEnv.state_harmonic``; 1 where not said)."""
        self.task_object = {"digest": str(task_object.get("digest", "")), "name": str(task_object.get("name", "")),
                            "symmetry_deg": float(task_object.get("symmetry_deg", 180.0)),
                            "state_harmonic": int(task_object.get("state_harmonic", 1)),
                            "task": str(task_object.get("task", "paper"))}
        book = self.codebook
        book.set_rule(book.metric, book.threshold, book.budget, self.task_object["state_harmonic"])
        if self.hindsight is not None:
            self.hindsight.period = self.task_object["symmetry_deg"]

    # -- state: what a checkpoint holds ---------------------------------------------------
    def state_dict(self) -> tuple[dict[str, np.ndarray], dict]:
        """(arrays, meta): everything needed to continue, for ``load_state_dict``."""
        arrays = {"codebook": self.codebook.acchs.copy(), "q": self.q.copy(),   # float64: resume exactly
                  "visits": self.visits.copy()}
        if self.model is not None:
            arrays.update(self.model.arrays())
        if self.hindsight is not None:
            arrays.update(self.hindsight.arrays(self.n_rows))
        arrays.update(self._open_episode_arrays())
        meta = {"settings": self.settings.model_dump(), "counters": self.counters.model_dump(),
                "expected_seq": {a: list(v) for a, v in self.expected_seq.items()},
                "palette": self.palette, "step_cost": self.step_cost, "object": self.task_object,
                # whole-episode rules: each actor's episode under way, so a resumed learner ends it
                "open_episodes": [[actor, int(e), len(rows)] for actor, (e, rows) in self._episodes.items()],
                # where the new states' initialisation stands: a resumed learner draws what this one would
                "rng": json.dumps(self.rng.bit_generator.state)}
        return arrays, meta

    def load_state_dict(self, arrays: dict[str, np.ndarray], meta: dict) -> None:
        """Continue from ``state_dict``'s output; raises ValueError when it does not fit."""
        if meta["settings"].get("algo") != self.settings.algo:
            raise ValueError(f"it was trained with --algo {meta['settings'].get('algo')}, not {self.settings.algo}")
        codebook = np.asarray(arrays["codebook"], np.float32)
        q, visits = arrays["q"], arrays["visits"]
        # its states are filed as the checkpoint's were (one saved before states knew the elevation: not)
        elevations = elevations_filed(codebook.shape[0], q.shape[0] if q.ndim == 2 else -1,
                                      ELEVATION_BANDS if meta["settings"].get("state_elevations") else 1)
        self.settings = self.settings.model_copy(update={"state_elevations": elevations > 1})
        self.codebook = self._new_codebook()
        n = q.shape[0]
        if q.shape != (n, N_ACTIONS) or visits.shape != (n, N_ACTIONS):
            raise ValueError(f"Q {q.shape} and visits {visits.shape} must both be ({n}, {N_ACTIONS})")
        self.codebook.extend(0, codebook)
        capacity = 64
        while capacity < n:           # as the rows grew: by doubling from 64
            capacity *= 2
        self._q = np.zeros((capacity, N_ACTIONS), np.float64)
        self._visits = np.zeros_like(self._q, dtype=np.int64)
        self._q[:n], self._visits[:n] = q, visits
        if self.hindsight is not None:
            self.hindsight = HindsightLabels(self._q.shape[0])
            self.hindsight.load(arrays)
        if self.model is not None:
            self.model.load(arrays)
        self.counters = LearnerCounters.model_validate(meta["counters"])
        self.expected_seq = {a: (str(inc), int(seq)) for a, (inc, seq) in meta["expected_seq"].items()}
        palette = meta.get("palette")   # a string since the actors report it (older checkpoints: a map)
        self.palette = palette if isinstance(palette, str) else None
        self.step_cost = meta.get("step_cost")
        self.task_object = None
        if isinstance(meta.get("object"), dict):
            self._take_object(meta["object"])
        self.rng = np.random.default_rng([self.settings.seed, int(meta.get("version", 0))])
        if isinstance(meta.get("rng"), str):
            self.rng.bit_generator.state = json.loads(meta["rng"])
        self._episodes = self._open_episodes(arrays, meta.get("open_episodes") or [])
        self.changed = True

    # the columns of an episode's rows (see learn): state, action, reward, next state, terminated,
    # step, final view (None: only an episode's last row has one, and an open episode has none yet)
    _OPEN_COLUMNS = (("states", np.int64), ("actions", np.int64), ("rewards", np.float64),
                     ("next_states", np.int64), ("terminated", bool), ("steps", np.int64))

    def _open_episode_arrays(self) -> dict[str, np.ndarray]:
        rows = [row for _, episode in self._episodes.values() for row in episode]
        return {f"open_{name}": np.array([row[k] for row in rows], dtype).reshape(len(rows))
                for k, (name, dtype) in enumerate(self._OPEN_COLUMNS)}

    def _open_episodes(self, arrays: dict[str, np.ndarray], open_episodes: list) -> dict[str, tuple[int, list]]:
        columns = [np.asarray(arrays.get(f"open_{name}", np.zeros(0)), dtype) for name, dtype in self._OPEN_COLUMNS]
        total = sum(int(n) for _, _, n in open_episodes)
        if any(c.shape != (total,) for c in columns):
            raise ValueError(f"the open episodes' rows ({total}) do not match their columns")
        out, at = {}, 0
        for actor, episode, n in open_episodes:
            out[str(actor)] = (int(episode), [(*(c[i] for c in columns), None) for i in range(at, at + int(n))])
            at += int(n)
        return out
