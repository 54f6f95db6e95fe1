"""guidance.consensus: the distributed estimate converges to the exact swarm distribution."""

from __future__ import annotations

import numpy as np
import pytest

import guidance.consensus as consensus
from guidance.bins import BinGrid
from guidance.consensus import consensus_estimate, exact_distribution, neighbour_pairs
from guidance.formations import load_formation

GRID = BinGrid.square(5, 5, 2.5, z_band=(0.5, 2.5))


def _swarm_in_formation(seed: int, n_agents: int = 200):
    rng = np.random.default_rng(seed)
    pi = load_formation("i_5x5", GRID)
    bins = rng.choice(GRID.n_bins, size=n_agents, p=pi)
    return bins, GRID.random_points(bins, rng)


def _connected(n: int, i: np.ndarray, j: np.ndarray) -> bool:
    seen = np.zeros(n, dtype=bool)
    seen[0] = True
    while True:
        grow = seen.copy()
        grow[j[seen[i]]] = True
        if grow.sum() == seen.sum():
            return bool(seen.all())
        seen = grow


@pytest.mark.parametrize("dense", [True, False])
def test_converges_to_the_exact_estimate_as_rounds_grow(dense, monkeypatch):
    if not dense:
        monkeypatch.setattr(consensus, "_DENSE_MAX_AGENTS", 0)     # the per-pair path of big swarms
    bins, pos = _swarm_in_formation(seed=5)
    i, j = neighbour_pairs(pos, 3.0)
    assert _connected(bins.size, i, j)          # the premise: one connected neighbour graph
    exact = exact_distribution(bins, GRID.n_bins)
    errors = []
    for rounds in (0, 1, 5, 25, 100, 400, 1500):
        res = consensus_estimate(bins, GRID.n_bins, pos, 3.0, rounds)
        np.testing.assert_allclose(res.exact, exact)
        # Doubly stochastic weights: the mean of the estimates is F* at every round.
        np.testing.assert_allclose(res.estimates.mean(axis=0), exact, atol=1e-12)
        np.testing.assert_allclose(res.estimates.sum(axis=1), 1.0, atol=1e-12)
        errors.append(res.max_error)
    assert errors[0] == pytest.approx(2.0 - 2.0 * exact[bins].min())  # own indicator vs F*
    assert all(b <= a + 1e-12 for a, b in zip(errors, errors[1:]))
    assert errors[-1] < 1e-6
    assert errors[3] < 0.5 * errors[0]
    assert errors[4] < 0.2 * errors[0]
    res = consensus_estimate(bins, GRID.n_bins, pos, 3.0, 1500)
    assert res.within(1e-6) and not consensus_estimate(bins, GRID.n_bins, pos, 3.0, 100).within(0.1)


def test_disconnected_groups_agree_only_among_themselves():
    # two groups 20 m apart, radius 3 m: each converges to its own distribution, not to F*
    bins = np.array([0] * 10 + [1] * 10 + [24] * 20)
    pos = np.zeros((40, 3))
    pos[20:, 0] = 20.0
    res = consensus_estimate(bins, 25, pos, 3.0, 200)
    np.testing.assert_allclose(res.estimates[0, [0, 1]], [0.5, 0.5], atol=1e-9)
    np.testing.assert_allclose(res.estimates[30, 24], 1.0, atol=1e-9)
    np.testing.assert_allclose(res.exact[[0, 1, 24]], [0.25, 0.25, 0.5])
    assert res.max_error == pytest.approx(1.0, abs=1e-8)
    assert not res.within(0.1)


def test_agents_outside_every_bin_relay_but_do_not_count():
    # a chain of 3 agents: bin 0, outside (relay), bin 3; the relay carries the information
    bins = np.array([0, -1, 3])
    pos = np.array([[0.0, 0, 0], [2.0, 0, 0], [4.0, 0, 0]])
    res = consensus_estimate(bins, 4, pos, 2.5, 300)
    np.testing.assert_allclose(res.exact, [0.5, 0, 0, 0.5])
    np.testing.assert_allclose(res.estimates[[0, 2]], [[0.5, 0, 0, 0.5]] * 2, atol=1e-9)
    assert res.errors[1] == 0.0
    # an isolated outside agent has heard from nobody in a bin: all-zero estimate
    alone = consensus_estimate(np.array([0, -1]), 2, np.array([[0.0, 0, 0], [9.0, 0, 0]]), 1.0, 5)
    np.testing.assert_array_equal(alone.estimates[1], [0.0, 0.0])


def test_neighbour_pairs_match_brute_force_in_blocks(monkeypatch):
    rng = np.random.default_rng(1)
    pos = rng.uniform(0.0, 10.0, (150, 3))
    d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    expect = {(a, b) for a, b in zip(*np.nonzero(d <= 2.0)) if a != b}
    monkeypatch.setattr(consensus, "_CHUNK_ELEMENTS", 1000)   # force many blocks
    i, j = neighbour_pairs(pos, 2.0)
    assert set(zip(i.tolist(), j.tolist())) == expect
    assert np.all(np.diff(i) >= 0)


def test_bad_input():
    with pytest.raises(ValueError, match="positions"):
        consensus_estimate(np.array([0, 1]), 2, np.zeros((3, 3)), 1.0, 1)
    with pytest.raises(ValueError, match="rounds"):
        consensus_estimate(np.array([0, 1]), 2, np.zeros((2, 3)), 1.0, -1)
    with pytest.raises(ValueError, match="radius"):
        neighbour_pairs(np.zeros((2, 3)), 0.0)
