"""``acch-servo eval``: the greedy controller over object rolls, in parallel workers.

For each object roll, the arm starts at elevation 0 and roll 0 and follows the greedy policy
until the episode terminates or is truncated; the achieved final roll and its errors are
recorded. Writes ``DIR/eval.json``, ``DIR/roll_errors.png`` (paper Figs. 4 and 6) and
``DIR/q_values_action3.png`` (paper Figs. 5 and 7).
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import sys
import time
from pathlib import Path

import numpy as np
from pydantic import ValidationError

from services.errors import UsageError, from_validation
from services.events import EventLog
from services.evaluation.grasp import floor_figures, floor_of, pose_figures, pose_line
from services.acch.constancy import DEFAULT_METHOD, METHODS
from services.world.camera import IDEAL as IDEAL_CAMERA
from services.world.camera import CameraSettings, check_placement, describe
from services.world.camera import add_arguments as camera_flags
from services.world.camera import from_args as camera_from_args
from services.env.tasks import check_placement_radius
from services.env.view import VIEW_FLAGS, ViewSettings
from services.env.view import add_view_arguments as view_flags
from services.world.light import DEFAULT_LIGHT, parse_light
from services.task import DEFAULT_JOINT_NOISE_DEG, DEFAULT_MAX_STEPS
from services.world.physics import checked_object
from services.records import live_view
from services.records.mcap import Recorder

_worker = {}


def parse_rolls(spec: str, flag: str = "--rolls") -> list[float]:
    """START:STOP:STEP (degrees, STOP excluded; fractions allowed), e.g. 0:360:1 or 0.5:360:1;
    UsageError naming ``flag`` otherwise."""
    parts = spec.split(":")
    try:
        if len(parts) != 3:
            raise ValueError
        start, stop, step = (float(p) for p in parts)
    except ValueError:
        raise UsageError(f"{flag} {spec!r} must be START:STOP:STEP in degrees, e.g. 0:360:1") from None
    if not all(math.isfinite(v) for v in (start, stop, step)) or step <= 0 or stop <= start:
        raise UsageError(f"{flag} {spec!r} needs STEP > 0 and STOP > START")
    rolls = np.arange(start, stop - 1e-9, step)
    if len(rolls) > 100_000:
        raise UsageError(f"{flag} {spec!r} asks for {len(rolls)} episodes; at most 100000")
    return [round(float(r), 6) for r in rolls]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", type=Path, required=True, help="a learner checkpoint (checkpoint.msgpack)")
    parser.add_argument("--out", type=Path, required=True, help="folder for eval.json and the figures")
    parser.add_argument("--rolls", default="0:360:1", help="object rolls START:STOP:STEP in deg (default 0:360:1)")
    parser.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    parser.add_argument("--noise-deg", type=float, default=DEFAULT_JOINT_NOISE_DEG,
                        help=f"joint noise sigma (default {DEFAULT_JOINT_NOISE_DEG})")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--light", default="1,1,1", metavar="R,G,B",
                        help="multipliers of the scene light's red, green, blue (default 1,1,1; "
                             "e.g. 1.1,0.85,0.6 for a warm cast)")
    parser.add_argument("--color-constancy", choices=METHODS, default=DEFAULT_METHOD,
                        help=f"how the camera corrects the light's colour (default {DEFAULT_METHOD}; "
                             "services/acch/constancy.py)")
    parser.add_argument("--no-figures", action="store_true", help="write eval.json only")
    parser.add_argument("--object", default=None, metavar="NAME|FOLDER",
                        help="the object on the turntable, which must be the checkpoint's (default: the one "
                             "the checkpoint records)")
    view_flags(parser, defaults="the checkpoint's own, found from its run's train.json or the recipes")
    parser.add_argument("--placement-radius-mm", type=float, default=None, metavar="MM",
                        help="the precise task: each episode's object anywhere this near its place, drawn from the "
                             "episode's seed (default: the arm's whole room around it, 40 mm for every built-in "
                             "object); --placement-offset-mm X,Y puts it at one place instead")
    camera_flags(parser)
    parser.add_argument("--record", type=Path, default=None, metavar="FILE.mcap",
                        help="record the first --record-rolls episodes step by step (MCAP, ROS 2 schemas)")
    parser.add_argument("--record-rolls", type=int, default=3, metavar="N",
                        help="episodes --record and --rerun show (default 3)")
    live_view.add_arguments(parser)


def _init(checkpoint_path: str, noise_deg: float, light, color_constancy: str, camera: dict, placement,
          view: dict, task_object, task: dict) -> None:
    from services.env.acch_servo import AcchServoEnv

    from .policy import GreedyPolicy

    _worker["policy"] = GreedyPolicy.load(Path(checkpoint_path))
    _worker["env"] = AcchServoEnv(object=task_object, joint_noise_deg=noise_deg, light=light,
                                  color_constancy=color_constancy,
                                  camera=camera, placement_offset_mm=placement, **view, **task)


def _episode(job: tuple[int, float, int]) -> dict:
    index, roll, seed = job
    return {"index": index, **episode_end(_worker["env"], _worker["policy"], roll, seed)}


def episode_end(env, policy, roll: float, seed: int) -> dict:
    """One greedy episode's end (``policy.rollout``) and, on the precise task, its cell's floor
    as the episode left it."""
    from .policy import rollout

    result = rollout(env, policy, roll, seed)
    if env.servo is not None:
        result["floor"] = floor_of(env, roll, seed)
    return result


def episode_seeds(seed: int, n: int) -> list[int]:
    """The noise seed of each of ``n`` evaluation episodes under ``--seed``."""
    return [int(np.random.SeedSequence([seed, i]).generate_state(1)[0]) for i in range(n)]


def evaluate(checkpoint_path: Path, rolls: list[float], workers: int, noise_deg: float, seed: int,
             progress=None, light=DEFAULT_LIGHT, color_constancy: str = DEFAULT_METHOD,
             camera: CameraSettings = IDEAL_CAMERA, placement=(0.0, 0.0), view: dict | None = None,
             task_object=None, task: dict | None = None) -> list[dict]:
    """Every roll's greedy episode, in ``workers`` processes; ``task``: the env's task settings
    (``task``, ``placement_radius_mm``; default the paper's)."""
    jobs = [(i, r, s) for i, (r, s) in enumerate(zip(rolls, episode_seeds(seed, len(rolls))))]
    results = []
    ctx = mp.get_context("spawn")   # GL contexts do not survive fork
    with ctx.Pool(workers, initializer=_init,
                  initargs=(str(checkpoint_path), noise_deg, tuple(light), color_constancy,
                            camera.model_dump(), tuple(placement), view or {}, task_object, task or {})) as pool:
        for result in pool.imap_unordered(_episode, jobs, chunksize=4):
            results.append(result)
            if progress:
                progress(len(results), len(jobs))
    return sorted(results, key=lambda r: r["index"])


TURNING_GROUPS = ((0.0, 45.0), (45.0, 90.0))


def by_turning(results: list[dict]) -> dict:
    """Mean error of the rolls grouped by how far the goal roll is from the start's roll 0
    (mod 180: 0-45 and 45-90 deg of turning), with each group's count."""
    turning = [r["turning_deg"] for r in results]   # in [0, 90]
    groups = {}
    for low, high in TURNING_GROUPS:
        errors = [r["error_deg"] for r, t in zip(results, turning) if low <= t < high or t == high == 90.0]
        groups[f"{low:g}-{high:g}"] = {"rolls": len(errors),
                                       "mean_error_deg": float(np.mean(errors)) if errors else None}
    return groups


def summarise(results: list[dict]) -> dict:
    errors = np.array([r["error_deg"] for r in results])
    return {
        "mean_error_deg": float(errors.mean()), "median_error_deg": float(np.median(errors)),
        "p95_error_deg": float(np.percentile(errors, 95)), "max_error_deg": float(errors.max()),
        "mean_error_360_deg": float(np.mean([r["error_360_deg"] for r in results])),
        "success_rate": float(np.mean([r["outcome"] == "goal" for r in results])),
        "reached_top_rate": float(np.mean([r["outcome"] in ("goal", "crash") for r in results])),
        "mean_steps": float(np.mean([r["steps"] for r in results])),
        "by_turning": by_turning(results),
        **pose_figures(results),
        **({"floor": floor_figures([r["floor"] for r in results])} if all("floor" in r for r in results) else {}),
    }


RAW_VIEW = {"smoothing_px": 0.0, "tone_correction": False}   # no smoothing, no tone correction


def checkpoint_view(policy, palette_digest: str, checkpoint_path: Path, given: dict | None = None) -> dict:
    """The --smoothing-px and --tone-correction the checkpoint's states were labelled with:
    those ``given`` (None for a flag not given), the rest found among the views it could have
    been trained with (its run's train.json, the recipes', none) by the digest it records
    (the scene's palette ``palette_digest`` with the view, ``env.view_digest``)."""
    from services.recipes import RECIPES
    from services.env.view import view_digest

    given = {k: v for k, v in (given or {}).items() if v is not None}
    recorded = policy.trained.palette
    candidates = []
    settings = checkpoint_path.parent / "train.json"
    try:
        trained = json.loads(settings.read_text()) if settings.is_file() else {}
        candidates.append({k: trained[k] for k in VIEW_FLAGS if k in trained})
    except (OSError, ValueError, TypeError):
        pass
    candidates += [recipe.view() for recipe in RECIPES.values()] + [RAW_VIEW]
    for candidate in candidates:
        view = {**RAW_VIEW, **candidate, **given}
        if recorded is None or view_digest(palette_digest, **view) == recorded:
            return view
    return {**RAW_VIEW, **given}   # check_palette says why it does not fit


def checkpoint_object(policy, checkpoint_path: Path, given=None):
    """The object to evaluate on: ``given`` (``--object``), which must be the one the checkpoint
    records, or by default the one it records (a built-in by its name, a user's by the folder its
    run's train.json names); UsageError in one sentence otherwise."""
    from services.world.builtin_objects import BUILT_IN, builtin

    recorded = policy.trained.object
    if given is not None:
        obj = checked_object(given)
        if recorded is not None and obj.digest != recorded["digest"]:
            raise UsageError(f"the checkpoint was trained on object {recorded['name'] or '(unnamed)'} "
                             f"({recorded['digest']}), not {obj.name} ({obj.digest}): its states are another "
                             f"object's views; evaluate it with --object {_where(recorded, checkpoint_path)}")
        if recorded is None and obj.digest != builtin("milk-pack").digest:
            raise UsageError(f"the checkpoint records no object, so it was trained on the milk pack, not "
                             f"{obj.name}; evaluate it without --object")
        return obj
    if recorded is None:
        return builtin("milk-pack")
    if recorded["name"] in BUILT_IN and builtin(recorded["name"]).digest == recorded["digest"]:
        return builtin(recorded["name"])
    folder = _where(recorded, checkpoint_path)
    if folder != "FOLDER":
        obj = checked_object(folder)
        if obj.digest == recorded["digest"]:
            return obj
    raise UsageError(f"the checkpoint was trained on object {recorded['name']} ({recorded['digest']}), which is "
                     f"no built-in one; give its folder with --object FOLDER")


def _where(recorded: dict, checkpoint_path: Path) -> str:
    """What to pass as --object for a recorded object: its built-in name, or the folder its run's
    train.json names (FOLDER when neither is known)."""
    from services.world.builtin_objects import BUILT_IN

    if recorded["name"] in BUILT_IN:
        return recorded["name"]
    try:
        trained = json.loads((checkpoint_path.parent / "train.json").read_text())
        return str(trained["object"]) if trained.get("object_digest") == recorded["digest"] else "FOLDER"
    except (OSError, ValueError, TypeError, KeyError):
        return "FOLDER"


def check_palette(policy, env) -> None:
    """Refuse a controller whose states were labelled with another palette (or other image
    smoothing and tone correction) than ``env``'s."""
    recorded = policy.trained.palette
    if recorded is not None and recorded != env.view_digest:
        raise UsageError(f"the checkpoint's states were labelled with palette {recorded}, this machine's "
                         f"scene labels with {env.view_digest} ({env.palette_path}, smoothing {env.smoothing_px:g} px, "
                         f"tone correction {'on' if env.tone_correction else 'off'}): the ACCHs would not match; "
                         "evaluate with the scene, palette, --smoothing-px and --tone-correction it was trained with")


def evaluate_checkpoint(checkpoint_path: Path, out: Path, rolls_spec: str = "0:360:1", workers: int = 2,
                        noise_deg: float = DEFAULT_JOINT_NOISE_DEG, seed: int = 0, figures: bool = True,
                        light=DEFAULT_LIGHT, color_constancy: str = DEFAULT_METHOD,
                        camera: CameraSettings = IDEAL_CAMERA, placement=(0.0, 0.0),
                        view: dict | None = None, task_object=None, placement_radius_mm: float | None = None,
                        listeners=(), record_rolls: int = 3) -> dict:
    """The whole evaluation (``acch-servo eval``, and the end of ``acch-servo train``): the greedy
    controller over the rolls, ``OUT/eval.json`` and the figures; returns the report. ``view``:
    the image smoothing and tone correction (None, or a None in it: the checkpoint's own,
    ``checkpoint_view``). ``task_object``: the object (``--object``; None: the checkpoint's own,
    ``checkpoint_object``). The task is the checkpoint's; in the precise one each episode's object
    stands at ``placement`` when given, else anywhere within ``placement_radius_mm`` (default the
    arm's whole room), drawn from the episode's seed. ``listeners`` (a recording, a live view)
    hear the first ``record_rolls`` episodes again, run the same way in this process."""
    rolls = parse_rolls(rolls_spec)
    light, placement = _check_settings(workers, noise_deg, light, placement, color_constancy)
    policy, task_object, view, palette = _controller(checkpoint_path, task_object, view, noise_deg)
    task = _task_of(policy, task_object, placement, placement_radius_mm)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"--out {out} cannot be created: {exc.strerror}") from None
    started = time.time()
    results = evaluate(checkpoint_path, rolls, workers, noise_deg, seed, _progress_bar(started), light,
                       color_constancy, camera, placement, view, task_object, task)
    report = {**summarise(results), "task": task["task"],
              "config": {"rolls": rolls_spec, "workers": workers, "noise_deg": noise_deg,
                         "seed": seed, "max_steps": DEFAULT_MAX_STEPS, "palette": palette,
                         "object": {"name": task_object.name, "digest": task_object.digest,
                                    "symmetry_deg": task_object.symmetry_deg, "source": task_object.source},
                         "light": list(light), "color_constancy": color_constancy,
                         "camera": camera.changed(), "placement_offset_mm": list(placement), **view, **task},
              "checkpoint": {"path": str(checkpoint_path), "version": policy.meta.get("version"),
                             "n_states": int(len(policy.q)), "settings": policy.meta.get("settings"),
                             "counters": policy.meta.get("counters"), "palette": policy.trained.palette,
                             "step_cost": policy.meta.get("step_cost")},
              "wall_time_s": time.time() - started,
              "per_roll": [{k: r[k] for k in ("object_roll_deg", "final_roll_deg", "error_deg", "error_360_deg",
                                              "outcome", "steps", "position_error_mm", "fine_steps",
                                              "placement_offset_mm") if k in r} for r in results]}
    (out / "eval.json").write_text(json.dumps(report, indent=1))
    report["figures"] = _figures(report, results, policy, task_object, out, figures)
    if listeners:
        _record(listeners, record_rolls, rolls, seed, (str(checkpoint_path), noise_deg, tuple(light), color_constancy,
                                                       camera.model_dump(), tuple(placement), view, task_object, task))
    return report


