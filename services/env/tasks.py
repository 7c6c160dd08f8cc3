"""Which task an env sets: the paper's (``AcchServo-v0``: the object at its place, the roll judged
at the top) or the precise one (``AcchServoPrecise-v0``: the object anywhere within the arm's room
around its place, the grasp pose to a fraction of a roll step; ``precise.py``), and the flags that
choose it on ``train``, ``actor`` and ``eval``."""

from __future__ import annotations

import argparse
import math
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from services.config import add_field_flag

TASKS = ("paper", "precise")
TASK_FLAGS = ("task", "placement_radius_mm")


class TaskSettings(BaseModel):
    model_config = ConfigDict(extra="forbid")
    task: Literal["paper", "precise"] = Field("paper", description="paper: the object at its place, the roll judged "
                                              "at the top (the paper's task); precise: the object anywhere near its "
                                              "place, the grasp pose to a fraction of a roll step, centred")
    placement_radius_mm: float | None = Field(None, ge=0, le=100, allow_inf_nan=False,
                                              description="the precise task: the object stands anywhere this near "
                                              "its place, drawn anew each episode (default: the arm's whole room "
                                              "around it, 40 mm for every built-in object; 0: at its place)")

    @field_validator("placement_radius_mm")
    @classmethod
    def _finite(cls, value):
        if value is not None and not math.isfinite(value):
            raise ValueError("must be a number of mm")
        return value


def add_task_arguments(parser: argparse.ArgumentParser, defaults: str | None = None) -> None:
    """--task and --placement-radius-mm; with ``defaults`` (what the command takes when --task is
    not given, in words) the parsed default of --task is None."""
    if defaults is None:
        add_field_flag(parser, TaskSettings, "task")
    else:
        add_field_flag(parser, TaskSettings, "task", default=None,
                       help=f"{TaskSettings.model_fields['task'].description} (default: {defaults})")
    add_field_flag(parser, TaskSettings, "placement_radius_mm", metavar="MM")


def check_placement_radius(radius_mm: float | None, task_object, task: str) -> None:
    """``--placement-radius-mm`` against the arm's room around the object (one sentence)."""
    from services.errors import UsageError
    from services.world.cell import placement_layout
    from services.world.physics import arm

    if radius_mm is None:
        return
    if task != "precise":
        if radius_mm:
            raise UsageError(f"--placement-radius-mm {radius_mm:g} is for --task precise (in the paper's task the "
                             f"object stands at its place; --placement-offset-mm moves it)")
        return
    room = placement_layout(task_object, arm()).placement_radius_m * 1000.0
    if radius_mm > room + 1e-9:
        raise UsageError(f"--placement-radius-mm {radius_mm:g} is beyond the {room:g} mm the arm can aim within "
                         f"around {task_object.name}'s place; give at most {room:g}")
