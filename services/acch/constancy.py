"""Colour constancy: the light's colour estimated against the palette, and divided out.

The scene's light multiplies every pixel's channels (a diagonal, von Kries model: MuJoCo's
lighting is ``texture * min(1, ambient + diffuse * cos)`` per channel). ``normalize_colors``
already removes brightness from the chromaticity, but not the light's colour: a warm cast
moves every pixel's chromaticity, the palette labels change and every view matches the wrong
state.

``PaletteConstancy.estimate`` finds three channel gains ``g`` for an image so that the
corrected pixels ``g * rgb`` sit as close to the palette's colours as possible: it minimises
the mean soft squared distance (a Gaussian mixture's -2 sigma^2 log-likelihood, capped), in the
``normalize_colors`` space, from about 1,250 pixels of the camera's disk to the palette centres,
read from a 128^3 table built once. The palette was fitted on renders under the default light,
so a cast is the gain that makes the colours look like the training colours again. Search:
red/green and blue/green log ratios over +-0.6 (ratios up to 1.8) at four brightness levels,
then brightness over 0.33..1.6x, again finer, then local refinement, in compiled code over the
sample's distinct colours (``_search``: the same candidates in the same order as ever, a poor
one left as soon as its partial sum shows it cannot win). The first image of an episode gets
the full search (1-5 ms); later ones refine its gains (about 0.3 ms).

MuJoCo clamps each channel's light term at 1, and the scene's upward faces already sit at
0.955 under the default light, so a channel brightened past 1/0.955 grows on the shaded faces
only: one image holds two casts. A second model lets each pixel take the better of the gains
and the gains no lower than 0.955 (``floor``); it is used when some gains lie below the floor
and others not, and it fits at least twice as well.

The light is taken to stay through an episode: its first image decides (the full search) and
later images follow that correction, or go uncorrected when the first needed none. No
correction when the best gains do not fit clearly better than none (``MIN_GAIN``: under the
default light the best fit is 0.74-1.0 of the identity's, under 0.8x light 0.2-0.59, under casts
0.01-0.03). So the default light's labels, and everything trained under it, are exactly what
they were.

The alternative measured against it (``bench/illumination.py``): per-image grey-world, gains
that give the image's pixels the palette's mean colour.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import cv2
import numba
import numpy as np

from .colors import INTENSITY_KNEE, INTENSITY_WEIGHT

METHODS = ("palette", "grey-world", "none")
IDENTITY = np.array([1.0, 1.0, 1.0, 0.0])   # gains R, G, B and floor: no correction
DEFAULT_METHOD = "palette"
STRIDE = 5            # every 5th pixel of the disk each way: about 1,250 pixels
ERROR_CAP = 0.01      # a pixel's squared distance counts at most this much
MIN_GAIN = 0.6        # correct only when the fit error falls below 0.6x the identity's (120 noisy
                      # views: default light 0.74-1.00, 0.8x light 0.20-0.59, casts 0.01-0.03)
MIN_TONE_GAIN = 0.85  # ... and a tone curve below 0.85x the linear one's (first views, 30 rolls: as
                      # rendered, noisy, JPEG, casts, 0.35x light 0.94-1.00; gamma 0.7-1.4 and all
                      # effects at half 0.09-0.77; at 0.6 a gamma of 1.4 went unread at 1 roll in 8)
TONE_TIE = 1.15      # ... and settled only when no curve bending the other way fits within 1.15x
TONE_NEAR = 1.05     # ... and of the curves within 1.05x of the best fit, the gentlest is taken
CLAMPED_GAIN = 0.5    # ... and the clamped-surface model only below 0.5x the plain model's
CHROMA_RANGE = 0.6    # log ratio: up to 1.82x between channels
BRIGHTNESS_RANGE = (-0.5, 1.1)   # log gain: 1/1.6 .. 1/0.33


FINE_STEPS = np.array([0.02, 0.007])   # the local refinement's two step sizes (log gain)
LINEAR = np.arange(256, dtype=np.float64)   # what each 8-bit level stands for without a tone curve
TONE_CANDIDATES = tuple(float(round(v, 3)) for v in np.exp(np.linspace(np.log(0.6), np.log(1.6), 11))) + (1.0,)
SIGMA = 0.01         # the soft nearest-centre distance's width (a smoother surface to search)
TABLE_BITS = 7       # the error table's resolution per channel (128 levels: 2 in 8-bit steps)


@numba.njit(cache=True, nogil=True)
def _error_table(centres, cap, bits):  # pragma: no cover - jitted
    """Squared distance (capped) from every colour of a 2^bits-per-channel RGB grid, in the
    ``normalize_colors`` space, to its nearest palette centre."""
    levels = 1 << bits
    step = 256.0 / levels
    knee = np.log1p(1.0 / INTENSITY_KNEE)
    table = np.empty(levels * levels * levels, np.float32)
    for r in range(levels):
        red = (r + 0.5) * step - 0.5
        for g in range(levels):
            green = (g + 0.5) * step - 0.5
            for b in range(levels):
                blue = (b + 0.5) * step - 0.5
                s = red + green + blue
                f0 = (red + 1.0) / (s + 3.0)
                f1 = (green + 1.0) / (s + 3.0)
                f2 = INTENSITY_WEIGHT * np.log1p(s / 765.0 / INTENSITY_KNEE) / knee
                like = np.exp(-cap / (2.0 * SIGMA * SIGMA))
                for c in range(centres.shape[0]):
                    d = (f0 - centres[c, 0]) ** 2 + (f1 - centres[c, 1]) ** 2 + (f2 - centres[c, 2]) ** 2
                    like += np.exp(-d / (2.0 * SIGMA * SIGMA))
                table[(r * levels + g) * levels + b] = max(0.0, -2.0 * SIGMA * SIGMA * np.log(like))
    return table


# -- the fit, in compiled code ----------------------------------------------------------------
# A sample is its distinct colours with how often each occurs, so a view of large flat faces is a
# few hundred colours, not 1,250 pixels; each colour is held as, per channel, the index of its
# level among the sample's distinct levels of that channel. A correction's error-table index of a
# colour is, per channel, a function of that level alone: ``min(255, int(value * g + 0.5)) >>
# shift`` (``value``: what the level stands for, the level itself or the level through a tone
# curve). So each candidate correction builds one small lookup per channel (as many entries as
# the sample has levels) and every colour costs three lookups and one read of the error table.
# The search evaluates the same candidates in the same order as it always has, and leaves a
# candidate's sum as soon as its partial mean exceeds the best so far (``bound``): the sum only
# grows, so such a candidate could never have won.
CHUNK = 16           # colours summed between two looks at the bound
ROUGH_COLOURS = 24   # about how many colours the coarse grid's quick ranking looks at


@numba.njit(cache=True, nogil=True, inline="always")
def _channel_lookup(values, n_levels, gain, shift, scale, out):  # pragma: no cover - jitted
    for k in range(np.uint64(n_levels)):
        out[k] = (min(255, int(values[k] * gain + 0.5)) >> shift) * scale


@numba.njit(cache=True, nogil=True, inline="always")
def _sum_error(colours, counts, n, lookups, r1, g1, b1, r2, g2, b2, two, table, bound):  # pragma: no cover - jitted
    """The mean error of a sample through one correction's channel lookups (rows ``r1, g1, b1``
    of ``lookups``: the gains'; rows ``r2, g2, b2``, when ``two``: the clamped surface's), or
    any value above ``bound`` once the partial mean passes it. Indexed unsigned: numba then
    leaves out its negative-index checks, which cost as much as the rest of the loop."""
    total = 0.0
    d = max(1.0, n)
    m = colours.shape[0]
    lr, lg, lb = lookups[np.uint64(r1)], lookups[np.uint64(g1)], lookups[np.uint64(b1)]
    hr, hg, hb = lookups[np.uint64(r2)], lookups[np.uint64(g2)], lookups[np.uint64(b2)]
    i = 0
    while i < m:
        stop = min(m, i + CHUNK)
        for j in range(np.uint64(i), np.uint64(stop)):
            r, g, b = np.uint64(colours[j, 0]), np.uint64(colours[j, 1]), np.uint64(colours[j, 2])
            e = table[np.uint64(lr[r] + lg[g] + lb[b])]
            if two:
                e = min(e, table[np.uint64(hr[r] + hg[g] + hb[b])])
            total += counts[j] * e
        i = stop
        if total / d > bound:
            break
    return total / d


@numba.njit(cache=True, nogil=True)
def _fit_error(colours, counts, n, values, n_levels, log_r, log_b, log_s, table, bits, floor, bound,
               work):  # pragma: no cover - jitted
    """Mean capped squared distance of the corrected sample to the palette (table lookups), or
    any value above ``bound`` once the partial mean passes it.

    Each colour takes the better of two corrections: the gains, or the gains no lower than
    ``floor`` (a surface whose light term clamped at 1: its channels grew at most 1/floor).
    Both are the same unless the light brightened a channel past 1/floor. ``values``: 3 x K,
    what each channel's levels stand for (``n_levels`` of them); ``work``: 6 x K scratch."""
    g0, g1, g2 = np.exp(log_r + log_s), np.exp(log_s), np.exp(log_b + log_s)
    h0, h1, h2 = max(g0, floor), max(g1, floor), max(g2, floor)
    two = h0 != g0 or h1 != g1 or h2 != g2
    shift, levels = 8 - bits, 1 << bits
    _channel_lookup(values[0], n_levels[0], g0, shift, levels * levels, work[0])
    _channel_lookup(values[1], n_levels[1], g1, shift, levels, work[1])
    _channel_lookup(values[2], n_levels[2], g2, shift, 1, work[2])
    if two:
        _channel_lookup(values[0], n_levels[0], h0, shift, levels * levels, work[3])
        _channel_lookup(values[1], n_levels[1], h1, shift, levels, work[4])
        _channel_lookup(values[2], n_levels[2], h2, shift, 1, work[5])
    return _sum_error(colours, counts, n, work, 0, 1, 2, 3, 4, 5, two, table, bound)


