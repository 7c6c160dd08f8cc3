"""``acch-servo learner``: the central learner service.

Subscribes to every actor's transitions, applies them in per-actor sequence order
(``core.TabularLearner``), broadcasts the Q-table (versioned) and codebook deltas, answers
snapshot queries for late joiners from start-up on, publishes its counters, and checkpoints
atomically every ``--checkpoint-every`` seconds and on SIGTERM/SIGINT.
"""

from __future__ import annotations

import argparse
import time
from collections import deque
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from protocol import keys
from protocol.messages import (N_ACTIONS, CodebookUpdate, LearnerStatus, ProtocolError, QTableSnapshot,
                               TransitionBatch, codebook_chunk_rows, count, decode, new_incarnation,
                               q_chunk_rows)
from protocol.qtable import table_messages
from protocol.signing import Signer, Verifier
from services.config import add_field_flag, picked
from services.errors import ServiceError, UsageError, from_validation, one_sentence
from services.lifecycle import stop_on_signals
from services.session import Inbox, Item, add_session_arguments, identity, open_session, put, reply

from . import checkpoint
from .core import LearnerSettings, TabularLearner
from .model import TransitionModel

LAG_WINDOW = 20_000   # transitions over which the policy lag is measured
REPEAT_S = 1.0        # while nothing changes, the latest delta is sent again this often

# the learning settings a user sets with flags (the rest keep their defaults)
SETTINGS_FLAGS = ("algo", "alpha", "q_order", "gamma", "mc_alpha", "seed", "q_init_scale", "inherit_q", "state_metric",
                  "state_threshold", "state_budget", "state_elevations")


class LearnerConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    out: Path = Field(description="folder for checkpoints")
    resume: bool = Field(False, description="continue from DIR/checkpoint.msgpack")
    broadcast_hz: float = Field(20.0, gt=0, le=1000, description="Q-table broadcasts per second at most")
    status_hz: float = Field(2.0, gt=0, le=100, description="status messages per second")
    checkpoint_every_s: float = Field(30.0, gt=0, description="seconds between checkpoints (and one on "
                                      "SIGTERM/SIGINT)")
    plan_hz: float = Field(5.0, gt=0, le=100, description="dyna: planning rounds per second at most")
    learning: LearnerSettings = LearnerSettings()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, required=True, help=LearnerConfig.model_fields["out"].description)
    parser.add_argument("--resume", action="store_true", help=LearnerConfig.model_fields["resume"].description)
    for name in SETTINGS_FLAGS:
        add_field_flag(parser, LearnerSettings, name)
    add_field_flag(parser, LearnerConfig, "broadcast_hz")
    add_field_flag(parser, LearnerConfig, "checkpoint_every_s", "--checkpoint-every", metavar="S")
    add_session_arguments(parser)


def config_from_args(args: argparse.Namespace) -> LearnerConfig:
    try:
        return LearnerConfig(out=args.out, resume=args.resume, broadcast_hz=args.broadcast_hz,
                             checkpoint_every_s=args.checkpoint_every_s,
                             learning=LearnerSettings(**picked(args, SETTINGS_FLAGS)))
    except ValidationError as exc:
        raise from_validation(exc, {"checkpoint_every_s": "--checkpoint-every"}) from None


