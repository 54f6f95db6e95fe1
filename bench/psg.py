"""Benchmark: one PSG step (Method 1, every agent) for 200 and 10,000 agents, 25 and 400 bins.

The figure is the median wall time of :func:`guidance.psg.psg_step` (exact estimate, eq. (1),
(3), (4), one inverse-CDF draw per agent, kernel built inside the step). The baseline, run in the
same process on the same inputs, is the plain per-agent Python loop of the same maths (for each
agent: alpha of its bin, its row of eq. (3), cumulative sum, inverse CDF), the way Method 1 reads.
Both give the same targets for the same uniform numbers; the bench checks it.

    python bench/psg.py [--repeats-fast 30] [--repeats-loop 3]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from guidance.bins import BinGrid
from guidance.formations import formation_from_weights, load_formation
from guidance.markov import hellinger_distance
from guidance.psg import exact_estimate, psg_step


def loop_step(bins: np.ndarray, pi: np.ndarray, distances: np.ndarray,
              rng: np.random.Generator) -> np.ndarray:
    """Method 1 lines 4-10 one agent at a time (the baseline)."""
    z = rng.random(bins.size)
    xi = hellinger_distance(pi, exact_estimate(bins, pi.size))
    targets = np.empty(bins.size, dtype=np.int64)
    for j in range(bins.size):
        p = bins[j]
        d = distances[p]
        alpha = 1.0 - d / (d.max() + 1.0)
        row = (xi * alpha[p] / (pi @ alpha)) * (pi * alpha)
        row[p] += 1.0 - xi * alpha[p]
        cdf = np.cumsum(row)
        targets[j] = min(int(np.searchsorted(cdf, z[j], side="right")), pi.size - 1)
    return targets


def _formation(grid: BinGrid) -> np.ndarray:
    if grid.n_bins == 25:
        return load_formation("i_5x5", grid)
    row, col, _ = grid.indices(np.arange(grid.n_bins))
    k = grid.rows // 5                    # the "I" scaled up: bars and column k bins thick
    mask = (row < k) | (row >= grid.rows - k) | ((col >= 2 * k) & (col < 3 * k))
    return formation_from_weights(mask.astype(float), grid)


def _median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats-fast", type=int, default=30)
    parser.add_argument("--repeats-loop", type=int, default=3)
    args = parser.parse_args()

    print(f"{'agents':>7} {'bins':>5} {'vectorised ms':>14} {'loop ms':>10} {'ratio':>8}")
    for n_agents in (200, 10_000):
        for side in (5, 20):
            grid = BinGrid.square(side, side, 12.5 / side)
            pi = _formation(grid)
            d = grid.step_distances()
            bins = np.random.default_rng(1).integers(0, grid.n_bins, n_agents)
            fast_t, _ = psg_step(bins, pi, d, np.random.default_rng(2))
            slow_t = loop_step(bins, pi, d, np.random.default_rng(2))
            if not np.array_equal(fast_t, slow_t):
                raise RuntimeError(f"vectorised and loop targets differ ({n_agents} agents, "
                                   f"{grid.n_bins} bins)")
            rng = np.random.default_rng(3)
            fast = _median_time(lambda: psg_step(bins, pi, d, rng), args.repeats_fast)
            slow = _median_time(lambda: loop_step(bins, pi, d, rng), args.repeats_loop)
            print(f"{n_agents:>7} {grid.n_bins:>5} {fast * 1e3:>14.3f} {slow * 1e3:>10.2f} "
                  f"{slow / fast:>7.0f}x")


if __name__ == "__main__":
    main()
