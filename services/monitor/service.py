"""``acch-servo monitor``: is training converging?

Subscribes to episode summaries, Q-table broadcasts, learner counters and liveliness, and
publishes a ``MonitorStatus`` on ``acchservo/<run>/monitor/status`` twice a second; with
``--out DIR`` it appends every status to ``DIR/status.jsonl`` and every episode summary to
``DIR/episodes.jsonl``.

Windows: success rate and mean final roll error over the last ``--window`` episodes (all
actors). Policy lag: the learner's own measure, relayed (for each transition it applied lately,
its version then minus the version the actor acted with; p50, p99, max, mean). Max |dQ|: the
largest change of any Q value between two consecutive versions of its replica of the table
(states present in both). Per actor: env steps, episodes and Q-table/codebook bytes received,
per second.

Convergence rule: after at least ``--min-episodes`` episodes (1000), converged when the max
|dQ| of every broadcast in the last 30 s is below ``--dq-bound`` (0.01), and over the last 4
disjoint windows of 100 episodes the success rate of each lies within 0.05 of their mean and
the mean grasp error of each within 2 deg of theirs. (With a 5-s, 3 x 50-episode rule a Monte
Carlo run stopped at 415 episodes and 18% success: its averaged updates are small early.)
"""

from __future__ import annotations

import argparse
import time
from collections import defaultdict, deque
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from protocol import keys
from protocol.messages import (EpisodeSummary, LearnerStatus, MonitorStatus, QTableSnapshot,
                               count, decode_counted, not_news)
from protocol.qtable import QTableReplica, from_followed_learner
from services.config import add_field_flag, picked
from services.errors import UsageError, from_validation
from services.lifecycle import stop_on_signals
from services.events import EventLog, monitor_scalars
from .jsonl import DEFAULT_KEEP, DEFAULT_MAX_MB, RotatingJsonl
from services.session import (Inbox, Item, add_session_arguments, identity, open_session, put,
                              query_payloads)


SCALARS_EVERY_S = 5.0   # TensorBoard points at most this often (one per status: 7 MB an hour)


class MonitorConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    window: int = Field(50, ge=1, le=100_000, description="episodes per rolling window")
    min_episodes: int = Field(1000, ge=0, description="no convergence before this many episodes")
    dq_bound: float = Field(0.01, gt=0, description="max |dQ| bound of the convergence rule")
    log_mb: float = Field(DEFAULT_MAX_MB, gt=0, le=1e6, description="MB of each JSONL log before it rotates "
                          f"(NAME.1 .. NAME.{DEFAULT_KEEP} kept, older ones removed; jsonl.py)")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=None, help="append status.jsonl and episodes.jsonl here")
    for name in MonitorConfig.model_fields:
        add_field_flag(parser, MonitorConfig, name)
    add_session_arguments(parser)


