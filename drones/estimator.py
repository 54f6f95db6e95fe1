"""The onboard state estimator: IMU dead reckoning corrected by late motion-capture poses.

:class:`Estimator` keeps, for N vehicles, position and velocity (world, m, m/s), attitude (body
to world) and a gyro bias. IMU samples are summed into a delta angle and a delta velocity, and
every ``every``-th sample (``filter_rate_hz``, 120 Hz by default) the filter propagates its state
on the sums (:meth:`Estimator.predict`), as PX4's EKF2 predicts on IMU data down-sampled to
``EKF2_PREDICT_US`` (``src/modules/ekf2/EKF/imu_down_sampler``); between its updates the body
rates and the delta angle are current (the output predictor the attitude controller uses). A
motion-capture pose, which was *captured* some time before it *arrives*, is compared with the
estimate the filter had at the capture time (kept in a short history on the filter's grid), and
the innovation corrects the present state (:meth:`Estimator.fuse`). This is the
delayed-measurement complementary filter that PX4's EKF2 and the Crazyflie's estimators use in
spirit: the fusion horizon is the capture time, the output is predicted forward to now.

Position and velocity follow a second-order complementary filter of bandwidth
``position_bandwidth_rad_s`` (per-sample gains ``2 zeta w dt`` and ``w^2 dt``, ``dt`` the time
between fused captures); attitude is pulled towards the measured one at ``attitude_gain_1_s``,
the gyro bias integrates the attitude innovation, and the accelerometer bias (body frame) the
position innovation (``accel_bias_gain_1_s3``, a third-order complementary filter, as EKF2's
delta-velocity bias states): dead reckoning in a motion-capture blackout then drifts by the
residual bias only.

Health: a vehicle is *degraded* before its first pose, when no pose captured within the last
``degraded_after_s`` has been fused, and until ``recover_samples`` poses have been fused after a
gap. After a gap the first pose resets position and attitude (no slow pull back over metres).
Poses older than the history (``history_s``) are dropped and counted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from drones.config import spec
from drones.model import GRAVITY
from drones.rotations import exp_so3, log_so3, matrix_to_quat, quat_to_matrix

__all__ = ["EstimatorConfig", "Estimator", "Rejected"]

_ALL = slice(None)  # every vehicle, in order
# (3, 9): the row-major cross-product matrix of a vector v, hat(v) = (v @ _HAT).reshape(3, 3)
_HAT = np.zeros((3, 9))
for _k, _s, _i in ((1, -1.0, 2), (2, 1.0, 1), (3, 1.0, 2), (5, -1.0, 0), (6, -1.0, 1), (7, 1.0, 0)):
    _HAT[_i, _k] = _s

# (9, 3): the vee of the skew part of a row-major 3x3 E, (E[2,1]-E[1,2], E[0,2]-E[2,0],
# E[1,0]-E[0,1]) / 2, as one product
_VEE = np.zeros((9, 3))
for _k, (_a, _b) in enumerate(((7, 5), (2, 6), (3, 1))):
    _VEE[_a, _k], _VEE[_b, _k] = 0.5, -0.5


@dataclass(frozen=True)
class EstimatorConfig:
    """Tuning and health limits of the onboard estimator."""

    position_bandwidth_rad_s: float = field(default=8.0, metadata=spec(gt=0.0, le=100.0, unit="rad/s"))
    position_zeta: float = field(default=0.9, metadata=spec(gt=0.0, le=5.0))
    attitude_gain_1_s: float = field(default=5.0, metadata=spec(gt=0.0, le=100.0, unit="1/s"))
    gyro_bias_gain_1_s2: float = field(default=2.0, metadata=spec(ge=0.0, le=50.0, unit="1/s^2"))
    accel_bias_gain_1_s3: float = field(default=30.0, metadata=spec(
        ge=0.0, le=1000.0, unit="1/s^3", doc="accelerometer bias per m of position innovation "
        "and s; 30 = a 0.5 rad/s bias loop under the 8 rad/s position filter"))
    accel_bias_after_samples: int = field(default=100, metadata=spec(
        ge=0, le=100000, doc="poses fused after a reset before the accelerometer bias learns"))
    degraded_after_s: float = field(default=0.25, metadata=spec(gt=0.0, le=10.0, unit="s"))
    recover_samples: int = field(default=3, metadata=spec(ge=1, le=100))
    history_s: float = field(default=0.5, metadata=spec(gt=0.0, le=5.0, unit="s"))
    max_sample_interval_s: float = field(
        default=0.05, metadata=spec(gt=0.0, le=1.0, unit="s", doc="cap of dt in the per-sample gains"))
    filter_rate_hz: float = field(default=120.0, metadata=spec(
        gt=0.0, le=10000.0, unit="Hz", doc="rate of the filter's prediction and fusion: every "
        "round(IMU rate / this) IMU samples (at least 1), on their delta angle and velocity "
        "(PX4's EKF2_PREDICT_US)"))


@dataclass(frozen=True)
class Rejected:
    """Poses :meth:`Estimator.fuse` kept out of the filter."""

    vehicles: np.ndarray  # (K,) vehicle indices
    distances_m: np.ndarray  # (K,) m from the estimate at the capture time; NaN: not finite


class Estimator:
    """Delayed-fusion estimator for N vehicles; IMU at a fixed step ``dt`` s."""

    def __init__(self, n: int, dt: float, config: EstimatorConfig | None = None) -> None:
        self.n = int(n)
        self.dt = float(dt)
        self.config = config or EstimatorConfig()
        n = self.n
        self.position = np.zeros((n, 3))
        self.velocity = np.zeros((n, 3))
        self._r_raw = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()  # gyro-integrated attitude
        self._corr = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()  # world-frame correction
        self._rot = self._corr @ self._r_raw  # their product, kept current (read every step)
        self._biases = np.zeros((n, 2, 3))  # both biases, updated together at fusion
        self.gyro_bias = self._biases[:, 0]  # body frame, rad/s (a view)
        self.accel_bias = self._biases[:, 1]  # body frame, m/s^2 (a view)
        self._bias_learning = False  # every vehicle's accelerometer bias learns (after resets)
        self.rates = np.zeros((n, 3))  # the latest IMU sample's, bias removed; rad/s body
        # Multi-rate (PX4's EKF2): IMU samples are summed into a delta angle and a delta
        # velocity, the filter predicts every ``every`` samples on their sums (``filter_dt``).
        self.every = max(1, int(round(1.0 / (self.config.filter_rate_hz * self.dt))))
        self.filter_dt = self.every * self.dt
        self.samples = 0  # IMU samples summed since the last filter update
        self.delta_angle = np.zeros((n, 3))  # rad, body: turned since the last filter update
        self._accel_sum = np.zeros((n, 3))  # sum of the specific force samples, m/s^2
        self.accel_mean = np.zeros((n, 3))  # bias-free mean specific force of the last update
        self.time = -np.inf  # time of the filter state (its last update), s
        self.initialised = np.zeros(n, dtype=bool)
        self.last_capture = np.full(n, -np.inf)
        self.since_gap = np.zeros(n, dtype=int)
        self.dropped_old = np.zeros(n, dtype=int)
        # Latency seen at fusion (arrival - capture), accumulated per vehicle.
        self.latency_sum = np.zeros(n)
        self.latency_count = np.zeros(n, dtype=int)
        self.last_latency = np.full(n, np.nan)
        h = int(np.ceil(self.config.history_s / self.filter_dt)) + 2
        self._h = h
        self._times = np.full(h, -np.inf)
        self._pbuf = np.zeros((h, n, 3))  # position minus the cumulative offset at record time
        self._rbuf = np.broadcast_to(np.eye(3), (h, n, 3, 3)).copy()
        self._offset = np.zeros((n, 3))
        self._all = np.arange(n)
        self._all_initialised = False  # every vehicle has had a pose
        self._fusions = 0  # fusions with the small-angle correction
        self._head = -1
        self._updates = 0
        self._2g = np.array([0.0, 0.0, -2.0 * GRAVITY])

    # --- outputs ---
    @property
    def rotation(self) -> np.ndarray:
        """Estimated attitude (N, 3, 3), body to world, at :attr:`time` (do not modify)."""
        return self._rot

    @property
    def quaternion(self) -> np.ndarray:
        """Estimated attitude (N, 4) xyzw."""
        return matrix_to_quat(self.rotation)

    def degraded(self, now: float) -> np.ndarray:
        """(N,) bool: no usable motion capture (see the module docstring)."""
        c = self.config  # (no pose yet: since_gap is 0, below recover_samples >= 1)
        return (self.last_capture < now - c.degraded_after_s) | (self.since_gap < c.recover_samples)

    def mean_latency(self) -> np.ndarray:
        """Mean latency (arrival - capture) of the fused poses per vehicle, s (NaN if none)."""
        with np.errstate(invalid="ignore", divide="ignore"):
            return self.latency_sum / self.latency_count

    # --- propagation ---
    def predict(self, now: float, gyro: np.ndarray, accel: np.ndarray) -> bool:
        """Take the IMU sample of the step ending at ``now``: body rates ``gyro`` (N, 3) rad/s and
        specific force ``accel`` (N, 3) m/s^2. Every ``every``-th sample the filter propagates
        its state to ``now`` on the summed samples and records it in the history: True then.

        As PX4's EKF2, which predicts on IMU data down-sampled to ``EKF2_PREDICT_US`` (10 ms;
        ``src/modules/ekf2/EKF/imu_down_sampler``) and keeps an output predictor at the IMU
        rate: between updates :attr:`rates` and :attr:`delta_angle` are current (the attitude
        controller turns the filter's attitude by the delta angle), position, velocity and
        :attr:`rotation` are the filter's at :attr:`time`.
        """
        rates = np.subtract(gyro, self.gyro_bias, out=self.rates)
        self.samples += 1
        if self.samples == 1:
            np.multiply(rates, self.dt, out=self.delta_angle)
            np.copyto(self._accel_sum, accel)
        else:
            self.delta_angle += rates * self.dt
            self._accel_sum += accel
        if self.samples < self.every:
            return False
        self._propagate(now)
        return True

    def _propagate(self, now: float) -> None:
        T = self.filter_dt
        if self._times[self._head] < now - 1.5 * T:  # first update (or a gap): the state before
            self._record(now - T)
        a_body = np.multiply(self._accel_sum, 1.0 / self.samples, out=self.accel_mean)
        a_body -= self.accel_bias
        rot_then = self._rot
        self._r_raw = self._r_raw @ exp_so3(self.delta_angle)
        self._updates += 1
        if self._updates % 256 == 0:  # keep the product of many small rotations orthonormal
            self._r_raw = quat_to_matrix(matrix_to_quat(self._r_raw))
        self._rot = self._corr @ self._r_raw
        # the mean rotation over the interval (midpoint rule) takes the mean force to the world
        # (twice the mean acceleration: the 1/2 is in the constants below)
        a_world = np.matmul(rot_then + self._rot, a_body[:, :, None])[:, :, 0]
        a_world += self._2g
        self.position += (self.velocity + (0.25 * T) * a_world) * T
        self.velocity += (0.5 * T) * a_world
        self.samples = 0
        self.time = now
        self._record(now)

    def _record(self, t: float) -> None:
        head = (self._head + 1) % self._h
        self._head = head
        self._times[head] = t
        np.subtract(self.position, self._offset, out=self._pbuf[head])
        self._rbuf[head] = self._r_raw

    # --- correction ---
    def fuse(
        self,
        now: float,
        vehicles: np.ndarray,
        capture_times: np.ndarray,
        positions: np.ndarray,
        quaternions: np.ndarray,
        arrival_times: np.ndarray | None = None,
        gate_m: float = np.inf,
    ) -> Rejected | None:
        """Fuse poses that arrived by ``now``: vehicle indices (M,), capture times (M,) s,
        positions (M, 3) m and quaternions (M, 4) xyzw, world frame; ``arrival_times`` (M,) s
        when each arrived (default ``now``), for the latency statistics.

        A pose that is not finite, or (vehicle not degraded) farther than ``gate_m`` from the
        estimate at its capture time, is rejected, as EKF2 gates vision innovations: the
        rejected poses are returned (None if none)."""
        vehicles = np.asarray(vehicles, dtype=int)
        if len(vehicles) == 0:
            return None
        arrival = (np.full(len(vehicles), float(now)) if arrival_times is None
                   else np.asarray(arrival_times, dtype=float))
        capture_times = np.asarray(capture_times, dtype=float)
        positions, quaternions = np.asarray(positions, float), np.asarray(quaternions, float)
        rejected: list[tuple[np.ndarray, np.ndarray]] = []
        # (a sum is finite only if every term is)
        if not math.isfinite(positions.sum() + quaternions.sum() + capture_times.sum()):
            finite = (np.isfinite(positions).all(axis=1) & np.isfinite(quaternions).all(axis=1)
                      & np.isfinite(capture_times))
            rejected.append((vehicles[~finite], np.full(int((~finite).sum()), np.nan)))
            vehicles, capture_times, arrival = vehicles[finite], capture_times[finite], arrival[finite]
            positions, quaternions = positions[finite], quaternions[finite]
        if len(vehicles) == 1 or len(vehicles) and np.bincount(vehicles).max() == 1:
            rejected.append(self._fuse_unique(now, vehicles, capture_times, positions, quaternions,
                                              arrival, gate_m))
        elif len(vehicles):
            # Several poses of one vehicle: fused in rounds, each vehicle's k-th pose in capture
            # order in round k (each round sorted by vehicle).
            order = np.lexsort((capture_times, vehicles))
            v_sorted = vehicles[order]
            index = np.arange(len(order))
            starts = np.ones(len(order), dtype=bool)
            starts[1:] = v_sorted[1:] != v_sorted[:-1]
            rank = index - np.maximum.accumulate(np.where(starts, index, 0))
            for k in range(int(rank.max()) + 1):
                take = order[rank == k]
                rejected.append(self._fuse_unique(now, vehicles[take], capture_times[take],
                                                  positions[take], quaternions[take], arrival[take],
                                                  gate_m))
        rejected = [r for r in rejected if r is not None]
        if not rejected:
            return None
        return Rejected(np.concatenate([r[0] for r in rejected]),
                        np.concatenate([r[1] for r in rejected]))

    def _slots(self, tc):
        """History slots around capture times ``tc`` (a float, or (M,)): newer slot ``k``, older
        ``k1``, weight ``w`` of the older one, and whether both hold the history around it (the
        history is on the uniform filter grid; the position is interpolated between them)."""
        h, head, times = self._h, self._head, self._times
        if isinstance(tc, float):
            back_f = max((times.item(head) - tc) / self.filter_dt, 0.0)
            back = math.floor(back_f + 1e-6)
            w = min(max(back_f - back, 0.0), 1.0)
            k, k1 = (head - min(back, h - 1)) % h, (head - min(back + 1, h - 1)) % h
            t_k, t_k1 = times.item(k), times.item(k1)
            found = (back + 1 < h and t_k >= tc - 1e-9 and t_k1 <= tc + 1e-9
                     and t_k - t_k1 <= 1.5 * self.filter_dt)
            return k, k1, w, found
        back_f = np.maximum((times[head] - tc) * (1.0 / self.filter_dt), 0.0)
        back = np.floor(back_f + 1e-6).astype(int)
        w = np.clip(back_f - back, 0.0, 1.0)
        k = (head - np.minimum(back, h - 1)) % h
        k1 = (head - np.minimum(back + 1, h - 1)) % h
        found = (back + 1 < h) & (times[k] >= tc - 1e-9) & (times[k1] <= tc + 1e-9) & (
            times[k] - times[k1] <= 1.5 * self.filter_dt)
        return k, k1, w, found

    def _gains(self, gap, uniform: float | None, reset, sel):
        """Per-pose gains (kp, kv, ka, kb, kab) for ``gap`` (M,) s since each vehicle's last pose
        (floats, kab (M, 1), when every pose has the gap ``uniform`` and none resets, else
        (M, 1)); ``reset`` (M,) bool or None (none)."""
        c = self.config
        wn = c.position_bandwidth_rad_s
        if uniform is not None:
            step = min(uniform, c.max_sample_interval_s)
            kp, ka = min(2.0 * c.position_zeta * wn * step, 1.0), min(c.attitude_gain_1_s * step, 1.0)
            kv, kb, kab = wn * wn * step, c.gyro_bias_gain_1_s2 * step, c.accel_bias_gain_1_s3 * step
        else:
            step = np.minimum(gap, c.max_sample_interval_s)[:, None]  # inf (first pose) -> cap
            kp = np.minimum((2.0 * c.position_zeta * wn) * step, 1.0)
            kv = (wn * wn) * step
            ka = np.minimum(c.attitude_gain_1_s * step, 1.0)
            kb = c.gyro_bias_gain_1_s2 * step
            kab = c.accel_bias_gain_1_s3 * step
        # the accelerometer bias learns once the position filter has settled after a reset
        if uniform is None or not self._bias_learning:
            kab = kab * (self.since_gap[sel] >= c.accel_bias_after_samples)[:, None]
        if reset is not None:
            r = reset[:, None]
            kp, kv, ka = np.where(r, 1.0, kp), np.where(r, 0.0, kv), np.where(r, 1.0, ka)
            kb, kab = np.where(r, 0.0, kb), np.where(r, 0.0, kab)
            first = ~self.initialised[sel]
            if first.any():
                self.velocity[self._all[sel][first]] = 0.0
                kv = np.where(first[:, None], 0.0, kv)
        return kp, kv, ka, kb, kab

    def _fuse_unique(self, now, veh, tc, z_p, z_q, t_arrival, gate_m):
        c = self.config
        m = len(veh)
        # Every vehicle once and in order (a motion-capture frame): slices instead of indexing.
        sel = _ALL if m == self.n and (m == 1 or (veh == self._all).all()) else veh
        one_time = m == 1 or tc[0] == tc[-1] and (tc == tc[0]).all()
        k, k1, w, found = self._slots(float(tc[0]) if one_time else tc)
        gap = tc - self.last_capture[sel]
        g_lo, g_hi = (float(gap[0]),) * 2 if m == 1 else (float(gap.min()), float(gap.max()))
        reset = None  # (M,) bool: the pose resets its vehicle's estimate (None: none does)
        uniform = g_lo if g_lo == g_hi else None  # the gap of every pose, if one
        if not (one_time and found and g_lo > 0.0 and g_hi <= c.degraded_after_s
                and self._all_initialised):  # (else the usual pose: found, fresh, no gap)
            fresh = gap > 0.0
            reset = (~self.initialised[sel]) | (gap > c.degraded_after_s)
            if reset.any():
                uniform = None
                # Too old for the history: usable only as a reset (with the velocity to bring
                # it forward).
                usable = fresh & (found | reset)
            else:
                reset = None
                usable = fresh & found
            if not usable.all():
                self.dropped_old[veh[~usable & fresh]] += 1
                if not usable.any():
                    return None
                sel = veh = veh[usable]
                tc, z_p, z_q, t_arrival = tc[usable], z_p[usable], z_q[usable], t_arrival[usable]
                gap = gap[usable]
                reset = None if reset is None else reset[usable]
                if not one_time:
                    k, k1, w, found = k[usable], k1[usable], w[usable], found[usable]
        if one_time:
            p_hist = self._pbuf[k, sel] * (1.0 - w) + self._pbuf[k1, sel] * w
            r_hist = self._rbuf[k if w < 0.5 else k1, sel]
            found_all = found
        else:
            wc = w[:, None]
            p_hist = self._pbuf[k, veh] * (1.0 - wc) + self._pbuf[k1, veh] * wc
            r_hist = self._rbuf[np.where(w < 0.5, k, k1), veh]
            found_all = bool(found.all())
        p_hist += self._offset[sel]
        if found_all:
            p_then, r_raw_then = p_hist, r_hist
        else:
            t_state = self.time if self.time > -np.inf else float(now)
            back = (t_state - tc)[:, None]  # before the filter's time (or after it: forward)
            found = np.broadcast_to(found, (len(tc),))
            p_then = np.where(found[:, None], p_hist, self.position[sel] - self.velocity[sel] * back)
            r_raw_then = np.where(found[:, None, None], r_hist, self._r_raw[sel])
        e_p = z_p - p_then
        rejected = None
        if gate_m < np.inf:  # the innovation gate (not while degraded: then the pose resets)
            d2 = (e_p * e_p).sum(axis=1)
            if d2.max() > gate_m * gate_m:
                far = (d2 > gate_m * gate_m) & ~self.degraded(now)[sel]
                if far.any():
                    rejected = (veh[far], np.sqrt((e_p[far] ** 2).sum(axis=1)))
                    keep = ~far
                    if not keep.any():
                        return rejected
                    sel = veh = veh[keep]
                    tc, z_q, t_arrival, e_p = tc[keep], z_q[keep], t_arrival[keep], e_p[keep]
                    gap, r_raw_then = gap[keep], r_raw_then[keep]
                    reset = None if reset is None else reset[keep]
        r_then = self._corr[sel] @ r_raw_then
        # world frame, estimate -> measurement; sin(angle) axis is the angle to 2e-5 below 0.03 rad
        e_mat = quat_to_matrix(z_q) @ r_then.transpose(0, 2, 1)
        e_r = e_mat.reshape(-1, 9) @ _VEE
        e_max2 = float((e_r * e_r).max())  # largest squared component
        if reset is not None or e_max2 > 1e-3 / 3.0:
            e_r = log_so3(e_mat)
        kp, kv, ka, kb, kab = self._gains(gap, uniform, reset, sel)
        dp = kp * e_p
        _add(self.position, sel, dp)
        _add(self._offset, sel, dp)
        _add(self.velocity, sel, kv * e_p)
        turn = ka * e_r
        corr = self._corr[sel]
        if uniform is not None and ka * ka * e_max2 < 1e-4 / 3.0:
            # below 0.01 rad: exp(K) = I + K + K^2 / 2 to 2e-7, re-orthonormalised now and then
            k_turn = (turn @ _HAT).reshape(-1, 3, 3)
            corr = corr + (k_turn + 0.5 * (k_turn @ k_turn)) @ corr
            self._fusions += 1
            if self._fusions % 64 == 0:
                corr = quat_to_matrix(matrix_to_quat(corr))
        else:
            corr = exp_so3(turn) @ corr
        rot = corr @ self._r_raw[sel]
        if sel is _ALL:
            self._corr, self._rot = corr, rot
        else:
            self._corr[sel], self._rot[sel] = corr, rot
        # body frame: attitude error (gyro bias) and position error (accelerometer bias, the
        # third integrator of the position filter); rows v^T R = (R^T v)^T
        body = np.matmul(np.concatenate((e_r, e_p), axis=1).reshape(-1, 2, 3), r_then)
        if isinstance(kab, float):
            gains = np.array([[-kb], [-kab]])
        else:
            gains = np.empty((len(e_r), 2, 1))
            gains[:, 0], gains[:, 1] = -kb, -kab
        _add(self._biases, sel, body * gains)
        if reset is not None:
            self.since_gap[sel] = np.where(reset, 1, self.since_gap[sel] + 1)
            self._bias_learning = False
        else:
            _add(self.since_gap, sel, 1)
            if not self._bias_learning:
                self._bias_learning = bool(self.since_gap.min() >= c.accel_bias_after_samples)
        if not self._all_initialised:
            self.initialised[sel] = True
            self._all_initialised = bool(self.initialised.all())
        self.last_capture[sel] = tc
        lat = t_arrival - tc
        _add(self.latency_sum, sel, lat)
        _add(self.latency_count, sel, 1)
        self.last_latency[sel] = lat
        return rejected


def _add(a: np.ndarray, sel, x) -> None:
    """``a[sel] += x`` in place (a whole-array slice costs no indexing)."""
    if sel is _ALL:
        a += x
    else:
        a[sel] += x
