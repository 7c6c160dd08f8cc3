"""``acch-servo train``: the whole system on this machine, each service its own process.

Starts a zenoh router (``acch-servo router``, on ``tcp/127.0.0.1:7447`` unless ``-l``), the
learner, N actors and the monitor; shows progress; stops at the episode or time budget, or when
the monitor declares convergence; makes the learner checkpoint; exits cleanly on Ctrl-C
(checkpoint first); then evaluates the controller. Logs of every service go to ``DIR/logs/``.

| module | what |
| --- | --- |
| ``flags.py`` | the command's flags |
| ``plan.py`` | what the run will do, every flag checked before anything starts; ``train.json`` |
| ``children.py`` | the services as child processes: start, restart, stop |
| ``supervise.py`` | progress, healing, the end of the run |
"""

from __future__ import annotations

import argparse
import signal

from services.world.camera import to_flags

from .children import Services, wait_listening
from .flags import add_arguments  # noqa: F401  (the command line's entry point)
from .plan import TrainPlan, announce, make_folder, plan, record
from .supervise import Progress, Supervisor, wait_for_monitor

EXIT_CODES = {"SIGINT": 130, "SIGTERM": 143}


class Stopped(KeyboardInterrupt):
    """SIGTERM (a timeout, docker stop, systemd): what Ctrl-C does."""


def run(args: argparse.Namespace) -> int:
    run_plan = plan(args)            # every flag checked: one sentence, before anything starts
    make_folder(run_plan, args)
    record(run_plan, args)
    announce(run_plan, args)
    check_object(run_plan, args)
    status, interrupted = train(run_plan, args)
    checkpoint_file = finish(run_plan, status, interrupted)
    if interrupted or checkpoint_file is None:
        return EXIT_CODES.get(interrupted, 1)
    if not args.no_eval:
        evaluate(run_plan, args, checkpoint_file)
    return 0


def check_object(run_plan: TrainPlan, args) -> None:
    """``--object`` other than the default: ``acch-servo check-object``'s findings first. A finding
    that says the object may miss the targets is said, with what would help; the run goes on."""
    from services.env.object_check import findings, measure, verdict
    from services.world.catalog import DEFAULT_OBJECT

    if args.no_check_object or args.object == DEFAULT_OBJECT:
        return
    name = run_plan.task_object.name
    print(f"train: checking {name} first (acch-servo check-object; --no-check-object skips it)", flush=True)
    found = findings(measure(run_plan.task_object, task=run_plan.task), run_plan.task)
    for finding in found:
        if not finding.ok:
            print(f"train: {name}: {finding.sentence}", flush=True)
    print(f"train: {name} {verdict(found, run_plan.task)}", flush=True)


def train(run_plan: TrainPlan, args) -> tuple:
    """Start the services, supervise them to the end, stop them in order (actors, learner,
    monitor, router). Returns (the monitor's last status, the signal that stopped it or None)."""
    services, progress = Services(run_plan.out), Progress(run_plan.episodes)
    interrupted, status = None, None

    def on_term(signum, frame):  # noqa: ARG001
        raise Stopped

    previous = (signal.signal(signal.SIGINT, signal.default_int_handler), signal.signal(signal.SIGTERM, on_term))
    try:
        actor_names = start_services(run_plan, args, services)
        status = Supervisor(run_plan.run_id, run_plan.session_flags, services, actor_names).run(
            args.minutes, not args.no_stop_on_convergence, progress)
    except KeyboardInterrupt as exc:
        interrupted = "SIGTERM" if isinstance(exc, Stopped) else "SIGINT"
        signal.signal(signal.SIGTERM, signal.SIG_IGN)     # a second one must not cut the stop path short
        print(f"\ntrain: {'interrupted' if interrupted == 'SIGINT' else 'stopped by SIGTERM'}; stopping the "
              "actors, then the learner checkpoints", flush=True)
    finally:
        services.stop([n for n in services.procs if n.startswith("actor-")])
        services.stop(["learner"], timeout=60.0)
        services.stop(["monitor"])
        services.stop(["router"])
        services.close()
        signal.signal(signal.SIGINT, previous[0])
        signal.signal(signal.SIGTERM, previous[1])
    if status is not None:
        progress.show(status, final=True)
    return status, interrupted


