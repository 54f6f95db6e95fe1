"""guidance.psg: Method 1 for a swarm; the paper's Fig. 1 run, the homogeneous chain, damage,
formation change and the distributed estimate (paper Sec. II and IV)."""

from __future__ import annotations

import numpy as np
import pytest

from drones.config import ConfigError, from_table
from guidance.bins import BinGrid
from guidance.formations import load_formation, parse_mask
from guidance.markov import alpha_weights, hellinger_distance, markov_matrix
from guidance.psg import Damage, PsgSettings, psg_step, simulate

GRID = BinGrid.square(5, 5, 2.5)              # Section IV: 5 x 5 bins of 2500 mm
PI_I = load_formation("i_5x5", GRID)          # the "I": 13 bins
TOP_BAR = tuple(GRID.bin_index(4, c) for c in range(5))
SEEDS = (0, 1, 2, 3, 4)
N_AGENTS, ITERATIONS = 200, 35


def _fig1(seed: int, **kwargs):
    return simulate(GRID, PI_I, N_AGENTS, ITERATIONS, np.random.default_rng(seed), **kwargs)


@pytest.mark.parametrize("seed", SEEDS)
def test_fig1_converges_and_settles(seed):
    r = _fig1(seed)
    assert r.hellinger.shape == (ITERATIONS + 1,)
    assert r.hellinger[0] > 0.45                    # uniformly random start over 25 bins
    assert r.hellinger[ITERATIONS] < 0.2
    first = r.transitions[1]
    last5 = r.transitions[ITERATIONS - 4:].mean()
    assert first > 50
    assert last5 < 0.25 * first
    # bookkeeping: counts per iteration add up to the swarm, and match the recorded bins
    assert np.all(r.counts.sum(axis=1) == N_AGENTS)
    np.testing.assert_array_equal(np.bincount(r.bins[-1], minlength=25), r.counts[-1])
    np.testing.assert_array_equal(
        r.transitions[1:], np.count_nonzero(r.bins[1:] != r.bins[:-1], axis=1))
    h = [hellinger_distance(PI_I, c / N_AGENTS) for c in r.counts]
    np.testing.assert_allclose(r.hellinger, h)


@pytest.mark.parametrize("seed", SEEDS)
def test_inhomogeneous_chain_moves_far_less_than_the_homogeneous_one(seed):
    inh = _fig1(seed)
    hom = _fig1(seed, settings=PsgSettings(homogeneous=True))
    np.testing.assert_array_equal(inh.bins[0], hom.bins[0])           # same start
    moves_inh = inh.transitions[25:36].sum()
    moves_hom = hom.transitions[25:36].sum()
    assert 5 * moves_inh <= moves_hom
    assert hom.hellinger[ITERATIONS] < 0.2 and inh.hellinger[ITERATIONS] < 0.2
    assert abs(inh.hellinger[25:].mean() - hom.hellinger[25:].mean()) < 0.1


@pytest.mark.parametrize("seed", SEEDS)
def test_swarm_repairs_itself_after_losing_the_top_bar(seed):
    r = _fig1(seed, damages=[Damage(iteration=20, bins=TOP_BAR, mode="remove")])
    assert np.isin(r.bins[19], TOP_BAR).sum() > 40      # the bar was populated before
    assert N_AGENTS - r.present[20].sum() > 40             # ... and its agents were removed
    assert r.counts[20][list(TOP_BAR)].sum() == 0          # nobody left in the top bar
    assert r.counts[20].sum() == r.present[20].sum()
    assert r.hellinger[19] < 0.2
    assert r.hellinger[20] > 0.4
    assert r.hellinger[ITERATIONS] < 0.2
    assert r.counts[ITERATIONS][list(TOP_BAR)].sum() > 0.25 * r.present[ITERATIONS].sum()
    assert np.all(r.bins[21:, ~r.present[20]] == -1)       # removed agents stay removed


def test_scattered_agents_come_back():
    half = tuple(range(0, N_AGENTS, 2))
    r = _fig1(0, damages=[Damage(iteration=20, agents=half, mode="scatter")])
    assert r.present[-1].all()
    assert r.hellinger[20] > r.hellinger[19] + 0.15
    assert r.hellinger[ITERATIONS] < 0.2
    assert r.transitions[21] > 2 * r.transitions[19]     # the chain wakes up: xi grew


def test_formation_change_mid_run():
    columns = parse_mask("X...X\n" * 5, GRID)             # two side columns, 10 bins
    r = _fig1(1, formation_changes={15: columns})
    assert r.hellinger[14] < 0.2                            # the "I" was formed
    assert hellinger_distance(columns, r.counts[14] / N_AGENTS) > 0.5
    assert r.hellinger[ITERATIONS] < 0.2                    # measured against the new formation
    assert r.counts[ITERATIONS][columns == 0].sum() < 0.1 * N_AGENTS


