"""``acch-servo actor``: a simulation actor, a thin loop around ``AcchServoEnv``.

Acts epsilon-greedily from its replica of the learner's codebook and Q-table (``replica.py``:
snapshot queries at start, then the broadcasts), publishes every transition (``batches.py``:
batched, flushed within 50 ms) and an episode summary, and takes its share of the object rolls
(``shard.py``). Exploration: epsilon falls linearly from ``--epsilon-start`` to
``--epsilon-end`` over ``--epsilon-episodes`` of this actor's episodes, then stays.

Before its second episode an actor waits until it holds a table the learner made after it
joined (one that learned from its first episode, or from another actor's): an actor never runs
its whole budget on the table it started with, however slow the learner is to answer.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
import zlib

import numpy as np

from protocol import keys
from protocol.messages import (N_ACTIONS, EpisodeSummary, LearnerStatus, count, decode_counted, encode,
                               new_incarnation, not_news)
from protocol.signing import Signer, Verifier
from services.acch import Codebook
from services.records import sim
from services.lifecycle import stop_on_signals
from services.errors import UsageError
from services.secrets import actor_name, claim_actor
from services.session import Inbox, identity, open_session, put, query_payloads, zenoh_encoding

from services.task.actions import InPlace, greedy_action, must_rise
from .batches import BatchBuilder
from .outbox import RESEND_AFTER_S, Outbox, OutboxError
from .config import ActorConfig, add_arguments, config_from_args  # noqa: F401 (the CLI's entry points)
from services.world.camera import CameraRandomizer, describe
from services.world.light import LightRandomizer
from .replica import Replica
from .shard import Shard
from services.task import Rewards

LEARNING_WAIT_S = 30.0   # the longest an actor waits for a table that learned from anything
FINAL_WAIT_S = 120.0     # ... and, its budget spent, for the learner to apply every row it sent
STOP_WAIT_S = 5.0        # ... and, asked to stop, the same (a learner that is gone is not waited for long)
FETCH_INTERVAL_S = 0.5   # the most often an actor that is out of step asks for the full snapshots


class Actor:
    def __init__(self, config: ActorConfig, run_id: str, env=None, signer: Signer | None = None,
                 verifier: Verifier | None = None):
        from services.env.acch_servo import AcchServoEnv

        self.config = config
        self.run_id = run_id
        self.env = env or AcchServoEnv(object=config.object, joint_noise_deg=config.joint_noise_deg,
                                       rewards=Rewards(step_cost=config.step_cost), camera=config.camera,
                                       placement_offset_mm=config.placement_offset_mm,
                                       smoothing_px=config.smoothing_px, tone_correction=config.tone_correction,
                                       task=config.task, placement_radius_mm=config.placement_radius_mm)
        self.shard = Shard(config.actor_id, config.actor_index, config.n_actors)
        stream = config.actor_index if config.actor_index is not None else zlib.crc32(config.actor_id.encode())
        self.rng = np.random.default_rng([config.seed, stream])
        harmonic = self.env.state_harmonic()
        self.replica = Replica(run_id, self.env.observation_space.shape[0], harmonic)
        self.signer, self.verifier = signer, verifier   # --secrets: sign what it sends, check what it takes
        obj = self.env.object
        self.batches = BatchBuilder(run_id, config.actor_id, new_incarnation(),
                                    self.env.view_digest, self.env.rewards.step_cost,
                                    task_object={"object_digest": obj.digest, "object_name": obj.name[:64],
                                                 "symmetry_deg": obj.symmetry_deg, "state_harmonic": harmonic,
                                                 "task": self.env.task})
        self.transitions_sent = 0
        self.episodes_done = 0
        self.steps_done = 0       # env steps taken (the --steps budget counts them)
        self.lights = LightRandomizer.parse(config.light_randomize) if config.light_randomize else None
        self.cameras = CameraRandomizer.parse(config.camera_randomize) if config.camera_randomize else None
        self.stop_requested = False
        self.publish = None   # set by run(): callable(batch bytes)
        self.inbox: Inbox | None = None   # set by run(): its dropped broadcasts go into each summary
        self.outbox: Outbox | None = None   # set by run(): what it sent, until a learner checkpoint holds it
        self.first_episode = 0              # the id of its first episode (after a predecessor's, on disk)
        self._learner_seen = None           # (learner incarnation, expected row, since when) of the last status
        self._status_at: float | None = None   # the stamp of the last learner status taken
        self._floors: dict[str, int] = {}   # learner incarnation -> states of its latest checkpoint
        self._batch_lineage = ""            # the learner whose state ids the batch being filled holds
        Codebook.compile_search(self.replica.codebook.n_bins)   # now, not in the first step
        self.listeners: list = []           # --record: recorders that hear the first episodes' steps
        self.record_episodes = 0

    # -- the loop -------------------------------------------------------------------------
    def choose(self, row: int, epsilon: float, in_place: InPlace = InPlace(), rise: bool = False) -> int:
        """Epsilon-greedy on the Q-values of table ``row`` (a state, or for a new state its nearest
        one, at the arm's commanded elevation: ``codebook.row``); the greedy choice follows the
        controller's rules (actions.greedy_action)."""
        q = self.replica.q_values(row)
        if q is None or self.rng.random() < epsilon:
            return int(self.rng.integers(N_ACTIONS))
        return greedy_action(q, in_place, rise)

    def flush(self) -> None:
        batch = self.batches.take()
        if batch is None:
            return
        outbox = self.outbox
        self.transitions_sent += len(batch)
        if outbox is None:
            self.publish(encode(batch))
            return
        batch.oldest_kept = batch.first_seq if outbox.oldest is None else outbox.oldest
        lineage = self._batch_lineage          # whose state ids the batch holds (a batch holds one learner's)
        payload = encode(batch)
        kept = outbox.add(batch, self.batches.taken_stored, self._floors.get(lineage, 0), lineage, payload)
        learner = (self._learner_seen[0] if self._learner_seen is not None else "") or lineage
        if learner == lineage:
            self.publish(payload)
        else:   # a learner restarted and this replica holds its predecessor's states yet: send them as ACCHs
            for part in Outbox.for_learner(kept, learner):
                self.publish(encode(part))

    # -- exactly once across a learner crash (outbox.py) -----------------------------------
    def on_learner_status(self, payload: bytes) -> None:
        """The learner's status: drop what its checkpoint holds; send again what it lacks."""
        status = decode_counted(payload, LearnerStatus, self.run_id, self.replica.rejected)
        if status is None:
            return
        reason = not_news(status.wall_time, self._status_at)
        if reason:
            count(self.replica.rejected, reason)     # a replayed status would resend or ack the wrong rows
            return
        self._status_at = status.wall_time
        self.replica.table.announce(status.learner_incarnation, status.version)
        if self.outbox is None:
            return
        me, incarnation = self.config.actor_id, self.batches.incarnation
        self._floors[status.learner_incarnation] = status.checkpoint_states
        done = status.checkpointed_seq.get(me)
        if done is not None and done[0] == incarnation:
            self.outbox.ack(done[1])
        mine = status.expected_seq.get(me)
        expected = mine[1] if mine is not None and mine[0] == incarnation else 0
        now = time.monotonic()
        seen = self._learner_seen
        if expected >= self.batches.next_seq or seen is None:
            self._learner_seen = (status.learner_incarnation, expected, now)
            return
        if seen[0] != status.learner_incarnation or (seen[1] == expected and now - seen[2] >= RESEND_AFTER_S):
            self.resend(expected, status.learner_incarnation)      # a new learner, or rows lost on the way
            self._learner_seen = (status.learner_incarnation, expected, time.monotonic())
        elif seen[1] != expected:
            self._learner_seen = (status.learner_incarnation, expected, now)

    def resend(self, expected: int, learner: str) -> None:
        """Everything kept from row ``expected`` on, again, in order (states as ``learner`` can read them)."""
        pending = self.outbox.pending(expected)
        for kept in pending:
            for batch in Outbox.for_learner(kept, learner):
                self.publish(encode(batch))
                self.outbox.resent += len(batch)
        if pending:
            print(f"actor {self.config.actor_id}: sent {sum(len(k.batch) for k in pending)} transitions again "
                  f"from row {max(expected, pending[0].batch.first_seq)} (learner {learner} expects row {expected})",
                  flush=True)

    def _wait_until_applied(self, poll, timeout: float = FINAL_WAIT_S) -> None:
        """The budget spent: stay (sending again what a restarted learner lacks) until the learner
        has applied every row, so none is lost with this process. Asked to stop, the same for at
        most ``STOP_WAIT_S``: the learner drops the unfinished episode of an actor whose token is
        gone, and rows that reached it after the token went (a token's end can overtake the last
        batch) would start an episode that never ends there."""
        waited = time.monotonic()
        while self._learner_behind():
            limit = min(timeout, STOP_WAIT_S) if self.stop_requested else timeout
            if time.monotonic() - waited > limit:
                print(f"actor {self.config.actor_id}: the learner has not applied rows "
                      f"{self._learner_seen[1] if self._learner_seen else 0}..{self.batches.next_seq - 1} within "
                      f"{limit:g} s of the last episode; stopping without them", flush=True)
                return
            poll(0.1)

    def _learner_behind(self) -> bool:
        seen = self._learner_seen
        return self.outbox is not None and self.batches.next_seq > 0 and (seen is None or seen[1] < self.batches.next_seq)

    def _wait_for_room(self, poll) -> None:
        """A full outbox: step no more until a learner checkpoint makes room (nothing is dropped)."""
        if self.outbox is None or not self.outbox.full:
            return
        self.outbox.waits += 1
        print(f"actor {self.config.actor_id}: outbox full ({self.outbox.bytes / 1e6:.0f} MB not yet in a learner "
              "checkpoint); pausing until one holds it", flush=True)
        while self.outbox.full and not self.stop_requested:
            poll(0.1)

    def episode(self, episode_id: int, object_roll: float, poll,
                step_limit: int | None = None) -> EpisodeSummary | None:
        """One episode of at most ``step_limit`` env steps; None when a stop or the limit cut it
        short (its transitions are still sent)."""
        env, replica, batches = self.env, self.replica, self.batches
        epsilon = self.config.epsilon(episode_id)
        obs, info = self._start_episode(object_roll)
        state, nearest = replica.state_id(obs)
        looked_up_at = replica.codebook.size   # the codebook size that lookup searched
        looked_up_in = replica.learner_incarnation   # ... and whose codebook it was
        total, t0, steps = 0.0, time.perf_counter(), 0
        terminated = truncated = False
        in_place = InPlace()
        while not (terminated or truncated) and not self.stop_requested and \
                (step_limit is None or steps < step_limit):
            poll()
            if replica.learner_incarnation != looked_up_in:
                # the replica took a restarted learner's codebook: its ids may name other states, so
                # the batch so far goes as it is, and the state is looked up again
                self.flush()
                state, nearest = replica.state_id(obs)
                looked_up_in = replica.learner_incarnation
            elif state < 0 and replica.codebook.size > looked_up_at:
                state, nearest = replica.state_id(obs)    # the learner added states meanwhile
            elevation = info["commanded_elevation_deg"]
            rise = must_rise(steps, env.max_steps, elevation)
            row = replica.codebook.row(state if state >= 0 else nearest, elevation)
            action = self.choose(row, epsilon, in_place, rise)
            recording = bool(self.listeners) and self.episodes_done < self.record_episodes
            if recording:
                q = replica.q_values(row)
                sim.before_step(self.listeners, env, {"state": state, "row": row, "action": action, "acch": obs,
                                                      "q_values": [] if q is None else q}, steps, episode_id, info)
            in_place = in_place.after(action)
            version = replica.version
            if not batches.rows:
                self._batch_lineage = looked_up_in or ""
            next_obs, reward, terminated, truncated, info = env.step(action)
            if recording:
                sim.after_step(self.listeners, env)
            next_state, next_nearest = replica.state_id(next_obs)
            looked_up_at = replica.codebook.size
            stored = replica.codebook.acchs
            batches.add(episode_id, steps, batches.ref(state, stored[state] if state >= 0 else obs), action, reward,
                        batches.ref(next_state, stored[next_state] if next_state >= 0 else next_obs),
                        terminated, truncated, version,
                        getattr(env, "final_view", None) if terminated else None,
                        (elevation, info["commanded_elevation_deg"]))
            obs, state, nearest = next_obs, next_state, next_nearest
            total += reward
            steps += 1
            self.steps_done += 1
            if batches.due(self.config.batch_size):
                self.flush()
                self._wait_for_room(poll)
        self.flush()
        if not (terminated or truncated):
            return None
        return self._summary(episode_id, info, steps, total, epsilon, time.perf_counter() - t0)

    def _start_episode(self, object_roll: float):
        """The episode's light and camera (a random one each, when training under them), then
        the env's reset at ``object_roll``: its first observation and info."""
        env = self.env
        if self.lights is not None:
            env.set_light(self.lights.sample(self.rng))
        if self.cameras is not None:
            camera, placement = self.cameras.sample(self.rng)
            env.set_camera(camera)
            env.set_placement(placement)
        return env.reset(seed=int(self.rng.integers(2**31)), options={"object_roll_deg": object_roll})

    def _summary(self, episode_id: int, info: dict, steps: int, total: float, epsilon: float,
                 elapsed: float) -> EpisodeSummary:
        """The summary the monitor and train read: the episode's end, and this actor's counters."""
        outbox = self.outbox
        return EpisodeSummary(
            run_id=self.run_id, actor_id=self.config.actor_id, episode_id=episode_id,
            object_roll_deg=info["object_roll_deg"], final_roll_deg=info["gripper_roll_deg"],
            roll_error_deg=info["roll_error_deg"], roll_error_360_deg=info["roll_error_360_deg"],
            outcome=info["outcome"], steps=steps, episode_return=total,
            policy_version=self.replica.version, epsilon=epsilon, transitions_sent=self.transitions_sent,
            env_steps_per_s=steps / elapsed if elapsed > 0 else 0.0, wall_time=time.time(),
            rejected=dict(self.replica.rejected), received_bytes=self.replica.received_bytes,
            **({} if outbox is None else {"outbox_bytes": outbox.bytes, "resent": outbox.resent,
                                          "outbox_waits": outbox.waits}),
            dropped=dict(self.inbox.dropped) if self.inbox is not None else {},
            shard_index=self.shard.index, shard_count=self.shard.count)

    def run(self, session) -> None:
        """Wait for a learner, get in step with it, then run episodes over this actor's share of
        the rolls until its budget is spent or it is asked to stop; then wait (at most
        ``FINAL_WAIT_S``) until the learner has applied what it sent."""
        cfg, replica = self.config, self.replica
        self.inbox = Inbox(verifier=self.verifier, rejected=replica.rejected)
        if self.outbox is None:
            self.outbox = Outbox(int(cfg.outbox_mb * 1e6))
        entities, pub_episodes = self._declare(session)
        handlers, last_fetch = self._handlers(), [0.0]

        def poll(timeout: float = 0.0) -> None:
            self.inbox.dispatch(handlers, timeout)
            if not replica.in_step and time.monotonic() - last_fetch[0] >= FETCH_INTERVAL_S:
                last_fetch[0] = time.monotonic()
                self._fetch_snapshots(session)   # a gap, a late join or a new learner

        try:
            if not self._wait_for_learner(session):
                return
            started = time.perf_counter()
            if self._fetch_snapshots(session):
                print(f"actor {cfg.actor_id}: in step with the learner: {replica.codebook.size} states, "
                      f"Q version {replica.version}, in {time.perf_counter() - started:.2f} s", flush=True)
            else:
                print(f"actor {cfg.actor_id}: not in step with the learner after asking "
                      f"({replica.codebook.size} of {replica.codebook_total} states); going on", flush=True)
            self._episodes(session, poll, lambda summary: put(pub_episodes, summary, self.signer))
            self.flush()
            self._wait_until_applied(poll)
        finally:
            self.flush()
            self.inbox.close()
            for entity in entities:
                entity.undeclare()

    def _declare(self, session):
        """Its publishers, the subscribers to the learner's broadcasts, its liveliness token, and
        ``self.publish`` (signed when it has a key); returns (what to undeclare, the episodes'
        publisher)."""
        import zenoh

        run, cfg, replica, inbox = self.run_id, self.config, self.replica, self.inbox
        reliable = dict(congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE)
        pub_transitions = session.declare_publisher(keys.transitions(run, cfg.actor_id), **reliable)
        pub_episodes = session.declare_publisher(keys.episodes(run, cfg.actor_id), **reliable)
        replica.live_learners = set()   # from now on, updates from a live learner only
        entities = [
            session.declare_subscriber(keys.codebook(run), inbox.callback("codebook", drop_when_full=True)),
            session.declare_subscriber(keys.qtable(run), inbox.callback("qtable", drop_when_full=True)),
            session.liveliness().declare_subscriber(keys.alive_role(run, "learner"), inbox.callback("learner_alive"),
                                                    history=True),
            session.declare_subscriber(keys.learner_status(run), inbox.callback("learner_status", drop_when_full=True)),
            session.liveliness().declare_token(keys.alive(run, "actor", cfg.actor_id))]
        encoding, key, signer = zenoh_encoding("transitions"), keys.transitions(run, cfg.actor_id), self.signer
        self.publish = lambda payload: pub_transitions.put(
            payload, encoding=encoding, attachment=signer.attachment(key, payload) if signer is not None else None)
        return entities, pub_episodes

    def _handlers(self) -> dict:
        replica = self.replica
        return {"codebook": lambda item: replica.on_codebook(item.payload),
                "qtable": lambda item: replica.on_qtable(item.payload),
                "learner_alive": lambda item: replica.on_learner_alive(item.key, item.kind),
                "learner_status": lambda item: self.on_learner_status(item.payload)}

    def _episodes(self, session, poll, publish_summary) -> None:
        """Passes over the shard's rolls in a seeded order, a new pass when the live actors change,
        until the budget is spent or a stop is asked."""
        cfg, replica = self.config, self.replica
        joined = (replica.learner_incarnation, replica.version)
        episode_id = 0
        while not self.stop_requested and not self.budget_spent(episode_id):
            self._refresh_shard(session)
            rolls = self.shard.rolls()
            order = self.rng.permutation(len(rolls))
            for i in order:
                if self.stop_requested or self.budget_spent(episode_id):
                    break
                if i != order[0] and self._refresh_shard(session):
                    break   # replicas came or went: start a pass over the new share
                if episode_id == 1:
                    self._wait_for_learning(poll, joined)
                left = None if cfg.steps is None else cfg.steps - self.steps_done
                summary = self.episode(self.first_episode + episode_id, float(rolls[i]), poll, left)
                if summary is None:
                    break
                publish_summary(summary)
                self.episodes_done += 1
                episode_id += 1

    def take_outbox(self, folder: Path) -> None:
        """Keep the outbox in ``folder`` (outbox.py), taking over what a predecessor with this id left
        there: its incarnation and numbering, and what no learner checkpoint holds yet (sent again
        as soon as a learner's status says what it lacks). Raises OutboxError."""
        self.outbox, taken = Outbox.open(folder, self.run_id, self.batches.incarnation, int(self.config.outbox_mb * 1e6))
        if taken is None:
            return
        self.batches.incarnation, self.batches.next_seq = taken.incarnation, taken.next_seq
        self.transitions_sent, self.first_episode = taken.next_seq, taken.next_episode
        self._learner_seen = ("", -1, 0.0)     # the first status sends what that learner lacks
        print(f"actor {self.config.actor_id}: took over its outbox {folder}: rows 0..{taken.next_seq - 1} of "
              f"incarnation {taken.incarnation} sent, {taken.rows} of them not yet in a learner checkpoint",
              flush=True)

    def budget_spent(self, episodes_done: int) -> bool:
        cfg = self.config
        return ((cfg.episodes is not None and episodes_done >= cfg.episodes)
                or (cfg.steps is not None and self.steps_done >= cfg.steps))

    def _refresh_shard(self, session) -> bool:
        changed = self.shard.refresh(session, self.run_id)
        if changed:
            print(f"actor {self.config.actor_id}: now actor {self.shard.index} of {self.shard.count}, "
                  f"{len(self.shard.rolls())} object rolls", flush=True)
        return changed

    def _live_learners(self, session) -> set[str]:
        """The incarnations of the run's live learners (their liveliness tokens)."""
        found = set()
        for reply in session.liveliness().get(keys.alive_role(self.run_id, "learner"), timeout=1.0):
            parsed = keys.parse_alive(reply.ok.key_expr) if reply.ok is not None else None
            if parsed is not None:
                found.add(parsed[1])
        return found

    def _wait_for_learner(self, session) -> bool:
        """Publish nothing until a learner is there to apply it (its liveliness token)."""
        waited = time.time()
        while not self.stop_requested:
            live = self._live_learners(session)
            if live:
                self.replica.live_learners |= live
                return True
            if time.time() - waited > 5.0:
                print(f"actor {self.config.actor_id}: waiting for a learner on run {self.run_id}", flush=True)
                waited = time.time()
            time.sleep(0.1)
        return False

    def _wait_for_learning(self, poll, joined: tuple) -> None:
        """Wait until the replica holds a table the learner made after this actor joined."""
        replica, started = self.replica, time.time()
        while (replica.learner_incarnation, replica.version) == joined and not self.stop_requested:
            poll(0.05)
            if time.time() - started > LEARNING_WAIT_S:
                print(f"actor {self.config.actor_id}: no new Q-table {LEARNING_WAIT_S:g} s after the first "
                      f"episode (is the learner refusing this actor's batches? see its status); going on",
                      flush=True)
                return

    def _fetch_snapshots(self, session, attempts: int = 3) -> bool:
        """Late joiner, or behind: ask the learner's queryables for the full codebook (in chunks),
        then the full Q-table (in parts); True when the replica is in step with the learner."""
        replica = self.replica
        replica.live_learners |= self._live_learners(session)
        for key, handler, missing in ((keys.codebook(self.run_id), replica.on_codebook, lambda: replica.needs_codebook),
                                      (keys.qtable(self.run_id), replica.on_qtable, lambda: replica.needs_qtable)):
            for _ in range(attempts):
                for payload in query_payloads(session, key, self.config.snapshot_timeout_s, self.verifier,
                                              replica.rejected):
                    handler(payload)
                if not missing() or self.stop_requested:
                    break
        return replica.in_step


def run(args: argparse.Namespace) -> int:
    config = config_from_args(args)
    if args.secrets is not None and args.actor_id is None and config.actor_index is None:
        try:     # --actor-index auto (compose's replicas): the first actor key no other process holds
            claimed, _lock = claim_actor(args.secrets)
        except (OSError, ValueError) as exc:
            raise UsageError(f"--secrets: {exc}") from None
        config = config.model_copy(update={"actor_id": claimed})
    login = identity(args, "actor", actor_name(config.actor_id))
    actor = Actor(config, args.run_id, signer=login.signer, verifier=login.verifier)
    if config.outbox_dir is not None:
        try:
            actor.take_outbox(Path(config.outbox_dir) / config.actor_id)
        except OutboxError as exc:
            raise UsageError(f"--outbox-dir: {exc}") from None

    if args.record is not None:
        from services.records.mcap import Recorder
        if args.record_episodes < 1:
            raise UsageError(f"--record-episodes must be >= 1, got {args.record_episodes}")
        actor.listeners, actor.record_episodes = [Recorder(args.record)], args.record_episodes
    stop_on_signals(lambda: setattr(actor, "stop_requested", True))
    with open_session(args, "actor", login=login) as session:
        if config.actor_index is None:
            share = "its share of the object rolls among the live actors"
        else:
            rolls = actor.shard.rolls()
            share = f"{len(rolls)} object rolls ({rolls[0]}, {rolls[1] if len(rolls) > 1 else ''}...)"
        print(f"actor {config.actor_id}: run {args.run_id}, {share}, step cost {config.step_cost:g}, "
              f"light {'randomised ' + config.light_randomize if config.light_randomize else 'fixed'}, camera "
              f"{'randomised ' + config.camera_randomize if config.camera_randomize else describe(config.camera, config.placement_offset_mm)}, "
              f"publishing {keys.transitions(args.run_id, config.actor_id)}", flush=True)
        try:
            actor.run(session)
        finally:
            if actor.outbox is not None:
                actor.outbox.close()
            for listener in actor.listeners:
                listener.close()
    print(f"actor {config.actor_id}: stopped after {actor.episodes_done} episodes, "
          f"{actor.transitions_sent} transitions sent", flush=True)
    actor.env.close()
    return 0
