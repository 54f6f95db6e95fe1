"""Simulated VICON motion capture: late, noisy and gappy poses of N rigid bodies.

A real motion-capture system strobes its cameras at a fixed rate, reconstructs every tracked body
of a frame, and streams the whole frame to the ground computer (the DataStream SDK, then a ROS
bridge such as ``vicon_bridge``). This module reproduces what the ground side sees:

- **rate**: frames on the nominal schedule ``k / rate_hz`` (k = 0, 1, ...) of simulated time. A
  frame is taken at the first :meth:`Vicon.update` call at or after its nominal time; given the
  previous call's poses (``previous``, as the lab does) it is captured at its nominal time, the
  poses interpolated between the two calls, so 100 Hz frames are 10 ms apart on a 240 Hz world
  (without it the capture time is the call's, quantised to the caller's step). If calls are
  coarser than a frame period, missed frames are skipped (one frame per call at most), as a late
  bridge would.
- **latency**: every body of one frame arrives together (a frame is one network message), at
  ``arrival = capture + latency_s + u``, ``u`` uniform on ``[-jitter_s, +jitter_s]`` drawn once per
  frame, so the mean latency is exactly ``latency_s``. A real bridge reads one ordered stream, so a
  frame never overtakes an earlier one: ``arrival_k = max(arrival_k, arrival_{k-1})``. While
  ``2 * jitter_s`` is at most one frame period (the defaults: 2 ms against 10 ms) that clamp never
  acts and the measured mean latency equals ``latency_s``; larger jitter (fault rehearsal) queues
  frames behind late ones, adding delay, as a real stream does.
- **noise**: position noise is Gaussian, ``position_noise_m`` standard deviation per axis;
  attitude noise is a small random rotation whose rotation vector (body frame) is Gaussian with
  ``attitude_noise_rad`` per axis, applied as ``q_measured = q_true * dq`` and re-normalised.
- **dropouts**: on a dropout nothing is published for that body (no stale or NaN sample), as
  ``vicon_bridge`` does for an occluded subject. Three causes: a random per-body, per-frame loss
  (``dropout_probability``); occlusion bursts per body, a Poisson process of ``occlusion_rate_hz``
  with exponentially distributed durations of mean ``occlusion_mean_s`` (in continuous time,
  independent of the frame rate); and scheduled per-vehicle ``blackouts`` for fault rehearsal
  (start inclusive, end exclusive). A whole frame may also be lost (``frame_loss_probability``),
  and a body outside the tracked volume (``volume_min``/``volume_max``, when given) is not seen.

- **scheduled faults**: a :class:`testbed.faults.ViconFaults` given as ``faults`` hides bodies
  (blackouts of one or all, dropout bursts), adds latency to the frames of a window, and
  corrupts single frames (marker swaps, offsets, NaN poses); it draws from its own generator.

Defaults match a well-set-up lab. Merriaux et al., "A Study of Vicon System Positioning
Performance", Sensors 17(7):1591, 2017: static mean absolute error 0.15 mm, variability below
0.025 mm, dynamic error below 2 mm; the default 0.5 mm standard deviation is the moving-body
figure. End-to-end latency of an optical system measured at the control host at ETH Zurich
(Qualisys, 200 Hz): 6-7 ms; VICON's own processing is a few ms, a ROS bridge adds 1-2 ms, hence
6 ms +/- 1 ms. Attitude from markers about 0.1 m apart at 0.5 mm gives about 0.005 rad per marker
pair, averaged over 4-5 markers about 0.002 rad. Occlusions in a well-covered volume are rare and
short (one 0.1 s burst per body per 100 s, 0.1 % random body losses).

API (all arrays indexed by body ``i`` = row of the positions passed to :meth:`Vicon.update`)::

    vicon = Vicon(ViconConfig(), n_bodies=4, rng=np.random.default_rng(seed), names=names)
    # every physics step, with the true poses (world frame, m, quaternions xyzw body->world):
    vicon.update(t, positions (N,3), quaternions (N,4))  -> number of samples published (int)
    vicon.due(t) -> bool                    # is a frame due at t (skip fetching poses otherwise)
    samples = vicon.arrived(t)              # pops every sample with arrival_time <= t
    samples.vehicle (M,) int, .positions (M,3), .quaternions (M,4), .capture_times (M,),
    samples.arrival_times (M,)              # in arrival order, then body index
    samples.latest(n_bodies)                # the newest sample of each body present

Randomness comes only from the ``numpy.random.Generator`` passed in (give each sensor its own,
e.g. ``rng.spawn``): the same generator state and the same call times give identical samples.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from drones.config import spec

__all__ = ["ViconBlackout", "ViconConfig", "ViconSamples", "Vicon", "quat_multiply", "small_rotation"]

log = logging.getLogger(__name__)

_EPS_T = 1e-9  # s: tolerance when comparing simulated times built from sums of steps


@dataclass(frozen=True)
class ViconBlackout:
    """No poses of one vehicle for ``start_s <= t < end_s`` (fault rehearsal).

    ``vehicle`` is the body's index, or its name when the :class:`Vicon` is given names, or
    ``"*"`` for every body.
    """

    vehicle: int | str
    start_s: float = field(metadata=spec(ge=0.0, unit="s"))
    end_s: float = field(metadata=spec(ge=0.0, unit="s"))

    def __post_init__(self) -> None:
        if not self.end_s > self.start_s:
            raise ValueError(f"blackout end_s ({self.end_s}) must be after start_s ({self.start_s})")
        if isinstance(self.vehicle, int) and self.vehicle < 0:
            raise ValueError(f"blackout vehicle index must be >= 0, got {self.vehicle}")


@dataclass(frozen=True)
class ViconConfig:
    """Motion-capture parameters (see the module docstring for the model and the sources)."""

    rate_hz: float = field(default=100.0, metadata=spec(gt=0.0, le=2000.0, unit="Hz",
                           doc="frame rate"))
    latency_s: float = field(default=0.006, metadata=spec(ge=0.0, le=1.0, unit="s",
                             doc="mean latency, capture to arrival at the ground computer"))
    jitter_s: float = field(default=0.001, metadata=spec(ge=0.0, le=1.0, unit="s",
                            doc="half-width of the uniform latency jitter, drawn per frame"))
    position_noise_m: float = field(default=0.0005, metadata=spec(ge=0.0, le=1.0, unit="m",
                                    doc="standard deviation per axis"))
    attitude_noise_rad: float = field(default=0.002, metadata=spec(ge=0.0, le=0.5, unit="rad",
                                      doc="standard deviation per axis of the rotation vector"))
    dropout_probability: float = field(default=0.001, metadata=spec(ge=0.0, le=1.0,
                                       doc="chance a body is missing from a frame"))
    frame_loss_probability: float = field(default=0.0, metadata=spec(ge=0.0, le=1.0,
                                          doc="chance a whole frame is lost"))
    occlusion_rate_hz: float = field(default=0.01, metadata=spec(ge=0.0, le=100.0, unit="Hz",
                                     doc="occlusion bursts per body per second"))
    occlusion_mean_s: float = field(default=0.1, metadata=spec(gt=0.0, le=60.0, unit="s",
                                    doc="mean duration of an occlusion burst"))
    blackouts: tuple[ViconBlackout, ...] = field(default=(), metadata=spec())
    volume_min: tuple[float, float, float] | None = field(default=None, metadata=spec(
        unit="m", doc="lower corner of the tracked volume (none: unlimited)"))
    volume_max: tuple[float, float, float] | None = field(default=None, metadata=spec(
        unit="m", doc="upper corner of the tracked volume (none: unlimited)"))

    def __post_init__(self) -> None:
        if (self.volume_min is None) != (self.volume_max is None):
            raise ValueError("give both volume_min and volume_max, or neither")
        if self.volume_min is not None and not all(
                lo < hi for lo, hi in zip(self.volume_min, self.volume_max)):
            raise ValueError(f"volume_min {self.volume_min} must be below volume_max "
                             f"{self.volume_max} on every axis")
        if self.jitter_s > self.latency_s:
            raise ValueError(
                f"jitter_s ({self.jitter_s} s) must not exceed latency_s ({self.latency_s} s): "
                "a sample cannot arrive before it was captured"
            )

    @property
    def period_s(self) -> float:
        """Nominal frame period, s."""
        return 1.0 / self.rate_hz


@dataclass(frozen=True)
class ViconSamples:
    """Samples that arrived, in arrival order (then body index); every array has M rows.

    ``vehicle`` (M,) int body index; ``positions`` (M,3) m and ``quaternions`` (M,4) xyzw, world
    frame; ``capture_times`` and ``arrival_times`` (M,) s of simulated time.
    """

    vehicle: np.ndarray
    positions: np.ndarray
    quaternions: np.ndarray
    capture_times: np.ndarray
    arrival_times: np.ndarray

    def __len__(self) -> int:
        return int(self.vehicle.shape[0])

    @classmethod
    def empty(cls) -> "ViconSamples":
        return cls(np.zeros(0, dtype=np.intp), np.zeros((0, 3)), np.zeros((0, 4)),
                   np.zeros(0), np.zeros(0))

    def select(self, rows: np.ndarray) -> "ViconSamples":
        """The samples at ``rows`` (an index or boolean array)."""
        return ViconSamples(self.vehicle[rows], self.positions[rows], self.quaternions[rows],
                            self.capture_times[rows], self.arrival_times[rows])

    def latest(self, n_bodies: int) -> "ViconSamples":
        """The newest sample (by capture time) of each body present, sorted by body index."""
        if len(self) == 0:
            return self
        order = np.lexsort((self.capture_times, self.vehicle))
        v = self.vehicle[order]
        last = np.ones(len(v), dtype=bool)
        last[:-1] = v[1:] != v[:-1]
        if np.any(v >= n_bodies):
            raise ValueError(f"sample of body {int(v.max())} but n_bodies is {n_bodies}")
        return self.select(order[last])


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` of quaternions (..., 4) in (x, y, z, w) order."""
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack((
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ), axis=-1)


