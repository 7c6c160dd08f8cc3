"""Distances between ACCHs, pairwise and nearest (the codebook of states has its own fast search).

All three metrics take normalised histograms (each sums to 1):

* ``l1``: sum |a - b|, in [0, 2]. For normalised histograms it equals
  ``2 * (1 - intersection)``, so L1 and histogram intersection rank alike.
* ``intersection``: histogram-intersection *distance* ``1 - sum min(a, b)``, in [0, 1].
* ``chi2``: ``0.5 * sum (a - b)^2 / (a + b)`` over bins where ``a + b > 0``, in [0, 1].
"""

from __future__ import annotations

import numba
import numpy as np

METRICS = ("l1", "intersection", "chi2")


@numba.njit(cache=True, nogil=True, inline="always")
def _pair_distance(a, b, metric_id):  # pragma: no cover - jitted
    total = 0.0
    if metric_id == 0:
        for i in range(a.shape[0]):
            total += abs(a[i] - b[i])
        return total
    if metric_id == 1:
        for i in range(a.shape[0]):
            total += min(a[i], b[i])
        return 1.0 - total
    for i in range(a.shape[0]):
        s = a[i] + b[i]
        if s > 0:
            d = a[i] - b[i]
            total += d * d / s
    return 0.5 * total


@numba.njit(cache=True, nogil=True)
def _pairwise(queries, prototypes, metric_id):  # pragma: no cover - jitted
    out = np.empty((queries.shape[0], prototypes.shape[0]), dtype=np.float64)
    for i in range(queries.shape[0]):
        for k in range(prototypes.shape[0]):
            out[i, k] = _pair_distance(queries[i], prototypes[k], metric_id)
    return out


def _metric_id(metric: str) -> int:
    try:
        return METRICS.index(metric)
    except ValueError:
        raise ValueError(f"unknown ACCH metric {metric!r}; choose one of {', '.join(METRICS)}") from None


def _as_batch(name: str, array: np.ndarray, dim: int | None = None) -> np.ndarray:
    array = np.asarray(array)
    if array.ndim == 1:
        array = array[None, :]
    if array.ndim != 2:
        raise ValueError(f"{name} must be a (N, D) array of ACCHs, got shape {array.shape}")
    if dim is not None and array.shape[1] != dim:
        raise ValueError(f"{name} have {array.shape[1]} bins, expected {dim}")
    if array.dtype.kind != "f":
        raise TypeError(f"{name} must be floating point, got {array.dtype}")
    return np.ascontiguousarray(array, dtype=np.float32)


def distance(a: np.ndarray, b: np.ndarray, metric: str = "l1") -> float:
    """Distance between two ACCHs."""
    q = _as_batch("a", a)
    p = _as_batch("b", b, q.shape[1])
    return float(_pairwise(q, p, _metric_id(metric))[0, 0])


def l1(a: np.ndarray, b: np.ndarray) -> float:
    return distance(a, b, "l1")


def intersection(a: np.ndarray, b: np.ndarray) -> float:
    return distance(a, b, "intersection")


def chi2(a: np.ndarray, b: np.ndarray) -> float:
    return distance(a, b, "chi2")


def pairwise(queries: np.ndarray, prototypes: np.ndarray, metric: str = "l1") -> np.ndarray:
    """(N, D) x (K, D) -> (N, K) float64 distances."""
    q = _as_batch("queries", queries)
    p = _as_batch("prototypes", prototypes, q.shape[1])
    return _pairwise(q, p, _metric_id(metric))


def nearest(queries: np.ndarray, prototypes: np.ndarray,
            metric: str = "l1") -> tuple[np.ndarray, np.ndarray]:
    """For each query ACCH, the index of the nearest prototype and its distance.

    ``queries`` (N, D) or (D,), ``prototypes`` (K, D) with K >= 1. Returns
    ``(index int64 (N,), distance float64 (N,))``; ties go to the lowest index.
    """
    metric_id = _metric_id(metric)
    q = _as_batch("queries", queries)
    p = _as_batch("prototypes", prototypes, q.shape[1])
    if p.shape[0] == 0:
        raise ValueError("nearest needs at least one prototype ACCH")
    d = _pairwise(q, p, metric_id)
    index = d.argmin(axis=1)
    return index.astype(np.int64), d[np.arange(d.shape[0]), index]
