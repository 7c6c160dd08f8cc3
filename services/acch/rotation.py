"""How far one view is turned against another, read from their ACCHs.

An in-plane rotation of the image by delta moves every offset angle by delta, so in each
colour pair's angular histogram h_p(phi) (phi folded into [0, 180)) it is a circular shift.
The k-th circular harmonic ``c_p = sum_b h_p[b] exp(i k 2 pi (b + 1/2) / n)`` of a shifted
histogram is turned by ``2 k delta``; pooled over the cross-colour pairs (weighted by their
own strength, ``sum_p c_p(a) conj(c_p(b))``), the phase gives delta to a fraction of a bin
though every single bin is 180/n deg wide. k = 1 is unambiguous over (-90, 90]; with 20 bins
or more, k = 2 (ambiguous modulo 90 deg, about twice as precise) refines it.

Measured on this scene at elevation 90, 36 bins, radius 12, with joint noise: the estimate is
within 0.15 deg (median) of the true rotation up to 5 deg, and within 0.5 deg up to 20 deg;
with the state's 10 bins it reads about 3.8 deg for 5 deg (k = 1 only, coarser binning).
"""

from __future__ import annotations

import functools
import math

import numpy as np

from .histogram import cross_color_part


@functools.lru_cache(maxsize=16)
def _phasors(n_angle_bins: int, k: int) -> np.ndarray:
    return np.exp(1j * 2.0 * np.pi * k * (np.arange(n_angle_bins) + 0.5) / n_angle_bins)


def part_harmonics(part: np.ndarray, n_angle_bins: int, k: int = 1) -> np.ndarray:
    """The k-th angular harmonic of every pair of a cross-colour part (``cross_color_part``)."""
    part = np.asarray(part).reshape(*np.shape(part)[:-1], -1, n_angle_bins).astype(np.float64)
    return part @ _phasors(n_angle_bins, k)


def harmonics(hist: np.ndarray, n_colors: int, n_angle_bins: int, k: int = 1) -> np.ndarray:
    """The k-th angular harmonic of every cross-colour pair of an ACCH (complex, one per pair)."""
    return part_harmonics(cross_color_part(hist, n_colors, n_angle_bins), n_angle_bins, k)


def rotation_deg(a: np.ndarray, b: np.ndarray, n_colors: int, n_angle_bins: int, period: float = 180.0) -> float:
    """The rotation of view ``a`` against view ``b`` in degrees, in (-period/2, period/2].

    Only relative: 0 for a view and itself; the sign follows the image's angle convention. With
    a ``period`` dividing 180 (a view that repeats every ``period`` deg: a square top, a hexagonal
    lid), the rotation modulo it, read from the harmonic m = 180/period, which such a view
    carries (the first harmonics of a square top are mostly noise: a read of them can land a
    quarter turn off); refined from the harmonic 2m when there are at least 20m bins."""
    m = _harmonic(period)
    part_a = cross_color_part(a, n_colors, n_angle_bins)
    part_b = cross_color_part(b, n_colors, n_angle_bins)

    def phase_deg(k: int) -> float:
        return math.degrees(np.angle(np.vdot(part_harmonics(part_b, n_angle_bins, k),
                                             part_harmonics(part_a, n_angle_bins, k))))

    coarse = phase_deg(m) / (2.0 * m)
    if n_angle_bins < 20 * m:
        return float(coarse)
    half = 90.0 / m                     # the fine read is ambiguous modulo half the period
    fine = phase_deg(2 * m) / (4.0 * m)
    best = min((fine + half * j for j in (-2, -1, 0, 1, 2)), key=lambda f: abs(f - coarse))
    return float((best + period / 2.0) % period - period / 2.0)


def turn_bins(hist: np.ndarray, turn_deg: float, n_angle_bins: int) -> np.ndarray:
    """An ACCH as the view turned by ``turn_deg`` (a whole number of angle bins) would give it:
    every pair's angular histogram shifted circularly (``rotation_deg`` reads the turn back)."""
    width = 180.0 / n_angle_bins
    shift = int(round(turn_deg / width))
    if abs(shift * width - turn_deg) > 1e-6:
        raise ValueError(f"a turn of {turn_deg:g} deg is no whole number of {width:g}-deg angle bins")
    hist = np.asarray(hist)
    return np.roll(hist.reshape(-1, n_angle_bins), shift, axis=1).reshape(hist.shape)


def _harmonic(period: float) -> int:
    m = int(round(180.0 / period))
    if m < 1 or abs(m * period - 180.0) > 1e-6:
        raise ValueError(f"a rotation period must divide 180 deg, got {period:g}")
    return m


def coherence(a: np.ndarray, b: np.ndarray, n_colors: int, n_angle_bins: int, period: float = 180.0) -> float:
    """How alike two views are up to an in-plane rotation, in [0, 1]: the magnitude of the
    pooled first harmonics' correlation (``rotation_deg`` reads its phase), normalised. 1 for
    a view and any turn of it; measured at elevation 90: 0.99 noise-free, median 0.97 through a
    real camera's noise, JPEG and tone (``CameraRandomizer``), 0.01-0.15 against the views from
    elevation 30-60 (another face, not this one turned into line). With a ``period`` dividing
    180 (an object whose grasp repeats every ``period`` deg), of the harmonic m = 180/period,
    which turns ``period`` into a whole turn: a square top's outline counts after a quarter turn
    as the same view."""
    m = _harmonic(period)
    h_a = part_harmonics(cross_color_part(a, n_colors, n_angle_bins), n_angle_bins, m)
    h_b = part_harmonics(cross_color_part(b, n_colors, n_angle_bins), n_angle_bins, m)
    norm = float(np.linalg.norm(h_a) * np.linalg.norm(h_b))
    return float(abs(np.vdot(h_b, h_a)) / norm) if norm > 0 else 0.0