class LearnerService:
    def __init__(self, config: LearnerConfig, run_id: str, signer: Signer | None = None,
                 verifier: Verifier | None = None):
        self.config = config
        self.run_id = run_id
        self.signer, self.verifier = signer, verifier   # --secrets: sign what it sends, check what it takes
        self.learner = TabularLearner(config.learning)
        self.version = 0
        self.incarnation = new_incarnation()   # replicas adopt a newer learner's table and codebook
        self.broadcast_states = 0       # codebook rows already broadcast
        self.broadcast_q = np.zeros((0, N_ACTIONS), np.float32)   # the table at self.version, as sent
        self.lags: deque = deque(maxlen=LAG_WINDOW)   # policy lag of the transitions applied lately
        self.latest_delta: list[QTableSnapshot] = []   # repeated while idle, so no replica stays behind
        self.stop_requested = False
        self.resumed_from: dict | None = None
        self.checkpointed_seq: dict[str, tuple[str, int]] = {}
        self.checkpoint_states = 0
        self._rate_t, self._rate_n, self.updates_per_s = time.time(), 0, 0.0
        self.path = config.out / checkpoint.CHECKPOINT_NAME
        if config.resume:
            self._resume()
        self._warm_up()

    def _warm_up(self) -> None:
        """Compile the JIT kernels before the first batch arrives, not while actors wait."""
        self.learner.codebook.compile_search(self.learner.codebook.n_bins, self.learner.codebook.metric)
        model = TransitionModel()
        model.add(np.zeros(1, np.int64), np.zeros(1, np.int64), np.zeros(1), np.zeros(1, np.int64),
                  np.zeros(1, bool))
        model.plan(np.zeros((1, N_ACTIONS)), np.zeros((1, N_ACTIONS), np.int64), 0.9, 1, 1.0)

    # -- checkpoints ----------------------------------------------------------------------
    def _resume(self) -> None:
        try:
            arrays, meta = checkpoint.load(self.path)
        except checkpoint.CheckpointError as exc:
            previous = checkpoint.previous_path(self.path)
            try:
                _, prev_meta = checkpoint.load(previous)
                hint = (f"; the one before, {previous} (version {prev_meta['version']}, saved "
                        f"{time.strftime('%Y-%m-%d %H:%M:%S', time.localtime(prev_meta['saved_at']))}), "
                        f"is good: copy it to {self.path} to resume from it")
            except checkpoint.CheckpointError:
                hint = "; no good earlier checkpoint is beside it"
            raise UsageError(f"cannot resume: {exc}{hint} (nothing was changed)") from None
        try:
            self.learner.load_state_dict(arrays, meta)
        except (KeyError, TypeError, ValueError) as exc:
            raise UsageError(f"cannot resume from {self.path}: it does not fit these settings ({exc})") from None
        self.version = int(meta["version"])
        self._checkpointed(meta)
        self.broadcast_states = 0       # broadcast the resumed table and codebook at once
        self.broadcast_q = self.learner.q.astype(np.float32)
        self.resumed_from = {"version": self.version,
                             "transitions_applied": self.learner.counters.transitions_applied,
                             "saved_at": meta["saved_at"]}

    def save_checkpoint(self) -> Path:
        arrays, meta = self.learner.state_dict()
        meta.update({"run_id": self.run_id, "version": self.version, "saved_at": time.time(),
                     "config": self.config.model_dump(mode="json")})
        self.config.out.mkdir(parents=True, exist_ok=True)
        path = checkpoint.save(self.path, arrays, meta)
        self._checkpointed(meta)
        return path

    def _checkpointed(self, meta: dict) -> None:
        """What the latest checkpoint holds, announced in every status: actors drop from their
        outboxes what it covers (``services/sim_actor/outbox.py``)."""
        self.checkpointed_seq = {a: (str(inc), int(seq)) for a, (inc, seq) in meta["expected_seq"].items()}
        self.checkpoint_states = self.learner.n_states

    # -- messages -------------------------------------------------------------------------
    def handle_transitions(self, item: Item) -> None:
        learner = self.learner
        try:
            batch = decode(item.payload, TransitionBatch, run_id=self.run_id)
            if batch.actor_id != keys.parse_transitions(item.key):
                raise ProtocolError("wrong_actor", f"actor {batch.actor_id} on {item.key}")
            first, gaps = learner.palette is None, learner.counters.gaps
            started = time.perf_counter()
            applied = learner.apply(batch)
            learner.counters.apply_seconds += time.perf_counter() - started
        except ProtocolError as exc:
            count(learner.counters.rejected, exc.reason)
            return
        if first and learner.palette is not None:
            print(f"learner: states are ACCHs labelled with palette {learner.palette or '(unnamed)'}, rewards "
                  f"carry a step cost of {learner.step_cost:g} (from actor {batch.actor_id})", flush=True)
        if learner.counters.gaps > gaps:
            print(f"learner: {learner.counters.gaps - gaps} transitions of actor {batch.actor_id} never "
                  f"arrived (sent while no learner ran, or lost); {learner.counters.gaps} in all", flush=True)
        self._rate_n += applied
        if applied:
            self.lags.extend((self.version - batch.policy_version[-applied:]).tolist())

    def qtable_messages(self, rows: np.ndarray | None = None, base_version: int = -1) -> list[QTableSnapshot]:
        """The table as broadcast at ``self.version``: all of it, or ``rows`` as a delta."""
        table = self.broadcast_q
        rows = np.arange(table.shape[0]) if rows is None else rows
        return table_messages(self.run_id, self.incarnation, self.version, table, rows, base_version,
                              time.time(), q_chunk_rows())

    def codebook_messages(self, first_id: int = 0) -> list[CodebookUpdate]:
        """Codebook rows from ``first_id`` on, in chunks that fit a message."""
        codebook = self.learner.codebook
        acchs, step = codebook.acchs, codebook_chunk_rows(codebook.n_bins)
        return [CodebookUpdate(run_id=self.run_id, learner_incarnation=self.incarnation, first_id=start,
                               acchs=acchs[start:start + step].copy(), total=len(acchs), metric=codebook.metric,
                               threshold=codebook.threshold, budget=codebook.budget,
                               harmonic=codebook.harmonic, elevations=codebook.elevations)
                for start in range(first_id, max(first_id + 1, len(acchs)), step)]

    def status_message(self, error: str | None = None) -> LearnerStatus:
        now = time.time()
        if now - self._rate_t >= 1.0:
            self.updates_per_s = self._rate_n / (now - self._rate_t)
            self._rate_t, self._rate_n = now, 0
        lag = np.array(self.lags) if self.lags else None
        policy_lag = {} if lag is None else {
            "p50": float(np.percentile(lag, 50)), "p99": float(np.percentile(lag, 99)),
            "max": float(lag.max()), "mean": float(lag.mean()), "n": float(lag.size)}
        return LearnerStatus(run_id=self.run_id, algo=self.config.learning.algo, version=self.version,
                             n_states=self.learner.n_states, updates_per_s=self.updates_per_s,
                             policy_lag=policy_lag, error=error, wall_time=now,
                             learner_incarnation=self.incarnation,
                             expected_seq=dict(self.learner.expected_seq), checkpointed_seq=self.checkpointed_seq,
                             checkpoint_states=self.checkpoint_states, **self.learner.counters.model_dump())

    # -- the loop -------------------------------------------------------------------------
    def run(self, session) -> None:
        import zenoh

        run = self.run_id
        inbox = Inbox(verifier=self.verifier, rejected=self.learner.counters.rejected)
        self._verified_before = self.learner.counters.verify_seconds     # a resumed learner's, so far
        # latest wins: a slow subscriber loses broadcasts (and catches up by version through the
        # queryables) instead of slowing the learner, and through it every actor
        latest_wins = dict(congestion_control=zenoh.CongestionControl.DROP,
                           reliability=zenoh.Reliability.RELIABLE)
        pub_q = session.declare_publisher(keys.qtable(run), **latest_wins)
        pub_codebook = session.declare_publisher(keys.codebook(run), priority=zenoh.Priority.DATA_LOW, **latest_wins)
        pub_status = session.declare_publisher(keys.learner_status(run))
        subscriber = session.declare_subscriber(keys.all_transitions(run), inbox.callback("transitions"))
        q_queryable = session.declare_queryable(keys.qtable(run), inbox.query_callback("query_q"))
        cb_queryable = session.declare_queryable(keys.codebook(run), inbox.query_callback("query_codebook"))
        actors = session.liveliness().declare_subscriber(keys.alive_role(run, "actor"), inbox.callback("alive"))
        # the token names this learner's incarnation: replicas take tables and codebooks from it only
        token = session.liveliness().declare_token(keys.alive(run, "learner", self.incarnation))
        try:
            self._loop(inbox, subscriber, pub_q, pub_codebook, pub_status)
        except Exception as exc:  # noqa: BLE001 - whatever it is: say so, save, stop
            self._stop_on_error(exc, pub_status)
        finally:
            inbox.close()
            for entity in (subscriber, actors, q_queryable, cb_queryable, token):
                try:
                    entity.undeclare()
                except Exception:  # noqa: BLE001 - already undeclared
                    pass

    def _loop(self, inbox, subscriber, pub_q, pub_codebook, pub_status) -> None:
        period = 1.0 / self.config.broadcast_hz
        last_broadcast = last_status = time.time()
        last_plan = 0.0       # the first change is planned on at once
        last_checkpoint = time.time()
        while not self.stop_requested:
            self._drain(inbox, timeout=0.005)
            now = time.time()
            if self.learner.changed and now - last_plan >= 1.0 / self.config.plan_hz:
                self.learner.plan()
                last_plan = now
            if self.learner.changed and now - last_broadcast >= period:
                self._broadcast(pub_q, pub_codebook)
                last_broadcast = now
            elif now - last_broadcast >= REPEAT_S:     # idle: the latest delta again
                self._publish_latest_delta(pub_q)
                last_broadcast = now
            if now - last_status >= 1.0 / self.config.status_hz:
                put(pub_status, self.status_message(), self.signer)
                last_status = now
            if now - last_checkpoint >= self.config.checkpoint_every_s:
                self.save_checkpoint()
                last_checkpoint = now
        # stopping: take what is on its way (until 0.3 s of quiet, at most 1 s: actors that
        # keep sending must not hold the stop off), then stop listening, drain, save
        quiet_since = stop_at = time.time()
        while time.time() - quiet_since < 0.3 and time.time() - stop_at < 1.0:
            if self._drain(inbox, timeout=0.05):
                quiet_since = time.time()
        subscriber.undeclare()
        while self._drain(inbox, timeout=0.0):
            pass
        if self.learner.changed:
            self.learner.plan()
            self._broadcast(pub_q, pub_codebook)
        put(pub_status, self.status_message(), self.signer)
        self.save_checkpoint()

    def _stop_on_error(self, exc: Exception, pub_status) -> None:
        """An error the loop cannot handle: one sentence, the checkpoint, a non-zero exit."""
        sentence = one_sentence(exc)
        print(f"learner: stopping on an error it cannot handle: {sentence}", flush=True)
        try:
            put(pub_status, self.status_message(error=sentence), self.signer)
        except Exception:  # noqa: BLE001 - the status is a courtesy
            pass
        try:
            saved = f"checkpoint {self.save_checkpoint()} written"
        except Exception as save_exc:  # noqa: BLE001
            saved = f"the checkpoint could not be written ({one_sentence(save_exc)})"
        raise ServiceError(f"the learner stopped on {sentence}; {saved}") from None

    def _drain(self, inbox: Inbox, timeout: float) -> int:
        """Handle what has arrived, for at most one broadcast period (then broadcast and plan)."""
        self.learner.counters.verify_seconds = self._verified_before + inbox.verify_seconds
        return inbox.dispatch({"transitions": self.handle_transitions, "alive": self._on_actor_alive,
                               "query_q": self._answer_qtable, "query_codebook": self._answer_codebook},
                              timeout, 1.0 / self.config.broadcast_hz)

    def _on_actor_alive(self, item: Item) -> None:
        parsed = keys.parse_alive(item.key)
        if parsed is not None and item.kind == "delete":
            self.learner.drop_actor_episode(parsed[1])   # a dead actor's MC episode never ends

    def _answer_qtable(self, item: Item) -> None:
        for message in self.qtable_messages():      # the table as broadcast at this version
            reply(item.query, keys.qtable(self.run_id), message, self.signer)
        item.query.drop()

    def _answer_codebook(self, item: Item) -> None:
        for message in self.codebook_messages(0):
            reply(item.query, keys.codebook(self.run_id), message, self.signer)
        item.query.drop()

    def _broadcast(self, pub_q, pub_codebook) -> None:
        """The Q rows that changed, then the codebook rows added since the last broadcast (at a
        lower priority: a burst of new states, megabytes to every actor, must not hold the
        table back; an actor uses Q-values only of states its codebook holds)."""
        table, previous = self.learner.q.astype(np.float32), self.broadcast_q
        n_old = previous.shape[0]
        changed = (table[:n_old].view(np.uint32) != previous.view(np.uint32)).any(axis=1)   # bit for bit
        rows = np.concatenate([np.flatnonzero(changed), np.arange(n_old, table.shape[0])])
        base = self.version
        self.version += 1
        self.learner.changed = False
        self.broadcast_q = table
        self.latest_delta = self.qtable_messages(rows, base)
        self._publish_latest_delta(pub_q)
        if self.learner.n_states > self.broadcast_states:
            for message in self.codebook_messages(self.broadcast_states):
                put(pub_codebook, message, self.signer)
            self.broadcast_states = self.learner.n_states

    def _publish_latest_delta(self, pub_q) -> None:
        """The latest delta, stamped now (``wall_time`` says when a message was sent)."""
        stamp = time.time()
        for message in self.latest_delta:
            message.wall_time = stamp
            put(pub_q, message, self.signer)


def run(args: argparse.Namespace) -> int:
    config = config_from_args(args)
    login = identity(args, "learner", "learner")
    existing = config.out / checkpoint.CHECKPOINT_NAME
    if config.resume and not existing.is_file():
        raise UsageError(f"--resume: no checkpoint at {existing}")
    if not config.resume and existing.is_file():
        raise UsageError(f"{existing} already exists: give --resume to continue that run, "
                         "or another --out for a new one")
    try:
        config.out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"--out {config.out} cannot be created: {exc.strerror}") from None
    service = LearnerService(config, args.run_id, login.signer, login.verifier)

    stop_on_signals(lambda: setattr(service, "stop_requested", True))
    with open_session(args, "learner", login=login) as session:
        where = f"resumed at version {service.version}" if service.resumed_from else "new"
        print(f"learner: run {args.run_id}, {config.learning.algo}, {where}; "
              f"keys {keys.all_transitions(args.run_id)} -> {keys.qtable(args.run_id)}", flush=True)
        service.run(session)
    print(f"learner: stopped at version {service.version}, {service.learner.n_states} states, "
          f"{service.learner.counters.transitions_applied} transitions applied, checkpoint {service.path}",
          flush=True)
    return 0
