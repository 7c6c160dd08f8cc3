"""``acch-servo actor``: a simulation actor, a thin loop around ``AcchServoEnv``.

Acts epsilon-greedily from replicas of the learner's codebook and Q-table (snapshot queries at
start, then the broadcasts), and publishes every transition (batched, flushed within 50 ms)
and an episode summary. Actor k of N takes the object rolls with roll mod N == k of 0..359,
shuffled anew for every pass. With ``--actor-index auto`` (compose replicas) k and N come from
the run's live actors instead (``Shard``), re-read before every episode.

Exploration: epsilon falls linearly from ``--epsilon-start`` to ``--epsilon-end`` over
``--epsilon-episodes`` of this actor's episodes, then stays.
"""

from __future__ import annotations

import argparse
import sys
import time
import uuid
import zlib
from collections import Counter

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from protocol import keys
from protocol.messages import (CodebookUpdate, EpisodeSummary, QTableSnapshot, TransitionBatch,
                               decode_counted, encode)
from services.errors import UsageError, from_validation
from services.lifecycle import stop_on_signals
from services.learner.codebook import DEFAULT_STATE_METRIC, Codebook
from services.sim_actor.actions import greedy_action, must_rise, turns_after
from services.session import Inbox, add_session_arguments, open_session

FLUSH_SECONDS = 0.05


class ActorConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    actor_index: int | None = Field(0, ge=0)   # None: auto (Shard)
    n_actors: int = Field(1, ge=1)
    actor_id: str = "0"
    episodes: int | None = Field(None, ge=1)
    seed: int = 0
    epsilon_start: float = Field(1.0, ge=0, le=1)
    epsilon_end: float = Field(0.05, ge=0, le=1)
    epsilon_episodes: int = Field(200, ge=1)
    batch_size: int = Field(64, ge=1, le=4096)
    joint_noise_deg: float = Field(0.5, ge=0)
    snapshot_timeout_s: float = Field(5.0, gt=0)

    @model_validator(mode="after")
    def _check(self) -> "ActorConfig":
        if self.actor_index is not None and self.actor_index >= self.n_actors:
            raise ValueError(f"actor index {self.actor_index} must be below the actor count {self.n_actors}")
        keys.check_chunk("actor id", self.actor_id)
        return self

    def epsilon(self, episode: int) -> float:
        frac = min(1.0, episode / self.epsilon_episodes)
        return self.epsilon_start + (self.epsilon_end - self.epsilon_start) * frac



def object_rolls(index: int, count: int) -> list[int]:
    """Actor k of N takes the object rolls r of 0..359 with r mod N == k."""
    return [r for r in range(360) if r % count == index]


class Shard:
    """Which actor of how many this one is: fixed (``--actor-index k --actors N``), or auto.

    Auto: the run's live actors (their liveliness tokens), sorted by id; this actor is number
    k of the N found. Every replica reads the same list, so together they cover every roll;
    read again before every episode (one liveliness query, about a millisecond), the shares
    follow replicas being added or stopped."""

    def __init__(self, config: "ActorConfig"):
        self.config = config
        # auto starts at "0 of 0", so the first refresh reports the share it finds
        self.index, self.count = (0, 0) if config.actor_index is None else (config.actor_index, config.n_actors)

    @property
    def auto(self) -> bool:
        return self.config.actor_index is None

    def refresh(self, session, run_id: str) -> bool:
        """Re-read the live actors (auto only); True when this actor's share changed."""
        if not self.auto:
            return False
        ids = {self.config.actor_id}
        for reply in session.liveliness().get(keys.alive_role(run_id, "actor"), timeout=1.0):
            parsed = keys.parse_alive(reply.ok.key_expr) if reply.ok is not None else None
            if parsed is not None:
                ids.add(parsed[1])
        ordered = sorted(ids)
        share = (ordered.index(self.config.actor_id), len(ordered))
        changed = share != (self.index, self.count)
        self.index, self.count = share
        return changed

    def rolls(self) -> list[int]:
        return object_rolls(self.index, self.count)