def test_distributed_estimate_in_the_loop():
    good = _fig1(2, settings=PsgSettings(estimate="consensus", comm_radius=3.0, rounds=50))
    blind = _fig1(2, settings=PsgSettings(estimate="consensus", comm_radius=3.0, rounds=0))
    assert np.isnan(good.consensus_error[0]) and np.all(np.isfinite(good.consensus_error[1:]))
    assert good.hellinger[ITERATIONS] < 0.2
    # with no consensus round each agent only knows itself: xi stays high, the swarm never settles
    assert np.nanmin(blind.xi[1:]) > 0.8
    assert blind.transitions[-5:].mean() > 3 * good.transitions[-5:].mean()
    assert blind.consensus_error[1:].min() > good.consensus_error[-5:].max()
    # enough rounds: the estimates meet eps_consensus in most iterations (the random positions in
    # the bins sometimes leave the neighbour graph badly connected), 50 rounds never do
    many = _fig1(2, settings=PsgSettings(estimate="consensus", comm_radius=3.0, rounds=500,
                                         eps_consensus=0.01))
    assert many.consensus_within_eps[1:].mean() > 0.8
    assert not np.any(good.consensus_error[1:] <= 0.01)
    assert many.hellinger[ITERATIONS] < 0.2


def test_settings_from_a_toml_table():
    s = from_table(PsgSettings, {"estimate": "consensus", "rounds": 30}, "run.toml", "psg")
    assert s == PsgSettings(estimate="consensus", rounds=30)
    with pytest.raises(ConfigError, match=r"run.toml: psg.comm_radius: .*> 0 m"):
        from_table(PsgSettings, {"comm_radius": 0.0}, "run.toml", "psg")
    with pytest.raises(ConfigError, match=r"psg.estimate"):
        from_table(PsgSettings, {"estimate": "oracle"}, "run.toml", "psg")


def _method1_loop(bins, pi, distances, z, f):
    """Method 1 lines 4-10, one agent at a time (the paper's loop), exact estimate f."""
    xi = hellinger_distance(pi, f)
    out = []
    for p, zj in zip(bins, z):
        row = markov_matrix(pi, xi, alpha_weights(distances[p]))[p]
        out.append(int(np.searchsorted(np.cumsum(row), zj, side="right")))
    return np.array(out)


def test_psg_step_is_method_1_for_every_agent():
    rng = np.random.default_rng(7)
    bins = rng.integers(0, 25, 200)
    d = GRID.step_distances()
    targets, xi = psg_step(bins, PI_I, GRID, np.random.default_rng(99))
    z = np.random.default_rng(99).random(200)
    f = np.bincount(bins, minlength=25) / 200
    np.testing.assert_array_equal(targets, _method1_loop(bins, PI_I, d, z, f))
    np.testing.assert_allclose(xi, hellinger_distance(PI_I, f))
    # passing the distance matrix instead of the grid, or the exact estimate explicitly, is the same
    t2, _ = psg_step(bins, PI_I, d, np.random.default_rng(99), estimate=f)
    np.testing.assert_array_equal(t2, targets)


def test_agents_stop_once_the_formation_is_reached():
    bins = np.repeat(np.flatnonzero(PI_I), 3)               # exactly pi: xi = 0, M = I
    targets, xi = psg_step(bins, PI_I, GRID, np.random.default_rng(0))
    np.testing.assert_array_equal(xi, 0.0)
    np.testing.assert_array_equal(targets, bins)


def test_per_agent_estimates_give_per_agent_xi():
    rng = np.random.default_rng(3)
    bins = rng.integers(0, 25, 50)
    est = rng.dirichlet(np.ones(25), size=50)
    _, xi = psg_step(bins, PI_I, GRID, rng, estimate=est)
    np.testing.assert_allclose(xi, hellinger_distance(PI_I, est))
    with pytest.raises(ValueError, match="estimate"):
        psg_step(bins, PI_I, GRID, rng, estimate=est[:10])


def test_agents_outside_every_bin_draw_from_pi():
    n_out = 100_000
    bins = np.r_[np.full(n_out, -1), np.arange(25)]
    targets, xi = psg_step(bins, PI_I, GRID, np.random.default_rng(4))
    assert np.all(xi[:n_out] == 1.0)
    assert np.all(targets >= 0)
    freq = np.bincount(targets[:n_out], minlength=25) / n_out
    assert np.all(freq[PI_I == 0] == 0.0)
    np.testing.assert_allclose(freq, PI_I, atol=5 * np.sqrt(PI_I.max() / n_out))
    # the exact estimate ignores them: the 25 agents in bins are uniform over the grid
    np.testing.assert_allclose(xi[n_out:], hellinger_distance(PI_I, np.full(25, 1 / 25)))
    # a whole swarm outside the grid still gets targets
    t_all, xi_all = psg_step(np.full(5, -1), PI_I, GRID, np.random.default_rng(0))
    assert np.all(PI_I[t_all] > 0) and np.all(xi_all == 1.0)


def test_bad_input():
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="current bins"):
        psg_step(np.array([0, 25]), PI_I, GRID, rng)
    with pytest.raises(ValueError, match="integer"):
        psg_step(np.array([0.0, 1.0]), PI_I, GRID, rng)
    with pytest.raises(ValueError, match="distances"):
        psg_step(np.array([0, 1]), PI_I, np.zeros((4, 4)), rng)
    with pytest.raises(ValueError, match="damage at iteration 40"):
        simulate(GRID, PI_I, 10, 35, rng, damages=[Damage(40, bins=(0,))])
    with pytest.raises(ValueError, match="formation change"):
        simulate(GRID, PI_I, 10, 35, rng, formation_changes={0: PI_I})
    with pytest.raises(ValueError, match="mode"):
        Damage(3, mode="explode")  # type: ignore[arg-type]
