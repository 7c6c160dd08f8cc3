"""``acch-servo train``: the whole system on this machine, each service its own process.

Starts a zenoh router (``acch-servo router``, on ``tcp/127.0.0.1:7447`` unless ``-l``), the
learner, N actors and the monitor; shows progress; stops at the episode or time budget, or when
the monitor declares convergence; makes the learner checkpoint; exits cleanly on Ctrl-C
(checkpoint first). Logs of every service go to ``DIR/logs/``.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import subprocess
import sys
import time
from pathlib import Path

from pydantic import ValidationError

from protocol import keys
from protocol.messages import EpisodeSummary, LearnerStatus, MonitorStatus, decode_counted
from services import processes
from services.config import add_field_flag
from services.errors import ServiceError, UsageError, from_validation
from services.learner import checkpoint
from services.learner.core import LearnerSettings
from services.processes import port_open
from services import secrets
from services.session import (DEFAULT_ROUTER, Inbox, Item, check_endpoint, identity, open_session,
                              session_args)
from services.recipes import DEFAULT_ALGO, RECIPES, unless_off
from services.sim_actor.camera import CameraRandomizer, describe, to_flags
from services.sim_actor.camera import add_arguments as camera_flags
from services.sim_actor.camera import from_args as camera_from_args
from services.sim_actor.config import VIEW_FLAGS, ActorConfig
from services.sim_actor.config import add_view_arguments as view_flags
from services.sim_actor.builtin_objects import BUILT_IN
from services.sim_actor.objects import DEFAULT_OBJECT
from services.sim_actor.physics import LightRandomizer, checked_object
from services.task import default_step_cost


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--actors", type=int, default=2, help="simulation actor processes (default 2)")
    parser.add_argument("--object", default=DEFAULT_OBJECT, metavar="NAME|FOLDER",
                        help=f"the object on the turntable: a built-in one ({', '.join(BUILT_IN)}) or a folder "
                             f"holding object.json (README: bring your own object; default {DEFAULT_OBJECT})")
    add_field_flag(parser, LearnerSettings, "algo")
    parser.add_argument("--step-cost", type=float, default=None,
                        help="the task's cost per step, subtracted from every reward the actors "
                             "publish (default 0.03 for hindsight and dyna, 0 for q and mc: the paper's rewards)")
    budget = parser.add_mutually_exclusive_group()
    budget.add_argument("--episodes", type=int, default=None, help="total episodes over all actors (default: "
                        + ", ".join(f"{r.budget()} for {a}" for a, r in RECIPES.items()) + ")")
    budget.add_argument("--steps", type=int, default=None, help="total env steps over all actors (each "
                        "actor stops at its share, within an episode if need be): the trials a real arm "
                        "would make, e.g. --algo hindsight --steps 5000")
    budget.add_argument("--minutes", type=float, default=None, help="wall-clock budget")
    parser.add_argument("--light-randomize", default=None, metavar="LOW:HIGH:RATIO|off",
                        help="train under a random light each episode (each channel's multiplier in "
                             "LOW..HIGH, at most RATIO between channels, e.g. 0.35:1.6:1.8), or off: the "
                             "scene's light (default: " + ", ".join(
                                 f"{r.light_randomize or 'off'} for {a}" for a, r in RECIPES.items()) + ")")
    parser.add_argument("--camera-randomize", default=None, metavar="real|off",
                        help="train under a random camera and placement each episode (real: sensor noise, "
                             "blur, JPEG, tone, white balance, vignetting, mount and placement up to a real "
                             "cell's levels, services/sim_actor/camera.py), or off: the ideal camera (default: "
                             + ", ".join(f"{r.camera_randomize or 'off'} for {a}" for a, r in RECIPES.items()) + ")")
    view_flags(parser, defaults="the algo's recipe: " + ", ".join(
        f"{r.smoothing_px:g} px and tone correction {'on' if r.tone_correction else 'off'} for {a}"
        for a, r in RECIPES.items()))
    camera_flags(parser)
    parser.add_argument("--out", type=Path, default=None, help="run folder (default runs/<run-id>)")
    parser.add_argument("--run-id", default=None, help="default: train-<date>-<time>")
    parser.add_argument("-l", "--listen", metavar="ENDPOINT", default=DEFAULT_ROUTER,
                        help=f"the router's endpoint (default {DEFAULT_ROUTER})")
    add_field_flag(parser, LearnerSettings, "seed", help="seed of the learner and the actors")
    parser.add_argument("--no-stop-on-convergence", action="store_true",
                        help="run the whole budget even after the monitor declares convergence")
    parser.add_argument("--learner-arg", action="append", default=[], metavar="ARG",
                        help="extra argument for the learner (repeatable), e.g. --learner-arg=--alpha=0.3")
    parser.add_argument("--actor-arg", action="append", default=[], metavar="ARG",
                        help="extra argument for every actor (repeatable)")
    parser.add_argument("--no-eval", action="store_true",
                        help="skip the evaluation over the 360 object rolls at the end (about 20 s)")
    parser.add_argument("--eval-rolls", default="0:360:1", metavar="START:STOP:STEP",
                        help="the object rolls of that evaluation, degrees, STOP excluded (default 0:360:1)")
    parser.add_argument("--open", action="store_true",
                        help="no secrets: a router that admits anyone and messages nobody signs (for "
                             "debugging; by default the run's keys and logins are made in RUN/secrets)")


def _wait_listening(endpoint: str, process: subprocess.Popen, timeout: float = 15.0) -> None:
    try:
        processes.wait_for(lambda: port_open(endpoint) or process.poll() is not None, timeout,
                           message=f"the router on {endpoint}")
    except TimeoutError:
        raise UsageError(f"the router did not listen on {endpoint} within {timeout:g} s") from None
    if process.poll() is not None:
        raise UsageError(f"the router exited at start-up (code {process.returncode}); see its log")


MAX_RESTARTS, RESTART_WINDOW_S = 5, 60.0    # a service dying a 6th time within a minute (a crash loop) is
                                            # not restarted again (systemd's StartLimitBurst / IntervalSec)


class Services:
    """The child processes, started and stopped in order."""

    def __init__(self, out: Path):
        self.logs = out / "logs"
        self.logs.mkdir(parents=True, exist_ok=True)
        self.procs: dict[str, subprocess.Popen] = {}
        self.argv: dict[str, list[str]] = {}
        self.restarts: dict[str, list[float]] = {}   # when each was restarted
        self.given_up: set[str] = set()

    def start(self, name: str, argv: list[str]) -> subprocess.Popen:
        proc = processes.start(argv, self.logs / f"{name}.log", append=name in self.procs)
        self.procs[name], self.argv[name] = proc, list(argv)
        return proc

    def failed(self, name: str) -> bool:
        """Did ``name`` exit unexpectedly (not 0, not from a SIGTERM), and not given up on?"""
        code = self.procs[name].poll()
        return code is not None and code not in (0, -signal.SIGTERM) and name not in self.given_up

    def restart(self, name: str, argv: list[str], why: str) -> bool:
        """Start ``name`` again with ``argv``, unless it was restarted ``MAX_RESTARTS`` times in
        the last ``RESTART_WINDOW_S`` (then it is given up on); says so in one sentence."""
        now = time.time()
        recent = [t for t in self.restarts.get(name, []) if now - t < RESTART_WINDOW_S]
        code = self.procs[name].returncode
        if len(recent) >= MAX_RESTARTS:
            self.given_up.add(name)
            print(f"\ntrain: {name} exited unexpectedly (code {code}), its {MAX_RESTARTS + 1}th time within "
                  f"{RESTART_WINDOW_S:g} s; not restarted again (see {self.logs / (name + '.log')})", flush=True)
            return False
        self.restarts[name] = [*recent, now]
        print(f"\ntrain: {name} exited unexpectedly (code {code}); restarted {why} ({len(recent) + 1} of at "
              f"most {MAX_RESTARTS} within {RESTART_WINDOW_S:g} s; see {self.logs / (name + '.log')})", flush=True)
        self.start(name, argv)
        return True

    def stop(self, names: list[str], timeout: float = 30.0) -> None:
        for name in names:
            proc = self.procs.get(name)
            if proc is not None and proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        deadline = time.time() + timeout
        for name in names:
            proc = self.procs.get(name)
            if proc is None:
                continue
            try:
                proc.wait(max(0.1, deadline - time.time()))
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()

    def close(self) -> None:
        self.stop(list(self.procs), timeout=10.0)


def _budget(episodes, steps, minutes) -> str:
    return f"{episodes} episodes" if episodes else (f"{steps} env steps" if steps else f"{minutes:g} min")


def randomizer(flag: str, given: str | None, default: str | None, kind) -> str | None:
    """A --light-randomize or --camera-randomize value as train passes it on (None: off), the
    recipe's unless given; ``UsageError`` in one sentence when ``kind.parse`` refuses it."""
    text = unless_off(default if given is None else given)
    if text is not None:
        try:
            kind.parse(text)
        except ValueError as exc:
            raise UsageError(f"{flag}: {exc}" + ("" if " off" in str(exc) else " (or off)")) from None
    return text