def _actor_index(text: str) -> int | None:
    if text == "auto":
        return None
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer or 'auto', got {text!r}") from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--actor-index", type=_actor_index, default=0, metavar="K|auto",
                        help="k of --actors N: takes rolls r with r mod N == k; 'auto': k and N "
                             "from the run's live actors (for compose replicas)")
    parser.add_argument("--actors", type=int, default=1, dest="n_actors", help="N, the number of actors")
    parser.add_argument("--actor-id", default=None,
                        help="id in keys and counters (default: the index; with auto, a random one)")
    parser.add_argument("--episodes", type=int, default=None, help="stop after this many episodes (default: run until stopped)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--epsilon-start", type=float, default=1.0)
    parser.add_argument("--epsilon-end", type=float, default=0.05)
    parser.add_argument("--epsilon-episodes", type=int, default=200)
    parser.add_argument("--batch-size", type=int, default=64, help="transitions per message (flushed within 50 ms anyway)")
    parser.add_argument("--noise-deg", type=float, default=0.5, dest="joint_noise_deg", help="joint noise sigma")
    add_session_arguments(parser)


def config_from_args(args: argparse.Namespace) -> ActorConfig:
    fields = {k: getattr(args, k) for k in ("actor_index", "n_actors", "episodes", "seed", "epsilon_start",
                                             "epsilon_end", "epsilon_episodes", "batch_size",
                                             "joint_noise_deg")}
    if args.actor_id is not None:
        fields["actor_id"] = args.actor_id
    else:
        fields["actor_id"] = str(args.actor_index) if args.actor_index is not None else f"a{uuid.uuid4().hex[:8]}"
    try:
        return ActorConfig(**fields)
    except ValidationError as exc:
        raise from_validation(exc, {"joint_noise_deg": "--noise-deg", "n_actors": "--actors"}) from None


class Replica:
    """The actor's copy of the codebook and Q-table, kept current from the broadcasts.

    The codebook's threshold and budget come with every update, so an actor matches ACCHs to
    states exactly as the learner does (and, once the codebook is full, sends no new ACCHs)."""

    def __init__(self, run_id: str, n_bins: int):
        self.run_id = run_id
        self.codebook = Codebook(n_bins, DEFAULT_STATE_METRIC)
        self.q = np.zeros((0, 5), dtype=np.float32)
        self.version = 0
        self.learner_incarnation: str | None = None
        self.rejected: Counter = Counter()
        self.needs_codebook = False

    def on_codebook(self, payload: bytes) -> None:
        update = decode_counted(payload, CodebookUpdate, self.run_id, self.rejected)
        if update is None:
            return
        if update.acchs.shape[0] and update.acchs.shape[1] != self.codebook.n_bins:
            self.rejected["bins"] += 1
            return
        if update.learner_incarnation != self.learner_incarnation:
            # a learner (re)started, perhaps from an older checkpoint: take its codebook whole
            if update.first_id != 0:
                self.needs_codebook = True
                return
            self.codebook = Codebook(self.codebook.n_bins, update.metric)
            self.learner_incarnation, self.version = update.learner_incarnation, 0
            self.q = np.zeros((0, 5), dtype=np.float32)
        try:
            self.codebook.set_rule(update.metric, update.threshold, update.budget)
        except ValueError:
            self.rejected["metric"] += 1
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


class BatchBuilder:
    """Transitions waiting to be published, as the columns of one TransitionBatch."""

    def __init__(self, run_id: str, actor_id: str, incarnation: str):
        self.run_id, self.actor_id, self.incarnation = run_id, actor_id, incarnation
        self.next_seq = 0
        self.rows: list[tuple] = []
        self.new_acchs: list[np.ndarray] = []
        self._new_ref: dict[int, int] = {}
        self.first_time = 0.0

    def ref(self, state_id: int, acch: np.ndarray) -> int:
        """A state as the batch refers to it: its id, or its row in new_acchs."""
        if state_id >= 0:
            return state_id
        key = id(acch)
        if key not in self._new_ref:
            self.new_acchs.append(acch)
            self._new_ref[key] = -len(self.new_acchs)
        return self._new_ref[key]

    def add(self, episode_id, step, state, action, reward, next_state, terminated, truncated, version):
        if not self.rows:
            self.first_time = time.monotonic()
        self.rows.append((episode_id, step, state, action, reward, next_state, terminated, truncated, version))

    def due(self, batch_size: int) -> bool:
        return bool(self.rows) and (len(self.rows) >= batch_size
                                    or time.monotonic() - self.first_time >= FLUSH_SECONDS)

    def take(self) -> TransitionBatch | None:
        if not self.rows:
            return None
        cols = list(zip(*self.rows))
        n_bins = self.new_acchs[0].shape[0] if self.new_acchs else 0
        batch = TransitionBatch(
            run_id=self.run_id, actor_id=self.actor_id, incarnation=self.incarnation,
            first_seq=self.next_seq,
            episode_id=np.array(cols[0], np.int64), step=np.array(cols[1], np.int32),
            state=np.array(cols[2], np.int32), action=np.array(cols[3], np.int8),
            reward=np.array(cols[4], np.float32), next_state=np.array(cols[5], np.int32),
            terminated=np.array(cols[6], bool), truncated=np.array(cols[7], bool),
            policy_version=np.array(cols[8], np.int64),
            new_acchs=np.array(self.new_acchs, np.float32).reshape(len(self.new_acchs), n_bins))
        self.next_seq += len(self.rows)
        self.rows, self.new_acchs, self._new_ref = [], [], {}
        return batch


