"""``acch-servo train``'s flags: the budget, the training light and camera, the view, the run."""

from __future__ import annotations

import argparse
from pathlib import Path

from services.config import add_field_flag
from services.env.tasks import add_task_arguments
from services.env.view import add_view_arguments as view_flags
from services.learner.core import LearnerSettings
from services.recipes import RECIPES
from services.session import DEFAULT_ROUTER
from services.world.builtin_objects import BUILT_IN
from services.world.camera import add_arguments as camera_flags
from services.world.catalog import DEFAULT_OBJECT


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--actors", type=int, default=2, help="simulation actor processes (default 2)")
    parser.add_argument("--object", default=DEFAULT_OBJECT, metavar="NAME|FOLDER",
                        help=f"the object on the turntable: a built-in one ({', '.join(BUILT_IN)}) or a folder "
                             f"holding object.json (README: bring your own object; default {DEFAULT_OBJECT})")
    add_field_flag(parser, LearnerSettings, "algo")
    add_task_arguments(parser, defaults="the algo's recipe: " + ", ".join(f"{r.task} for {a}" for a, r in RECIPES.items()))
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
                             "cell's levels, services/world/camera.py), or off: the ideal camera (default: "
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
    parser.add_argument("--no-check-object", action="store_true",
                        help="with --object: skip acch-servo check-object's measurements before training (about 15 s)")
    parser.add_argument("--no-eval", action="store_true",
                        help="skip the evaluation over the 360 object rolls at the end (about 20 s)")
    parser.add_argument("--eval-rolls", default="0:360:1", metavar="START:STOP:STEP",
                        help="the object rolls of that evaluation, degrees, STOP excluded (default 0:360:1)")
    parser.add_argument("--open", action="store_true",
                        help="no secrets: a router that admits anyone and messages nobody signs (for "
                             "debugging; by default the run's keys and logins are made in RUN/secrets)")
