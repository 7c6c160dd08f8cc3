"""ACCH appearance library: colour normalisation, palette, histogram, distances, and the
codebook of states (stored ACCHs with their nearest-match search).

    from services.acch import Palette, acch
    palette = Palette.fit([rgb_image], n_colors=20)
    state = acch(palette.labels(rgb_image))       # float32, 2100 bins
"""

from .codebook import (DEFAULT_STATE_BUDGET, DEFAULT_STATE_METRIC, DEFAULT_STATE_THRESHOLD, ELEVATION_BANDS, Codebook,
                       elevation_band)
from .colors import normalize_colors
from .distance import METRICS, chi2, distance, intersection, l1, nearest, pairwise
from .histogram import (DEFAULT_N_ANGLE_BINS, DEFAULT_N_COLORS, DEFAULT_RADIUS, acch,
                        acch_length, acch_reference, cross_color_part, disk_mask,
                        pair_colors, pair_index)
from .palette import Palette, PaletteError
from .rotation import coherence, harmonics, rotation_deg

__all__ = [
    "Codebook", "DEFAULT_STATE_BUDGET", "DEFAULT_STATE_METRIC", "DEFAULT_STATE_THRESHOLD", "ELEVATION_BANDS",
    "DEFAULT_N_ANGLE_BINS", "DEFAULT_N_COLORS", "DEFAULT_RADIUS", "METRICS", "Palette",
    "PaletteError", "acch", "acch_length", "acch_reference", "chi2", "cross_color_part",
    "disk_mask", "distance", "elevation_band", "harmonics",
    "intersection", "l1", "nearest", "normalize_colors", "pair_colors", "pair_index", "pairwise",
    "rotation_deg",
]
