"""Distributed estimate of the swarm distribution (paper Sec. II, "consensus algorithm [27]").

Each agent starts from its own indicator vector ``r_j`` (1 on its bin) and, for ``rounds``
rounds, replaces its estimate by a weighted average of its own and those of its neighbours
within the communication radius (Euclidean, 3-D, m). The weights are the Metropolis-Hastings
weights ``w_ij = 1 / (1 + max(deg_i, deg_j))`` for neighbours and ``w_ii = 1 - sum_j w_ij``:
symmetric and doubly stochastic, so on a connected neighbour graph every estimate converges to
the exact ensemble mean ``F* = (1/N) sum_j r_j`` (a plain "mean of my neighbours" would converge
to a degree-weighted mean instead).

Agents outside every bin (bin ``-1``) take part in the averaging with a zero indicator. Each
agent also averages an "I am in a bin" flag, and its estimate is the ratio of the two averages,
so it converges to the distribution over the agents that are in a bin, like
:func:`guidance.psg.exact_estimate`. An agent that has heard from no agent in a bin has an
all-zero estimate (it is outside every bin itself; PSG does not use its estimate).

The error of an estimate is its 1-norm distance to the exact distribution, ``||F_j - F*||_1``,
reported per agent against ``eps_consensus``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["neighbour_pairs", "metropolis_weights", "ConsensusResult", "consensus_estimate",
           "exact_distribution"]

_CHUNK_ELEMENTS = 2_000_000
_DENSE_MAX_AGENTS = 3000      # up to here one round is a dense (N, N) product; above, per pair


def exact_distribution(bins: np.ndarray, n_bins: int) -> np.ndarray:
    """The ensemble mean (n_bins,) over the agents in a bin (bins ``>= 0``); zeros if none is."""
    b = np.asarray(bins)
    b = b[b >= 0]
    counts = np.bincount(b, minlength=n_bins).astype(float)
    return counts / b.size if b.size else counts


def neighbour_pairs(positions: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Ordered pairs ``(i, j)``, ``i != j``, of agents within ``radius`` m of each other.

    Both directions are listed, sorted by ``i``. Memory is bounded by working on blocks of rows.
    """
    p = np.asarray(positions, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"positions must be (N, 3), got {p.shape}")
    if not radius > 0.0:
        raise ValueError(f"communication radius must be > 0 m, got {radius!r}")
    n = p.shape[0]
    sq = np.sum(p * p, axis=1)
    block = max(1, _CHUNK_ELEMENTS // max(n, 1))
    rows, cols = [], []
    r2 = float(radius) ** 2
    for start in range(0, n, block):
        stop = min(n, start + block)
        d2 = sq[start:stop, None] + sq[None, :] - 2.0 * (p[start:stop] @ p.T)
        i, j = np.nonzero(d2 <= r2)
        i = i + start
        keep = i != j
        rows.append(i[keep])
        cols.append(j[keep])
    if not rows:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    return np.concatenate(rows), np.concatenate(cols)


def metropolis_weights(n: int, i: np.ndarray, j: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Metropolis-Hastings weights for the pairs ``(i, j)``: ``(w_pairs (E,), w_self (n,))``."""
    deg = np.bincount(i, minlength=n)
    w = 1.0 / (1.0 + np.maximum(deg[i], deg[j]))
    w_self = 1.0 - np.bincount(i, weights=w, minlength=n)
    return w, w_self


@dataclass(frozen=True)
class ConsensusResult:
    """Outcome of :func:`consensus_estimate`.

    ``estimates`` (N, n_bins): each agent's estimate of the swarm distribution; ``errors`` (N,):
    ``||F_j - F*||_1``; ``exact`` (n_bins,): F*; ``rounds``: consensus rounds run.
    """

    estimates: np.ndarray
    errors: np.ndarray
    exact: np.ndarray
    rounds: int

    @property
    def max_error(self) -> float:
        """Largest estimate error over the agents in a bin (1-norm)."""
        return float(np.max(self.errors)) if self.errors.size else 0.0

    def within(self, eps_consensus: float) -> bool:
        """True when every agent's estimate is within ``eps_consensus`` (1-norm) of F*."""
        return self.max_error <= eps_consensus


def consensus_estimate(
    bins: np.ndarray,
    n_bins: int,
    positions: np.ndarray,
    radius: float,
    rounds: int,
) -> ConsensusResult:
    """Every agent's estimate of the swarm distribution after ``rounds`` consensus rounds.

    ``bins`` (N,) current bins (-1 = outside), ``positions`` (N, 3) m (who can talk to whom),
    ``radius`` the communication radius in m. ``errors`` are reported for agents in a bin (agents
    outside every bin get error 0: PSG does not use their estimate).
    """
    b = np.asarray(bins)
    n = b.size
    if np.shape(positions) != (n, 3):
        raise ValueError(f"positions must be ({n}, 3), got {np.shape(positions)}")
    if isinstance(rounds, bool) or int(rounds) != rounds or rounds < 0:
        raise ValueError(f"rounds must be an integer >= 0, got {rounds!r}")
    inside = b >= 0
    state = np.zeros((n, n_bins + 1))
    state[np.flatnonzero(inside), b[inside]] = 1.0
    state[:, n_bins] = inside
    i, j = neighbour_pairs(positions, radius)
    w, w_self = metropolis_weights(n, i, j)
    if n <= _DENSE_MAX_AGENTS:
        weights = np.diag(w_self)
        weights[i, j] = w
        for _ in range(int(rounds)):
            state = weights @ state
    else:
        starts = np.flatnonzero(np.r_[True, i[1:] != i[:-1]]) if i.size else i
        owners = i[starts]
        for _ in range(int(rounds)):
            new = w_self[:, None] * state
            if i.size:
                new[owners] += np.add.reduceat(w[:, None] * state[j], starts, axis=0)
            state = new
    flag = state[:, n_bins:]
    estimates = np.divide(state[:, :n_bins], flag, out=np.zeros((n, n_bins)), where=flag > 0.0)
    exact = exact_distribution(b, n_bins)
    errors = np.where(inside, np.abs(estimates - exact).sum(axis=1), 0.0)
    return ConsensusResult(estimates=estimates, errors=errors, exact=exact, rounds=int(rounds))
