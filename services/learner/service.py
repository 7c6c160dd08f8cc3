"""``acch-servo learner``: the central learner service.

Subscribes to every actor's transitions, applies them in per-actor sequence order
(``core.TabularLearner``), broadcasts the Q-table (versioned) and codebook deltas, answers
snapshot queries for late joiners from start-up on, publishes its counters, and checkpoints
atomically every ``--checkpoint-every`` seconds and on SIGTERM/SIGINT.
"""

from __future__ import annotations

import argparse
import sys
import time
import uuid
from collections import Counter
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from protocol import keys
from protocol.messages import (CodebookUpdate, LearnerStatus, ProtocolError, QTableSnapshot,
                               TransitionBatch, decode, encode)
from services.errors import UsageError, from_validation
from services.lifecycle import stop_on_signals
from services.session import Inbox, add_session_arguments, open_session

from . import checkpoint
from .core import DYNA_STEP_COST, LearnerSettings, TabularLearner
from .model import TransitionModel


class LearnerConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    out: Path
    resume: bool = False
    broadcast_hz: float = Field(20.0, gt=0, le=1000)
    status_hz: float = Field(2.0, gt=0, le=100)
    checkpoint_every_s: float = Field(30.0, gt=0)
    plan_hz: float = Field(5.0, gt=0, le=100, description="dyna: planning rounds per second at most")
    learning: LearnerSettings = LearnerSettings()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, required=True, help="folder for checkpoints")
    parser.add_argument("--resume", action="store_true", help="continue from DIR/checkpoint.msgpack")
    parser.add_argument("--algo", choices=["dyna", "q", "mc"], default="dyna",
                        help="dyna: Q-learning plus planning on a learned model (default); "
                             "q: Q-learning, mc: Monte Carlo (the paper's baselines)")
    parser.add_argument("--alpha", type=float, default=LearnerSettings().alpha)
    parser.add_argument("--gamma", type=float, default=LearnerSettings().gamma)
    parser.add_argument("--step-cost", type=float, default=None,
                        help=f"subtracted from every reward (default {DYNA_STEP_COST} for dyna, 0 for q and mc)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the Q initialisation")
    parser.add_argument("--state-threshold", type=float, default=LearnerSettings().state_threshold,
                        help="L1 distance beyond which an ACCH becomes a new state")
    parser.add_argument("--state-budget", type=int, default=LearnerSettings().state_budget,
                        help="most states; past it every ACCH is matched to its nearest state")
    parser.add_argument("--broadcast-hz", type=float, default=20.0, help="Q-table broadcasts per second")
    parser.add_argument("--checkpoint-every", type=float, default=30.0, metavar="S",
                        help="seconds between checkpoints (and one on SIGTERM/SIGINT)")
    add_session_arguments(parser)


def config_from_args(args: argparse.Namespace) -> LearnerConfig:
    try:
        return LearnerConfig(
            out=args.out, resume=args.resume, broadcast_hz=args.broadcast_hz,
            checkpoint_every_s=args.checkpoint_every,
            learning=LearnerSettings(algo=args.algo, alpha=args.alpha, gamma=args.gamma,
                                     step_cost=args.step_cost, seed=args.seed,
                                     state_threshold=args.state_threshold,
                                     state_budget=args.state_budget))
    except ValidationError as exc:
        raise from_validation(exc, {"checkpoint_every_s": "--checkpoint-every"}) from None


def palette_reference() -> dict:
    """Which palette the actors label with (the evaluation loads the same one)."""
    from services.sim_actor.palette_cache import cache_dir, palette_key
    from services.sim_actor.physics import KatanaPhysics, scene_digest

    physics = KatanaPhysics()
    key = palette_key(20, physics)
    return {"palette_key": key, "palette_file": str(cache_dir() / f"palette-{key}.npz"),
            "scene_digest": scene_digest()}


