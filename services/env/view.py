"""How an image becomes labels: the same in training and in evaluation, so a checkpoint names it.

``smoothing_px`` blurs each image (a Gaussian of that sigma) before its colours are labelled,
and ``tone_correction`` reads the camera's tone curve from each episode's first images and
undoes it. Both change the labels, so the view's digest (``view_digest``) is the palette's
with them, and ``acch-servo eval`` refuses a checkpoint labelled under another view.
"""

from __future__ import annotations

import argparse
import hashlib

from pydantic import BaseModel, ConfigDict, Field

from services.config import add_field_flag

VIEW_FLAGS = ("smoothing_px", "tone_correction")


class ViewSettings(BaseModel):
    """The view's two settings, as flags on ``train``, ``actor`` and ``eval``."""
    model_config = ConfigDict(extra="forbid")
    smoothing_px: float = Field(0.0, ge=0, le=5, allow_inf_nan=False,
                                description="Gaussian blur (sigma, px) of each image before its colours are "
                                "labelled: sensor noise and JPEG flip far fewer labels (0: none)")
    tone_correction: bool = Field(False, description="read the camera's tone curve (gamma) from each episode's "
                                  "first image and undo it before labelling")


def view_digest(palette_digest: str, smoothing_px: float = 0.0, tone_correction: bool = False) -> str:
    """The palette's digest with the view's settings (``AcchServoEnv.view_digest``): the
    palette's own when neither is on."""
    if not smoothing_px and not tone_correction:
        return palette_digest
    text = f"{palette_digest}:smoothing {float(smoothing_px):g}:tone {int(bool(tone_correction))}"
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def add_view_arguments(parser: argparse.ArgumentParser, defaults: str | None = None) -> None:
    """--smoothing-px and --tone-correction; with ``defaults`` (what the command takes when they
    are not given, in words) their parsed default is None."""
    for name in VIEW_FLAGS:
        if defaults is None:
            add_field_flag(parser, ViewSettings, name)
        else:
            add_field_flag(parser, ViewSettings, name, default=None,
                           help=f"{ViewSettings.model_fields[name].description} (default: {defaults})")
