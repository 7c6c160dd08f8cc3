"""The actor's settings (``ActorConfig``) and the flags that fill them."""

from __future__ import annotations

import argparse
from pathlib import Path
import uuid
from typing import Literal

from pydantic import ConfigDict, Field, ValidationError, field_validator, model_validator

from protocol import keys
from services.config import add_field_flag, picked
from services.errors import from_validation
from services.recipes import DEFAULT_ALGO, EPSILON_EPISODES_BY_ALGO, RECIPES, unless_off
from services.session import add_session_arguments

from services.env.tasks import TaskSettings, check_placement_radius
from services.env.view import ViewSettings
from services.world.builtin_objects import BUILT_IN
from services.world.camera import IDEAL as IDEAL_CAMERA
from services.world.camera import CameraRandomizer, CameraSettings
from services.world.camera import add_arguments as camera_flags
from services.world.camera import from_args as camera_from_args
from services.world.catalog import DEFAULT_OBJECT
from services.world.light import LightRandomizer
from services.world.physics import checked_object
from services.task import DEFAULT_JOINT_NOISE_DEG, DEFAULT_STEP_COST

# Exploration by learning rule (services/recipes.py): the one-step rules need more of it than
# the planning ones. train passes it to every actor; an actor alone takes the default rule's.

FLAGS = ("object", "task", "placement_radius_mm", "episodes", "steps", "light_randomize", "camera_randomize",
         "smoothing_px", "tone_correction", "seed", "epsilon_start", "epsilon_end", "epsilon_episodes", "batch_size",
         "outbox_mb", "outbox_dir", "joint_noise_deg", "step_cost")


class ActorConfig(ViewSettings, TaskSettings):
    """An actor's settings; the view's (``smoothing_px``, ``tone_correction``) from ``ViewSettings``,
    the task's from ``TaskSettings`` (the default recipe's task unless told)."""
    model_config = ConfigDict(extra="forbid")
    task: Literal["paper", "precise"] = Field(RECIPES[DEFAULT_ALGO].task,
                                              description=TaskSettings.model_fields["task"].description)
    actor_index: int | None = Field(0, ge=0)   # None: auto (see shard.py)
    n_actors: int = Field(1, ge=1)
    actor_id: str = "0"
    object: str = Field(DEFAULT_OBJECT, description="the object on the turntable: a built-in one "
                        f"({', '.join(BUILT_IN)}) or a folder holding object.json (README: bring your own object)")
    episodes: int | None = Field(None, ge=1, description="stop after this many episodes (default: run until stopped)")
    steps: int | None = Field(None, ge=1, le=10**12, description="stop after this many env steps, within an "
                              "episode if need be (default: no limit)")
    seed: int = Field(0, ge=0, lt=2**63, description="seed of the episodes and the exploration")
    epsilon_start: float = Field(1.0, ge=0, le=1, description="exploration at the first episode")
    epsilon_end: float = Field(0.05, ge=0, le=1, description="exploration after --epsilon-episodes")
    epsilon_episodes: int = Field(EPSILON_EPISODES_BY_ALGO[DEFAULT_ALGO], ge=1,
                                  description="episodes over which epsilon falls linearly")
    batch_size: int = Field(64, ge=1, le=4096, description="transitions per message (flushed within 50 ms anyway)")
    outbox_mb: float = Field(256.0, gt=0, le=65536, description="MB of sent transitions kept until a learner "
                             "checkpoint holds them (full: the actor pauses; outbox.py)")
    outbox_dir: str | None = Field(None, description="keep the outbox on disk in DIR/<actor id>: an actor "
                                   "restarted with the same id takes over what its predecessor had not yet got "
                                   "into a learner checkpoint (default: in memory only)")
    joint_noise_deg: float = Field(DEFAULT_JOINT_NOISE_DEG, ge=0, le=10, allow_inf_nan=False,
                                   description="joint noise sigma, deg")
    step_cost: float = Field(DEFAULT_STEP_COST, ge=0, le=1, description="the task's cost per step, "
                             "subtracted from every reward (0: the paper's rewards)")
    light_randomize: str | None = Field(None, description="a random light each episode: each channel's "
                                        "multiplier in LOW..HIGH, at most RATIO between two "
                                        "channels, LOW:HIGH:RATIO (e.g. 0.35:1.6:1.8), or off (default: the scene's light)")
    camera_randomize: str | None = Field(None, description="a random camera and placement each episode: "
                                         "real (sensor noise, blur, JPEG, tone, white balance, vignetting, "
                                         "mount and placement up to a real cell's levels, camera.py), or off "
                                         "(default: the ideal camera)")
    camera: CameraSettings = Field(IDEAL_CAMERA, description="the camera's image effects and mount (camera.py)")
    placement_offset_mm: tuple[float, float] = Field((0.0, 0.0), description="the pack off its nominal place, mm")
    snapshot_timeout_s: float = Field(5.0, gt=0)

    @model_validator(mode="after")
    def _check(self) -> "ActorConfig":
        if self.actor_index is not None and self.actor_index >= self.n_actors:
            raise ValueError(f"actor index {self.actor_index} must be below the actor count {self.n_actors}")
        keys.check_chunk("actor id", self.actor_id)
        return self

    @field_validator("object")
    @classmethod
    def _object(cls, value: str) -> str:
        checked_object(value)      # ObjectError: one sentence, before anything starts
        return value

    @model_validator(mode="after")
    def _room(self) -> "ActorConfig":
        check_placement_radius(self.placement_radius_mm, checked_object(self.object), self.task)
        return self

    @field_validator("light_randomize", "camera_randomize")
    @classmethod
    def _randomizer(cls, value: str | None, info) -> str | None:
        value = unless_off(value)
        if value is not None:
            {"light_randomize": LightRandomizer, "camera_randomize": CameraRandomizer}[info.field_name].parse(value)
        return value

    def epsilon(self, episode: int) -> float:
        frac = min(1.0, episode / self.epsilon_episodes)
        return self.epsilon_start + (self.epsilon_end - self.epsilon_start) * frac


