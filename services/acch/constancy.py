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
then brightness over 0.33..1.6x, again finer, then local refinement. The first image of an
episode gets the full search (2-15 ms); later ones refine its gains (about 0.4 ms).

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

import math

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


@numba.njit(cache=True, nogil=True, inline="always")
def _lookup(table, bits, red, green, blue):  # pragma: no cover - jitted
    shift = 8 - bits
    levels = 1 << bits
    r = min(255, int(red + 0.5)) >> shift
    g = min(255, int(green + 0.5)) >> shift
    b = min(255, int(blue + 0.5)) >> shift
    return table[(r * levels + g) * levels + b]


@numba.njit(cache=True, nogil=True)
def _fit_error(pixels, log_r, log_b, log_s, table, bits, floor):  # pragma: no cover - jitted
    """Mean capped squared distance of the corrected pixels to the palette (table lookups).

    Each pixel takes the better of two corrections: the gains, or the gains no lower than
    ``floor`` (a surface whose light term clamped at 1: its channels grew at most 1/floor).
    Both are the same unless the light brightened a channel past 1/floor."""
    g1 = np.array([np.exp(log_r + log_s), np.exp(log_s), np.exp(log_b + log_s)])
    g2 = np.maximum(g1, floor)
    two = np.any(g2 != g1)
    total = 0.0
    for i in range(pixels.shape[0]):
        e = _lookup(table, bits, pixels[i, 0] * g1[0], pixels[i, 1] * g1[1], pixels[i, 2] * g1[2])
        if two:
            e = min(e, _lookup(table, bits, pixels[i, 0] * g2[0], pixels[i, 1] * g2[1], pixels[i, 2] * g2[2]))
        total += e
    return total / max(1, pixels.shape[0])


@numba.njit(cache=True, nogil=True)
def _apply(rgb, gains, floor, table, bits):  # pragma: no cover - jitted
    """The corrected image: each pixel by the gains, or by the clamped surface's gains."""
    g2 = np.maximum(gains, floor)
    two = np.any(g2 != gains)
    out = np.empty_like(rgb)
    for i in range(rgb.shape[0]):
        g = gains
        if two and (_lookup(table, bits, rgb[i, 0] * g2[0], rgb[i, 1] * g2[1], rgb[i, 2] * g2[2])
                    < _lookup(table, bits, rgb[i, 0] * gains[0], rgb[i, 1] * gains[1], rgb[i, 2] * gains[2])):
            g = g2
        for c in range(3):
            out[i, c] = min(255, int(rgb[i, c] * g[c] + 0.5))
    return out


@numba.njit(cache=True, nogil=True)
def _refine(pixels, table, bits, floor, start, steps):  # pragma: no cover - jitted
    """Coordinate-free local search: 3x3x3 neighbourhoods at each step size in turn."""
    br, bb, bs = start[0], start[1], start[2]
    best = _fit_error(pixels, br, bb, bs, table, bits, floor)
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
                        e = _fit_error(pixels, cr + i * step, cb + j * step, cs + k * step, table, bits, floor)
                        if e < best:
                            best, br, bb, bs, moved = e, cr + i * step, cb + j * step, cs + k * step, True
    return br, bb, bs, best