def _defaults_taken(args) -> list[str]:
    """The settings this run took from its algo's recipe (services/recipes.py), not from a flag."""
    taken = []
    if args.episodes is None and args.steps is None and args.minutes is None:
        taken.append("budget")
    for name in ("light_randomize", "camera_randomize", "smoothing_px", "tone_correction"):
        if getattr(args, name) is None:
            taken.append(name)
    return taken


def _split(total: int, parts: int) -> list[int]:
    return [total // parts + (1 if k < total % parts else 0) for k in range(parts)]


class Progress:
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


def run(args: argparse.Namespace) -> int:
    if not args.no_eval:
        from services.evaluation.run_eval import parse_rolls
        parse_rolls(args.eval_rolls, "--eval-rolls")   # a bad spec is one sentence now, not after the training
    if args.actors < 1:
        raise UsageError(f"--actors must be >= 1, got {args.actors}")
    if args.episodes is not None and args.episodes < 1:
        raise UsageError(f"--episodes must be >= 1, got {args.episodes}")
    if args.steps is not None and not 1 <= args.steps <= 10**12:
        raise UsageError(f"--steps must be >= 1, got {args.steps}")
    if args.minutes is not None and not (math.isfinite(args.minutes) and args.minutes > 0):
        raise UsageError(f"--minutes must be > 0, got {args.minutes}")
    recipe = RECIPES[args.algo]
    light_randomize = randomizer("--light-randomize", args.light_randomize, recipe.light_randomize, LightRandomizer)
    camera_randomize = randomizer("--camera-randomize", args.camera_randomize, recipe.camera_randomize,
                                  CameraRandomizer)
    camera, placement = camera_from_args(args)
    view = {name: recipe.view()[name] if getattr(args, name) is None else getattr(args, name) for name in VIEW_FLAGS}
    try:
        ActorConfig(**view)
    except ValidationError as exc:
        raise from_validation(exc) from None
    task_object = checked_object(args.object)      # ObjectError: one sentence, before anything starts
    object_flag = args.object if task_object.source == "built-in" else str(Path(args.object).resolve())
    step_cost = default_step_cost(args.algo) if args.step_cost is None else args.step_cost
    if not (math.isfinite(step_cost) and 0 <= step_cost <= 1):
        raise UsageError(f"--step-cost must lie in 0..1, got {step_cost}")
    endpoint = check_endpoint(args.listen)
    if not endpoint.startswith("tcp/"):
        raise UsageError("train's router endpoint must be tcp/HOST:PORT")
    if port_open(endpoint):
        raise UsageError(f"{endpoint} is in use; stop what listens there or give another with -l")
    run_id = args.run_id or time.strftime("train-%Y%m%d-%H%M%S")
    try:
        keys.check_chunk("run id", run_id)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    out = (args.out or Path("runs") / run_id).resolve()
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"--out {out} cannot be created: {exc.strerror}") from None
    if (out / checkpoint.CHECKPOINT_NAME).is_file():
        raise UsageError(f"{out} already holds a trained checkpoint; give another --out or --run-id "
                         "(to continue it, run the learner with --resume)")
    if args.open:
        secrets_dir = None
        print("train: warning: --open: the router admits anyone and no message is signed; any process that "
              "reaches it can speak for the learner", file=sys.stderr, flush=True)
    else:
        try:     # the run's keys and logins, one per service (services/secrets.py)
            secrets_dir = secrets.make(out / "secrets", run_id, [str(k) for k in range(args.actors)])
        except OSError as exc:
            raise UsageError(f"--out {out}: the run's secrets cannot be written: {exc.strerror}") from None
    session_flags = ["-e", endpoint, "--run-id", run_id, *(["--secrets", str(secrets_dir)] if secrets_dir else [])]
    budget_given = args.episodes is not None or args.steps is not None or args.minutes is not None
    episodes = args.episodes if budget_given else recipe.episodes
    steps = args.steps if budget_given else recipe.steps
    shares = _split(episodes, args.actors) if episodes is not None else [None] * args.actors
    if any(s == 0 for s in (shares if episodes is not None else [])):
        raise UsageError(f"--episodes {episodes} gives some of the {args.actors} actors no episode")
    step_shares = _split(steps, args.actors) if steps is not None else [None] * args.actors
    if any(s == 0 for s in step_shares):
        raise UsageError(f"--steps {steps} gives some of the {args.actors} actors no step")
    (out / "train.json").write_text(json.dumps({
        "run_id": run_id, "actors": args.actors, "object": object_flag, "object_digest": task_object.digest,
        "algo": args.algo, "step_cost": step_cost, "episodes": episodes,
        "steps": steps, "light_randomize": light_randomize, "epsilon_episodes": recipe.epsilon_episodes,
        "from_recipe": _defaults_taken(args), "default_algo": DEFAULT_ALGO,
        "camera_randomize": camera_randomize, "camera": camera.changed(), "placement_offset_mm": list(placement),
        **view,
        "minutes": args.minutes, "seed": args.seed, "router": endpoint,
        "secrets": str(secrets_dir) if secrets_dir else None,
        "learner_args": args.learner_arg, "actor_args": args.actor_arg, "started": time.time()}, indent=2))
    default = " (the default: the best measured, bench/repeatability.py)" if args.algo == DEFAULT_ALGO else ""
    light = f"randomised {light_randomize}" if light_randomize else "the scene's"
    cell = f"randomised {camera_randomize}" if camera_randomize else describe(camera, placement)
    if view["smoothing_px"] or view["tone_correction"]:
        cell += (f", images smoothed {view['smoothing_px']:g} px" if view["smoothing_px"] else ", images") + \
            (" and tone-corrected" if view["tone_correction"] else "")
    print(f"train: run {run_id}, {args.actors} actors, object {task_object.describe()}, algo {args.algo}{default}, "
          f"budget {_budget(episodes, steps, args.minutes)}, light {light}, camera {cell}, "
          f"router {endpoint}, out {out}", flush=True)
    if secrets_dir:
        print(f"train: the router admits only this run's services, and each signs what it sends; to look in, "
              f"give watch, sub and get --secrets {secrets_dir}", flush=True)

    services = Services(out)
    progress = Progress(episodes)
    interrupted = None     # the signal that stopped the run, if one did

    class Stopped(KeyboardInterrupt):
        pass

    def on_term(signum, frame):  # noqa: ARG001 - SIGTERM (timeout, docker stop, systemd) does what Ctrl-C does
        raise Stopped

    previous = (signal.signal(signal.SIGINT, signal.default_int_handler), signal.signal(signal.SIGTERM, on_term))
    try:
        router = services.start("router", ["router", "-l", endpoint, *session_flags[2:]])
        _wait_listening(endpoint, router)
        services.start("learner", ["learner", "--out", str(out), "--algo", args.algo, "--seed",
                                   str(args.seed), *session_flags, *args.learner_arg])
        services.start("monitor", ["monitor", "--out", str(out), *session_flags])
        _wait_for_monitor(session_flags, run_id, services)
        actor_names = []
        for k in range(args.actors):
            argv = ["actor", "--actor-index", str(k), "--actors", str(args.actors), "--seed", str(args.seed),
                    "--object", object_flag,
                    "--step-cost", str(step_cost), "--epsilon-episodes", str(recipe.epsilon_episodes),
                    "--outbox-dir", str(out / "outbox"), *session_flags, *args.actor_arg]
            if shares[k] is not None:
                argv += ["--episodes", str(shares[k])]
            if step_shares[k] is not None:
                argv += ["--steps", str(step_shares[k])]
            if light_randomize is not None:
                argv += ["--light-randomize", light_randomize]
            if camera_randomize is not None:
                argv += ["--camera-randomize", camera_randomize]
            argv += to_flags(camera, placement)
            if view["smoothing_px"]:
                argv += ["--smoothing-px", f"{view['smoothing_px']:g}"]
            if view["tone_correction"]:
                argv += ["--tone-correction", "on"]
            services.start(f"actor-{k}", argv)
            actor_names.append(f"actor-{k}")
        status = _supervise(args, session_flags, run_id, services, actor_names, progress)
    except KeyboardInterrupt as exc:
        interrupted = "SIGTERM" if isinstance(exc, Stopped) else "SIGINT"
        signal.signal(signal.SIGTERM, signal.SIG_IGN)     # a second one must not cut the stop path short
        print(f"\ntrain: {'interrupted' if interrupted == 'SIGINT' else 'stopped by SIGTERM'}; stopping the "
              "actors, then the learner checkpoints", flush=True)
        status = None
    finally:
        services.stop([n for n in services.procs if n.startswith("actor-")])
        services.stop(["learner"], timeout=60.0)
        services.stop(["monitor"])
        services.stop(["router"])
        services.close()
        signal.signal(signal.SIGINT, previous[0])
        signal.signal(signal.SIGTERM, previous[1])
    checkpoint_file = out / checkpoint.CHECKPOINT_NAME
    if status is not None:
        progress.show(status, final=True)
    print(f"train: {'interrupted' if interrupted else 'done'}; checkpoint {checkpoint_file}"
          f"{'' if checkpoint_file.is_file() else ' (missing: see ' + str(out / 'logs') + ')'}", flush=True)
    if interrupted or not checkpoint_file.is_file():
        return {"SIGINT": 130, "SIGTERM": 143}.get(interrupted, 1)
    if not args.no_eval:
        from services.evaluation.run_eval import evaluate_checkpoint, summary_line
        rolls = "0..359" if args.eval_rolls == "0:360:1" else args.eval_rolls
        print(f"train: evaluating the greedy controller over object rolls {rolls} (--no-eval to skip)", flush=True)
        report = evaluate_checkpoint(checkpoint_file, out / "eval", args.eval_rolls, view=view,
                                     task_object=task_object)
        print(summary_line(report, out / "eval"), flush=True)
    return 0


