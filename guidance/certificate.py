"""Exact continuous-time separation certificate of piecewise-polynomial trajectories.

Two agents flying :class:`guidance.trajectory.Trajectory` plans (constant acceleration between
knots: position quadratic in time) are *certified* on ``[t_from, t_to]`` when the minimum over
time of their distance, in the scaled metric

    rho(d) = sqrt((dx^2 + dy^2) / R^2 + dz^2 / Rz^2)      (world frame, m)

is at least 1: the ellipsoid of horizontal radius ``R`` and vertical radius ``Rz`` (downwash; the
paper's sphere when ``Rz = R``) around one agent never contains the other. Results are reported as
``R * rho`` (m), the *scaled separation*: the Euclidean distance when ``Rz = R``.

**Exact, not sampled.** Every trajectory is re-expressed on the union of all knot times in the
window, so that on each interval every agent's position is one quadratic. The squared scaled
distance of a pair on an interval of length ``h`` is then a quartic in time; its minimum on the
closed interval is at an end or at a real root of its derivative (a cubic), found as the
eigenvalues of the companion matrix (batched over every pair and interval at once) and polished by
Newton steps on the cubic. An interval whose relative acceleration moves the pair by less than
``1e-6 m`` is treated as straight-line motion and that bound is subtracted from the result, so the
reported separation never exceeds the true one by more than rounding.

**Near pairs only.** The window is cut into blocks of ``block_s`` seconds; each agent's exact
axis-aligned bounding box per block (ends plus the interior extremum of every axis) goes into a
k-d tree, and only pairs of boxes closer than the examination distance are solved exactly, interval
by interval. At 200 agents this leaves a few hundred pairs of a block instead of 19,900.

Before its first knot a trajectory is at its first position, after its last it holds the last
position (as :meth:`Trajectory.sample` does for positions).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from guidance.trajectory import Trajectory

__all__ = ["Certificate", "certify", "certify_bars", "min_separation"]

_STRAIGHT_M = 1e-6  # m: below this deviation from a straight line, an interval is linear
_NEWTON_STEPS = 3


@dataclass(frozen=True)
class Certificate:
    """Result of :func:`certify` over ``[t_from, t_to]`` s.

    ``pairs`` (C, 2) int, ``i < j``: the pairs that come closer than ``radius`` in the scaled
    metric; ``times`` (C,) s: when each is closest; ``separations`` (C,) m: the scaled separation
    ``R * rho`` there. ``closest_*``: the closest approach among every pair examined (every pair
    whose bounding boxes came within ``examined_within`` m); ``closest_separation`` is ``inf`` when
    no pair came that close.
    """

    radius: float
    vertical_radius: float
    t_from: float
    t_to: float
    pairs: np.ndarray
    times: np.ndarray
    separations: np.ndarray
    closest_pair: tuple[int, int] | None
    closest_time: float
    closest_separation: float
    examined_pairs: int
    examined_within: float

    @property
    def ok(self) -> bool:
        """True when no pair comes closer than ``radius``: the set of plans is certified."""
        return self.pairs.shape[0] == 0

    def agents(self) -> np.ndarray:
        """Sorted indices of the agents in at least one conflicting pair."""
        return np.unique(self.pairs.reshape(-1))

    def partners(self, i: int) -> np.ndarray:
        """Agents that agent ``i`` conflicts with."""
        rows = np.any(self.pairs == i, axis=1)
        other = self.pairs[rows]
        return np.sort(np.where(other[:, 0] == i, other[:, 1], other[:, 0]))

    def summary(self) -> str:
        """One line for logs and reports."""
        if self.ok:
            close = ("" if not np.isfinite(self.closest_separation)
                     else f", closest {self.closest_separation:.3f} m")
            return f"certified on [{self.t_from:.2f}, {self.t_to:.2f}] s{close}"
        k = int(np.argmin(self.separations))
        i, j = self.pairs[k]
        return (f"{self.pairs.shape[0]} pairs closer than {self.radius:.3f} m; worst {i}-{j} "
                f"{self.separations[k]:.3f} m at {self.times[k]:.2f} s")


@dataclass(frozen=True)
class _Pieces:
    """Every agent on the common interval grid: start times ``u`` (I,), lengths ``h`` (I,), and
    per agent and interval position, velocity, acceleration at the interval start (N, I, 3),
    in scaled coordinates (z multiplied by R / Rz)."""

    u: np.ndarray
    h: np.ndarray
    p: np.ndarray
    v: np.ndarray
    a: np.ndarray


def certify(
    trajectories: Sequence[Trajectory],
    radius: float,
    vertical_radius: float | None = None,
    *,
    t_from: float,
    t_to: float = np.inf,
    among: np.ndarray | None = None,
    include: np.ndarray | None = None,
    examine_within: float | None = None,
    block_s: float = 0.5,
) -> Certificate:
    """Certify every pair of ``trajectories`` on ``[t_from, t_to]`` s (``t_to`` inf: until every
    trajectory is at rest) against ``radius`` m horizontally and ``vertical_radius`` m vertically
    (default ``radius``: a sphere).

    ``include`` (N,) bool: the agents taking part (default all); ``among`` (N,) bool: only pairs
    with at least one agent in it are checked (new plans against everything flown). Pairs whose
    bounding boxes come within ``examine_within`` m (default ``radius``) are solved exactly.
    """
    rz = float(radius if vertical_radius is None else vertical_radius)
    radius = float(radius)
    if not (radius > 0.0 and rz > 0.0):
        raise ValueError(f"radii must be positive, got {radius} m and {rz} m")
    n = len(trajectories)
    thr = radius if examine_within is None else float(examine_within)
    inc = np.ones(n, bool) if include is None else np.asarray(include, bool).reshape(n)
    amg = np.ones(n, bool) if among is None else np.asarray(among, bool).reshape(n)
    idx = np.flatnonzero(inc)
    t_end = max((trajectories[i].t_end for i in idx), default=t_from)
    t_to = float(min(t_to, max(t_end, t_from)))
    empty = Certificate(radius, rz, float(t_from), t_to, np.zeros((0, 2), int), np.zeros(0),
                        np.zeros(0), None, np.nan, np.inf, 0, thr)
    if idx.size < 2 or not np.any(amg[idx]):
        return empty
    pieces = _pieces([trajectories[i] for i in idx], float(t_from), t_to, radius / rz)
    return _solve(pieces, idx, amg[idx], empty, block_s)


def certify_bars(
    trajectories: Sequence[Trajectory],
    bars_xy: np.ndarray,
    radius: float,
    *,
    t_from: float,
    t_to: float = np.inf,
    include: np.ndarray | None = None,
    block_s: float = 0.5,
) -> Certificate:
    """Certify ``trajectories`` against vertical bars (infinite cylinders of ``radius`` m about the
    axes ``bars_xy`` (M, 2) m): the same exact minimum of the *horizontal* distance. In the result
    a pair is ``(agent, bar)``; ``vertical_radius`` is inf."""
    bars = np.asarray(bars_xy, dtype=float).reshape(-1, 2)
    n = len(trajectories)
    inc = np.ones(n, bool) if include is None else np.asarray(include, bool).reshape(n)
    idx = np.flatnonzero(inc)
    t_end = max((trajectories[i].t_end for i in idx), default=t_from)
    t_to = float(min(t_to, max(t_end, t_from)))
    empty = Certificate(float(radius), np.inf, float(t_from), t_to, np.zeros((0, 2), int),
                        np.zeros(0), np.zeros(0), None, np.nan, np.inf, 0, float(radius))
    if idx.size == 0 or bars.shape[0] == 0:
        return empty
    posts = [Trajectory.hold(t_from, np.r_[b, 0.0]) for b in bars]
    pieces = _pieces([trajectories[i] for i in idx] + posts, float(t_from), t_to, 0.0)
    among = np.r_[np.zeros(idx.size, bool), np.ones(bars.shape[0], bool)]
    # rows past the agents are bars: map them back to bar numbers
    labels = np.r_[idx, np.arange(bars.shape[0])]
    cert = _solve(pieces, labels, among, empty, block_s, cross=True)
    return cert


def _solve(pieces: _Pieces, labels: np.ndarray, among: np.ndarray, empty: Certificate,
           block_s: float, cross: bool = False) -> Certificate:
    """Candidates, exact minima, and the per-pair closest approach, as a :class:`Certificate`
    (rows of ``pieces`` named by ``labels``)."""
    radius, thr = empty.radius, empty.examined_within
    cand = _candidate_intervals(pieces, thr, block_s, among, cross)
    if cand is None:
        return empty
    pi, pj, k = cand
    idx = labels
    tau, sep = _closest_on_intervals(pieces, pi, pj, k)
    # Per pair: the closest interval.
    key = pi * idx.size + pj
    order = np.lexsort((sep, key))
    first = np.ones(order.size, bool)
    first[1:] = key[order][1:] != key[order][:-1]
    best = order[first]
    bi, bj = idx[pi[best]], idx[pj[best]]
    bt = pieces.u[k[best]] + tau[best]
    bs = sep[best]
    w = int(np.argmin(bs))
    bad = bs < radius
    return Certificate(radius, empty.vertical_radius, empty.t_from, empty.t_to,
                       np.stack([bi[bad], bj[bad]], axis=1).astype(int), bt[bad], bs[bad],
                       (int(bi[w]), int(bj[w])), float(bt[w]), float(bs[w]), int(best.size), thr)


def min_separation(a: Trajectory, b: Trajectory, radius: float,
                   vertical_radius: float | None = None, *, t_from: float,
                   t_to: float = np.inf) -> tuple[float, float]:
    """Exact closest approach of two trajectories on ``[t_from, t_to]``: ``(time s, scaled
    separation m)`` (the Euclidean distance when ``vertical_radius`` is ``radius`` or None)."""
    c = certify([a, b], radius, vertical_radius, t_from=t_from, t_to=t_to,
                examine_within=np.inf)
    return c.closest_time, c.closest_separation


# ---------------------------------------------------------------------------- internals
def _pieces(trajs: Sequence[Trajectory], t_from: float, t_to: float, zscale: float) -> _Pieces:
    knots = np.concatenate([tr.times for tr in trajs])
    inner = knots[(knots > t_from) & (knots < t_to)]
    grid = np.unique(np.concatenate([[t_from], inner, [t_to]]))
    if grid.size == 1:  # a single instant: one interval of zero length
        grid = np.array([t_from, t_from])
    u, h = grid[:-1], np.diff(grid)
    n, m = len(trajs), u.size
    p, v, a = np.zeros((n, m, 3)), np.zeros((n, m, 3)), np.zeros((n, m, 3))
    groups: dict[bytes, list[int]] = {}  # trajectories on the same knots, evaluated together
    for r, tr in enumerate(trajs):
        groups.setdefault(tr.times.tobytes(), []).append(r)
    for rows in groups.values():
        times = trajs[rows[0]].times
        k = np.searchsorted(times, u, side="right") - 1
        moving = ((k >= 0) & (k < times.size - 1))[None, :, None]
        kk = np.clip(k, 0, times.size - 1)
        tau = np.where(moving[0], (u - times[kk])[:, None], 0.0)[None]
        acc = np.where(moving, np.stack([trajs[r].accelerations for r in rows])[:, kk], 0.0)
        vel = np.where(moving, np.stack([trajs[r].velocities for r in rows])[:, kk], 0.0)
        p[rows] = (np.stack([trajs[r].positions for r in rows])[:, kk] + tau * vel
                   + 0.5 * tau**2 * acc)
        v[rows] = vel + tau * acc
        a[rows] = acc
    scale = np.array([1.0, 1.0, zscale])
    return _Pieces(u, h, p * scale, v * scale, a * scale)


def _interval_boxes(pc: _Pieces) -> tuple[np.ndarray, np.ndarray]:
    """Exact bounding boxes (N, I, 3) of every agent on every interval: both ends and the
    interior extremum of each axis."""
    h = pc.h[None, :, None]
    end = pc.p + pc.v * h + 0.5 * pc.a * h**2
    with np.errstate(divide="ignore", invalid="ignore"):
        ts = np.where(pc.a != 0.0, -pc.v / pc.a, 0.0)
    ts = np.clip(ts, 0.0, h)
    mid = pc.p + pc.v * ts + 0.5 * pc.a * ts**2
    return np.minimum(np.minimum(pc.p, end), mid), np.maximum(np.maximum(pc.p, end), mid)


def _box_gap(lo_i: np.ndarray, hi_i: np.ndarray, lo_j: np.ndarray, hi_j: np.ndarray) -> np.ndarray:
    gap = np.maximum(0.0, np.maximum(lo_j - hi_i, lo_i - hi_j))
    return np.linalg.norm(gap, axis=-1)


def _candidate_intervals(pc: _Pieces, thr: float, block_s: float, among: np.ndarray,
                         cross: bool = False):
    """(pair i, pair j, interval k) arrays of the pair-intervals whose boxes come within ``thr``,
    ``i < j``, at least one of them in ``among`` (exactly one when ``cross``); None when there
    are none."""
    lo, hi = _interval_boxes(pc)
    n = lo.shape[0]
    block = np.floor((pc.u - pc.u[0]) / max(block_s, 1e-9)).astype(int)
    starts = np.flatnonzero(np.r_[True, block[1:] != block[:-1]])
    blo = np.minimum.reduceat(lo, starts, axis=1)  # (N, B, 3)
    bhi = np.maximum.reduceat(hi, starts, axis=1)
    ends = np.r_[starts[1:], pc.u.size]
    out_i, out_j, out_k = [], [], []
    for b in range(starts.size):
        c = 0.5 * (blo[:, b] + bhi[:, b])
        half = 0.5 * np.linalg.norm(bhi[:, b] - blo[:, b], axis=1)
        reach = 2.0 * float(half.max()) + thr if np.isfinite(thr) else np.inf
        if np.isfinite(reach):
            pairs = cKDTree(c).query_pairs(reach, output_type="ndarray")
        else:
            pairs = np.stack(np.triu_indices(n, 1), axis=1)
        if pairs.size == 0:
            continue
        i, j = pairs[:, 0], pairs[:, 1]
        keep = (among[i] != among[j]) if cross else (among[i] | among[j])
        keep &= _box_gap(blo[i, b], bhi[i, b], blo[j, b], bhi[j, b]) < thr
        i, j = i[keep], j[keep]
        if i.size == 0:
            continue
        ks = np.arange(starts[b], ends[b])
        ii, kk = np.repeat(i, ks.size), np.tile(ks, i.size)
        jj = np.repeat(j, ks.size)
        near = _box_gap(lo[ii, kk], hi[ii, kk], lo[jj, kk], hi[jj, kk]) < thr
        out_i.append(ii[near])
        out_j.append(jj[near])
        out_k.append(kk[near])
    if not out_i or sum(x.size for x in out_i) == 0:
        return None
    i, j = np.concatenate(out_i), np.concatenate(out_j)
    swap = i > j
    i, j = np.where(swap, j, i), np.where(swap, i, j)
    return i, j, np.concatenate(out_k)


def _closest_on_intervals(pc: _Pieces, i: np.ndarray, j: np.ndarray,
                          k: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact minimum of the scaled distance of pairs ``(i, j)`` on intervals ``k``: the offset
    into the interval (s) and the separation (m), both (M,)."""
    h = pc.h[k]
    d0 = pc.p[i, k] - pc.p[j, k]
    # Normalised time s = tau / h in [0, 1]: d(s) = d0 + w s + q s^2.
    w = (pc.v[i, k] - pc.v[j, k]) * h[:, None]
    q = 0.5 * (pc.a[i, k] - pc.a[j, k]) * (h**2)[:, None]
    qn = np.linalg.norm(q, axis=1)
    straight = qn < _STRAIGHT_M
    q = np.where(straight[:, None], 0.0, q)
    # d.d' / 2 = c3 s^3 + c2 s^2 + c1 s + c0
    c3 = 2.0 * np.einsum("ij,ij->i", q, q)
    c2 = 3.0 * np.einsum("ij,ij->i", w, q)
    c1 = np.einsum("ij,ij->i", w, w) + 2.0 * np.einsum("ij,ij->i", d0, q)
    c0 = np.einsum("ij,ij->i", d0, w)
    cand = [np.zeros_like(h), np.ones_like(h)]
    # straight (or no relative motion): the foot of the perpendicular
    ww = np.einsum("ij,ij->i", w, w)
    with np.errstate(divide="ignore", invalid="ignore"):
        cand.append(np.where(straight & (ww > 0.0), -c0 / ww, 0.0))
    curved = np.flatnonzero(~straight)
    if curved.size:
        comp = np.zeros((curved.size, 3, 3))
        comp[:, 0, 0] = -c2[curved] / c3[curved]
        comp[:, 0, 1] = -c1[curved] / c3[curved]
        comp[:, 0, 2] = -c0[curved] / c3[curved]
        comp[:, 1, 0] = comp[:, 2, 1] = 1.0
        roots = np.real(np.linalg.eigvals(comp))  # complex roots add harmless candidates
        for r in range(3):
            raw = np.zeros_like(h)
            raw[curved] = roots[:, r]
            polished = np.zeros_like(h)
            polished[curved] = _polish(roots[:, r], c3[curved], c2[curved], c1[curved],
                                       c0[curved])
            cand += [raw, polished]
    s_all = np.clip(np.stack(cand, axis=1), 0.0, 1.0)  # (M, C)
    d = d0[:, None] + w[:, None] * s_all[..., None] + q[:, None] * (s_all**2)[..., None]
    dist = np.linalg.norm(d, axis=2)
    best = np.argmin(dist, axis=1)
    rows = np.arange(h.size)
    sep = dist[rows, best] - np.where(straight, qn, 0.0)
    return s_all[rows, best] * h, np.maximum(sep, 0.0)


def _polish(s: np.ndarray, c3: np.ndarray, c2: np.ndarray, c1: np.ndarray,
            c0: np.ndarray) -> np.ndarray:
    """Newton steps on the cubic from the eigenvalue estimates, kept inside [0, 1]."""
    s = np.clip(s, 0.0, 1.0)
    for _ in range(_NEWTON_STEPS):
        g = ((c3 * s + c2) * s + c1) * s + c0
        dg = (3.0 * c3 * s + 2.0 * c2) * s + c1
        with np.errstate(divide="ignore", invalid="ignore"):
            step = np.where(np.abs(dg) > 1e-300, g / dg, 0.0)
        s = np.clip(s - step, 0.0, 1.0)
    return s
