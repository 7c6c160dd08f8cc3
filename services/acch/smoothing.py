"""The view's smoothing before labelling: ``cv2.GaussianBlur`` of an 8-bit image, bit for bit,
in 2.2x less time.

OpenCV blurs 8-bit images on an exact fixed-point path: the Gaussian's taps quantised to
integers summing to 256 (error diffusion from the outside in), a pass down the columns and
one along the rows in integers, and one rounding at the end, ``(sum + 2^15) >> 16``. Every
partial sum is then an integer below 2^24 (at most 255 x 256 x 256), so float32 holds it
exactly: the same sums in float32, which the compiler vectorises, give the same image. On
this machine a 200 x 200 RGB image at sigma 1.5 (``BORDER_REFLECT``, one thread): 0.29 ms
against OpenCV's 0.63. ``tests/test_smoothing.py`` holds it equal to OpenCV's over sigmas,
sizes and channel counts.
"""

from __future__ import annotations

import functools
import math

import cv2
import numba
import numpy as np


@functools.lru_cache(maxsize=32)
def taps(sigma: float) -> np.ndarray:
    """OpenCV's 8-bit Gaussian taps for ``sigma`` (``getGaussianKernelBitExact``, then
    ``getGaussianKernelFixedPoint_ED`` with 8 fraction bits): integers summing to 256, as many
    as ``GaussianBlur`` takes for ``ksize=(0, 0)`` on 8-bit images (``round(6 sigma + 1) | 1``)."""
    n = int(round(sigma * 3 * 2 + 1)) | 1
    half = (n - 1) // 2
    scale2x = -0.125 / (sigma * sigma)
    values = [math.exp(((1 - n + 2 * i) ** 2) * scale2x) for i in range(half)]
    mul = 1.0 / (2.0 * sum(values) + 1.0)
    out = np.zeros(n, np.int64)
    error, total = 0.0, 0
    for i, v in enumerate(values):    # from the outside in, each tap's rounding error carried on
        adjusted = v * mul * 256.0 + error
        fixed = round(adjusted)           # to even on a tie, as cvRound
        error = adjusted - fixed
        out[i] = out[n - 1 - i] = fixed
        total += 2 * fixed
    out[half] = 256 - total
    return out


@numba.njit(cache=True, nogil=True)
def _blur(src, channels, k, out):  # pragma: no cover - jitted
    """``src`` (h, w * channels, uint8) blurred by the integer taps ``k`` into ``out``, with the
    border reflected (``fedcba|abcdef|fedcba``); the integer sums held in float32 (exact)."""
    h, row_len = src.shape
    centre = k.shape[0] // 2
    r = centre
    while r > 0 and k[centre + r] == 0:     # OpenCV's outer taps are often 0: they add nothing
        r -= 1
    pad = channels * r
    plain = np.empty((h, row_len), np.float32)
    for y in range(h):
        a, b = src[y], plain[y]
        for x in range(row_len):
            b[x] = np.float32(a[x])
    kf = k.astype(np.float32)
    line = np.empty(row_len + 2 * pad, np.float32)
    acc = np.empty(row_len, np.float32)
    half, scale, top = np.float32(32768.0), np.float32(1.0 / 65536.0), np.float32(255.0)
    kc = kf[centre]
    for y in range(h):
        col = line[pad:pad + row_len]
        row = plain[y]
        for x in range(row_len):            # down the columns
            col[x] = kc * row[x]
        for j in range(1, r + 1):
            up, down = y - j, y + j
            if up < 0:
                up = -up - 1
            if down >= h:
                down = 2 * h - down - 1
            kj, a, b = kf[centre + j], plain[up], plain[down]
            for x in range(row_len):
                col[x] += kj * (a[x] + b[x])
        for i in range(1, r + 1):           # the reflected columns, channel by channel
            for c in range(channels):
                line[pad - channels * i + c] = line[pad + channels * (i - 1) + c]
                line[pad + row_len + channels * (i - 1) + c] = line[pad + row_len - channels * i + c]
        for x in range(row_len):            # along the row
            acc[x] = kc * col[x] + half
        for j in range(1, r + 1):
            kj = kf[centre + j]
            left = line[pad - channels * j:pad - channels * j + row_len]
            right = line[pad + channels * j:pad + channels * j + row_len]
            for x in range(row_len):
                acc[x] += kj * (left[x] + right[x])
        o = out[y]
        for x in range(row_len):            # (sum + 2^15) >> 16, exact: a power of two
            o[x] = np.uint8(min(top, acc[x] * scale))
    return out


def gaussian_blur(image: np.ndarray, sigma: float) -> np.ndarray:
    """``cv2.GaussianBlur(image, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)``, the same
    bits; compiled for 8-bit images of 1-4 channels larger than the kernel, OpenCV's own
    otherwise."""
    image = np.asarray(image)
    k = taps(float(sigma)) if sigma > 0 else None
    channels = 1 if image.ndim == 2 else (image.shape[2] if image.ndim == 3 else 0)
    if (k is None or image.dtype != np.uint8 or not 1 <= channels <= 4
            or min(image.shape[:2]) <= k.shape[0] // 2):
        return cv2.GaussianBlur(image, (0, 0), sigma, borderType=cv2.BORDER_REFLECT).reshape(image.shape)
    h, w = image.shape[:2]
    out = np.empty((h, w * channels), np.uint8)
    _blur(np.ascontiguousarray(image).reshape(h, w * channels), channels, k, out)
    return out.reshape(image.shape)