class LearnerService:
    def __init__(self, config: LearnerConfig, run_id: str):
        self.config = config
        self.run_id = run_id
        self.learner = TabularLearner(config.learning)
        self.version = 0
        self.incarnation = uuid.uuid4().hex[:12]   # replicas adopt a new learner's table and codebook
        self.rejected: Counter = Counter()
        self.broadcast_states = 0       # codebook rows already broadcast
        self.snapshot_bytes: bytes | None = None
        self.stop_requested = False
        self.resumed_from: dict | None = None
        self._rate_t, self._rate_n, self.updates_per_s = time.time(), 0, 0.0
        self.palette = palette_reference()
        self.path = config.out / checkpoint.CHECKPOINT_NAME
        if config.resume:
            self._resume()
        self._warm_up()

    def _warm_up(self) -> None:
        """Compile the JIT kernels before the first batch arrives, not while actors wait."""
        from .codebook import Codebook

        Codebook.compile_search(self.learner.codebook.n_bins, self.learner.codebook.metric)
        model = TransitionModel()
        model.add(np.zeros(1, np.int64), np.zeros(1, np.int64), np.zeros(1), np.zeros(1, np.int64),
                  np.zeros(1, bool))
        model.plan(np.zeros((1, 5)), np.zeros((1, 5), np.int64), 0.9, 1, 1.0)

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
        if meta.get("settings", {}).get("algo") != self.config.learning.algo:
            raise UsageError(f"cannot resume: checkpoint {self.path} was trained with --algo "
                             f"{meta.get('settings', {}).get('algo')}, not {self.config.learning.algo}")
        learner = self.learner
        try:
            learner.codebook.extend(0, arrays["codebook"])
            learner.load_tables(arrays["q"].astype(np.float64), arrays["visits"].astype(np.int64))
            if learner.model is not None:
                learner.model.load(arrays)
        except (KeyError, ValueError) as exc:
            raise UsageError(f"cannot resume from {self.path}: it does not fit these settings ({exc})") from None
        learner.rng = np.random.default_rng([self.config.learning.seed, int(meta["version"])])
        counters = meta["counters"]
        learner.transitions_applied = counters["transitions_applied"]
        learner.applied_per_actor.update(counters["applied_per_actor"])
        learner.gaps, learner.duplicates = counters["gaps"], counters["duplicates"]
        learner.episodes_dropped = counters.get("episodes_dropped", 0)
        learner.expected_seq = {a: (inc, seq) for a, (inc, seq) in meta["expected_seq"].items()}
        self.rejected.update(counters["rejected"])
        self.version = int(meta["version"])
        self.broadcast_states = 0
        learner.changed = True      # broadcast the resumed table and codebook at once
        self.resumed_from = {"version": self.version, "transitions_applied": learner.transitions_applied,
                             "saved_at": meta["saved_at"]}

    def save_checkpoint(self) -> Path:
        learner = self.learner
        meta = {
            "run_id": self.run_id, "version": self.version, "saved_at": time.time(),
            "settings": self.config.learning.model_dump(),
            "config": self.config.model_dump(mode="json"),
            "counters": self.counters(),
            "expected_seq": {a: list(v) for a, v in learner.expected_seq.items()},
            "palette": self.palette,
        }
        self.config.out.mkdir(parents=True, exist_ok=True)
        arrays = {"codebook": learner.codebook.acchs.copy(), "q": learner.q.astype(np.float32),
                  "visits": learner.visits.copy()}
        if learner.model is not None:
            arrays.update(learner.model.arrays())
        return checkpoint.save(self.path, arrays, meta)

    def counters(self) -> dict:
        learner = self.learner
        return {"transitions_applied": learner.transitions_applied,
                "applied_per_actor": dict(learner.applied_per_actor),
                "gaps": learner.gaps, "duplicates": learner.duplicates,
                "episodes_dropped": learner.episodes_dropped,
                "rejected": dict(self.rejected)}

    # -- messages -------------------------------------------------------------------------
    def handle_transitions(self, payload: bytes) -> None:
        try:
            batch = decode(payload, TransitionBatch, run_id=self.run_id)
            gaps = self.learner.gaps
            applied = self.learner.apply(batch)
            if self.learner.gaps > gaps:
                print(f"learner: {self.learner.gaps - gaps} transitions of actor {batch.actor_id} never arrived "
                      f"(sent while no learner ran, or lost); {self.learner.gaps} in all", flush=True)
        except ProtocolError as exc:
            self.rejected[exc.reason] += 1
            return
        self._rate_n += applied

    def qtable_message(self) -> QTableSnapshot:
        return QTableSnapshot(run_id=self.run_id, learner_incarnation=self.incarnation, version=self.version,
                              n_states=self.learner.n_states,
                              q=self.learner.q.astype(np.float32), wall_time=time.time())

    def codebook_message(self, first_id: int = 0) -> CodebookUpdate:
        acchs = self.learner.codebook.acchs
        codebook = self.learner.codebook
        return CodebookUpdate(run_id=self.run_id, learner_incarnation=self.incarnation, first_id=first_id,
                              acchs=acchs[first_id:].copy(),
                              total=len(acchs), metric=codebook.metric, threshold=codebook.threshold,
                              budget=codebook.budget)

    def status_message(self) -> LearnerStatus:
        now = time.time()
        if now - self._rate_t >= 1.0:
            self.updates_per_s = self._rate_n / (now - self._rate_t)
            self._rate_t, self._rate_n = now, 0
        c = self.counters()
        return LearnerStatus(run_id=self.run_id, algo=self.config.learning.algo, version=self.version,
                             n_states=self.learner.n_states, transitions_applied=c["transitions_applied"],
                             updates_per_s=self.updates_per_s, applied_per_actor=c["applied_per_actor"],
                             gaps=c["gaps"], duplicates=c["duplicates"], rejected=c["rejected"],
                             episodes_dropped=c["episodes_dropped"], wall_time=now)

    # -- the loop -------------------------------------------------------------------------
    def run(self, session) -> None:
        import zenoh

        run = self.run_id
        inbox = Inbox()
        reliable = dict(congestion_control=zenoh.CongestionControl.BLOCK,
                        reliability=zenoh.Reliability.RELIABLE)
        pub_q = session.declare_publisher(keys.qtable(run), **reliable)
        pub_codebook = session.declare_publisher(keys.codebook(run), **reliable)
        pub_status = session.declare_publisher(keys.learner_status(run))
        subscriber = session.declare_subscriber(keys.all_transitions(run), inbox.callback("transitions"))
        q_queryable = session.declare_queryable(keys.qtable(run), self._query_callback(inbox, "q"))
        cb_queryable = session.declare_queryable(keys.codebook(run), self._query_callback(inbox, "codebook"))
        actors = session.liveliness().declare_subscriber(keys.alive_role(run, "actor"), inbox.callback("alive"))
        token = session.liveliness().declare_token(keys.alive(run, "learner", "0"))
        self.snapshot_bytes = encode(self.qtable_message())
        period = 1.0 / self.config.broadcast_hz
        last_broadcast = last_status = last_plan = time.time()
        last_checkpoint = time.time()
        try:
            while not self.stop_requested:
                self._drain(inbox, timeout=0.005)
                now = time.time()
                if self.learner.changed and now - last_plan >= 1.0 / self.config.plan_hz:
                    self.learner.plan()
                    last_plan = now
                if self.learner.changed and now - last_broadcast >= period:
                    self._broadcast(pub_q, pub_codebook)
                    last_broadcast = now
                if now - last_status >= 1.0 / self.config.status_hz:
                    pub_status.put(encode(self.status_message()))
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
            pub_status.put(encode(self.status_message()))
            self.save_checkpoint()
        finally:
            inbox.close()
            for entity in (subscriber, actors, q_queryable, cb_queryable, token):
                try:
                    entity.undeclare()
                except Exception:  # noqa: BLE001 - already undeclared
                    pass

    def _query_callback(self, inbox: Inbox, tag: str):
        def on_query(query) -> None:
            inbox.queue.put((f"query_{tag}", query, None, None))
        return on_query

    def _drain(self, inbox: Inbox, timeout: float, limit: int = 2000) -> int:
        handled = 0
        item = inbox.get(timeout)
        while item is not None:
            tag, payload = item[0], item[1]
            if tag == "transitions":
                self.handle_transitions(payload)
            elif tag == "alive":
                parsed = keys.parse_alive(item[2])
                if parsed is not None and str(item[3]).endswith("DELETE"):
                    self.learner.drop_actor_episode(parsed[1])   # a dead actor's MC episode never ends
            elif tag == "query_q":
                payload.reply(keys.qtable(self.run_id), self.snapshot_bytes)
                payload.drop()
            elif tag == "query_codebook":
                payload.reply(keys.codebook(self.run_id), encode(self.codebook_message(0)))
                payload.drop()
            handled += 1
            if handled >= limit:
                break
            item = inbox.get(0)
        return handled

    def _broadcast(self, pub_q, pub_codebook) -> None:
        if self.learner.n_states > self.broadcast_states:
            pub_codebook.put(encode(self.codebook_message(self.broadcast_states)))
            self.broadcast_states = self.learner.n_states
        self.version += 1
        self.learner.changed = False
        self.snapshot_bytes = encode(self.qtable_message())
        pub_q.put(self.snapshot_bytes)


def run(args: argparse.Namespace) -> int:
    config = config_from_args(args)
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
    service = LearnerService(config, args.run_id)

    stop_on_signals(lambda: setattr(service, "stop_requested", True))
    with open_session(args, "learner") as session:
        where = f"resumed at version {service.version}" if service.resumed_from else "new"
        print(f"learner: run {args.run_id}, {config.learning.algo}, {where}; "
              f"keys {keys.all_transitions(args.run_id)} -> {keys.qtable(args.run_id)}", flush=True)
        service.run(session)
    c = service.counters()
    print(f"learner: stopped at version {service.version}, {service.learner.n_states} states, "
          f"{c['transitions_applied']} transitions applied, checkpoint {service.path}", flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    from services.cli import main as cli_main
    return cli_main(["learner", *(argv if argv is not None else sys.argv[1:])])