def _record(listeners, n: int, rolls: list[float], seed: int, settings: tuple) -> None:
    """The first ``n`` episodes again in this process (the same seeds: the same episodes), heard
    by ``listeners``."""
    from .policy import rollout
    _init(*settings)
    for index, (roll, episode_seed) in enumerate(list(zip(rolls, episode_seeds(seed, len(rolls))))[:n]):
        rollout(_worker["env"], _worker["policy"], roll, episode_seed, listeners=listeners, episode=index)
    _worker["env"].close()


def _task_of(policy, task_object, placement, radius_mm: float | None) -> dict:
    """The env's task settings for the checkpoint's task: the precise task's placements (one
    place given: it; else drawn within ``radius_mm``, one sentence when beyond the arm's room)."""
    task = policy.trained.task
    check_placement_radius(radius_mm, task_object, task)
    if task != "precise":
        return {"task": task}
    if tuple(placement) != (0.0, 0.0):
        if radius_mm:
            raise UsageError("give --placement-offset-mm (one place) or --placement-radius-mm (anywhere within), not both")
        from services.world.cell import placement_layout
        from services.world.physics import arm
        room = placement_layout(task_object, arm()).placement_radius_m * 1000.0
        if math.hypot(*placement) > room + 1e-9:
            raise UsageError(f"--placement-offset-mm {placement[0]:g},{placement[1]:g} lies "
                             f"{math.hypot(*placement):.1f} mm from {task_object.name}'s place, beyond the {room:g} mm "
                             f"the arm can aim within; give a place within {room:g} mm")
        radius_mm = 0.0
    return {"task": task, "placement_radius_mm": radius_mm}


