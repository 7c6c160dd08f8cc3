"""The stored ACCHs: the paper's states ("the closest match is searched in amongst the stored
ACCH's"). The learner owns the codebook and grows it online; actors keep replicas from its
broadcasts. Ids are append-only, so an id means the same state everywhere forever.

Metric (``cross_l1``): the L1 distance between the ACCHs' cross-colour parts
(``services.acch.cross_color_part``: pairs of different colours, renormalised). Same-colour
pairs mostly measure areas, which the joint noise changes through the camera's distance; the
cross-colour pairs carry the orientation. Measured on this scene (median over noise draws,
object roll 50): a change of gripper roll by 0 / 5 / 10 / 20 deg costs 0.073 / 0.12 / 0.17 /
0.29 at elevation 0 and 0.038 / 0.068 / 0.10 / 0.18 at elevation 90, while the plain L1 of the
whole ACCHs is flat (0.045 / 0.083 / 0.059 / 0.079 at elevation 0). Threshold: 0.12, about a
5-10 deg change of roll; a new ACCH farther than that from every stored one becomes a state.

Search: L1 of non-negative vectors is ``|a| + |b| - 2 sum min(a, b)``, and the sum needs only
the query's non-zero bins, so the stored features are kept bin-major and the kernel walks the
query's few hundred non-zeros across all states at once.
"""

from __future__ import annotations

import numba
import numpy as np

from services.acch import cross_color_part

DEFAULT_STATE_METRIC = "cross_l1"
DEFAULT_STATE_THRESHOLD = 0.12


@numba.njit(cache=True, nogil=True, boundscheck=False)
def _nearest_l1(features_t, sums, size, idx, vals, q_sum):  # pragma: no cover - jitted
    overlap = np.zeros(size, dtype=np.float64)
    for j in range(idx.shape[0]):
        row = features_t[idx[j]]
        v = vals[j]
        for k in range(size):
            p = row[k]
            overlap[k] += p if p < v else v
    best, best_d = -1, np.inf
    for k in range(size):
        d = q_sum + sums[k] - 2.0 * overlap[k]
        if d < best_d:
            best_d, best = d, k
    return best, max(best_d, 0.0)


class Codebook:
    """Append-only array of ACCHs with nearest-match search on their cross-colour parts."""

    def __init__(self, n_bins: int, metric: str = DEFAULT_STATE_METRIC,
                 threshold: float = DEFAULT_STATE_THRESHOLD, acchs: np.ndarray | None = None,
                 n_colors: int = 20, n_angle_bins: int = 10):
        if metric != "cross_l1":
            raise ValueError(f"codebook metric must be 'cross_l1', got {metric!r}")
        self.n_bins = int(n_bins)
        self.metric = metric
        self.threshold = float(threshold)
        self.n_colors, self.n_angle_bins = n_colors, n_angle_bins
        n_features = cross_color_part(np.zeros(self.n_bins, np.float32), n_colors, n_angle_bins).shape[0]
        capacity = 64
        self._acchs = np.zeros((capacity, self.n_bins), dtype=np.float32)
        self._features_t = np.zeros((n_features, capacity), dtype=np.float32)
        self._sums = np.zeros(capacity, dtype=np.float64)
        self.size = 0
        if acchs is not None and len(acchs):
            self.extend(0, acchs)

    @property
    def acchs(self) -> np.ndarray:
        return self._acchs[:self.size]

    def __len__(self) -> int:
        return self.size

    def features(self, acch: np.ndarray) -> np.ndarray:
        return cross_color_part(acch, self.n_colors, self.n_angle_bins)

    def match(self, acch: np.ndarray) -> tuple[int, float]:
        """(id, distance) of the nearest stored ACCH; (-1, inf) when the codebook is empty."""
        if self.size == 0:
            return -1, float("inf")
        f = self.features(acch)
        idx = np.flatnonzero(f)
        index, dist = _nearest_l1(self._features_t, self._sums, self.size, idx,
                                  f[idx].astype(np.float32), float(f.sum(dtype=np.float64)))
        return int(index), float(dist)

    def lookup(self, acch: np.ndarray) -> int:
        """The id of the stored ACCH within the threshold, or -1 for a new state."""
        index, dist = self.match(acch)
        return index if dist <= self.threshold else -1

    def add(self, acch: np.ndarray) -> int:
        if self.size == self._acchs.shape[0]:
            capacity = 2 * self.size
            self._acchs = np.concatenate([self._acchs, np.zeros_like(self._acchs)])
            grown = np.zeros((self._features_t.shape[0], capacity), dtype=np.float32)
            grown[:, :self.size] = self._features_t[:, :self.size]
            self._features_t = grown
            self._sums = np.concatenate([self._sums, np.zeros(self.size)])
        f = self.features(acch)
        self._acchs[self.size] = acch
        self._features_t[:, self.size] = f
        self._sums[self.size] = float(f.sum(dtype=np.float64))
        self.size += 1
        return self.size - 1

    def lookup_or_add(self, acch: np.ndarray) -> tuple[int, bool]:
        """(id, added): the matching state, or a new one made from this ACCH."""
        index = self.lookup(acch)
        if index >= 0:
            return index, False
        return self.add(acch), True

    def extend(self, first_id: int, acchs: np.ndarray) -> bool:
        """Apply a broadcast delta (or full set). False when it does not follow on (a gap)."""
        acchs = np.asarray(acchs, dtype=np.float32)
        if acchs.ndim != 2 or acchs.shape[1] != self.n_bins:
            raise ValueError(f"codebook rows must have {self.n_bins} bins, got shape {acchs.shape}")
        if first_id > self.size:
            return False
        for row in acchs[self.size - first_id:]:
            self.add(row)
        return True