class Monitor:
    CONVERGENCE_WINDOWS, CONVERGENCE_WINDOW, DQ_SECONDS = 4, 100, 30.0

    def __init__(self, run_id: str, config: MonitorConfig = MonitorConfig()):
        self.run_id, self.window = run_id, config.window
        self.min_episodes, self.dq_bound = config.min_episodes, config.dq_bound
        # the latest episodes (what the windows and the convergence rule read), and counts of all:
        # a long run's monitor stays the same size
        self.episodes: deque = deque(maxlen=max(self.window, self.CONVERGENCE_WINDOWS * self.CONVERGENCE_WINDOW))
        self.n_episodes = 0
        self.actor_episodes: dict[str, int] = defaultdict(int)
        self.alive: set[str] = set()
        self.learner: LearnerStatus | None = None
        self.table = QTableReplica()
        self.dq_history: deque = deque()   # (time, max |dQ|)
        self.per_actor_steps: dict[str, deque] = defaultdict(lambda: deque(maxlen=200))   # (t, steps, bytes)
        self.rejected: dict[str, int] = {}
        self.dropped: dict[str, int] = {}     # actor -> broadcasts its inbox dropped unread (latest summary)
        self.errors: dict[str, str] = {}   # service -> the error it stopped on
        self.last_episode_at: dict[str, float] = {}   # actor -> its latest summary's stamp

    def on_episode(self, payload: bytes, key: str | None = None) -> EpisodeSummary | None:
        """An actor's episode summary, taken only from that actor's own key (``wrong_actor``
        otherwise: an actor's valid signature vouches for its key, not for the actor the
        summary names), only once and in order (``replayed``), and never stamped ahead of this
        clock (``future``: it would make every genuine summary look old)."""
        summary = decode_counted(payload, EpisodeSummary, self.run_id, self.rejected)
        if summary is None:
            return None
        if key is not None and keys.parse_episodes(key) != summary.actor_id:
            count(self.rejected, "wrong_actor")
            return None
        reason = not_news(summary.wall_time, self.last_episode_at.get(summary.actor_id), max_age=None)
        if reason:
            count(self.rejected, reason)     # an actor's summaries are stamped one after another
            return None
        self.last_episode_at[summary.actor_id] = summary.wall_time
        self.episodes.append(summary)
        self.n_episodes += 1
        self.actor_episodes[summary.actor_id] += 1
        self.per_actor_steps[summary.actor_id].append((time.time(), summary.steps, summary.received_bytes))
        self.dropped[summary.actor_id] = sum(summary.dropped.values())
        return summary

    def on_qtable(self, payload: bytes) -> None:
        snapshot = decode_counted(payload, QTableSnapshot, self.run_id, self.rejected)
        if snapshot is None:
            return
        live = {name.split("/", 1)[1] for name in self.alive if name.startswith("learner/")}
        if not from_followed_learner(snapshot.learner_incarnation, self.table.incarnation, live):
            count(self.rejected, "not_the_learner")
            return
        before, incarnation = self.table.q, self.table.incarnation
        moved = self.table.offer(snapshot)
        if moved is None:
            count(self.rejected, self.table.refusal)
        elif moved and incarnation == self.table.incarnation and len(before):
            n = min(len(before), len(self.table.q))
            dq = float(np.abs(self.table.q[:n] - before[:n]).max()) if n else 0.0
            self.dq_history.append((time.time(), dq))

    def on_learner(self, payload: bytes) -> None:
        """The learner's status, when it is news (``not_news``): its version is then the least a
        full table of that learner may carry (a replayed old table is refused, ``replayed``)."""
        status = decode_counted(payload, LearnerStatus, self.run_id, self.rejected)
        if status is None:
            return
        reason = not_news(status.wall_time, self.learner.wall_time if self.learner is not None else None)
        if reason:
            count(self.rejected, reason)
            return
        self.learner = status
        self.table.announce(status.learner_incarnation, status.version)
        if status.error:
            self.errors["learner"] = status.error

    def learner_alive(self) -> bool:
        return any(name.startswith("learner/") for name in self.alive)

    def on_alive(self, key: str, kind: str) -> None:
        parsed = keys.parse_alive(key)
        if parsed is None:
            return
        name = f"{parsed[0]}/{parsed[1]}"
        if kind == "put":
            self.alive.add(name)
        else:
            self.alive.discard(name)

    def converged(self) -> bool:
        n, w, k = len(self.episodes), self.CONVERGENCE_WINDOW, self.CONVERGENCE_WINDOWS
        if self.n_episodes < max(self.min_episodes, k * w):
            return False
        episodes = list(self.episodes)
        now = time.time()
        recent = [dq for t, dq in self.dq_history if now - t <= self.DQ_SECONDS]
        if not recent or max(recent) >= self.dq_bound:
            return False
        windows = [episodes[n - (i + 1) * w:n - i * w] for i in range(k)]
        rates = [np.mean([e.outcome == "goal" for e in win]) for win in windows]
        errors = [np.mean([e.roll_error_deg for e in win]) for win in windows]
        return (max(abs(r - np.mean(rates)) for r in rates) <= 0.05
                and max(abs(e - np.mean(errors)) for e in errors) <= 2.0)

    def status(self) -> MonitorStatus:
        now = time.time()
        while self.dq_history and now - self.dq_history[0][0] > 2 * self.DQ_SECONDS:
            self.dq_history.popleft()
        recent = list(self.episodes)[-self.window:]
        learner_version = self.learner.version if self.learner else self.table.version
        per_actor = {}
        total_steps_per_s = 0.0
        for actor, hist in self.per_actor_steps.items():
            span = [h for h in hist if now - h[0] <= 30.0]
            steps_per_s = eps_per_s = bytes_per_s = 0.0
            if len(span) >= 2 and span[-1][0] > span[0][0]:
                dt = span[-1][0] - span[0][0]
                steps_per_s = sum(h[1] for h in span[1:]) / dt
                eps_per_s = (len(span) - 1) / dt
                bytes_per_s = max(0, span[-1][2] - span[0][2]) / dt
            per_actor[actor] = {"env_steps_per_s": steps_per_s, "episodes_per_s": eps_per_s,
                                "received_bytes_per_s": bytes_per_s,
                                "dropped_broadcasts": float(self.dropped.get(actor, 0)),
                                "episodes": float(self.actor_episodes.get(actor, 0))}
            total_steps_per_s += steps_per_s
        return MonitorStatus(
            run_id=self.run_id, episodes=self.n_episodes,
            success_rate=float(np.mean([e.outcome == "goal" for e in recent])) if recent else None,
            mean_roll_error_deg=float(np.mean([e.roll_error_deg for e in recent])) if recent else None,
            window=self.window, n_states=self.learner.n_states if self.learner else 0,
            q_version=learner_version,
            max_abs_dq=self.dq_history[-1][1] if self.dq_history else None,
            env_steps_per_s=total_steps_per_s,
            episodes_per_s=sum(a["episodes_per_s"] for a in per_actor.values()),
            actors_alive=sorted(n.split("/", 1)[1] for n in self.alive if n.startswith("actor/")),
            per_actor=per_actor,
            policy_lag=dict(self.learner.policy_lag) if self.learner else {},
            converged=self.converged(),
            transitions_applied=self.learner.transitions_applied if self.learner else 0,
            wall_time=now, rejected=dict(self.rejected), errors=dict(self.errors))