@numba.njit(cache=True, nogil=True)
def _sample(flat, positions):  # pragma: no cover - jitted
    """The pixels of ``flat`` (n x 3 uint8) at ``positions`` that no channel clips, as their
    distinct colours in ascending order (each as its channels' level indices), each one's
    count, the count of them all, and each channel's distinct levels (3 x 256, ``n_levels``)."""
    codes = np.empty(positions.shape[0], np.int32)
    k = 0
    for p in positions:
        r, g, b = flat[p, 0], flat[p, 1], flat[p, 2]
        if r < 255 and g < 255 and b < 255:
            codes[k] = (np.int32(r) << 16) | (np.int32(g) << 8) | np.int32(b)
            k += 1
    codes = np.sort(codes[:k])
    present = np.zeros((3, 256), np.bool_)
    for i in range(k):
        present[0, codes[i] >> 16], present[1, (codes[i] >> 8) & 255], present[2, codes[i] & 255] = True, True, True
    levels = np.zeros((3, 256), np.int64)
    index = np.zeros((3, 256), np.int32)
    n_levels = np.zeros(3, np.int64)
    for c in range(3):
        for v in range(256):
            if present[c, v]:
                index[c, v], levels[c, n_levels[c]] = n_levels[c], v
                n_levels[c] += 1
    distinct = np.empty(k, np.int32)
    counted = np.zeros(k, np.float64)
    m = -1
    for i in range(k):
        if i == 0 or codes[i] != codes[i - 1]:
            m += 1
            distinct[m] = codes[i]
        counted[m] += 1.0
    m += 1
    # in a fixed scrambled order: a partial sum over the first colours is then a fair estimate of
    # the whole, so the search's bound leaves a poor candidate after few of them
    order = np.argsort((distinct[:m].astype(np.uint64) * np.uint64(2654435761)) & np.uint64(0xFFFFFFFF))
    colours = np.empty((m, 3), np.int32)
    counts = np.empty(m, np.float64)
    for i in range(m):
        code = distinct[order[i]]
        colours[i, 0], colours[i, 1], colours[i, 2] = index[0, code >> 16], index[1, (code >> 8) & 255], index[2, code & 255]
        counts[i] = counted[order[i]]
    return colours, counts, float(k), levels, n_levels


