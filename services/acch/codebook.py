"""The codebook of states: stored ACCHs, the paper's "closest match amongst the stored ACCH's".

The learner owns it and grows it online; actors keep replicas from its broadcasts; the
evaluation loads it from a checkpoint. Ids are append-only, so an id means the same state
everywhere for ever. A new ACCH farther than ``threshold`` from every stored one becomes a
state, until ``budget`` states are stored; from then on every ACCH is matched to its nearest
state, however far. The learner sends its metric, threshold and budget with every update, so
replicas decide exactly as it does.

Metrics (``METRICS``): the L1 distance between the ACCHs' cross-colour parts
(``cross_color_part``), plus a weight per degree of the rotation read between them
(``rotation.part_harmonics``): 0 (``cross_l1``), 0.08 (``cross_l1_rot``), 0.12
(``cross_l1_rot_fine``, the default). Why these, with the measurements: docs/codebook.md.
The rotation is read from the angular histograms' first harmonic (unambiguous over a half
turn). An object whose top carries little of it (a square white lid: every edge repeats a
quarter turn on) has a ``harmonic`` > 1: where two views agree in the first harmonic less than
``COHERENT`` (the magnitude of their pooled phase over the sum of the magnitudes), the rotation
is read from that harmonic instead; its side views, which carry the first, still read it
(``harmonic_for`` decides; ``AcchServoEnv.state_harmonic``; docs/codebook.md).

Search: L1 of non-negative vectors is ``|a| + |b| - 2 sum min(a, b)``, and the sum needs only
the query's non-zero bins, so the stored features are kept bin-major and the kernel walks the
query's non-zeros across all states at once; the rotation term is computed only for states
whose L1 alone is below the best score found so far.
"""

from __future__ import annotations

import numba
import numpy as np

from protocol.messages import MAX_STATE_HARMONIC

from .histogram import cross_color_part
from .rotation import part_harmonics

METRICS = {"cross_l1": 0.0, "cross_l1_rot": 0.08, "cross_l1_rot_fine": 0.12}   # -> rotation weight per deg
DEFAULT_STATE_METRIC = "cross_l1_rot_fine"
DEFAULT_STATE_THRESHOLD = 0.4
DEFAULT_STATE_BUDGET = 8192
COHERENT = 0.9    # two views agree in their first harmonic at least this well: it is read


@numba.njit(cache=True, nogil=True, boundscheck=False)
def _nearest(features_t, sums, size, idx, vals, q_sum, h_re, h_im, q_re, q_im, g_re, g_im, r_re, r_im,
             weight, harmonic):  # pragma: no cover
    """Nearest stored state by L1 of the cross-colour parts plus ``weight`` x |rotation| (deg).
    The rotation is read from the first angular harmonic (``h``, the query's ``q``); with
    ``harmonic`` > 1, where the two views agree in the first less than ``COHERENT`` (pooled
    phase magnitude over the sum of magnitudes), from that harmonic (``g``, the query's ``r``)."""
    overlap = np.zeros(size, dtype=np.float32)    # float32: the loop below runs 8 states a vector (1.4 -> 1.1 ms at 8,192)
    for j in range(idx.shape[0]):
        row = features_t[idx[j]]
        v = vals[j]
        for k in range(size):
            p = row[k]
            overlap[k] += p if p < v else v
    l1 = np.empty(size, dtype=np.float64)
    first, first_d = -1, np.inf
    for k in range(size):
        d = q_sum + sums[k] - 2.0 * overlap[k]
        l1[k] = d if d > 0.0 else 0.0
        if d < first_d:
            first_d, first = d, k
    if weight == 0.0 or first < 0:
        return first, max(first_d, 0.0)
    q_abs = np.sqrt(q_re * q_re + q_im * q_im)
    best, best_d = -1, np.inf
    for k in range(size):      # the rotation term only where the L1 alone is below the best score
        if l1[k] >= best_d:
            continue
        re, im = 0.0, 0.0
        for p in range(q_re.shape[0]):
            re += h_re[k, p] * q_re[p] + h_im[k, p] * q_im[p]
            im += h_re[k, p] * q_im[p] - h_im[k, p] * q_re[p]
        turn = np.degrees(np.arctan2(im, re)) / 2.0
        if harmonic > 1:
            magnitude = 0.0
            for p in range(q_re.shape[0]):
                magnitude += np.sqrt(h_re[k, p] * h_re[k, p] + h_im[k, p] * h_im[k, p]) * q_abs[p]
            if np.sqrt(re * re + im * im) < COHERENT * magnitude:
                re, im = 0.0, 0.0
                for p in range(r_re.shape[0]):
                    re += g_re[k, p] * r_re[p] + g_im[k, p] * r_im[p]
                    im += g_re[k, p] * r_im[p] - g_im[k, p] * r_re[p]
                turn = np.degrees(np.arctan2(im, re)) / (2.0 * harmonic)
        d = l1[k] + weight * abs(turn)
        if d < best_d:
            best_d, best = d, k
    return best, best_d