def start_services(run_plan: TrainPlan, args, services: Services) -> list[str]:
    """The router, the learner, the monitor (listening before any actor starts, so it records
    every episode) and the actors; returns the actors' names."""
    flags = run_plan.session_flags
    router = services.start("router", ["router", "-l", run_plan.endpoint, *flags[2:]])
    wait_listening(run_plan.endpoint, router)
    services.start("learner", ["learner", "--out", str(run_plan.out), "--algo", args.algo, "--seed",
                               str(args.seed), *flags, *args.learner_arg])
    services.start("monitor", ["monitor", "--out", str(run_plan.out), *flags])
    wait_for_monitor(flags, run_plan.run_id, services)
    names = []
    for k in range(args.actors):
        services.start(f"actor-{k}", actor_argv(run_plan, args, k))
        names.append(f"actor-{k}")
    return names


def actor_argv(run_plan: TrainPlan, args, k: int) -> list[str]:
    """Actor ``k``'s command line: its share of the budget, the recipe's light, camera and view."""
    argv = ["actor", "--actor-index", str(k), "--actors", str(args.actors), "--seed", str(args.seed),
            "--object", run_plan.object_flag, "--task", run_plan.task, "--step-cost", str(run_plan.step_cost),
            "--epsilon-episodes", str(run_plan.recipe.epsilon_episodes),
            "--outbox-dir", str(run_plan.out / "outbox"), *run_plan.session_flags, *args.actor_arg]
    if run_plan.placement_radius_mm is not None:
        argv += ["--placement-radius-mm", f"{run_plan.placement_radius_mm:g}"]
    for flag, share in (("--episodes", run_plan.episode_shares[k]), ("--steps", run_plan.step_shares[k])):
        if share is not None:
            argv += [flag, str(share)]
    if run_plan.light_randomize is not None:
        argv += ["--light-randomize", run_plan.light_randomize]
    if run_plan.camera_randomize is not None:
        argv += ["--camera-randomize", run_plan.camera_randomize]
    argv += to_flags(run_plan.camera, run_plan.placement)
    if run_plan.view["smoothing_px"]:
        argv += ["--smoothing-px", f"{run_plan.view['smoothing_px']:g}"]
    if run_plan.view["tone_correction"]:
        argv += ["--tone-correction", "on"]
    return argv


def finish(run_plan: TrainPlan, status, interrupted):
    """Say how the run ended and where its checkpoint is; the checkpoint's path, or None."""
    from services.learner import checkpoint

    checkpoint_file = run_plan.out / checkpoint.CHECKPOINT_NAME
    print(f"train: {'interrupted' if interrupted else 'done'}; checkpoint {checkpoint_file}"
          f"{'' if checkpoint_file.is_file() else ' (missing: see ' + str(run_plan.out / 'logs') + ')'}", flush=True)
    return checkpoint_file if checkpoint_file.is_file() else None


def evaluate(run_plan: TrainPlan, args, checkpoint_file) -> None:
    """The greedy controller over ``--eval-rolls`` (train's last step)."""
    from services.evaluation.run_eval import evaluate_checkpoint, summary_line

    rolls = "0..359" if args.eval_rolls == "0:360:1" else args.eval_rolls
    print(f"train: evaluating the greedy controller over object rolls {rolls} (--no-eval to skip)", flush=True)
    report = evaluate_checkpoint(checkpoint_file, run_plan.out / "eval", args.eval_rolls, view=run_plan.view,
                                 task_object=run_plan.task_object)
    print(summary_line(report, run_plan.out / "eval"), flush=True)