@numba.njit(cache=True, nogil=True)
def _search(pixels, table, bits, floor, chroma_range, b_low, b_high):  # pragma: no cover - jitted
    """Coarse grid over the two chromatic ratios at four brightness levels, then a scan of
    brightness; the same again, finer, around the result; then local refinement."""
    best, br, bb, bs = _fit_error(pixels, 0.0, 0.0, 0.0, table, bits, floor), 0.0, 0.0, 0.0
    n = int(round(chroma_range / 0.12))
    for level in (-0.3, 0.0, 0.4, 0.8):
        for i in range(-n, n + 1):
            for j in range(-n, n + 1):
                e = _fit_error(pixels, i * 0.12, j * 0.12, level, table, bits, floor)
                if e < best:
                    best, br, bb, bs = e, i * 0.12, j * 0.12, level
    for step, width, b_step, b_lo, b_hi in ((0.0, 0, 0.05, b_low, b_high), (0.04, 3, 0.02, -0.2, 0.2)):
        cr, cb = br, bb
        for i in range(-width, width + 1):
            for j in range(-width, width + 1):
                e = _fit_error(pixels, cr + i * step, cb + j * step, bs, table, bits, floor)
                if e < best:
                    best, br, bb = e, cr + i * step, cb + j * step
        base = 0.0 if b_lo == b_low else bs
        k = b_lo
        while k <= b_hi + 1e-9:
            e = _fit_error(pixels, br, bb, base + k, table, bits, floor)
            if e < best:
                best, bs = e, base + k
            k += b_step
    return _refine(pixels, table, bits, floor, np.array([br, bb, bs]), np.array([0.02, 0.007]))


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
        self._sample: np.ndarray | None = None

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

    def _pixels(self, rgb: np.ndarray) -> np.ndarray:
        if self._sample is None or self._sample.shape != rgb.shape[:2]:
            sample = np.zeros(rgb.shape[:2], bool)
            sample[::STRIDE, ::STRIDE] = True
            if self.mask is not None and self.mask.shape == sample.shape:
                sample &= self.mask
            self._sample = sample
        pixels = rgb[self._sample].astype(np.float64)
        return pixels[pixels.max(axis=1) < 255]       # clipped pixels say nothing about the light

    def estimate(self, rgb: np.ndarray, previous: np.ndarray | None = None) -> np.ndarray:
        """The correction for ``rgb``: (gain R, gain G, gain B, floor), ``IDENTITY`` for none.

        ``floor`` > 0 says that the light brightened some channels past what the brightest
        surfaces can show (their light term clamped at 1), so each pixel takes the better of
        the gains and the gains no lower than ``floor`` (``_fit_error``). ``previous`` (the last
        image's correction, e.g. within an episode) makes it a local refinement from there."""
        if self.method == "none":
            return IDENTITY.copy()
        pixels = self._pixels(rgb)
        if len(pixels) < 50:
            return IDENTITY.copy()
        if self.method == "grey-world":
            return np.array([*(self.reference_rgb / np.maximum(pixels.mean(axis=0), 1.0)), 0.0])
        fine = np.array([0.02, 0.007])
        if previous is not None:
            # the light stays through an episode: what its first image needed, followed
            if np.array_equal(previous, IDENTITY):
                return IDENTITY.copy()
            logs = np.log(np.asarray(previous[:3], np.float64))
            start = np.array([logs[0] - logs[1], logs[2] - logs[1], logs[1]])
            if self._straddles(previous[:3]):
                best = self._model(_refine(pixels, self.table, TABLE_BITS, 0.0, start, fine) + (0.0,),
                                   _refine(pixels, self.table, TABLE_BITS, self.floor, start, fine) + (self.floor,))
            else:
                floor = float(previous[3])
                best = _refine(pixels, self.table, TABLE_BITS, floor, start, fine) + (floor,)
            if best[3] < _fit_error(pixels, 0.0, 0.0, 0.0, self.table, TABLE_BITS, 0.0):
                return self._correction(*best)
            return np.asarray(previous, np.float64).copy()
        identity = _fit_error(pixels, 0.0, 0.0, 0.0, self.table, TABLE_BITS, 0.0)
        plain = _search(pixels, self.table, TABLE_BITS, 0.0, CHROMA_RANGE, *BRIGHTNESS_RANGE) + (0.0,)
        clamped = _search(pixels, self.table, TABLE_BITS, self.floor, CHROMA_RANGE, *BRIGHTNESS_RANGE) + (self.floor,)
        best = self._model(plain, clamped)
        if best[3] >= MIN_GAIN * identity:
            return IDENTITY.copy()       # no gain explains the image clearly better than none
        return self._correction(*best)

    def tone_evidence(self, rgb: np.ndarray, candidates=TONE_CANDIDATES) -> dict[float, float] | None:
        """How well each tone exponent ``t`` fits this image: the palette fit error of the best
        light's gains after the linearisation ``255 (x / 255) ^ t``, over the linear one's (1.0
        for ``t = 1``); None when the image cannot say (too few pixels, or not ``palette``)."""
        pixels = self._pixels(rgb)
        if self.method != "palette" or len(pixels) < 50:
            return None
        errors = {t: _search(255.0 * (pixels / 255.0) ** t, self.table, TABLE_BITS, 0.0, CHROMA_RANGE,
                             *BRIGHTNESS_RANGE)[3] for t in candidates}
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
        return _apply(flat, correction[:3].copy(), correction[3], self.table, TABLE_BITS).reshape(rgb.shape)
