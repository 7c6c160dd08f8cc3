"""The colour palette (codebook of colours): k-means over normalised colours.

``Palette.fit`` clusters the normalised colours (``normalize_colors``) of sample images with
OpenCV's k-means (k-means++ seeding), so centres follow pixel density; ``labels`` maps every
pixel to its nearest centre. Centres are sorted (by damped intensity, then chromaticity) so
the same data give the same label numbering whatever order k-means found them in.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Iterable

import cv2
import numba
import numpy as np

from .colors import normalize_colors

PALETTE_FORMAT = 1
MAX_FIT_SAMPLES = 200_000


@numba.njit(cache=True, nogil=True)
def _nearest_centre(features, centres):  # pragma: no cover - jitted
    n = features.shape[0]
    k = centres.shape[0]
    out = np.empty(n, dtype=np.uint8)
    for i in range(n):
        f0, f1, f2 = features[i, 0], features[i, 1], features[i, 2]
        best = 0
        best_d = np.inf
        for c in range(k):
            d0 = f0 - centres[c, 0]
            d1 = f1 - centres[c, 1]
            d2 = f2 - centres[c, 2]
            d = d0 * d0 + d1 * d1 + d2 * d2
            if d < best_d:
                best_d = d
                best = c
        out[i] = best
    return out


@numba.njit(cache=True, nogil=True)
def _lookup(rgb_flat, table):  # pragma: no cover - jitted
    n = rgb_flat.shape[0]
    out = np.empty(n, dtype=np.uint8)
    for i in range(n):
        out[i] = table[(np.uint32(rgb_flat[i, 0]) << 16) | (np.uint32(rgb_flat[i, 1]) << 8)
                       | np.uint32(rgb_flat[i, 2])]
    return out


def _build_label_table(centres: np.ndarray) -> np.ndarray:
    """Nearest centre of every 24-bit colour, from ``normalize_colors`` itself (so the table
    and the definition can never disagree). About a second; cached by ``palette_cache``."""
    table = np.empty(1 << 24, dtype=np.uint8)
    levels = np.arange(256, dtype=np.uint8)
    gb = np.stack(np.meshgrid(levels, levels, indexing="ij"), axis=-1).reshape(1, -1, 2)
    for r in range(0, 256, 16):  # 16 red levels = 1M colours a chunk
        chunk = np.empty((16, 65536, 3), dtype=np.uint8)
        chunk[..., 0] = np.arange(r, r + 16, dtype=np.uint8)[:, None]
        chunk[..., 1:] = gb
        features = normalize_colors(chunk).reshape(-1, 3)
        table[r << 16:(r + 16) << 16] = _nearest_centre(features, centres)
    return table


class PaletteError(ValueError):
    """A palette file that cannot be used (missing, damaged or of another format)."""


class Palette:
    """``n_colors`` centres in the normalised colour space, plus their mean RGB for display."""

    def __init__(self, centres: np.ndarray, rgb_means: np.ndarray):
        centres = np.ascontiguousarray(centres, dtype=np.float32)
        rgb_means = np.ascontiguousarray(rgb_means, dtype=np.float32)
        if centres.ndim != 2 or centres.shape[1] != 3 or not 1 <= centres.shape[0] <= 254:
            raise PaletteError(f"palette centres must have shape (n_colors, 3), n_colors <= 254; "
                               f"got {centres.shape}")
        if rgb_means.shape != centres.shape:
            raise PaletteError(f"palette rgb_means must match centres {centres.shape}, got {rgb_means.shape}")
        if not np.isfinite(centres).all():
            raise PaletteError("palette centres contain NaN or infinite values")
        self.centres = centres
        self.rgb_means = rgb_means
        self._label_table: np.ndarray | None = None

    @property
    def n_colors(self) -> int:
        return int(self.centres.shape[0])

    @property
    def digest(self) -> str:
        """Content hash of the centres: two processes with equal digests label alike."""
        return hashlib.sha256(self.centres.tobytes()).hexdigest()[:16]

    @classmethod
    def fit(cls, images: Iterable[np.ndarray], n_colors: int = 20, seed: int = 0,
            max_samples: int = MAX_FIT_SAMPLES) -> "Palette":
        """k-means (k-means++ init, 3 attempts) over the normalised colours of ``images``."""
        if not isinstance(n_colors, (int, np.integer)) or not 1 <= n_colors <= 254:
            raise ValueError(f"n_colors must be an integer in 1..254, got {n_colors!r}")
        rgb = [np.asarray(img) for img in images]
        if not rgb:
            raise ValueError("Palette.fit needs at least one image")
        features = np.concatenate([normalize_colors(img).reshape(-1, 3) for img in rgb])
        pixels = np.concatenate([img.reshape(-1, 3) for img in rgb]).astype(np.float32)
        if features.shape[0] < n_colors:
            raise ValueError(f"Palette.fit needs at least n_colors={n_colors} pixels, got {features.shape[0]}")
        rng = np.random.default_rng(seed)
        if features.shape[0] > max_samples:
            pick = rng.choice(features.shape[0], size=max_samples, replace=False)
            features, pixels = features[pick], pixels[pick]
        cv2.setRNGSeed(int(seed))
        criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-5)
        _, assign, centres = cv2.kmeans(features, int(n_colors), None, criteria, 3,
                                        cv2.KMEANS_PP_CENTERS)
        assign = assign.ravel()
        rgb_means = np.zeros((n_colors, 3), dtype=np.float32)
        for c in range(n_colors):
            members = pixels[assign == c]
            if len(members):
                rgb_means[c] = members.mean(axis=0)
        order = np.lexsort((centres[:, 1], centres[:, 0], centres[:, 2]))
        return cls(centres[order], rgb_means[order])

    def labels(self, rgb: np.ndarray) -> np.ndarray:
        """(H, W, 3) uint8 RGB -> (H, W) uint8 index of the nearest centre (in the
        ``normalize_colors`` space), looked up in a table of all 2^24 colours."""
        if not isinstance(rgb, np.ndarray) or rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[-1] != 3:
            normalize_colors(rgb)  # raises the one clear error for bad images
        flat = _lookup(np.ascontiguousarray(rgb).reshape(-1, 3), self.label_table())
        return flat.reshape(rgb.shape[:2])

    def label_table(self) -> np.ndarray:
        """The (2^24,) uint8 nearest-centre table, built on first use."""
        if self._label_table is None:
            self._label_table = _build_label_table(self.centres)
        return self._label_table

    def install_label_table(self, table: np.ndarray) -> None:
        """Use a table built earlier for these centres (e.g. read from a cache)."""
        if table.shape != (1 << 24,) or table.dtype != np.uint8 or int(table.max()) >= self.n_colors:
            raise PaletteError("label table does not fit this palette")
        self._label_table = table

    def save(self, path: str | os.PathLike) -> Path:
        """Write the palette as .npz (atomically: a temporary file, then a rename)."""
        path = Path(path)
        tmp = path.with_name(path.name + ".tmp")
        with open(tmp, "wb") as handle:
            np.savez(handle, format=np.int64(PALETTE_FORMAT), centres=self.centres,
                     rgb_means=self.rgb_means)
        os.replace(tmp, path)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> "Palette":
        path = Path(path)
        if not path.is_file():
            raise PaletteError(f"palette file {path} does not exist")
        try:
            with np.load(path, allow_pickle=False) as data:
                fmt = int(data["format"])
                centres, rgb_means = data["centres"], data["rgb_means"]
        except Exception as exc:  # noqa: BLE001 - any damage is reported the same way
            raise PaletteError(f"palette file {path} is not a readable palette ({exc})") from None
        if fmt != PALETTE_FORMAT:
            raise PaletteError(f"palette file {path} has format {fmt}, this version reads {PALETTE_FORMAT}")
        return cls(centres, rgb_means)

    def __repr__(self) -> str:
        return f"Palette(n_colors={self.n_colors}, digest={self.digest})"
