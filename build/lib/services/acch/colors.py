"""Illumination-robust colour space for the k-means palette.

``normalize_colors`` maps 8-bit RGB to three float32 channels:

* ``r = (R + 1) / (R + G + B + 3)`` and ``g = (G + 1) / (R + G + B + 3)``: chromaticity,
  which does not change when the light gets brighter or dimmer (a scaled pixel keeps its
  ratios). The +1 keeps black defined (it maps to grey chromaticity, 1/3, 1/3) and damps
  the chromaticity noise of very dark pixels, whose 8-bit ratios are coarse.
* ``v = INTENSITY_WEIGHT * log1p(I / I0) / log1p(1 / I0)`` with ``I = (R + G + B) / 765``:
  a *damped* intensity. Chromaticity alone cannot tell black, grey and white apart, so
  intensity stays, but compressed: a brightness change by a factor s moves ``v`` by about
  ``INTENSITY_WEIGHT * log(s) / log1p(1 / I0)`` for bright pixels (0.025 for s = 0.6),
  a fraction of the distance between typical palette colours.

Measured (``tests/test_acch.py::test_brightness_scaling_keeps_labels``): scaling an image's
brightness by 0.6 changes the label of well under 5% of its pixels.
"""

from __future__ import annotations

import numpy as np

INTENSITY_WEIGHT = 0.15
INTENSITY_KNEE = 0.05  # I0: below this the damping is roughly linear


def normalize_colors(rgb_uint8: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 RGB -> (H, W, 3) float32 (chromaticity r, g; damped intensity)."""
    if not isinstance(rgb_uint8, np.ndarray):
        raise TypeError(f"expected an RGB image as a numpy array, got {type(rgb_uint8).__name__}")
    if rgb_uint8.dtype != np.uint8:
        raise TypeError(f"expected a uint8 RGB image, got dtype {rgb_uint8.dtype}")
    if rgb_uint8.ndim != 3 or rgb_uint8.shape[-1] != 3:
        raise ValueError(f"expected an RGB image of shape (H, W, 3), got {rgb_uint8.shape}")
    rgb = rgb_uint8.astype(np.float32)
    total = rgb.sum(axis=-1)
    out = np.empty(rgb.shape, dtype=np.float32)
    denom = total + 3.0
    out[..., 0] = (rgb[..., 0] + 1.0) / denom
    out[..., 1] = (rgb[..., 1] + 1.0) / denom
    intensity = total / 765.0
    out[..., 2] = INTENSITY_WEIGHT * np.log1p(intensity / INTENSITY_KNEE) / np.log1p(1.0 / INTENSITY_KNEE)
    return out
