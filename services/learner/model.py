"""The learned tabular model behind ``--algo dyna`` (Sutton's Dyna-Q, with full expected backups).

Every real transition (s, a, r, s', terminated) is counted: one edge per distinct
(s, a, s', terminated), holding how often it happened and the sum of its rewards. Planning
sweeps apply the Bellman optimality backup of that empirical model to every (s, a) seen so far:

    Q(s,a) <- sum_e  n_e / N(s,a) * [ rbar_e + gamma * (1 - terminated_e) * max_a' Q(s'_e, a') ]

until the largest change falls below a tolerance (or a sweep budget runs out). Rendering a
step costs milliseconds; a sweep over 10^5 edges costs about a millisecond, so every real
transition is squeezed for all it is worth. Pairs never tried keep their initial Q.
Truncated transitions are not terminal (they bootstrap), as in the Q-learning rule. The value
of a next state is taken over the actions tried there (see ``plan``).
"""

from __future__ import annotations

import numba
import numpy as np

from protocol.messages import N_ACTIONS


@numba.njit(cache=True, nogil=True)
def _sweeps(q, visits, fixed, order, starts, sa, nxt, term, count, rsum, gamma, max_sweeps, tol):  # pragma: no cover
    n_actions = q.shape[1]
    done = 0
    delta = 0.0
    for _ in range(max_sweeps):
        delta = 0.0
        for g in range(starts.shape[0] - 1):
            e0 = order[starts[g]]
            s, a = sa[e0] // n_actions, sa[e0] % n_actions
            if fixed[s]:
                continue
            total, value = 0.0, 0.0
            for k in range(starts[g], starts[g + 1]):
                e = order[k]
                target = rsum[e] / count[e]
                if not term[e]:
                    s2 = nxt[e]
                    best, tried = -np.inf, False     # the value of s': its best *tried* action
                    for b in range(n_actions):
                        if (visits[s2, b] > 0 or fixed[s2]) and q[s2, b] > best:
                            best, tried = q[s2, b], True
                    if not tried:
                        best = q[s2, 0]
                        for b in range(1, n_actions):
                            if q[s2, b] > best:
                                best = q[s2, b]
                    target += gamma * best
                value += count[e] * target
                total += count[e]
            new = value / total
            change = abs(new - q[s, a])
            if change > delta:
                delta = change
            q[s, a] = new
        done += 1
        if delta < tol:
            break
    return done, delta


class TransitionModel:
    """Counts of observed transitions; ``plan`` runs expected-backup sweeps on a Q-table."""

    def __init__(self):
        self._index: dict[tuple[int, int, bool], int] = {}
        self._capacity = 1024
        self.sa = np.zeros(self._capacity, np.int64)     # s * N_ACTIONS + a
        self.next_state = np.zeros(self._capacity, np.int64)
        self.terminated = np.zeros(self._capacity, np.bool_)
        self.count = np.zeros(self._capacity, np.float64)
        self.reward_sum = np.zeros(self._capacity, np.float64)
        self.n_edges = 0
        self._groups: tuple[np.ndarray, np.ndarray] | None = None   # (order, starts), by sa

    def __len__(self) -> int:
        return self.n_edges

    def _grow(self) -> None:
        self._capacity *= 2
        for name in ("sa", "next_state", "terminated", "count", "reward_sum"):
            old = getattr(self, name)
            new = np.zeros(self._capacity, old.dtype)
            new[:old.shape[0]] = old
            setattr(self, name, new)

    def add(self, states, actions, rewards, next_states, terminated) -> None:
        index = self._index
        for s, a, r, s2, done in zip(states.tolist(), actions.tolist(), rewards.tolist(),
                                     next_states.tolist(), terminated.tolist()):
            key = (s * N_ACTIONS + a, s2, done)
            e = index.get(key)
            if e is None:
                if self.n_edges == self._capacity:
                    self._grow()
                e = index[key] = self.n_edges
                self.sa[e], self.next_state[e], self.terminated[e] = key
                self.n_edges += 1
                self._groups = None
            self.count[e] += 1.0
            self.reward_sum[e] += r

    def plan(self, q: np.ndarray, visits: np.ndarray, gamma: float, max_sweeps: int,
             tol: float, fixed: np.ndarray | None = None) -> tuple[int, float]:
        """Sweep the model's backups over ``q`` in place; (sweeps run, last largest change).

        A next state's value is the best Q among the actions tried there (``visits > 0``), or
        among all when none was tried (a ``fixed`` state's, whose values are all known and which
        the sweeps leave as they are, counts as tried): an untried action's Q is a guess (the initialisation,
        or the nearest state's values when the state was made), and letting guesses back up
        through the model spread phantom values that made the greedy controller worse the
        longer it trained."""
        n = self.n_edges
        if n == 0 or max_sweeps <= 0:
            return 0, 0.0
        if self._groups is None:
            order = np.argsort(self.sa[:n], kind="stable")
            keys = self.sa[order]
            starts = np.flatnonzero(np.r_[True, keys[1:] != keys[:-1], True]).astype(np.int64)
            self._groups = (order.astype(np.int64), starts)
        order, starts = self._groups
        if fixed is None:
            fixed = np.zeros(q.shape[0], np.bool_)
        return _sweeps(q, visits, fixed, order, starts, self.sa, self.next_state, self.terminated, self.count,
                       self.reward_sum, float(gamma), int(max_sweeps), float(tol))

    # -- checkpoints ----------------------------------------------------------------------
    def arrays(self) -> dict[str, np.ndarray]:
        n = self.n_edges
        return {"model_sa": self.sa[:n].copy(), "model_next": self.next_state[:n].copy(),
                "model_terminated": self.terminated[:n].copy(), "model_count": self.count[:n].copy(),
                "model_reward_sum": self.reward_sum[:n].copy()}

    def load(self, arrays: dict[str, np.ndarray]) -> None:
        sa, nxt = arrays["model_sa"].astype(np.int64), arrays["model_next"].astype(np.int64)
        term = arrays["model_terminated"].astype(np.bool_)
        count, rsum = arrays["model_count"].astype(np.float64), arrays["model_reward_sum"].astype(np.float64)
        self.__init__()
        while self._capacity < sa.shape[0]:
            self._capacity *= 2
        for name, values in (("sa", sa), ("next_state", nxt), ("terminated", term), ("count", count),
                             ("reward_sum", rsum)):
            column = np.zeros(self._capacity, values.dtype)
            column[:values.shape[0]] = values
            setattr(self, name, column)
        self.n_edges = sa.shape[0]
        self._index = {(int(a), int(b), bool(c)): i for i, (a, b, c) in enumerate(zip(sa, nxt, term))}