@numba.njit(cache=True, nogil=True)
def _apply(rgb, gains, floor, table, bits):  # pragma: no cover - jitted
    """The corrected image: each pixel by the gains, or by the clamped surface's gains, whichever
    lies nearer the palette."""
    g2 = np.maximum(gains, floor)
    two = np.any(g2 != gains)
    shift, levels = 8 - bits, 1 << bits
    ident = np.arange(256).astype(np.float64)
    work = np.empty((6, 256), np.int64)
    scales = (levels * levels, levels, 1)
    out_lut = np.empty((6, 256), np.uint8)
    for c in range(3):
        _channel_lookup(ident, 256, gains[c], shift, scales[c], work[c])
        _channel_lookup(ident, 256, g2[c], shift, scales[c], work[3 + c])
        for v in range(256):
            out_lut[c, v] = min(255, int(v * gains[c] + 0.5))
            out_lut[3 + c, v] = min(255, int(v * g2[c] + 0.5))
    out = np.empty_like(rgb)
    for i in range(rgb.shape[0]):
        r, g, b = rgb[i, 0], rgb[i, 1], rgb[i, 2]
        k = 0
        if two and table[work[3, r] + work[4, g] + work[5, b]] < table[work[0, r] + work[1, g] + work[2, b]]:
            k = 3
        out[i, 0], out[i, 1], out[i, 2] = out_lut[k, r], out_lut[k + 1, g], out_lut[k + 2, b]
    return out


