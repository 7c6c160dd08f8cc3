"""While a run trains: its progress line, the services healed when one dies, and the end (the
budget spent, the time budget, or the monitor's convergence), after which train waits until the
learner has applied every transition the actors reported sending."""

from __future__ import annotations

import math
import signal
import sys
import time

from protocol import keys
from protocol.messages import EpisodeSummary, LearnerStatus, MonitorStatus, count, decode_counted, not_news
from services.errors import ServiceError
from services.session import Inbox, Item, identity, open_session, session_args

from .children import Services, resuming, rest_of, wait_listening

APPLIED_WAIT_S = 10.0    # the longest train waits at the end for the learner to apply what was sent


class Progress:
    """The progress line: in place on a terminal (each second), a line each 10 s in a log."""

    def __init__(self, total_episodes: int | None):
        self.total = total_episodes
        self.tty = sys.stdout.isatty()
        self.last = 0.0
        self.started = time.time()

    def show(self, status: MonitorStatus | None, final: bool = False) -> None:
        now = time.time()
        if not final and now - self.last < (1.0 if self.tty else 10.0):
            return
        self.last = now
        if status is None:
            line = f"[{now - self.started:6.0f}s] starting..."
        else:
            budget = f"/{self.total}" if self.total else ""
            rate = "-" if status.success_rate is None else f"{status.success_rate:4.0%}"
            err = "-" if status.mean_roll_error_deg is None else f"{status.mean_roll_error_deg:5.1f} deg"
            line = (f"[{now - self.started:6.0f}s] episodes {status.episodes}{budget} | success {rate} | "
                    f"roll error {err} | states {status.n_states} | Q v{status.q_version} | "
                    f"{status.env_steps_per_s:5.0f} steps/s | actors {len(status.actors_alive)}")
        print(("\r" + line.ljust(110)) if self.tty and not final else line, end="" if self.tty and not final else "\n",
              flush=True)


def viewer_session(session_flags: list[str]):
    """train's own session: the run's read-only viewer (its secrets' login and keys, if any)."""
    args = session_args(session_flags)
    login = identity(args, "train")
    return open_session(args, "train", login=login), login


def wait_for_monitor(session_flags: list[str], run_id: str, services: Services, timeout: float = 120.0) -> None:
    """Start no actor before the monitor listens (its liveliness token follows its subscribers),
    so it records every episode: short episodes were over before a slow monitor was up. A
    monitor killed meanwhile is started again; one that fails by itself ends the run."""
    log = services.logs / "monitor.log"
    opened, _ = viewer_session(session_flags)
    with opened as session:
        deadline = time.time() + timeout
        while time.time() < deadline:
            monitor = services.procs["monitor"]
            if monitor.poll() is not None and not (monitor.returncode < 0 and services.restart(
                    "monitor", services.argv["monitor"], "as it was")):
                raise ServiceError(f"the monitor exited at start-up (code {monitor.returncode}); see {log}")
            if any(reply.ok is not None for reply in
                   session.liveliness().get(keys.alive(run_id, "monitor", "0"), timeout=1.0)):
                return
            time.sleep(0.1)
    raise ServiceError(f"the monitor was not up within {timeout:g} s; see {log}")


