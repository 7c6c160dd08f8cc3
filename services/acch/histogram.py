"""Angular Colour Co-occurrence Histogram (paper section 4.2).

Definition (exact; ``tests/test_acch.py`` checks it against a plain loop):

* every unordered pair of pixels p, q with Euclidean distance
  ``1 <= |q - p| <= radius`` is counted once;
* with ``dx`` the column offset and ``dy`` the row offset of q - p (rows grow
  downward), the angle ``atan2(dy, dx)`` in degrees is folded into [0, 180) and
  binned as ``floor(angle / (180 / n_angle_bins))``;
* the colour pair is unordered (i <= j), indexed upper-triangular row-major by
  :func:`pair_index`; the histogram bin is ``pair_index * n_angle_bins + angle_bin``;
* with a mask, both pixels must lie inside it; counts are normalised to sum 1
  (all zeros when no pair exists).

Because angles are folded and pairs unordered, the ACCH of an image turned by a
half turn (``np.rot90(labels, 2)``) is *identical* to the original's: the ACCH
cannot tell a view from the same view turned by 180 deg. A quarter turn maps
angle bin b to ``(b + n_angle_bins // 2) mod n_angle_bins`` when the bin count is even.

Default radius: 4.2 px. It is the smallest "round" radius at which every one of
the 10 angular bins receives at least one pixel offset (the offsets (4, 1) and
(1, 4), |d| = 4.12, are the first to fall in bins 0/9 and 4/5 beside the exact
axes); at radius 4 bins 4 and 9 are empty, so a quarter of the angular
resolution would be wasted. 28 offsets per pixel.

The kernel is a numba loop (see docs/dependencies.md for the measured reason):
the label image is padded with a sentinel colour so that the inner loop over
offsets needs no bounds checks, and the counts are kept per offset so that
consecutive increments hit different counters (blocky rendered images would
otherwise serialise on one counter).
"""

from __future__ import annotations

import functools
import math

import cv2
import numba
import numpy as np

DEFAULT_RADIUS = 4.2
DEFAULT_N_COLORS = 20
DEFAULT_N_ANGLE_BINS = 10


def n_pairs(n_colors: int) -> int:
    """Number of unordered colour pairs (i <= j)."""
    return n_colors * (n_colors + 1) // 2


def acch_length(n_colors: int = DEFAULT_N_COLORS, n_angle_bins: int = DEFAULT_N_ANGLE_BINS) -> int:
    """Length of an ACCH vector: 2100 for 20 colours and 10 angle bins."""
    return n_pairs(n_colors) * n_angle_bins


def pair_index(i: int, j: int, n_colors: int) -> int:
    """Index of the unordered colour pair {i, j}, upper-triangular row-major.

    (0,0)=0, (0,1)=1, ..., (0,n-1)=n-1, (1,1)=n, (1,2)=n+1, ...
    """
    if not (0 <= i < n_colors and 0 <= j < n_colors):
        raise ValueError(f"colour indices ({i}, {j}) must lie in 0..{n_colors - 1}")
    if i > j:
        i, j = j, i
    return i * n_colors - i * (i - 1) // 2 + (j - i)


def pair_colors(index: int, n_colors: int) -> tuple[int, int]:
    """Inverse of :func:`pair_index`: the colours (i, j), i <= j, of a pair index."""
    for i in range(n_colors):
        row_len = n_colors - i
        if index < row_len:
            return i, i + index
        index -= row_len
    raise ValueError(f"pair index out of range for {n_colors} colours")


