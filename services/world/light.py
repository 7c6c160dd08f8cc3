"""The scene's light: three multipliers of its colour (R, G, B), and a random one per training
episode (``--light-randomize``). MuJoCo's lighting is ``texture * min(1, ambient + diffuse *
cos)`` per channel, so a multiplier is a cast (unequal channels) or a brightness (equal ones)."""

from __future__ import annotations

import math

import numpy as np

from services.errors import UsageError

DEFAULT_LIGHT = (1.0, 1.0, 1.0)
LIGHT_RANGE = (0.05, 4.0)   # each multiplier of the light's colour


def check_light(light) -> tuple[float, float, float]:
    """Three multipliers of the scene light's red, green and blue (ValueError otherwise)."""
    try:
        values = tuple(float(v) for v in light)
    except (TypeError, ValueError):
        raise ValueError(f"the light must be three numbers R,G,B, got {light!r}") from None
    low, high = LIGHT_RANGE
    if len(values) != 3 or not all(math.isfinite(v) and low <= v <= high for v in values):
        raise ValueError(f"the light must be three multipliers R,G,B, each in {low:g}..{high:g}, got {light!r}")
    return values


def parse_light(text: str) -> tuple[float, float, float]:
    """``--light R,G,B`` (e.g. 1.1,0.85,0.6 for a warm, tungsten-like cast); UsageError otherwise."""
    try:
        return check_light(str(text).split(","))
    except ValueError:
        low, high = LIGHT_RANGE
        raise UsageError(f"--light {text!r} must be three multipliers R,G,B of the scene light, each in "
                         f"{low:g}..{high:g}, e.g. --light 1.1,0.85,0.6") from None


class LightRandomizer:
    """A random light per training episode (``--light-randomize LOW:HIGH:RATIO``): each channel's
    multiplier in LOW..HIGH, the largest at most RATIO times the smallest (e.g. 0.35:1.6:1.8,
    the range a controller is held to)."""

    def __init__(self, low: float, high: float, ratio: float):
        lo, hi = LIGHT_RANGE
        if not (all(math.isfinite(v) for v in (low, high, ratio)) and lo <= low <= high <= hi and ratio >= 1):
            raise ValueError(f"the light range needs {lo:g} <= LOW <= HIGH <= {hi:g} and RATIO >= 1, "
                             f"got {low:g}:{high:g}:{ratio:g}")
        self.low, self.high, self.ratio = float(low), float(high), float(ratio)

    @classmethod
    def parse(cls, text: str) -> "LightRandomizer":
        """LOW:HIGH:RATIO; ValueError otherwise."""
        try:
            low, high, ratio = (float(v) for v in str(text).split(":"))
        except ValueError:
            raise ValueError(f"the light range must be LOW:HIGH:RATIO, e.g. 0.35:1.6:1.8, got {text!r}") from None
        return cls(low, high, ratio)

    def sample(self, rng) -> tuple[float, float, float]:
        """A brightness log-uniform in LOW..HIGH, each channel spread around it by at most half
        of log RATIO either way, then kept inside LOW..HIGH (which only narrows the spread)."""
        low, high, spread = math.log(self.low), math.log(self.high), math.log(self.ratio) / 2
        base = rng.uniform(low, high)
        light = np.clip(np.exp(base + rng.uniform(-spread, spread, 3)), self.low, self.high)
        return tuple(float(v) for v in light)