class Logs:
    """What a monitor with ``--out`` keeps: its statuses and the episodes' summaries as rotating
    JSON lines, and the headline figures for TensorBoard (every ``SCALARS_EVERY_S``, and the
    run's last); without ``--out`` nothing."""

    def __init__(self, out: Path | None, log_mb: float):
        self.out = out
        self.status_file = self.episodes_file = self.events = None
        self.unplotted = None       # the latest status not yet in TensorBoard
        self.last_scalars = 0.0
        if out is None:
            return
        try:
            out.mkdir(parents=True, exist_ok=True)
            self.status_file, self.episodes_file = (RotatingJsonl(out / name, int(log_mb * 1e6))
                                                    for name in ("status.jsonl", "episodes.jsonl"))
        except OSError as exc:
            raise UsageError(f"--out {out} cannot be written: {exc.strerror}") from None
        self.events = EventLog(out)       # TensorBoard: tensorboard --logdir runs

    def episode(self, summary) -> None:
        if self.episodes_file:
            self.episodes_file.write(summary.model_dump_json(by_alias=True))

    def status(self, status: MonitorStatus) -> None:
        if not self.status_file:
            return
        self.status_file.write(status.model_dump_json(by_alias=True))
        self.unplotted = status
        if time.time() - self.last_scalars >= SCALARS_EVERY_S:
            self.events.scalars(status.episodes, monitor_scalars(status))
            self.last_scalars, self.unplotted = time.time(), None

    def close(self) -> None:
        for handle in (self.status_file, self.episodes_file):
            if handle:
                handle.close()

    def finish(self, window: int, episodes: int) -> None:
        """The run's last figures in TensorBoard, and the learning curve."""
        if self.out is None:
            return
        if self.unplotted is not None:
            self.events.scalars(self.unplotted.episodes, monitor_scalars(self.unplotted))
        from .plots import learning_curve
        figure = learning_curve(self.out, window)
        if figure is not None:
            self.events.image("figures/learning_curve", figure, episodes)
            print(f"monitor: wrote {figure}", flush=True)
        self.events.close()


def run(args: argparse.Namespace) -> int:
    try:
        config = MonitorConfig(**picked(args, MonitorConfig.model_fields))
    except ValidationError as exc:
        raise from_validation(exc) from None
    login = identity(args, "monitor", "monitor")
    monitor = Monitor(args.run_id, config)
    stop = {"now": False}
    stop_on_signals(lambda: stop.update(now=True))
    logs = Logs(args.out, config.log_mb)
    try:
        with open_session(args, "monitor", login=login) as session:
            serve(session, monitor, login, logs, lambda: stop["now"])
    finally:
        logs.close()
    logs.finish(args.window, monitor.n_episodes)
    print(f"monitor: stopped after {monitor.n_episodes} episodes", flush=True)
    return 0


def serve(session, monitor: Monitor, login, logs: Logs, stopped) -> None:
    """Listen to the run (episodes, tables, the learner's status, who is alive) and publish the
    monitor's status every half second until ``stopped()``."""
    run_id = monitor.run_id
    inbox = Inbox(verifier=login.verifier, rejected=monitor.rejected)
    entities = [
        session.declare_subscriber(keys.all_episodes(run_id), inbox.callback("episode")),
        session.declare_subscriber(keys.qtable(run_id), inbox.callback("qtable", drop_when_full=True)),
        session.declare_subscriber(keys.learner_status(run_id), inbox.callback("learner", drop_when_full=True)),
        session.liveliness().declare_subscriber(keys.all_alive(run_id), inbox.callback("alive"), history=True),
        session.liveliness().declare_token(keys.alive(run_id, "monitor", "0")),
    ]
    publisher = session.declare_publisher(keys.monitor_status(run_id))
    print(f"monitor: run {run_id}, publishing {keys.monitor_status(run_id)}", flush=True)

    def on_episode(item: Item) -> None:
        summary = monitor.on_episode(item.payload, item.key)
        if summary is not None:
            logs.episode(summary)

    handlers = {"episode": on_episode, "qtable": lambda item: monitor.on_qtable(item.payload),
                "learner": lambda item: monitor.on_learner(item.payload),
                "alive": lambda item: monitor.on_alive(item.key, item.kind)}
    last = 0.0

    def catch_up() -> None:
        for payload in query_payloads(session, keys.qtable(run_id), 2.0, login.verifier, monitor.rejected):
            monitor.on_qtable(payload)

    try:
        while not stopped():
            inbox.dispatch(handlers, 0.05)
            if time.time() - last < 0.5:
                continue
            if monitor.table.behind or (monitor.table.incarnation is None and monitor.learner_alive()):
                catch_up()      # joining (the learner's queryable before any broadcast), a lost broadcast, a new learner
            status = monitor.status()
            put(publisher, status, login.signer)
            logs.status(status)
            last = time.time()
    finally:
        inbox.close()
        for entity in entities:
            entity.undeclare()
