"""The stored ACCHs: the paper's states ("the closest match is searched in amongst the stored
ACCH's"). The learner owns the codebook and grows it online; actors keep replicas from its
broadcasts. Ids are append-only, so an id means the same state everywhere forever.
"""

from __future__ import annotations

import numpy as np

from services.acch import nearest

DEFAULT_STATE_METRIC = "l1"
DEFAULT_STATE_THRESHOLD = 0.15


class Codebook:
    """Append-only array of ACCHs with nearest-match search."""

    def __init__(self, n_bins: int, metric: str = DEFAULT_STATE_METRIC,
                 threshold: float = DEFAULT_STATE_THRESHOLD, acchs: np.ndarray | None = None):
        self.n_bins = int(n_bins)
        self.metric = metric
        self.threshold = float(threshold)
        self._data = np.zeros((64, self.n_bins), dtype=np.float32)
        self.size = 0
        if acchs is not None and len(acchs):
            self.extend(0, acchs)

    @property
    def acchs(self) -> np.ndarray:
        return self._data[:self.size]

    def __len__(self) -> int:
        return self.size

    def match(self, acch: np.ndarray) -> tuple[int, float]:
        """(id, distance) of the nearest stored ACCH; (-1, inf) when the codebook is empty."""
        if self.size == 0:
            return -1, float("inf")
        index, dist = nearest(acch[None, :], self.acchs, self.metric)
        return int(index[0]), float(dist[0])

    def lookup(self, acch: np.ndarray) -> int:
        """The id of the stored ACCH within the threshold, or -1 for a new state."""
        index, dist = self.match(acch)
        return index if dist <= self.threshold else -1

    def add(self, acch: np.ndarray) -> int:
        if self.size == self._data.shape[0]:
            grown = np.zeros((2 * self._data.shape[0], self.n_bins), dtype=np.float32)
            grown[:self.size] = self._data[:self.size]
            self._data = grown
        self._data[self.size] = acch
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