class Actor:
    def __init__(self, config: ActorConfig, run_id: str, env=None):
        from .env import AcchServoEnv

        self.config = config
        self.run_id = run_id
        self.env = env or AcchServoEnv(joint_noise_deg=config.joint_noise_deg)
        self.shard = Shard(config)
        stream = config.actor_index if config.actor_index is not None else zlib.crc32(config.actor_id.encode())
        self.rng = np.random.default_rng([config.seed, stream])
        self.replica = Replica(run_id, self.env.observation_space.shape[0])
        self.batches = BatchBuilder(run_id, config.actor_id, uuid.uuid4().hex[:12])
        self.transitions_sent = 0
        self.episodes_done = 0
        self.stop_requested = False
        self.publish = None   # set by run(): callable(batch bytes)
        Codebook.compile_search(self.replica.codebook.n_bins)   # now, not in the first step

    # -- the loop -------------------------------------------------------------------------
    def choose(self, state: int, epsilon: float, turns_in_place: int = 0, rise: bool = False) -> int:
        """Epsilon-greedy on the Q-values of ``state`` (for a new state: of its nearest one);
        the greedy choice follows the controller's rules (actions.greedy_action)."""
        q = self.replica.q_values(state)
        if q is None or self.rng.random() < epsilon:
            return int(self.rng.integers(5))
        return greedy_action(q, turns_in_place, rise)

    def flush(self) -> None:
        batch = self.batches.take()
        if batch is not None:
            self.publish(encode(batch))
            self.transitions_sent += len(batch)

    def episode(self, episode_id: int, object_roll: float, poll) -> EpisodeSummary | None:
        """One episode; None when a stop cut it short (its transitions are still sent)."""
        env, replica, batches = self.env, self.replica, self.batches
        epsilon = self.config.epsilon(episode_id)
        obs, info = env.reset(seed=int(self.rng.integers(2**31)), options={"object_roll_deg": object_roll})
        state, nearest = replica.state_id(obs)
        looked_up_at = replica.codebook.size   # the codebook size that lookup searched
        total, t0, steps = 0.0, time.perf_counter(), 0
        terminated = truncated = False
        turns = 0
        while not (terminated or truncated) and not self.stop_requested:
            poll()
            if state < 0 and replica.codebook.size > looked_up_at:
                state, nearest = replica.state_id(obs)    # the learner added states meanwhile
            rise = must_rise(steps, env.max_steps, info["commanded_elevation_deg"])
            action = self.choose(state if state >= 0 else nearest, epsilon, turns, rise)
            turns = turns_after(turns, action)
            version = replica.version
            next_obs, reward, terminated, truncated, info = env.step(action)
            next_state, next_nearest = replica.state_id(next_obs)
            looked_up_at = replica.codebook.size
            batches.add(episode_id, steps, batches.ref(state, obs), action, reward,
                        batches.ref(next_state, next_obs), terminated, truncated, version)
            obs, state, nearest = next_obs, next_state, next_nearest
            total += reward
            steps += 1
            if batches.due(self.config.batch_size):
                self.flush()
        self.flush()
        if not (terminated or truncated):
            return None
        elapsed = time.perf_counter() - t0
        return EpisodeSummary(
            run_id=self.run_id, actor_id=self.config.actor_id, episode_id=episode_id,
            object_roll_deg=info["object_roll_deg"], final_roll_deg=info["gripper_roll_deg"],
            roll_error_deg=info["roll_error_deg"], roll_error_360_deg=info["roll_error_360_deg"],
            outcome=info["outcome"], steps=steps, episode_return=total,
            policy_version=replica.version, epsilon=epsilon, transitions_sent=self.transitions_sent,
            env_steps_per_s=steps / elapsed if elapsed > 0 else 0.0, wall_time=time.time(),
            rejected=dict(self.replica.rejected))

    def run(self, session) -> None:
        import zenoh

        run, cfg = self.run_id, self.config
        inbox = Inbox()
        reliable = dict(congestion_control=zenoh.CongestionControl.BLOCK,
                        reliability=zenoh.Reliability.RELIABLE)
        pub_transitions = session.declare_publisher(keys.transitions(run, cfg.actor_id), **reliable)
        pub_episodes = session.declare_publisher(keys.episodes(run, cfg.actor_id), **reliable)
        subs = [session.declare_subscriber(keys.codebook(run), inbox.callback("codebook")),
                session.declare_subscriber(keys.qtable(run), inbox.callback("qtable"))]
        token = session.liveliness().declare_token(keys.alive(run, "actor", cfg.actor_id))
        self.publish = pub_transitions.put
        if not self._wait_for_learner(session):
            return
        self._fetch_snapshots(session)

        def poll() -> None:
            while True:
                item = inbox.get(0)
                if item is None:
                    break
                (self.replica.on_codebook if item[0] == "codebook" else self.replica.on_qtable)(item[1])
            if self.replica.needs_codebook:
                self.replica.needs_codebook = False
                self._fetch_snapshots(session)

        try:
            episode_id = 0
            while not self.stop_requested and (cfg.episodes is None or episode_id < cfg.episodes):
                self._refresh_shard(session)
                rolls = self.shard.rolls()
                order = self.rng.permutation(len(rolls))
                for i in order:
                    if self.stop_requested or (cfg.episodes is not None and episode_id >= cfg.episodes):
                        break
                    if i != order[0] and self._refresh_shard(session):
                        break   # replicas came or went: start a pass over the new share
                    summary = self.episode(episode_id, float(rolls[i]), poll)
                    if summary is None:
                        break
                    pub_episodes.put(encode(summary))
                    self.episodes_done += 1
                    episode_id += 1
        finally:
            self.flush()
            inbox.close()
            for entity in (*subs, token):
                entity.undeclare()

    def _refresh_shard(self, session) -> bool:
        changed = self.shard.refresh(session, self.run_id)
        if changed:
            print(f"actor {self.config.actor_id}: now actor {self.shard.index} of {self.shard.count}, "
                  f"{len(self.shard.rolls())} object rolls", flush=True)
        return changed

    def _wait_for_learner(self, session) -> bool:
        """Publish nothing until a learner is there to apply it (its liveliness token)."""
        selector = keys.alive_role(self.run_id, "learner")
        waited = time.time()
        while not self.stop_requested:
            if any(r.ok is not None for r in session.liveliness().get(selector, timeout=1.0)):
                return True
            if time.time() - waited > 5.0:
                print(f"actor {self.config.actor_id}: waiting for a learner on run {self.run_id}", flush=True)
                waited = time.time()
            time.sleep(0.1)
        return False

    def _fetch_snapshots(self, session) -> None:
        """Late joiner: ask the learner's queryables for the full codebook and Q-table."""
        for key, handler in ((keys.codebook(self.run_id), self.replica.on_codebook),
                             (keys.qtable(self.run_id), self.replica.on_qtable)):
            for reply in session.get(key, timeout=self.config.snapshot_timeout_s):
                if reply.ok is not None:
                    handler(reply.ok.payload.to_bytes())


def run(args: argparse.Namespace) -> int:
    config = config_from_args(args)
    actor = Actor(config, args.run_id)

    stop_on_signals(lambda: setattr(actor, "stop_requested", True))
    with open_session(args, "actor") as session:
        if config.actor_index is None:
            share = "its share of the object rolls among the live actors"
        else:
            rolls = object_rolls(config.actor_index, config.n_actors)
            share = f"{len(rolls)} object rolls ({rolls[0]}, {rolls[1] if len(rolls) > 1 else ''}...)"
        print(f"actor {config.actor_id}: run {args.run_id}, {share}, publishing "
              f"{keys.transitions(args.run_id, config.actor_id)}", flush=True)
        actor.run(session)
    print(f"actor {config.actor_id}: stopped after {actor.episodes_done} episodes, "
          f"{actor.transitions_sent} transitions sent", flush=True)
    actor.env.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    from services.cli import main as cli_main
    return cli_main(["actor", *(argv if argv is not None else sys.argv[1:])])