def small_rotation(rotvec: np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4) xyzw of rotation vectors (..., 3) rad (exact, any size)."""
    angle = np.linalg.norm(rotvec, axis=-1, keepdims=True)
    half = 0.5 * angle
    # sin(a/2)/a, with its series near 0 so tiny rotations stay exact
    k = np.where(angle > 1e-8, np.sin(half) / np.where(angle > 1e-8, angle, 1.0),
                 0.5 - angle**2 / 48.0)
    return np.concatenate((rotvec * k, np.cos(half)), axis=-1)


class Vicon:
    """Simulated motion capture of ``n_bodies`` rigid bodies (see the module docstring)."""

    def __init__(self, config: ViconConfig, n_bodies: int, rng: np.random.Generator,
                 names: tuple[str, ...] | list[str] | None = None, faults=None) -> None:
        if n_bodies < 1:
            raise ValueError(f"n_bodies must be >= 1, got {n_bodies}")
        if names is not None and len(names) != n_bodies:
            raise ValueError(f"{len(names)} names given for {n_bodies} bodies")
        self.config = config
        self.n_bodies = int(n_bodies)
        self.names = tuple(names) if names is not None else None
        self._rng = rng
        # each body's burst process draws from its own stream, so when and how often it is
        # queried (occluded() may be called by anyone) never shifts any other draw
        self._occ_rngs = rng.spawn(self.n_bodies) if config.occlusion_rate_hz > 0.0 else []
        self._next_frame = 0  # index k of the next nominal frame, at k / rate_hz
        self._rate = float(config.rate_hz)
        self._last_arrival = -math.inf
        self._last_t = -math.inf
        self._queue: deque[ViconSamples] = deque()
        self._blackouts = self._resolve_blackouts(config.blackouts)
        # scheduled fault rehearsal (testbed.faults.ViconFaults), consulted at each frame
        self.faults = faults if faults is not None and faults.active else None
        self.frames_captured = 0
        self.samples_published = 0
        # occlusion bursts: per body the current or next burst [start, end)
        self._occ_start = np.full(self.n_bodies, math.inf)
        self._occ_end = np.full(self.n_bodies, math.inf)
        if config.occlusion_rate_hz > 0.0:
            for i, g in enumerate(self._occ_rngs):
                self._occ_start[i] = g.exponential(1.0 / config.occlusion_rate_hz)
                self._occ_end[i] = self._occ_start[i] + g.exponential(config.occlusion_mean_s)
        self._occ_check = float(self._occ_start.min())  # no burst starts or ends before this, s
        b = self._blackouts
        self._blackout_lo = float(b[:, 1].min()) if len(b) else math.inf
        self._blackout_hi = float(b[:, 2].max()) if len(b) else -math.inf
        self._all = np.arange(self.n_bodies)
        self._ones = np.ones(self.n_bodies)
        self._blk_size = max(4, min(256, 4096 // self.n_bodies))  # frames drawn at once
        self._blk_k = self._blk_size
        self._blk: tuple = ()

    def _resolve_blackouts(self, blackouts: tuple[ViconBlackout, ...]) -> np.ndarray:
        rows = []
        for b in blackouts:
            if b.vehicle == "*":
                rows.extend((i, b.start_s, b.end_s) for i in range(self.n_bodies))
                continue
            if isinstance(b.vehicle, str):
                if self.names is None or b.vehicle not in self.names:
                    raise ValueError(f"blackout of unknown vehicle {b.vehicle!r}; "
                                     f"known: {self.names}")
                index = self.names.index(b.vehicle)
            else:
                index = b.vehicle
                if not 0 <= index < self.n_bodies:
                    raise ValueError(f"blackout of vehicle {index}, but there are "
                                     f"{self.n_bodies} bodies")
            rows.append((index, b.start_s, b.end_s))
        return np.array(rows, dtype=float).reshape(-1, 3)

    @property
    def next_frame_time(self) -> float:
        """Nominal time of the next frame, s."""
        return self._next_frame / self.config.rate_hz

    def due(self, t: float) -> bool:
        """True when :meth:`update` at ``t`` would capture a frame."""
        return t + _EPS_T >= self._next_frame / self._rate

    def occluded(self, t: float) -> np.ndarray:
        """(N,) bool: which bodies are inside an occlusion burst or a blackout at ``t``.

        A query of the present: the burst processes move forward to ``t`` (ask with
        non-decreasing times; each body has its own random stream, so asking never changes the
        samples)."""
        self._advance_occlusions(t)
        hidden = (self._occ_start <= t) & (t < self._occ_end)
        for index, start, end in self._blackouts:
            if start <= t < end:
                hidden[int(index)] = True
        return hidden

    def _advance_occlusions(self, t: float) -> None:
        rate = self.config.occlusion_rate_hz
        if rate <= 0.0:
            return
        for i in np.flatnonzero(self._occ_end <= t):  # rare: only bodies whose burst ended
            g = self._occ_rngs[i]
            while self._occ_end[i] <= t:
                self._occ_start[i] = self._occ_end[i] + g.exponential(1.0 / rate)
                self._occ_end[i] = self._occ_start[i] + g.exponential(self.config.occlusion_mean_s)

    def update(self, t: float, positions: np.ndarray, quaternions: np.ndarray,
               previous: tuple[float, np.ndarray, np.ndarray] | None = None) -> int:
        """Offer the true poses at simulated time ``t`` s; capture a frame if one is due.

        ``positions`` (N,3) m and ``quaternions`` (N,4) xyzw, body to world. ``previous``, the
        time and poses of the previous call: a frame whose nominal time lies between the two is
        captured *at* its nominal time, the poses interpolated (linearly; quaternions normalised
        linearly), so frames are exactly ``1 / rate_hz`` apart whatever the caller's step.
        Without it the frame is captured at ``t``. Returns the number of samples published (0
        when no frame was due, or every body dropped out). Call with non-decreasing ``t``.
        """
        if t < self._last_t - _EPS_T:
            raise ValueError(f"time went backwards: update at {t} s after {self._last_t} s")
        self._last_t = t
        if not self.due(t):
            return 0
        cfg = self.config
        p = np.asarray(positions, dtype=float)
        q = np.asarray(quaternions, dtype=float)
        if p.shape != (self.n_bodies, 3) or q.shape != (self.n_bodies, 4):
            raise ValueError(f"expected positions ({self.n_bodies}, 3) and quaternions "
                             f"({self.n_bodies}, 4), got {p.shape} and {q.shape}")
        # the next nominal frame strictly after t (skips frames missed by coarse calls)
        self._next_frame = int(math.floor((t + _EPS_T) * cfg.rate_hz)) + 1
        t_nominal = (self._next_frame - 1) / cfg.rate_hz  # the latest frame due
        if previous is not None and previous[0] - _EPS_T <= t_nominal and previous[0] < t:
            t0, p0, q0 = previous
            w = min(max((t_nominal - t0) / (t - t0), 0.0), 1.0)
            p = p0 + w * (p - p0)
            q0 = np.asarray(q0, dtype=float)
            # normalised linear interpolation on the shorter arc (normalised with the noise below)
            q = (1.0 - w) * q0 + np.copysign(w, np.add.reduce(q * q0, axis=1))[:, None] * q
            t = t_nominal
        self.frames_captured += 1
        lost, jitter, any_dropped, dropped, dp, noise = self._draws()
        hidden = self._hidden(t)
        faults = self.faults
        if faults is not None:
            fh = faults.hidden(t)
            hidden = fh if hidden is None else hidden | fh
        if any_dropped:
            hidden = dropped if hidden is None else hidden | dropped
        if cfg.volume_min is not None:
            out = ~np.all((p >= cfg.volume_min) & (p <= cfg.volume_max), axis=1)
            hidden = out if hidden is None else hidden | out
        if hidden is None or not np.count_nonzero(hidden):
            idx = self._all
        else:
            idx = np.flatnonzero(~hidden)
            if len(idx) == 0:
                return 0
            p, q, dp, noise = p[idx], q[idx], dp[idx], noise[idx]
        if lost:
            return 0
        extra = faults.extra_latency(t) if faults is not None else 0.0
        arrival = max(t + cfg.latency_s + jitter + extra, self._last_arrival)
        self._last_arrival = arrival
        # q_measured = q * dq, as dq's right-multiplication matrix on q, then normalised
        qm = np.matmul(noise, q[:, :, None])[:, :, 0]
        qm /= np.sqrt(np.add.reduce(qm * qm, axis=1, keepdims=True))
        pm = p + dp
        if faults is not None:
            faults.corrupt(t, idx, pm, qm)
        m = len(idx)
        ones = self._ones[:m]
        self._queue.append(ViconSamples(idx, pm, qm, ones * float(t), ones * arrival))
        self.samples_published += m
        return m

    def _draws(self) -> tuple:
        """This frame's random draws: (frame lost, jitter s, any body dropped, dropped (N,),
        position noise (N, 3) m, attitude noise as right-multiplication matrices (N, 4, 4)).

        Drawn for a block of B frames at once (one generator call per kind, not five per
        frame), in a fixed order whatever is dropped, so a seed gives one sequence: B
        frame-loss uniforms, B jitters, B x N dropout uniforms, B x N x 3 position and
        B x N x 3 attitude normals."""
        k = self._blk_k
        if k == self._blk_size:
            self._refill()
            k = 0
        self._blk_k = k + 1
        b = self._blk
        return b[0][k], b[1][k], b[2][k], b[3][k], b[4][k], b[5][k]

    def _refill(self) -> None:
        """Draw the next block of frames (see :meth:`_draws`); the attitude noise becomes the
        right-multiplication matrices of its quaternions dq, ``q * dq = M(dq) q`` (xyzw)."""
        cfg, rng, n = self.config, self._rng, self.n_bodies
        size = self._blk_size
        lost = rng.random(size) < cfg.frame_loss_probability
        jitter = (rng.uniform(-cfg.jitter_s, cfg.jitter_s, size) if cfg.jitter_s > 0.0
                  else np.zeros(size))
        dropped = rng.random((size, n)) < cfg.dropout_probability
        dp = rng.standard_normal((size, n, 3)) * cfg.position_noise_m
        d = small_rotation(rng.standard_normal((size, n, 3)) * cfg.attitude_noise_rad)
        dx, dy, dz, dw = d[..., 0], d[..., 1], d[..., 2], d[..., 3]
        noise = np.stack((np.stack((dw, dz, -dy, dx), axis=-1),
                          np.stack((-dz, dw, dx, dy), axis=-1),
                          np.stack((dy, -dx, dw, dz), axis=-1),
                          np.stack((-dx, -dy, -dz, dw), axis=-1)), axis=-2)
        self._blk = (lost.tolist(), jitter.tolist(), dropped.any(axis=1).tolist(), dropped, dp, noise)
        self._blk_k = 0

    def _hidden(self, t: float) -> np.ndarray | None:
        """:meth:`occluded` at ``t``, or None when no burst or blackout can cover ``t`` (the
        common case, decided without array work)."""
        if t >= self._occ_check or self._blackout_lo <= t < self._blackout_hi:
            hidden = self.occluded(t)
            self._occ_check = float(min(self._occ_start.min(), self._occ_end.min()))
            return hidden
        return None

    def arrived(self, t: float) -> ViconSamples:
        """Pop and return every sample that has arrived by ``t`` s, in arrival order."""
        out = []
        while self._queue and self._queue[0].arrival_times[0] <= t + _EPS_T:
            out.append(self._queue.popleft())
        if not out:
            return ViconSamples.empty()
        if len(out) == 1:
            return out[0]
        return ViconSamples(*(np.concatenate([getattr(s, f) for s in out]) for f in
                              ("vehicle", "positions", "quaternions", "capture_times",
                               "arrival_times")))

    @property
    def next_arrival_time(self) -> float:
        """Arrival time of the next sample in flight, s (inf when none is)."""
        return float(self._queue[0].arrival_times[0]) if self._queue else math.inf

    @property
    def in_flight(self) -> int:
        """Number of samples captured but not yet arrived."""
        return sum(len(s) for s in self._queue)