class Supervisor:
    """What train hears of its run (the monitor's and the learner's statuses, every episode's
    summary) and what it does about the services."""

    def __init__(self, run_id: str, session_flags: list[str], services: Services, actor_names: list[str]):
        self.run_id, self.session_flags, self.services, self.actor_names = run_id, session_flags, services, actor_names
        self.latest: dict[str, MonitorStatus | LearnerStatus | None] = {"monitor": None, "learner": None}
        self.sent: dict[str, int] = {}        # actor id -> the transitions it reported sending
        self.episodes: dict[str, int] = {}    # actor id -> its episodes so far (a restarted actor runs the rest)
        self.steps: dict[str, int] = {}
        self.rejected: dict[str, int] = {}
        self.last_episode_at: dict[str, float] = {}   # actor id -> its latest summary's stamp
        self.handlers = {"monitor": self._status("monitor", MonitorStatus),
                         "learner": self._status("learner", LearnerStatus), "episode": self._on_episode}

    def _on_episode(self, item: Item) -> None:
        """A summary counts for the actor whose key and signature it came with (``wrong_actor``
        otherwise), once, in order, never stamped ahead of this clock."""
        summary = decode_counted(item.payload, EpisodeSummary, self.run_id, self.rejected)
        if summary is None:
            return
        if keys.parse_episodes(item.key) != summary.actor_id:
            count(self.rejected, "wrong_actor")
            return
        reason = not_news(summary.wall_time, self.last_episode_at.get(summary.actor_id), max_age=None)
        if reason:
            count(self.rejected, reason)
            return
        actor = summary.actor_id
        self.last_episode_at[actor] = summary.wall_time
        self.sent[actor] = max(self.sent.get(actor, 0), summary.transitions_sent)
        self.episodes[actor] = self.episodes.get(actor, 0) + 1
        self.steps[actor] = self.steps.get(actor, 0) + summary.steps

    def _status(self, kind: str, cls):
        """The latest status of ``kind``: only one newer than the one held (``not_news``), so a
        replayed status of a minute before is not taken for the run's progress."""
        def on_status(item: Item) -> None:
            message = decode_counted(item.payload, cls, self.run_id, self.rejected)
            if message is None:
                return
            held = self.latest[kind]
            reason = not_news(message.wall_time, held.wall_time if held is not None else None)
            if reason:
                count(self.rejected, reason)
                return
            self.latest[kind] = message
        return on_status

    def run(self, minutes: float | None, stop_on_convergence: bool, progress: Progress) -> MonitorStatus | None:
        """Show progress until the budget, the time budget or convergence; heal what dies; then
        wait for the learner to catch up. Returns the monitor's last status."""
        opened, login = viewer_session(self.session_flags)
        inbox = Inbox(verifier=login.verifier, rejected=self.rejected)
        with opened as session:
            subs = [session.declare_subscriber(keys.monitor_status(self.run_id), inbox.callback("monitor")),
                    session.declare_subscriber(keys.learner_status(self.run_id), inbox.callback("learner")),
                    session.declare_subscriber(keys.all_episodes(self.run_id), inbox.callback("episode"))]
            try:
                reason = self._until_done(inbox, minutes, stop_on_convergence, progress)
                if reason != "budget":
                    self.services.stop(self.actor_names)
                self._report_failed_actors()
                self._wait_until_applied(inbox)
                print(f"{chr(10) if progress.tty else ''}train: stopping ({reason})", flush=True)
            finally:
                inbox.close()
                for sub in subs:
                    sub.undeclare()
        return self.latest["monitor"]

    def _until_done(self, inbox: Inbox, minutes: float | None, stop_on_convergence: bool,
                    progress: Progress) -> str:
        """Why the run ends: its budget, its time budget or the monitor's convergence."""
        deadline = time.time() + minutes * 60 if minutes else math.inf
        while True:
            inbox.dispatch(self.handlers, 0.2)
            status = self.latest["monitor"]
            progress.show(status)
            self._heal_learner(inbox)
            self._heal_router_and_monitor()
            self._heal_actors()
            if all(self.services.procs[n].poll() is not None for n in self.actor_names):
                return "budget"
            if time.time() >= deadline:
                return "time budget"
            if status is not None and status.converged and stop_on_convergence:
                return "convergence"

    def _heal_learner(self, inbox: Inbox) -> None:
        """A learner killed, or dead without a word: again, from its checkpoint (the actors'
        outboxes send it what that lacks); one stopped on an error it names, or too often: the end."""
        services = self.services
        if services.procs["learner"].poll() is None:
            return
        inbox.dispatch(self.handlers, 0.5)       # its last status says why, when it could
        said = self.latest["learner"].error if self.latest["learner"] else None
        if said or not (services.failed("learner") and services.restart(
                "learner", resuming(services.argv["learner"]), "from its checkpoint")):
            raise ServiceError(f"the learner exited (code {services.procs['learner'].returncode})"
                               f"{': ' + said if said else ''}; see {services.logs / 'learner.log'}")
        self.latest["learner"] = None

    def _heal_router_and_monitor(self) -> None:
        services = self.services
        for name in ("router", "monitor"):
            if not services.failed(name):
                continue
            if services.restart(name, services.argv[name], "as it was"):
                if name == "router":
                    wait_listening(self.session_flags[1], services.procs["router"])
            elif name == "router":
                raise ServiceError(f"the router keeps dying; see {services.logs / 'router.log'}")

    def _heal_actors(self) -> None:
        """A dead actor again, for the rest of its share."""
        for name in self.actor_names:
            if self.services.failed(name):
                actor = name.split("-", 1)[1]
                argv = rest_of(self.services.argv[name], self.episodes.get(actor, 0), self.steps.get(actor, 0))
                if argv is not None:
                    self.services.restart(name, argv, "for the rest of its share")

    def _report_failed_actors(self) -> None:
        failed = [n for n in self.actor_names if self.services.procs[n].returncode not in (0, -signal.SIGTERM)]
        if failed:
            print(f"\ntrain: {', '.join(failed)} failed; see {self.services.logs}", flush=True)

    def _wait_until_applied(self, inbox: Inbox) -> None:
        """Every transition an actor reported sending applied before the checkpoint (at most
        ``APPLIED_WAIT_S``)."""
        wait_until = time.time() + APPLIED_WAIT_S
        while time.time() < wait_until:
            inbox.dispatch(self.handlers, 0.2)
            applied = self.latest["learner"].applied_per_actor if self.latest["learner"] else {}
            if all(applied.get(a, 0) >= n for a, n in self.sent.items()):
                return
