"""What one ``acch-servo train`` run will do, decided from its flags before anything starts.

Every bad flag is one sentence here (``UsageError``), before a process is started or a file
written: the budget, the training light and camera, the view, the object, the step cost, the
router's endpoint, the run id and its folder. The plan is then recorded in ``RUN/train.json``
and announced in one line.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from pydantic import ValidationError

from protocol import keys
from services import secrets
from services.env.tasks import check_placement_radius
from services.env.view import VIEW_FLAGS, ViewSettings
from services.errors import UsageError, from_validation
from services.learner import checkpoint
from services.processes import port_open
from services.recipes import DEFAULT_ALGO, RECIPES, Recipe, unless_off
from services.session import check_endpoint
from services.task import default_step_cost
from services.world.camera import CameraRandomizer, CameraSettings, describe
from services.world.camera import from_args as camera_from_args
from services.world.light import LightRandomizer
from services.world.objects import SceneObject
from services.world.physics import checked_object


@dataclass
class TrainPlan:
    """A run's settings, each checked (``plan``)."""
    run_id: str
    out: Path
    endpoint: str
    recipe: Recipe
    task_object: SceneObject
    object_flag: str                 # what the actors are given: a built-in's name or the folder's full path
    step_cost: float
    light_randomize: str | None
    camera_randomize: str | None
    camera: CameraSettings
    placement: tuple[float, float]
    view: dict
    task: str                        # "paper" or "precise" (services/env/tasks.py)
    placement_radius_mm: float | None   # the precise task's disk (None: the arm's whole room)
    episodes: int | None
    steps: int | None
    episode_shares: list             # each actor's share of the budget (None: no such budget)
    step_shares: list
    secrets_dir: Path | None = None

    @property
    def session_flags(self) -> list[str]:
        """The session flags every service of the run is started with."""
        return ["-e", self.endpoint, "--run-id", self.run_id,
                *(["--secrets", str(self.secrets_dir)] if self.secrets_dir else [])]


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


def split(total: int, parts: int) -> list[int]:
    """``total`` in ``parts`` shares that differ by one at most."""
    return [total // parts + (1 if k < total % parts else 0) for k in range(parts)]


def plan(args: argparse.Namespace) -> TrainPlan:
    """The run ``args`` ask for, every flag checked; ``UsageError`` in one sentence otherwise."""
    _check_counts(args)
    recipe = RECIPES[args.algo]
    camera, placement = camera_from_args(args)
    task_object = checked_object(args.object)      # ObjectError: one sentence, before anything starts
    task = recipe.task if args.task is None else args.task
    check_placement_radius(args.placement_radius_mm, task_object, task)
    episodes, steps = _budget_of(args, recipe)
    return TrainPlan(
        run_id=_run_id(args), out=Path(), endpoint=_free_endpoint(args.listen), recipe=recipe,
        task_object=task_object,
        object_flag=args.object if task_object.source == "built-in" else str(Path(args.object).resolve()),
        step_cost=_step_cost(args), camera=camera, placement=placement, view=_view(args, recipe), task=task,
        placement_radius_mm=args.placement_radius_mm,
        light_randomize=randomizer("--light-randomize", args.light_randomize, recipe.light_randomize,
                                   LightRandomizer),
        camera_randomize=randomizer("--camera-randomize", args.camera_randomize, recipe.camera_randomize,
                                    CameraRandomizer),
        episodes=episodes, steps=steps, episode_shares=_shares(episodes, args.actors, "--episodes", "episode"),
        step_shares=_shares(steps, args.actors, "--steps", "step"))


def _check_counts(args) -> None:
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


def _view(args, recipe: Recipe) -> dict:
    view = {name: recipe.view()[name] if getattr(args, name) is None else getattr(args, name) for name in VIEW_FLAGS}
    try:
        ViewSettings(**view)
    except ValidationError as exc:
        raise from_validation(exc) from None
    return view


def _step_cost(args) -> float:
    step_cost = default_step_cost(args.algo) if args.step_cost is None else args.step_cost
    if not (math.isfinite(step_cost) and 0 <= step_cost <= 1):
        raise UsageError(f"--step-cost must lie in 0..1, got {step_cost}")
    return step_cost


def _free_endpoint(listen: str) -> str:
    endpoint = check_endpoint(listen)
    if not endpoint.startswith("tcp/"):
        raise UsageError("train's router endpoint must be tcp/HOST:PORT")
    if port_open(endpoint):
        raise UsageError(f"{endpoint} is in use; stop what listens there or give another with -l")
    return endpoint


def _run_id(args) -> str:
    run_id = args.run_id or time.strftime("train-%Y%m%d-%H%M%S")
    try:
        keys.check_chunk("run id", run_id)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    return run_id


def _budget_of(args, recipe: Recipe) -> tuple[int | None, int | None]:
    """(episodes, env steps) over all actors: the flags', else the recipe's."""
    if args.episodes is not None or args.steps is not None or args.minutes is not None:
        return args.episodes, args.steps
    return recipe.episodes, recipe.steps


def _shares(total: int | None, actors: int, flag: str, what: str) -> list:
    if total is None:
        return [None] * actors
    shares = split(total, actors)
    if any(s == 0 for s in shares):
        raise UsageError(f"{flag} {total} gives some of the {actors} actors no {what}")
    return shares


def make_folder(run: TrainPlan, args) -> None:
    """The run's folder (``--out``, default runs/RUN_ID), which must hold no trained checkpoint,
    and its secrets unless ``--open``."""
    out = (args.out or Path("runs") / run.run_id).resolve()
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"--out {out} cannot be created: {exc.strerror}") from None
    if (out / checkpoint.CHECKPOINT_NAME).is_file():
        raise UsageError(f"{out} already holds a trained checkpoint; give another --out or --run-id "
                         "(to continue it, run the learner with --resume)")
    run.out = out
    if args.open:
        print("train: warning: --open: the router admits anyone and no message is signed; any process that "
              "reaches it can speak for the learner", file=sys.stderr, flush=True)
        return
    try:     # the run's keys and logins, one per service (services/secrets.py)
        run.secrets_dir = secrets.make(out / "secrets", run.run_id, [str(k) for k in range(args.actors)])
    except OSError as exc:
        raise UsageError(f"--out {out}: the run's secrets cannot be written: {exc.strerror}") from None