def _check_settings(workers: int, noise_deg: float, light, placement, color_constancy: str):
    """The evaluation's own settings, each one sentence when wrong; (light, placement) parsed."""
    if workers < 1:
        raise UsageError(f"--workers must be >= 1, got {workers}")
    if not (math.isfinite(noise_deg) and noise_deg >= 0):
        raise UsageError(f"--noise-deg must be a number >= 0, got {noise_deg}")
    light = parse_light(light) if isinstance(light, str) else parse_light(",".join(map(str, light)))
    if color_constancy not in METHODS:
        raise UsageError(f"--color-constancy must be one of {', '.join(METHODS)}, got {color_constancy!r}")
    return light, check_placement(placement)


def _controller(checkpoint_path: Path, task_object, view: dict | None, noise_deg: float):
    """The checkpoint's greedy controller, the object and the view it was trained with (each
    refused in one sentence when it does not fit) and the scene's palette digest."""
    from services.env.acch_servo import AcchServoEnv
    from services.learner import CheckpointError

    from .policy import GreedyPolicy

    if task_object is not None:
        task_object = checked_object(task_object)    # a bad folder: one sentence, before anything else
    try:
        policy = GreedyPolicy.load(checkpoint_path)   # fail here, not in every worker
    except CheckpointError as exc:
        raise UsageError(str(exc)) from None
    try:
        ViewSettings(**{k: v for k, v in (view or {}).items() if v is not None})   # the flags given: as train checks them
    except ValidationError as exc:
        raise from_validation(exc) from None
    task_object = checkpoint_object(policy, checkpoint_path, task_object)
    env = AcchServoEnv(object=task_object, joint_noise_deg=noise_deg, task=policy.trained.task)
    try:
        view = checkpoint_view(policy, env.palette.digest, checkpoint_path, view)
        env.set_view(**view)
        check_palette(policy, env)
        return policy, task_object, view, env.palette.digest
    finally:
        env.close()