@functools.lru_cache(maxsize=64)
def half_offsets(radius: float, n_angle_bins: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One offset (dy, dx) of each +/- pair with 1 <= |d| <= radius, and its angle bin.

    Chosen with dy > 0, or dy == 0 and dx > 0, so the angle atan2(dy, dx) is already in
    [0, 180). Returned as int64 arrays (dy, dx, angle_bin).
    """
    r = int(math.floor(radius))
    dys, dxs, bins = [], [], []
    bin_width = 180.0 / n_angle_bins
    for dy in range(0, r + 1):
        for dx in range(-r, r + 1):
            if dy == 0 and dx <= 0:
                continue
            d2 = dx * dx + dy * dy
            if d2 < 1 or d2 > radius * radius:
                continue
            if dx == 0:
                angle = 90.0  # exact, avoids atan2 rounding at the bin edge
            else:
                angle = math.degrees(math.atan2(dy, dx)) % 180.0
            dys.append(dy)
            dxs.append(dx)
            bins.append(min(int(angle // bin_width), n_angle_bins - 1))
    return (np.array(dys, dtype=np.int64), np.array(dxs, dtype=np.int64),
            np.array(bins, dtype=np.int64))


@functools.lru_cache(maxsize=16)
def _window_kernel(pad: int) -> np.ndarray:
    return np.ones((pad + 1, 2 * pad + 1), dtype=np.uint8)


COUNTS_BYTES = 64 * 1024   # the per-offset counts up to this size, else per angle bin


def _slots(n_offsets: int, bins: np.ndarray, n_angle_bins: int, n1: int) -> tuple[np.ndarray, tuple[int, ...]]:
    """Where each offset's pairs are counted, and each slot's angle bin. Counts per offset while
    they fit in ``COUNTS_BYTES`` (the state's 28 offsets: 49 KB; separate counters keep two
    offsets from waiting on one another's increments); per angle bin when they would not (the
    goal check's 220 offsets would need 388 KB, its 36 bins need 64 KB, which the cache holds:
    a median 2.3x faster over 7 whole-process runs, 0.64-3.9x: its speed is set per process,
    for a reason not found). The two slot layouts walk their offsets in two copies of
    the pixel loop: one loop that branched on the layout inside cost the state's ACCH 4-11%."""
    if n_offsets * n1 * n1 * 4 <= COUNTS_BYTES:
        return np.arange(n_offsets, dtype=np.int64), tuple(int(b) for b in bins)
    return bins.astype(np.int64), tuple(range(n_angle_bins))


@functools.lru_cache(maxsize=64)
def _fold_table(n_colors: int, n_angle_bins: int,
                slot_bins: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """For the flat per-slot counts: the ACCH bin of each count that touches no sentinel
    colour, and the mask selecting those counts."""
    n1 = n_colors + 1
    table = np.full((len(slot_bins), n1 * n1), -1, dtype=np.int64)
    for k, b in enumerate(slot_bins):
        for a in range(n_colors):
            for c in range(n_colors):
                table[k, a * n1 + c] = pair_index(a, c, n_colors) * n_angle_bins + b
    table = table.ravel()
    keep = table >= 0
    return table[keep], keep


@numba.njit(cache=True, nogil=True, boundscheck=False)
def _count_offsets(padded, uniform_window, height, width, pad, dys, dxs, slots, n_slots, n1):  # pragma: no cover
    """counts[s * n1^2 + a * n1 + b]: pairs (p, p + offset_k) over the offsets k counted in
    slot s (``_slots``), p of label a and its neighbour of label b.

    A pixel whose whole (pad+1) x (2 pad+1) window below it is one colour a adds to (a, a) in
    each slot as many as the slot has offsets; only the others walk their offsets. Indices are
    unsigned so numba emits no negative-index wraparound code in the hot loop.
    """
    n_off = dys.shape[0]
    nb = np.uintp(n1 * n1)
    row_len = padded.shape[1]
    counts = np.zeros(n_slots * n1 * n1, dtype=np.int32)
    uniform_count = np.zeros(n1, dtype=np.int32)
    shifts = np.empty(n_off, dtype=np.uintp)
    starts = np.empty(n_off, dtype=np.uintp)
    per_slot = np.zeros(n_slots, dtype=np.int32)
    for k in range(n_off):
        shifts[k] = np.uintp(dys[k] * row_len + dxs[k] + pad)
        starts[k] = np.uintp(slots[k]) * nb
        per_slot[slots[k]] += 1
    flat = padded.ravel()
    uniform_flat = uniform_window.ravel()
    upad = np.uintp(pad)
    un1 = np.uintp(n1)
    per_offset = True
    for k in range(n_off):
        per_offset = per_offset and slots[k] == k
    if per_offset:    # slot k is offset k: its start by a running sum (a load per pair is 15% slower)
        for y in range(height):
            base = np.uintp(y * row_len)
            for x in range(width):
                p = base + np.uintp(x)
                a = flat[p + upad]
                if uniform_flat[p + upad]:
                    uniform_count[a] += 1
                    continue
                row = np.uintp(a) * un1
                q = np.uintp(0)
                for k in range(n_off):
                    counts[q + row + np.uintp(flat[p + shifts[k]])] += 1
                    q += nb
    else:
        for y in range(height):
            base = np.uintp(y * row_len)
            for x in range(width):
                p = base + np.uintp(x)
                a = flat[p + upad]
                if uniform_flat[p + upad]:
                    uniform_count[a] += 1
                    continue
                row = np.uintp(a) * un1
                for k in range(n_off):
                    counts[starts[k] + row + np.uintp(flat[p + shifts[k]])] += 1
    for c in range(n1 - 1):
        for t in range(n_slots):
            counts[t * n1 * n1 + c * n1 + c] += uniform_count[c] * per_slot[t]
    return counts


def _check_labels(labels: np.ndarray, n_colors: int, mask: np.ndarray | None) -> None:
    if not isinstance(labels, np.ndarray):
        raise TypeError(f"labels must be a numpy array, got {type(labels).__name__}")
    if labels.ndim != 2:
        raise ValueError(f"labels must be a 2-D (H, W) image, got ndim={labels.ndim}")
    if labels.dtype.kind not in "ui":
        raise TypeError(f"labels must have an integer dtype (uint8 from Palette.labels), got {labels.dtype}")
    if labels.size and (labels.min() < 0 or labels.max() >= n_colors):
        raise ValueError(
            f"labels must lie in 0..{n_colors - 1} for n_colors={n_colors}, "
            f"found {int(labels.min())}..{int(labels.max())}")
    if mask is not None:
        if not isinstance(mask, np.ndarray) or mask.shape != labels.shape:
            raise ValueError(f"mask must be an array of the labels' shape {labels.shape}")
        if mask.dtype != bool:
            raise TypeError(f"mask must be a boolean array, got {mask.dtype}")


def acch(labels: np.ndarray, n_colors: int = DEFAULT_N_COLORS,
         n_angle_bins: int = DEFAULT_N_ANGLE_BINS, radius: float = DEFAULT_RADIUS,
         mask: np.ndarray | None = None) -> np.ndarray:
    """The ACCH of a label image (see the module docstring for the exact definition).

    Returns a float32 vector of length ``n_colors*(n_colors+1)//2 * n_angle_bins``.
    """
    if not (isinstance(n_colors, (int, np.integer)) and 1 <= n_colors <= 254):
        raise ValueError(f"n_colors must be an integer in 1..254, got {n_colors!r}")
    if not (isinstance(n_angle_bins, (int, np.integer)) and n_angle_bins >= 1):
        raise ValueError(f"n_angle_bins must be a positive integer, got {n_angle_bins!r}")
    if not (isinstance(radius, (int, float, np.integer, np.floating)) and math.isfinite(radius)
            and radius >= 1):
        raise ValueError(f"radius must be a finite number >= 1 (pixels), got {radius!r}")
    _check_labels(labels, n_colors, mask)
    height, width = labels.shape
    dys, dxs, bins = half_offsets(float(radius), int(n_angle_bins))
    pad = int(math.floor(radius))
    sentinel = n_colors
    padded = np.full((height + pad, width + 2 * pad), sentinel, dtype=np.uint8)
    body = padded[:height, pad:pad + width]
    body[...] = labels
    if mask is not None:
        body[~mask] = sentinel
    n1 = n_colors + 1
    # Pixels whose window [y, y+pad] x [x-pad, x+pad] holds one colour (max == min).
    window = _window_kernel(pad)
    uniform_window = cv2.dilate(padded, window, anchor=(pad, 0)) == cv2.erode(
        padded, window, anchor=(pad, 0))
    slots, slot_bins = _slots(len(dys), bins, int(n_angle_bins), n1)
    counts = _count_offsets(padded, uniform_window, height, width, pad, dys, dxs, slots, len(slot_bins), n1)
    table, keep = _fold_table(int(n_colors), int(n_angle_bins), slot_bins)
    hist = np.bincount(table, weights=counts[keep], minlength=acch_length(n_colors, n_angle_bins))
    total = hist.sum()
    if total > 0:
        hist /= total
    return hist.astype(np.float32)


def acch_reference(labels: np.ndarray, n_colors: int = DEFAULT_N_COLORS,
                   n_angle_bins: int = DEFAULT_N_ANGLE_BINS, radius: float = DEFAULT_RADIUS,
                   mask: np.ndarray | None = None) -> np.ndarray:
    """Plain-loop transcription of the definition: slow, for tests and the benchmark."""
    _check_labels(labels, n_colors, mask)
    height, width = labels.shape
    hist = np.zeros(acch_length(n_colors, n_angle_bins), dtype=np.float64)
    r = int(math.floor(radius))
    bin_width = 180.0 / n_angle_bins
    for y in range(height):
        for x in range(width):
            for qy in range(max(0, y - r), min(height, y + r + 1)):
                for qx in range(max(0, x - r), min(width, x + r + 1)):
                    if (qy, qx) <= (y, x):  # each unordered pair once
                        continue
                    dy, dx = qy - y, qx - x
                    if not 1 <= dx * dx + dy * dy <= radius * radius:
                        continue
                    if mask is not None and not (mask[y, x] and mask[qy, qx]):
                        continue
                    angle = 90.0 if dx == 0 else math.degrees(math.atan2(dy, dx)) % 180.0
                    b = min(int(angle // bin_width), n_angle_bins - 1)
                    i, j = int(labels[y, x]), int(labels[qy, qx])
                    hist[pair_index(i, j, n_colors) * n_angle_bins + b] += 1
    total = hist.sum()
    if total > 0:
        hist /= total
    return hist.astype(np.float32)


def cross_color_part(hist: np.ndarray, n_colors: int = DEFAULT_N_COLORS,
                     n_angle_bins: int = DEFAULT_N_ANGLE_BINS) -> np.ndarray:
    """The bins of pairs of *different* colours, renormalised to sum 1 (zeros if none).

    Same-colour pairs mostly measure areas, which change with scale and framing but hardly
    with rotation; pairs across colour edges carry the orientation. Comparing these parts
    makes a distance that follows rotation and ignores small changes of scale.
    """
    hist = np.asarray(hist)
    if hist.shape[-1] != acch_length(n_colors, n_angle_bins):
        raise ValueError(f"expected ACCHs of {acch_length(n_colors, n_angle_bins)} bins, got {hist.shape[-1]}")
    part = hist[..., _cross_bins(n_colors, n_angle_bins)].astype(np.float32)
    total = part.sum(axis=-1, keepdims=True)
    return np.divide(part, total, out=np.zeros_like(part), where=total > 0)


@functools.lru_cache(maxsize=16)
def _cross_bins(n_colors: int, n_angle_bins: int) -> np.ndarray:
    """Indices of the ACCH bins whose colour pair has two different colours."""
    same = {pair_index(i, i, n_colors) for i in range(n_colors)}
    return np.array([p * n_angle_bins + b for p in range(n_pairs(n_colors)) if p not in same
                     for b in range(n_angle_bins)], dtype=np.int64)


def disk_mask(size: int) -> np.ndarray:
    """The largest disk centred in a size x size image: the camera's circular field of view.

    Masking the ACCH to it makes an in-plane rotation of the view a rotation of the
    histogram's content only (square frame corners would bring other content in), and it
    maps onto itself under a half turn, so the half-turn symmetry stays exact.
    """
    centre = (size - 1) / 2.0
    yy, xx = np.mgrid[:size, :size]
    return (yy - centre) ** 2 + (xx - centre) ** 2 <= (size / 2.0) ** 2
