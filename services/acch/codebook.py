"""The codebook of states: stored ACCHs, the paper's "closest match amongst the stored ACCH's".

The learner owns it and grows it online; actors keep replicas from its broadcasts; the
evaluation loads it from a checkpoint. Ids are append-only, so an id means the same state
everywhere for ever. A new ACCH farther than ``threshold`` from every stored one becomes a
state, until ``budget`` states are stored; from then on every ACCH is matched to its nearest
state, however far. The learner sends its metric, threshold, budget and harmonic with every
update, so replicas decide exactly as it does.

Metrics (``METRICS``): the L1 distance between the ACCHs' cross-colour parts
(``cross_color_part``), plus a weight per degree of the rotation read between them
(``rotation.part_harmonics``): 0 (``cross_l1``), 0.08 (``cross_l1_rot``), 0.12
(``cross_l1_rot_fine``, the default). Why these, with the measurements: docs/codebook.md.
The rotation is read from the angular histograms' ``harmonic``-th harmonic (1: unambiguous over
a half turn): an object whose top carries little of the first (a square white lid: every edge
repeats a quarter turn on) has it read from the one it carries (``harmonic_for`` decides,
``AcchServoEnv.state_harmonic`` per object; docs/codebook.md).

Elevations (``elevations``: 1, or ``ELEVATION_BANDS``, the default recipe's): a state may know
the arm's commanded elevation, which the arm knows from its own joints. Then a state is a stored
ACCH *at* one of the commanded elevations 0, 5, ..., 90, and its Q-table row is ``row(id,
elevation)`` = id x 19 + elevation / 5. The search, the budget, the threshold and the stored
ACCHs are the views' (one search per step, as before); what the elevation adds is that one
view seen at elevations 75 and 85 has values for each, where a state of the view alone held the
mean of both (docs/objects.md, "The misses"). The learner sends ``elevations`` with every
update, so replicas and checkpoints file their rows alike.

Search: L1 of non-negative vectors is ``|a| + |b| - 2 sum min(a, b)``, and the sum needs only
the query's non-zero bins, so the stored features are kept bin-major and the kernel walks the
query's non-zeros across all states at once; the rotation term is computed only for states
whose L1 alone is below the best score found so far. ``match_among(acch, among)`` finds, in the
same single pass, the nearest of the states a mask marks too (the greedy controller's: the
states whose row at the arm's elevation training learned, ``services/evaluation/policy.py``).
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
ELEVATION_STEP_DEG = 5.0     # the arm's rise: its commanded elevations lie on this grid
ELEVATION_BANDS = 19         # 0, 5, ..., 90 deg


def elevations_filed(n_states: int, n_rows: int, default: int = 1) -> int:
    """How a table of ``n_rows`` rows over ``n_states`` states files them: one row per state (1)
    or one per state and elevation (``ELEVATION_BANDS``); ``default`` for an empty one. ValueError
    for neither."""
    if n_states == 0 and n_rows == 0:
        return default
    if n_rows == n_states:
        return 1
    if n_rows == n_states * ELEVATION_BANDS:
        return ELEVATION_BANDS
    raise ValueError(f"{n_rows} Q-table rows fit neither {n_states} states nor {n_states} states x "
                     f"{ELEVATION_BANDS} elevations")


def elevation_band(elevation_deg: float) -> int:
    """The band of a commanded elevation (deg): 0 for 0 deg .. 18 for 90."""
    return int(min(ELEVATION_BANDS - 1, max(0, round(float(elevation_deg) / ELEVATION_STEP_DEG))))


@numba.njit(cache=True, nogil=True, boundscheck=False)
def _nearest(features_t, sums, size, idx, vals, q_sum, h_re, h_im, q_re, q_im, weight, harmonic, among):  # pragma: no cover
    """Nearest stored state by L1 of the cross-colour parts plus ``weight`` x |rotation| (deg),
    the rotation read from the ``harmonic``-th angular harmonic; and the nearest of the states
    ``among`` marks: (state, distance, state among, distance)."""
    overlap = np.zeros(size, dtype=np.float32)    # float32: the loop below runs 8 states a vector (1.4 -> 1.1 ms at 8,192)
    for j in range(idx.shape[0]):
        row = features_t[idx[j]]
        v = vals[j]
        for k in range(size):
            p = row[k]
            overlap[k] += p if p < v else v
    l1 = np.empty(size, dtype=np.float64)
    first, first_d, first_in, first_in_d = -1, np.inf, -1, np.inf
    for k in range(size):
        d = q_sum + sums[k] - 2.0 * overlap[k]
        l1[k] = d if d > 0.0 else 0.0
        if d < first_d:
            first_d, first = d, k
        if d < first_in_d and among[k]:
            first_in_d, first_in = d, k
    if weight == 0.0 or first < 0:
        return first, max(first_d, 0.0), first_in, max(first_in_d, 0.0)
    best, best_d, best_in, best_in_d = -1, np.inf, -1, np.inf
    for k in range(size):      # the rotation term only where the L1 alone is below a best score
        if l1[k] >= best_d and (l1[k] >= best_in_d or not among[k]):
            continue
        re, im = 0.0, 0.0
        for p in range(q_re.shape[0]):
            re += h_re[k, p] * q_re[p] + h_im[k, p] * q_im[p]
            im += h_re[k, p] * q_im[p] - h_im[k, p] * q_re[p]
        d = l1[k] + weight * abs(np.degrees(np.arctan2(im, re)) / (2.0 * harmonic))
        if d < best_d:
            best_d, best = d, k
        if d < best_in_d and among[k]:
            best_in_d, best_in = d, k
    return best, best_d, best_in, best_in_d


class Codebook:
    """Append-only array of ACCHs with nearest-match search on their cross-colour parts."""

    def __init__(self, n_bins: int, metric: str = DEFAULT_STATE_METRIC,
                 threshold: float = DEFAULT_STATE_THRESHOLD, acchs: np.ndarray | None = None,
                 n_colors: int = 20, n_angle_bins: int = 10, budget: int = DEFAULT_STATE_BUDGET,
                 harmonic: int = 1, elevations: int = 1):
        self.harmonic, self.elevations = 1, 1
        self.size = 0
        self.set_rule(metric, threshold, budget, harmonic, elevations)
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
        self._everyone = np.ones(capacity, dtype=np.bool_)
        if acchs is not None and len(acchs):
            self.extend(0, acchs)

    @property
    def acchs(self) -> np.ndarray:
        return self._acchs[:self.size]

    def __len__(self) -> int:
        return self.size

    @property
    def n_rows(self) -> int:
        """Q-table rows of the stored states: one per state and commanded elevation."""
        return self.size * self.elevations

    def row(self, state: int, elevation_deg: float | None = None) -> int:
        """The Q-table row of ``state`` at the arm's commanded ``elevation_deg`` (the state
        itself when states do not know the elevation); -1 for -1."""
        if state < 0 or self.elevations == 1:
            return state
        if elevation_deg is None:
            raise ValueError("this codebook's states know the arm's commanded elevation: give it")
        return state * self.elevations + elevation_band(elevation_deg)

    def rows(self, states: np.ndarray, elevations_deg: np.ndarray) -> np.ndarray:
        """``row`` of each state (>= 0) at each commanded elevation."""
        states = np.asarray(states, np.int64)
        if self.elevations == 1:
            return states
        bands = np.clip(np.rint(np.asarray(elevations_deg, np.float64) / ELEVATION_STEP_DEG), 0, ELEVATION_BANDS - 1)
        return states * self.elevations + bands.astype(np.int64)

    def features(self, acch: np.ndarray) -> np.ndarray:
        return cross_color_part(acch, self.n_colors, self.n_angle_bins)

    def match(self, acch: np.ndarray) -> tuple[int, float]:
        """(id, distance) of the nearest stored ACCH; (-1, inf) when the codebook is empty."""
        return self.match_among(acch, self._everyone)[:2]

    def match_among(self, acch: np.ndarray, among: np.ndarray) -> tuple[int, float, int, float]:
        """(id, distance) of the nearest stored ACCH and (id, distance) of the nearest of the
        states ``among`` marks (a boolean per state), in one search; -1 and inf where there is none."""
        if among is not self._everyone and (among.shape != (self.size,) or among.dtype != np.bool_):
            raise ValueError(f"among must be a boolean per stored state ({self.size}), got {among.dtype} {among.shape}")
        if self.size == 0:
            return -1, float("inf"), -1, float("inf")
        f = self.features(acch)
        idx = np.flatnonzero(f)
        h = part_harmonics(f, self.n_angle_bins, self.harmonic) if self.weight else np.zeros(0, np.complex128)
        index, dist, index_in, dist_in = _nearest(
            self._features_t, self._sums, self.size, idx, f[idx].astype(np.float32), float(f.sum(dtype=np.float64)),
            self._h_re, self._h_im, h.real.copy(), h.imag.copy(), self.weight, self.harmonic, among)
        return int(index), float(dist), int(index_in), float(dist_in)

    def set_rule(self, metric: str, threshold: float, budget: int, harmonic: int,
                 elevations: int | None = None) -> None:
        """The matching rule; a replica adopts its learner's from every update (``elevations``
        None: as it is; it can change only while the codebook is empty)."""
        if metric not in METRICS:
            raise ValueError(f"codebook metric must be one of {sorted(METRICS)}, got {metric!r}")
        if int(budget) < 1:
            raise ValueError(f"codebook budget must be at least 1 state, got {budget!r}")
        if not (isinstance(harmonic, (int, np.integer)) and 1 <= harmonic <= MAX_STATE_HARMONIC):
            raise ValueError(f"codebook harmonic must be a whole number in 1..{MAX_STATE_HARMONIC}, got {harmonic!r}")
        if elevations is not None and int(elevations) != self.elevations:
            if int(elevations) not in (1, ELEVATION_BANDS):
                raise ValueError(f"codebook elevations must be 1 or {ELEVATION_BANDS}, got {elevations!r}")
            if self.size:
                raise ValueError("a codebook's elevations cannot change once it holds states")
            self.elevations = int(elevations)
        self.metric, self.weight = metric, METRICS[metric]
        self.threshold, self.budget = float(threshold), int(budget)
        if int(harmonic) != self.harmonic:
            self.harmonic = int(harmonic)
            for k in range(self.size):    # the stored states' harmonics, read afresh
                h = part_harmonics(self._features_t[:, k], self.n_angle_bins, self.harmonic)
                self._h_re[k], self._h_im[k] = h.real, h.imag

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
            self._everyone = np.ones(capacity, dtype=np.bool_)
        f = self.features(acch)
        self._acchs[self.size] = acch
        self._features_t[:, self.size] = f
        self._sums[self.size] = float(f.sum(dtype=np.float64))
        h = part_harmonics(f, self.n_angle_bins, self.harmonic)
        self._h_re[self.size], self._h_im[self.size] = h.real, h.imag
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