def _progress_bar(started: float):
    tty = sys.stderr.isatty()

    def progress(done: int, total: int) -> None:
        if tty or done == total or done % max(1, total // 10) == 0:
            width = 30
            bar = "#" * (width * done // total)
            rate = done / max(time.time() - started, 1e-9)
            print(f"\reval [{bar:<{width}}] {done}/{total} rolls, {rate:.1f}/s",
                  end=("\n" if done == total else "") if tty else "\n", file=sys.stderr, flush=True)
    return progress


def _figures(report: dict, results: list[dict], policy, task_object, out: Path, figures: bool) -> list[Path]:
    """The headline figures for TensorBoard, and (``figures``) the paper's two plots."""
    events = EventLog(out)
    events.scalars(0, {f"eval/{name}": report[name] for name in (
        "mean_error_deg", "median_error_deg", "p95_error_deg", "max_error_deg", "success_rate", "reached_top_rate",
        "mean_position_mm", "p95_position_mm", "max_position_mm") if name in report})
    written = []
    if figures:
        from . import plots
        written = [plots.roll_errors(results, report["mean_error_deg"], out / "roll_errors.png"),
                   plots.q_values_action3(policy, out / "q_values_action3.png", task_object=task_object)]
        if report["task"] == "precise":
            written.append(plots.grasp_errors(results, out / "grasp_errors.png"))
        for figure in written:
            events.image(f"eval/{figure.stem}", figure)
    events.close()
    return written


def summary_line(report: dict, out: Path) -> str:
    """The paper-style result in one line, and which quality targets it meets (targets.py)."""
    from .targets import verdict

    config = report["config"]
    cell = describe(CameraSettings(**config.get("camera", {})), config.get("placement_offset_mm", (0.0, 0.0)))
    return (f"eval: {len(report['per_roll'])} rolls{'' if cell == 'ideal' else ' (' + cell + ')'}, mean grasp error {report['mean_error_deg']:.2f} deg "
            f"(median {report['median_error_deg']:.2f}, p95 {report['p95_error_deg']:.2f}, "
            f"max {report['max_error_deg']:.2f}), mean error mod 360 {report['mean_error_360_deg']:.2f} deg, "
            f"success {report['success_rate']:.0%}, reached the top {report['reached_top_rate']:.0%}, "
            f"mean steps {report['mean_steps']:.1f}; by turning from the start "
            + ", ".join(f"{k} deg {v['mean_error_deg']:.2f}" for k, v in report["by_turning"].items()
                        if v["mean_error_deg"] is not None)
            + pose_line(report) + f"; {verdict(report)}; wrote {out / 'eval.json'}"
            + (f" and {', '.join(str(f.name) for f in report['figures'])}" if report["figures"] else ""))


def run(args: argparse.Namespace) -> int:
    camera, placement = camera_from_args(args)
    view = {name: getattr(args, name) for name in VIEW_FLAGS}
    if args.record_rolls < 1:
        raise UsageError(f"--record-rolls must be >= 1, got {args.record_rolls}")
    listeners = [x for x in (Recorder(args.record) if args.record is not None else None,
                             live_view.from_args(args, "eval")) if x is not None]
    try:
        report = evaluate_checkpoint(args.checkpoint, args.out, args.rolls, args.workers, args.noise_deg, args.seed,
                                     not args.no_figures, args.light, args.color_constancy, camera, placement, view,
                                     args.object, args.placement_radius_mm, listeners, args.record_rolls)
    finally:
        for listener in listeners:
            listener.close()
    print(summary_line(report, args.out))
    return 0