def _viewer_session(session_flags: list[str]):
    """train's own session: the run's read-only viewer (its secrets' login and keys, if any)."""
    args = session_args(session_flags)
    login = identity(args, "train")
    return open_session(args, "train", login=login), login


def _wait_for_monitor(session_flags: list[str], run_id: str, services: "Services", timeout: float = 120.0) -> None:
    """Start no actor before the monitor listens (its liveliness token follows its subscribers),
    so it records every episode: short episodes were over before a slow monitor was up. A
    monitor killed meanwhile is started again; one that fails by itself ends the run."""
    log = services.logs / "monitor.log"
    opened, _ = _viewer_session(session_flags)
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


def _resuming(argv: list[str]) -> list[str]:
    """A learner's argv, continuing from its checkpoint when it wrote one."""
    argv = [a for a in argv if a != "--resume"]
    out = Path(argv[argv.index("--out") + 1])
    return [*argv, "--resume"] if (out / checkpoint.CHECKPOINT_NAME).is_file() else argv


def _rest_of(argv: list[str], episodes_done: int, steps_done: int) -> list[str] | None:
    """An actor's argv for what is left of its share (None: nothing is)."""
    argv = list(argv)
    for flag, done in (("--episodes", episodes_done), ("--steps", steps_done)):
        if flag in argv:
            i = argv.index(flag) + 1
            left = int(argv[i]) - done
            if left <= 0:
                return None
            argv[i] = str(left)
    return argv