def _actor_index(text: str) -> int | None:
    if text == "auto":
        return None
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer or 'auto', got {text!r}") from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--actor-index", type=_actor_index, default=0, metavar="K|auto",
                        help="k of --actors N: takes rolls r with r mod N == k; 'auto': k and N "
                             "from the run's live actors (for compose replicas)")
    add_field_flag(parser, ActorConfig, "n_actors", "--actors", help="N, the number of actors")
    parser.add_argument("--actor-id", default=None,
                        help="id in keys and counters (default: the index; with auto, a random one)")
    for name in FLAGS:
        flag = {"joint_noise_deg": "--noise-deg"}.get(name)
        add_field_flag(parser, ActorConfig, name, flag)
    camera_flags(parser)
    parser.add_argument("--record", type=Path, default=None, metavar="FILE.mcap",
                        help="record the first --record-episodes episodes step by step (MCAP, ROS 2 schemas)")
    parser.add_argument("--record-episodes", type=int, default=3, metavar="N", help="episodes --record keeps (default 3)")
    add_session_arguments(parser)


def config_from_args(args: argparse.Namespace) -> ActorConfig:
    fields = picked(args, ("actor_index", "n_actors", *FLAGS))
    if args.actor_id is not None:
        fields["actor_id"] = args.actor_id
    else:
        fields["actor_id"] = str(args.actor_index) if args.actor_index is not None else f"a{uuid.uuid4().hex[:8]}"
    fields["camera"], fields["placement_offset_mm"] = camera_from_args(args)
    try:
        return ActorConfig(**fields)
    except ValidationError as exc:
        raise from_validation(exc, {"joint_noise_deg": "--noise-deg", "n_actors": "--actors"}) from None