class Codebook:
    """Append-only array of ACCHs with nearest-match search on their cross-colour parts."""

    def __init__(self, n_bins: int, metric: str = DEFAULT_STATE_METRIC,
                 threshold: float = DEFAULT_STATE_THRESHOLD, acchs: np.ndarray | None = None,
                 n_colors: int = 20, n_angle_bins: int = 10, budget: int = DEFAULT_STATE_BUDGET,
                 harmonic: int = 1):
        self.harmonic, self.size = 1, 0
        self.n_bins = int(n_bins)
        self.n_colors, self.n_angle_bins = n_colors, n_angle_bins
        n_features = cross_color_part(np.zeros(self.n_bins, np.float32), n_colors, n_angle_bins).shape[0]
        capacity = 64
        self._acchs = np.zeros((capacity, self.n_bins), dtype=np.float32)
        self._features_t = np.zeros((n_features, capacity), dtype=np.float32)
        self._sums = np.zeros(capacity, dtype=np.float64)
        n_cross_pairs = n_features // n_angle_bins
        self._h_re = np.zeros((capacity, n_cross_pairs), dtype=np.float64)
        self._h_im = np.zeros((capacity, n_cross_pairs), dtype=np.float64)
        self._g_re = self._g_im = np.zeros((capacity, 0), dtype=np.float64)   # the harmonic-th (harmonic > 1)
        self.set_rule(metric, threshold, budget, harmonic)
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
        h, g = self._harmonics(f)
        index, dist = _nearest(self._features_t, self._sums, self.size, idx,
                               f[idx].astype(np.float32), float(f.sum(dtype=np.float64)),
                               self._h_re, self._h_im, h.real.copy(), h.imag.copy(),
                               self._g_re, self._g_im, g.real.copy(), g.imag.copy(), self.weight, self.harmonic)
        return int(index), float(dist)

    def set_rule(self, metric: str, threshold: float, budget: int, harmonic: int) -> None:
        """The matching rule; a replica adopts its learner's from every update."""
        if metric not in METRICS:
            raise ValueError(f"codebook metric must be one of {sorted(METRICS)}, got {metric!r}")
        if int(budget) < 1:
            raise ValueError(f"codebook budget must be at least 1 state, got {budget!r}")
        if not (isinstance(harmonic, (int, np.integer)) and 1 <= harmonic <= MAX_STATE_HARMONIC):
            raise ValueError(f"codebook harmonic must be a whole number in 1..{MAX_STATE_HARMONIC}, got {harmonic!r}")
        self.metric, self.weight = metric, METRICS[metric]
        self.threshold, self.budget = float(threshold), int(budget)
        if int(harmonic) != self.harmonic:
            self.harmonic = int(harmonic)
            width = self._h_re.shape[1] if self.harmonic > 1 else 0
            self._g_re = np.zeros((self._h_re.shape[0], width), dtype=np.float64)
            self._g_im = np.zeros_like(self._g_re)
            for k in range(self.size):    # the stored states' harmonic-th harmonics, read afresh
                g = self._harmonics(self._features_t[:, k])[1]
                if g.size:
                    self._g_re[k], self._g_im[k] = g.real, g.imag

    def _harmonics(self, features: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The first and the ``harmonic``-th angular harmonic of every pair (the second empty
        when ``harmonic`` is 1)."""
        first = part_harmonics(features, self.n_angle_bins, 1)
        return first, (part_harmonics(features, self.n_angle_bins, self.harmonic) if self.harmonic > 1
                       else np.zeros(0, np.complex128))

    @property
    def full(self) -> bool:
        return self.size >= self.budget

    def classify(self, acch: np.ndarray) -> tuple[int, int]:
        """(state, nearest): state is the stored ACCH within the threshold (any distance once
        full) or -1 for a new state; nearest is the closest stored one (-1 when empty)."""
        index, dist = self.match(acch)
        return (index if dist <= self.threshold or self.full else -1), index

    def add(self, acch: np.ndarray) -> int:
        if self.size == self._acchs.shape[0]:
            capacity = 2 * self.size
            self._acchs = np.concatenate([self._acchs, np.zeros_like(self._acchs)])
            grown = np.zeros((self._features_t.shape[0], capacity), dtype=np.float32)
            grown[:, :self.size] = self._features_t[:, :self.size]
            self._features_t = grown
            self._sums = np.concatenate([self._sums, np.zeros(self.size)])
            self._h_re = np.concatenate([self._h_re, np.zeros_like(self._h_re)])
            self._h_im = np.concatenate([self._h_im, np.zeros_like(self._h_im)])
            self._g_re = np.concatenate([self._g_re, np.zeros_like(self._g_re)])
            self._g_im = np.concatenate([self._g_im, np.zeros_like(self._g_im)])
        f = self.features(acch)
        self._acchs[self.size] = acch
        self._features_t[:, self.size] = f
        self._sums[self.size] = float(f.sum(dtype=np.float64))
        h, g = self._harmonics(f)
        self._h_re[self.size], self._h_im[self.size] = h.real, h.imag
        if self.harmonic > 1:
            self._g_re[self.size], self._g_im[self.size] = g.real, g.imag
        self.size += 1
        return self.size - 1

    def lookup_or_add(self, acch: np.ndarray) -> tuple[int, int]:
        """(id, nearest): the matching state and nearest = -1, or a new state made from this
        ACCH and the id of the stored state nearest to it (-1 for the very first)."""
        index, nearest = self.classify(acch)
        if index >= 0:
            return index, -1
        return self.add(acch), nearest

    @classmethod
    def compile_search(cls, n_bins: int, metric: str = DEFAULT_STATE_METRIC) -> None:
        """Compile (or load from numba's cache) the search kernel now, so the first real
        lookup of a service does not pay for it."""
        probe = cls(n_bins, metric)
        probe.add(np.zeros(n_bins, np.float32))
        probe.match(np.zeros(n_bins, np.float32))

    def extend(self, first_id: int, acchs: np.ndarray) -> bool:
        """Apply a broadcast delta (or full set). False when it does not follow on (a gap)."""
        acchs = np.asarray(acchs, dtype=np.float32)
        if first_id + acchs.shape[0] > self.budget:
            raise ValueError(f"codebook rows up to {first_id + acchs.shape[0]} exceed the budget of {self.budget} states")
        if acchs.ndim != 2 or acchs.shape[1] != self.n_bins:
            raise ValueError(f"codebook rows must have {self.n_bins} bins, got shape {acchs.shape}")
        if first_id > self.size:
            return False
        for row in acchs[self.size - first_id:]:
            self.add(row)
        return True


def harmonic_for(views, metric: str = DEFAULT_STATE_METRIC,
                 threshold: float = DEFAULT_STATE_THRESHOLD) -> tuple[int, dict[int, tuple[float, float]]]:
    """The angular harmonic the codebook should read rotations from on an object, from its top
    views ``views``: (one pose's view, another view of that pose, the view a roll step on), as
    ACCHs. The lowest harmonic under which one pose is one state and a roll step another (the
    median distance of the second view from the first within ``threshold``, of the third past
    it); where none is, the one that tells them apart best. Also the figures: harmonic ->
    (median distances of the second and the third view, in thresholds)."""
    figures = {}
    for harmonic in range(1, MAX_STATE_HARMONIC + 1):
        spread, turn = [], []
        for view, again, turned in views:
            book = Codebook(len(view), metric, threshold, harmonic=harmonic)
            book.add(view)
            spread.append(book.match(again)[1] / threshold)
            turn.append(book.match(turned)[1] / threshold)
        figures[harmonic] = (float(np.median(spread)), float(np.median(turn)))
    fits = [h for h, (spread, turn) in figures.items() if spread <= 1.0 < turn]
    best = fits[0] if fits else max(figures, key=lambda h: figures[h][1] / max(figures[h][0], 1e-9))
    return best, figures