def defaults_taken(args) -> list[str]:
    """The settings this run took from its algo's recipe (services/recipes.py), not from a flag."""
    taken = []
    if args.episodes is None and args.steps is None and args.minutes is None:
        taken.append("budget")
    for name in ("light_randomize", "camera_randomize", "smoothing_px", "tone_correction", "task"):
        if getattr(args, name) is None:
            taken.append(name)
    return taken


def record(run: TrainPlan, args) -> None:
    """``RUN/train.json``: everything the run was started with, and which came from the recipe."""
    (run.out / "train.json").write_text(json.dumps({
        "run_id": run.run_id, "actors": args.actors, "object": run.object_flag,
        "object_digest": run.task_object.digest, "algo": args.algo, "step_cost": run.step_cost,
        "episodes": run.episodes, "steps": run.steps, "light_randomize": run.light_randomize,
        "epsilon_episodes": run.recipe.epsilon_episodes, "from_recipe": defaults_taken(args),
        "default_algo": DEFAULT_ALGO, "camera_randomize": run.camera_randomize, "camera": run.camera.changed(),
        "placement_offset_mm": list(run.placement), **run.view, "task": run.task,
        "placement_radius_mm": run.placement_radius_mm,
        "minutes": args.minutes, "seed": args.seed, "router": run.endpoint,
        "secrets": str(run.secrets_dir) if run.secrets_dir else None,
        "learner_args": args.learner_arg, "actor_args": args.actor_arg, "started": time.time()}, indent=2))


def announce(run: TrainPlan, args) -> None:
    """The run's one line: what it trains, on what, under which light and camera, and where."""
    default = " (the default: the best measured, bench/repeatability.py)" if args.algo == DEFAULT_ALGO else ""
    light = f"randomised {run.light_randomize}" if run.light_randomize else "the scene's"
    cell = f"randomised {run.camera_randomize}" if run.camera_randomize else describe(run.camera, run.placement)
    view = run.view
    if view["smoothing_px"] or view["tone_correction"]:
        cell += (f", images smoothed {view['smoothing_px']:g} px" if view["smoothing_px"] else ", images") + \
            (" and tone-corrected" if view["tone_correction"] else "")
    print(f"train: run {run.run_id}, {args.actors} actors, object {run.task_object.describe()}, {task_text(run)}, "
          f"algo {args.algo}{default}, budget {budget_text(run.episodes, run.steps, args.minutes)}, light {light}, "
          f"camera {cell}, router {run.endpoint}, out {run.out}", flush=True)
    if run.secrets_dir:
        print(f"train: the router admits only this run's services, and each signs what it sends; to look in, "
              f"give watch, sub and get --secrets {run.secrets_dir}", flush=True)


def task_text(run: TrainPlan) -> str:
    if run.task == "paper":
        return "task paper (the object at its place)"
    from services.world.cell import placement_layout
    from services.world.physics import arm
    radius = run.placement_radius_mm
    room = placement_layout(run.task_object, arm()).placement_radius_m * 1000
    return f"task precise (the object anywhere within {room if radius is None else radius:g} mm of its place)"


def budget_text(episodes, steps, minutes) -> str:
    return f"{episodes} episodes" if episodes else (f"{steps} env steps" if steps else f"{minutes:g} min")