def _supervise(args, session_flags, run_id, services: Services, actor_names, progress: "Progress"):
    """Show progress until the budget or convergence; then wait for the learner to catch up."""
    latest: dict[str, MonitorStatus | LearnerStatus | None] = {"monitor": None, "learner": None}
    sent: dict[str, int] = {}
    rejected: dict[str, int] = {}
    opened, login = _viewer_session(session_flags)
    inbox = Inbox(verifier=login.verifier, rejected=rejected)

    episodes: dict[str, int] = {}     # actor id -> its episodes so far (a restarted actor runs the rest)
    steps: dict[str, int] = {}

    def on_episode(item: Item) -> None:
        summary = decode_counted(item.payload, EpisodeSummary, run_id, rejected)
        if summary is not None:
            sent[summary.actor_id] = max(sent.get(summary.actor_id, 0), summary.transitions_sent)
            episodes[summary.actor_id] = episodes.get(summary.actor_id, 0) + 1
            steps[summary.actor_id] = steps.get(summary.actor_id, 0) + summary.steps

    def latest_of(kind, cls):
        def on_status(item: Item) -> None:
            message = decode_counted(item.payload, cls, run_id, rejected)
            if message is not None:
                latest[kind] = message
        return on_status

    handlers = {"monitor": latest_of("monitor", MonitorStatus), "learner": latest_of("learner", LearnerStatus),
                "episode": on_episode}
    with opened as session:
        subs = [session.declare_subscriber(keys.monitor_status(run_id), inbox.callback("monitor")),
                session.declare_subscriber(keys.learner_status(run_id), inbox.callback("learner")),
                session.declare_subscriber(keys.all_episodes(run_id), inbox.callback("episode"))]
        try:
            deadline = time.time() + args.minutes * 60 if args.minutes else math.inf
            reason = "budget"
            while True:
                inbox.dispatch(handlers, 0.2)
                status = latest["monitor"]
                progress.show(status)
                if services.procs["learner"].poll() is not None:
                    inbox.dispatch(handlers, 0.5)       # its last status says why, when it could
                    said = latest["learner"].error if latest["learner"] else None
                    # killed, or dead without a word: again, from its checkpoint (the actors' outboxes
                    # send it what that lacks); stopped on an error it names, or too often: the end
                    if said or not (services.failed("learner") and services.restart(
                            "learner", _resuming(services.argv["learner"]), "from its checkpoint")):
                        raise ServiceError(f"the learner exited (code {services.procs['learner'].returncode})"
                                           f"{': ' + said if said else ''}; see {services.logs / 'learner.log'}")
                    latest["learner"] = None
                for name in ("router", "monitor"):
                    if services.failed(name):
                        if services.restart(name, services.argv[name], "as it was"):
                            if name == "router":
                                _wait_listening(session_flags[1], services.procs["router"])
                        elif name == "router":
                            raise ServiceError(f"the router keeps dying; see {services.logs / 'router.log'}")
                for name in actor_names:
                    if services.failed(name):
                        argv = _rest_of(services.argv[name], episodes.get(name.split("-", 1)[1], 0),
                                        steps.get(name.split("-", 1)[1], 0))
                        if argv is not None:
                            services.restart(name, argv, "for the rest of its share")
                if all(services.procs[n].poll() is not None for n in actor_names):
                    break
                if time.time() >= deadline:
                    reason = "time budget"
                    break
                if status is not None and status.converged and not args.no_stop_on_convergence:
                    reason = "convergence"
                    break
            if reason != "budget":
                services.stop(actor_names)
            failed = [n for n in actor_names if services.procs[n].returncode not in (0, -signal.SIGTERM)]
            if failed:
                print(f"\ntrain: {', '.join(failed)} failed; see {services.logs}", flush=True)
            # every transition an actor reported sending must be applied before the checkpoint
            wait_until = time.time() + 10.0
            while time.time() < wait_until:
                inbox.dispatch(handlers, 0.2)
                applied = latest["learner"].applied_per_actor if latest["learner"] else {}
                if all(applied.get(a, 0) >= n for a, n in sent.items()):
                    break
            print(f"{chr(10) if progress.tty else ''}train: stopping ({reason})", flush=True)
        finally:
            inbox.close()
            for sub in subs:
                sub.undeclare()
    return latest["monitor"]