@numba.njit(cache=True, nogil=True)
def _refine(colours, counts, n, values, n_levels, table, bits, floor, start, steps, best, work):  # pragma: no cover
    """Coordinate-free local search: 3x3x3 neighbourhoods at each step size in turn, from
    ``start`` whose error is ``best``."""
    br, bb, bs = start[0], start[1], start[2]
    for step in steps:
        moved = True
        rounds = 0
        while moved and rounds < 4:
            moved = False
            rounds += 1
            cr, cb, cs = br, bb, bs
            for i in range(-1, 2):
                for j in range(-1, 2):
                    for k in range(-1, 2):
                        if i == 0 and j == 0 and k == 0:
                            continue
                        e = _fit_error(colours, counts, n, values, n_levels, cr + i * step, cb + j * step,
                                       cs + k * step, table, bits, floor, best, work)
                        if e < best:
                            best, br, bb, bs, moved = e, cr + i * step, cb + j * step, cs + k * step, True
    return br, bb, bs, best


@numba.njit(cache=True, nogil=True)
def _coarse(colours, counts, n, values, n_levels, table, bits, floor, chroma_range, best):  # pragma: no cover - jitted
    """The coarse grid over the two chromatic ratios at four brightness levels: the first
    candidate (in the grid's order) of the least error below ``best``, or (0, 0, 0, best).
    Its channel lookups are built once per distinct gain (a red gain is one of 44, a green one
    of 4). Candidates are summed in the order a quick look at about ``ROUGH_COLOURS`` colours ranks them,
    so the bound is tight early; the answer is the grid's order's, whatever the summing order."""
    n_side = int(round(chroma_range / 0.12))
    side = 2 * n_side + 1
    levels4 = (-0.3, 0.0, 0.4, 0.8)
    shift, levels = 8 - bits, 1 << bits
    bank = np.empty((2, 3, 4, side, values.shape[1]), np.int64)    # [gains | clamped][channel][level][ratio]
    clamps = np.zeros((2, 4, side), np.bool_)             # red, blue: the gain below the floor
    low_green = np.zeros(4, np.bool_)
    for li in range(4):
        level = levels4[li]
        g = np.exp(level)
        low_green[li] = max(g, floor) != g
        _channel_lookup(values[1], n_levels[1], g, shift, levels, bank[0, 1, li, 0])
        _channel_lookup(values[1], n_levels[1], max(g, floor), shift, levels, bank[1, 1, li, 0])
        for i in range(-n_side, n_side + 1):
            g = np.exp(i * 0.12 + level)
            clamps[0, li, i + n_side] = max(g, floor) != g
            _channel_lookup(values[0], n_levels[0], g, shift, levels * levels, bank[0, 0, li, i + n_side])
            _channel_lookup(values[0], n_levels[0], max(g, floor), shift, levels * levels, bank[1, 0, li, i + n_side])
            _channel_lookup(values[2], n_levels[2], g, shift, 1, bank[0, 2, li, i + n_side])
            _channel_lookup(values[2], n_levels[2], max(g, floor), shift, 1, bank[1, 2, li, i + n_side])
            clamps[1, li, i + n_side] = clamps[0, li, i + n_side]
    m = 4 * side * side
    rough = np.empty(m)
    step = max(1, colours.shape[0] // ROUGH_COLOURS)
    sub_colours, sub_counts = np.ascontiguousarray(colours[::step]), np.ascontiguousarray(counts[::step])
    rows = bank.reshape(2 * 3 * 4 * side, values.shape[1])

    def row(kind, channel, li, ratio):
        return ((kind * 3 + channel) * 4 + li) * side + ratio

    sub_n = max(1.0, sub_counts.sum())
    for pass_ in range(2):
        order = np.arange(m) if pass_ == 0 else np.argsort(rough, kind="mergesort")
        chosen = -1
        for o in order:
            li, rest = o // (side * side), o % (side * side)
            i, j = rest // side, rest % side
            two = clamps[0, li, i] or low_green[li] or clamps[1, li, j]
            r1, g1, b1 = row(0, 0, li, i), row(0, 1, li, 0), row(0, 2, li, j)
            r2, g2, b2 = row(1, 0, li, i), row(1, 1, li, 0), row(1, 2, li, j)
            if pass_ == 0:
                rough[o] = _sum_error(sub_colours, sub_counts, sub_n, rows, r1, g1, b1, r2, g2, b2, two, table, np.inf)
                continue
            e = _sum_error(colours, counts, n, rows, r1, g1, b1, r2, g2, b2, two, table, best)
            if e < best or (e == best and chosen >= 0 and o < chosen):
                best, chosen = e, o
    if chosen < 0:
        return 0.0, 0.0, 0.0, best
    li, rest = chosen // (side * side), chosen % (side * side)
    return (rest // side - n_side) * 0.12, (rest % side - n_side) * 0.12, levels4[li], best


@numba.njit(cache=True, nogil=True)
def _search(colours, counts, n, values, n_levels, table, bits, floor, chroma_range, b_low, b_high):  # pragma: no cover
    """Coarse grid over the two chromatic ratios at four brightness levels, then a scan of
    brightness; the same again, finer, around the result; then local refinement."""
    work = np.empty((6, values.shape[1]), np.int64)
    identity = _fit_error(colours, counts, n, values, n_levels, 0.0, 0.0, 0.0, table, bits, floor, np.inf, work)
    br, bb, bs, best = _coarse(colours, counts, n, values, n_levels, table, bits, floor, chroma_range, identity)
    for step, width, b_step, b_lo, b_hi in ((0.0, 0, 0.05, b_low, b_high), (0.04, 3, 0.02, -0.2, 0.2)):
        cr, cb = br, bb
        for i in range(-width, width + 1):
            for j in range(-width, width + 1):
                e = _fit_error(colours, counts, n, values, n_levels, cr + i * step, cb + j * step, bs, table, bits,
                               floor, best, work)
                if e < best:
                    best, br, bb = e, cr + i * step, cb + j * step
        base = 0.0 if b_lo == b_low else bs
        k = b_lo
        while k <= b_hi + 1e-9:
            e = _fit_error(colours, counts, n, values, n_levels, br, bb, base + k, table, bits, floor, best, work)
            if e < best:
                best, bs = e, base + k
            k += b_step
    return _refine(colours, counts, n, values, n_levels, table, bits, floor, np.array([br, bb, bs]),
                   FINE_STEPS, best, work)


@functools.lru_cache(maxsize=32)
def _tone_values(tone: float) -> np.ndarray:
    """What each 8-bit level stands for once the tone curve ``tone`` is undone: ``255 (v / 255) ^ t``."""
    return 255.0 * (LINEAR / 255.0) ** tone


class Sample(NamedTuple):
    """A sample of an image's pixels as its distinct colours (m x 3, each channel's level as an
    index into ``levels``), how often each occurs, how many pixels it holds, and each channel's
    distinct levels (3 x 256, the first ``n_levels`` of each row)."""
    colours: np.ndarray
    counts: np.ndarray
    n: float
    levels: np.ndarray
    n_levels: np.ndarray

    def values(self, tone: float | None = None) -> np.ndarray:
        """What each channel's levels stand for (3 x 256): the levels themselves, or with the tone
        curve ``tone`` undone."""
        return (LINEAR if tone is None else _tone_values(tone))[self.levels]


class PaletteConstancy:
    """Gains that map an image's colours back onto the palette's (see the module docstring)."""

    def __init__(self, palette, mask: np.ndarray | None = None, method: str = DEFAULT_METHOD,
                 headroom: float = 1.0, reference_rgb: np.ndarray | None = None):
        if method not in METHODS:
            raise ValueError(f"colour constancy must be one of {', '.join(METHODS)}, got {method!r}")
        self.method = method
        self.centres = np.ascontiguousarray(palette.centres, dtype=np.float64)
        self._table: np.ndarray | None = None      # built on first need (about 0.4 s)
        self.mask = mask
        # the brightest surface's light term under the default light, h: a channel of it can
        # grow at most 1/h before the renderer (or a sensor) clamps it, so its gain is >= h
        self.floor = float(headroom)
        # grey-world's target: the mean colour of the palette's fitting renders (the palette's
        # colours weighted alike is close enough for a reference)
        self.reference_rgb = (np.asarray(reference_rgb, np.float64) if reference_rgb is not None
                              else np.asarray(palette.rgb_means, np.float64).mean(axis=0))
        self._samples: dict = {}      # image shape -> the sampled pixels' flat indices

    @property
    def table(self) -> np.ndarray:
        """The soft distance of every colour of a 128^3 grid to the palette (``_error_table``),
        built on first use (about 0.4 s)."""
        if self._table is None:
            self._table = _error_table(self.centres, ERROR_CAP, TABLE_BITS)
        return self._table

    def install_table(self, table: np.ndarray) -> None:
        """Use a table built earlier for this palette (e.g. read from a cache); ValueError if it
        does not fit."""
        levels = 1 << TABLE_BITS
        if (not isinstance(table, np.ndarray) or table.shape != (levels ** 3,) or table.dtype != np.float32
                or not np.isfinite(table).all()):
            raise ValueError("the colour-constancy table does not fit this palette")
        self._table = table

    def _pixels(self, rgb: np.ndarray) -> "Sample":
        """Every ``STRIDE``-th pixel of the disk each way, clipped ones left out (they say nothing
        about the light), as its distinct colours and their counts."""
        key = rgb.shape[:2]
        if key not in self._samples:
            sample = np.zeros(rgb.shape[:2], bool)
            sample[::STRIDE, ::STRIDE] = True
            if self.mask is not None and self.mask.shape == sample.shape:
                sample &= self.mask
            self._samples[key] = np.flatnonzero(sample)
        return Sample(*_sample(np.ascontiguousarray(rgb).reshape(-1, 3), self._samples[key]))

    def _error(self, sample: "Sample", gains=(0.0, 0.0, 0.0), floor: float = 0.0) -> float:
        """The fit error of ``sample`` under log gains (red/green, blue/green, green)."""
        return _fit_error(sample.colours, sample.counts, sample.n, sample.values(), sample.n_levels, *gains,
                          self.table, TABLE_BITS, floor, np.inf, np.empty((6, 256), np.int64))

    def _search(self, sample: "Sample", floor: float, tone: float | None = None) -> tuple:
        return _search(sample.colours, sample.counts, sample.n, sample.values(tone), sample.n_levels, self.table,
                       TABLE_BITS, floor, CHROMA_RANGE, *BRIGHTNESS_RANGE)

    def _refine(self, sample: "Sample", floor: float, start: np.ndarray) -> tuple:
        return _refine(sample.colours, sample.counts, sample.n, sample.values(), sample.n_levels, self.table,
                       TABLE_BITS, floor, start, FINE_STEPS, self._error(sample, tuple(start), floor),
                       np.empty((6, 256), np.int64))

    def estimate(self, rgb: np.ndarray, previous: np.ndarray | None = None) -> np.ndarray:
        """The correction for ``rgb``: (gain R, gain G, gain B, floor), ``IDENTITY`` for none.

        ``floor`` > 0 says that the light brightened some channels past what the brightest
        surfaces can show (their light term clamped at 1), so each pixel takes the better of
        the gains and the gains no lower than ``floor`` (``_fit_error``). ``previous`` (the last
        image's correction, e.g. within an episode) makes it a local refinement from there."""
        if self.method == "none":
            return IDENTITY.copy()
        if self.method == "palette" and previous is not None and np.array_equal(previous, IDENTITY):
            return IDENTITY.copy()   # the light stays through an episode: its first image needed none
        sample = self._pixels(rgb)
        if sample.n < 50:
            return IDENTITY.copy()
        if self.method == "grey-world":
            rgb_of = np.stack([sample.levels[c][sample.colours[:, c]] for c in range(3)], axis=1)
            mean = (rgb_of.astype(np.float64) * sample.counts[:, None]).sum(axis=0) / sample.n
            return np.array([*(self.reference_rgb / np.maximum(mean, 1.0)), 0.0])
        if previous is not None:
            # the light stays through an episode: what its first image needed, followed
            logs = np.log(np.asarray(previous[:3], np.float64))
            start = np.array([logs[0] - logs[1], logs[2] - logs[1], logs[1]])
            if self._straddles(previous[:3]):
                best = self._model(self._refine(sample, 0.0, start) + (0.0,),
                                   self._refine(sample, self.floor, start) + (self.floor,))
            else:
                floor = float(previous[3])
                best = self._refine(sample, floor, start) + (floor,)
            if best[3] < self._error(sample):
                return self._correction(*best)
            return np.asarray(previous, np.float64).copy()
        identity = self._error(sample)
        plain = self._search(sample, 0.0) + (0.0,)
        clamped = self._search(sample, self.floor) + (self.floor,)
        best = self._model(plain, clamped)
        if best[3] >= MIN_GAIN * identity:
            return IDENTITY.copy()       # no gain explains the image clearly better than none
        return self._correction(*best)

    def tone_evidence(self, rgb: np.ndarray, candidates=TONE_CANDIDATES) -> dict[float, float] | None:
        """How well each tone exponent ``t`` fits this image: the palette fit error of the best
        light's gains after the linearisation ``255 (x / 255) ^ t``, over the linear one's (1.0
        for ``t = 1``); None when the image cannot say (too few pixels, or not ``palette``)."""
        sample = self._pixels(rgb)
        if self.method != "palette" or sample.n < 50:
            return None
        errors = {t: self._search(sample, 0.0, t)[3] for t in candidates}
        linear = max(errors[1.0], 1e-12)
        return {t: e / linear for t, e in errors.items()}

    @staticmethod
    def decide_tone(evidence: dict[float, float], reads: int = 1) -> tuple[float, bool]:
        """(exponent, settled) from the evidence of ``reads`` images summed: the best exponent
        when it fits clearly better than the linear one (``MIN_TONE_GAIN``), else 1 (settled);
        a curve is unsettled from one image, and while an exponent on the other side of 1 fits
        nearly as well (within ``TONE_TIE``: one view can fit a brighter curve and a cast as
        well as a darker curve and another cast)."""
        best = min(evidence, key=evidence.get)
        if evidence[best] >= MIN_TONE_GAIN * reads:
            return 1.0, True
        rivals = [e for t, e in evidence.items() if (t - 1.0) * (best - 1.0) < 0]
        # a curve is taken from two views at least (one view's fit is bumpy: noise, JPEG, one
        # face of the pack), and while a curve bending the other way fits nearly as well, more
        settled = reads >= 2 and (not rivals or min(rivals) > TONE_TIE * evidence[best])
        # the fit's surface is bumpy (noise, JPEG): of the curves that fit about as well, the
        # gentlest, which undoes least when the image is unsure
        near = [t for t, e in evidence.items() if (t - 1.0) * (best - 1.0) > 0 and e <= TONE_NEAR * evidence[best]]
        return float(min(near, key=lambda t: abs(math.log(t)))), settled

    def _model(self, plain, clamped):
        """The clamped-surface model's fit when the light brightened some channels past the
        clamp and not all, and it fits far better (``CLAMPED_GAIN``), else the plain one's. It
        lets each pixel take the better of two gains, so it nearly always fits somewhat better:
        through a camera's white balance (nothing clamps) taking it whenever it did (89-97% of
        108 views) labelled 1.4-2.6% more of the disk wrong on average; under lights that clamp
        it fits 0.10-0.5x the plain one where it is needed."""
        if self._straddles(self._correction(*clamped)[:3]) and clamped[3] < CLAMPED_GAIN * plain[3]:
            return clamped
        return plain

    def _straddles(self, gains) -> bool:
        """Some channels brightened past the clamp (gain below the floor), not all."""
        return bool(np.min(gains) < self.floor <= np.max(gains))

    @staticmethod
    def _correction(log_r, log_b, log_s, _error, floor) -> np.ndarray:
        return np.array([np.exp(log_r + log_s), np.exp(log_s), np.exp(log_b + log_s), floor])

    def correct(self, rgb: np.ndarray, correction: np.ndarray) -> np.ndarray:
        """The image as under the default light: each pixel times the gains (or, with a floor,
        by the better of the two corrections), rounded and clipped to uint8; the image itself
        for ``IDENTITY``."""
        correction = np.asarray(correction, np.float64)
        if np.array_equal(correction, IDENTITY):
            return rgb
        flat = np.ascontiguousarray(rgb).reshape(-1, 3)
        if self.method != "palette":
            return np.clip(np.rint(flat * correction[:3]), 0, 255).astype(np.uint8).reshape(rgb.shape)
        if np.all(correction[:3] >= correction[3]):
            # no gain below the floor: one gain per channel for every pixel, min(255, int(v g + 0.5))
            levels = np.arange(256, dtype=np.float64)[:, None]
            lut = np.minimum(255, (levels * correction[:3] + 0.5).astype(np.int64)).astype(np.uint8)
            return cv2.LUT(np.ascontiguousarray(rgb), lut.reshape(256, 1, 3))
        return _apply(flat, correction[:3].copy(), correction[3], self.table, TABLE_BITS).reshape(rgb.shape)
