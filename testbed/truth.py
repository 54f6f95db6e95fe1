"""The ground truth of a simulated run: true states, physical contacts, room exits.

:class:`Truth` is filled by :class:`testbed.world.World` as the physics steps, and read by tests
and reports. It is never handed to the guidance stack (the ground side sees only motion-capture
samples through the Fleet): keep it that way.

Contacts come from the physics engine as *episodes*: a :class:`ContactEvent` begins on the first
step two bodies touch and ends when they have been apart for the world's ``contact_release_s``
(so a resting vehicle's contact points flickering between steps stay one episode). Each carries
the impact speed (relative speed of the two bodies on the step before the contact) and whether it
counts as a collision:

- vehicle-vehicle and vehicle-bar contacts always count;
- a vehicle-floor contact counts only if the vehicle hit the floor faster than the world's
  ``floor_impact_speed_m_s`` (default 1 m/s). Standing on the floor before take-off (contact at
  speed 0, present from the first step) and gentle touch-downs (PX4 lands at 0.7 m/s by default)
  are recorded but are not collisions; a vehicle that falls or is flown into the floor is.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["ContactEvent", "TrueState", "TruthHistory", "Truth", "RoomExit"]


@dataclass
class ContactEvent:
    """One contact episode between two bodies (names as in the world)."""

    start_time: float  # s, simulated time of the first touching step
    body_a: str
    body_b: str
    kind: str  # "vehicle-vehicle", "vehicle-bar" or "vehicle-floor"
    impact_speed_m_s: float
    collision: bool
    end_time: float | None = None  # s, None while still touching
    max_normal_force_n: float = 0.0
    position: tuple[float, float, float] = (0.0, 0.0, 0.0)  # world, m, first contact point

    @property
    def names(self) -> tuple[str, str]:
        """The two bodies' names."""
        return (self.body_a, self.body_b)


@dataclass(frozen=True)
class RoomExit:
    """A vehicle's centre left the room bounds at ``time`` (s) at ``position`` (m)."""

    time: float
    vehicle: str
    position: tuple[float, float, float]


@dataclass(frozen=True)
class TrueState:
    """True states of all vehicles at ``time`` (world frame, quaternions xyzw)."""

    time: float
    positions: np.ndarray  # (N, 3) m
    quaternions: np.ndarray  # (N, 4)
    velocities: np.ndarray  # (N, 3) m/s
    angular_velocities: np.ndarray  # (N, 3) rad/s, world frame


@dataclass(frozen=True)
class TruthHistory:
    """Recorded true states: ``times`` (K,) and arrays (K, N, ...) like :class:`TrueState`."""

    names: tuple[str, ...]
    times: np.ndarray
    positions: np.ndarray
    quaternions: np.ndarray
    velocities: np.ndarray
    angular_velocities: np.ndarray

    def positions_at(self, t: np.ndarray | float) -> np.ndarray:
        """Positions interpolated linearly at times ``t`` ((M,) -> (M, N, 3); scalar -> (N, 3))."""
        t_arr = np.atleast_1d(np.asarray(t, dtype=float))
        k = np.clip(np.searchsorted(self.times, t_arr) - 1, 0, len(self.times) - 2)
        t0, t1 = self.times[k], self.times[k + 1]
        w = np.clip((t_arr - t0) / np.where(t1 > t0, t1 - t0, 1.0), 0.0, 1.0)[:, None, None]
        out = self.positions[k] * (1 - w) + self.positions[k + 1] * w
        return out[0] if np.ndim(t) == 0 else out


_NEAR_FROM = 16  # vehicles from which the separation looks at near pairs only
_LIST_M = 1.5  # m, pairs kept in the near-pair list
_MARGIN_M = 0.5  # m, its margin


def _pairs_within(positions: np.ndarray, r: float) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i < j) of points closer than ``r``."""
    sq = np.einsum("ij,ij->i", positions, positions)
    d2 = sq[:, None] + sq[None, :] - 2.0 * (positions @ positions.T)
    return np.nonzero(np.triu(d2 < r * r, 1))


@dataclass
class Truth:
    """Ground truth of one world: current state, optional history, contacts and room exits.

    ``history_every``: record the state every this many physics steps (0 = no history).
    ``min_separation_m`` (with its time and pair) is the smallest centre distance between two
    vehicles in the air (centre more than 5 cm above resting height), over every physics step
    (exact; from 16 vehicles on computed over the near pairs only, see :meth:`_separation`).
    """

    names: tuple[str, ...]
    room_lo: np.ndarray
    room_hi: np.ndarray
    history_every: int = 1
    contacts: list[ContactEvent] = field(default_factory=list)
    room_exits: list[RoomExit] = field(default_factory=list)
    min_separation_m: float = float("inf")
    min_separation_time: float = float("nan")
    min_separation_pair: tuple[str, str] = ("", "")
    _latest: tuple | None = None  # (time, positions, quaternions, velocities, angular velocities)
    _chunks: list[np.ndarray] = field(default_factory=list)  # history, (C, N, 13) each
    _chunk_times: list[np.ndarray] = field(default_factory=list)
    _fill: int = 0  # records in the last chunk
    _outside: np.ndarray | None = None  # who was outside the room at the last record (None: nobody)
    _count: int = 0
    _built: np.ndarray | None = None  # positions at the last near-pair list build
    _near: tuple[np.ndarray, np.ndarray] = (np.zeros(0, int), np.zeros(0, int))
    _all_pairs: tuple[np.ndarray, np.ndarray] | None = None  # (i < j) index pairs, few vehicles

    def record(self, time: float, positions, quaternions, velocities, angular_velocities,
               in_air: np.ndarray | None = None, packed: np.ndarray | None = None) -> None:
        """Called by the world after each physics step with the true states; ``packed``, if
        given, is the same states as one (N, >= 13) array whose first columns are position,
        quaternion, velocity, angular velocity (the world's read buffer: one copy, not four)."""
        self._latest = (time, positions, quaternions, velocities, angular_velocities)
        out = (positions < self.room_lo) | (positions > self.room_hi)
        if np.count_nonzero(out):  # (count_nonzero: no reduction machinery on small arrays)
            outside = out.any(axis=1)
            new = outside if self._outside is None else outside & ~self._outside
            for i in np.flatnonzero(new):
                self.room_exits.append(RoomExit(time, self.names[i], tuple(positions[i].tolist())))
            self._outside = outside
        else:
            self._outside = None  # everyone inside
        if self.history_every and self._count % self.history_every == 0:
            self._store(time, positions, quaternions, velocities, angular_velocities, packed)
        if len(positions) > 1:
            self._separation(time, positions, in_air)
        self._count += 1

    def _store(self, time: float, positions, quaternions, velocities, angular_velocities,
               packed: np.ndarray | None) -> None:
        """Copy one record into the preallocated history (chunks of about 0.5 MB: no arrays
        made per record)."""
        if not self._chunks or self._fill == len(self._chunk_times[-1]):
            n = len(positions)
            rows = max(16, min(4096, (1 << 19) // (104 * n)))
            self._chunks.append(np.empty((rows, n, 13)))
            self._chunk_times.append(np.empty(rows))
            self._fill = 0
        row, k = self._chunks[-1][self._fill], self._fill
        if packed is not None:
            row[:] = packed[:, :13]
        else:
            row[:, 0:3] = positions
            row[:, 3:7] = quaternions
            row[:, 7:10] = velocities
            row[:, 10:13] = angular_velocities
        self._chunk_times[-1][k] = time
        self._fill = k + 1

    def _separation(self, time: float, positions: np.ndarray, in_air) -> None:
        n = len(positions)
        if n < _NEAR_FROM:  # every pair, from a fixed index list
            if self._all_pairs is None:
                self._all_pairs = np.triu_indices(n, 1)
            a, b = self._all_pairs
        elif self.min_separation_m < _LIST_M - _MARGIN_M:
            # Only near pairs can lower the minimum: a Verlet list of the pairs within the
            # minimum so far plus _MARGIN_M (at most _LIST_M), rebuilt when a vehicle has moved
            # half the margin; until then a pair outside it stays farther than the minimum at
            # the build, which can only have fallen since.
            if self._built is None or float(((positions - self._built) ** 2).sum(axis=1).max()) > (
                    0.5 * _MARGIN_M) ** 2:
                self._built = positions.copy()
                self._near = _pairs_within(positions, min(_LIST_M, self.min_separation_m + _MARGIN_M))
            a, b = self._near
        else:
            self._dense_separation(time, positions, in_air)
            return
        if in_air is not None and np.count_nonzero(in_air) < n:
            both = in_air[a] & in_air[b]
            a, b = a[both], b[both]
        if len(a) == 0:
            return
        d = np.take(positions, a, axis=0) - np.take(positions, b, axis=0)
        d2 = np.einsum("ij,ij->i", d, d)
        k = int(np.argmin(d2))
        if d2[k] < self.min_separation_m ** 2:
            self._new_minimum(time, float(np.sqrt(d2[k])), int(a[k]), int(b[k]))

    def _dense_separation(self, time: float, positions: np.ndarray, in_air) -> None:
        """Every pair by one matrix product (many vehicles, none yet closer than the list)."""
        sel = np.arange(len(positions)) if in_air is None else np.flatnonzero(in_air)
        if len(sel) < 2:
            return
        p = positions[sel]
        sq = np.einsum("ij,ij->i", p, p)
        d2 = sq[:, None] + sq[None, :] - 2.0 * (p @ p.T)
        np.fill_diagonal(d2, np.inf)
        i, j = divmod(int(np.argmin(d2)), len(sel))
        dist = float(np.linalg.norm(p[i] - p[j]))  # exact for the closest pair
        if dist < self.min_separation_m:
            self._new_minimum(time, dist, int(sel[i]), int(sel[j]))

    def _new_minimum(self, time: float, dist: float, i: int, j: int) -> None:
        self.min_separation_m = dist
        self.min_separation_time = time
        self.min_separation_pair = (self.names[i], self.names[j])

    def state(self) -> TrueState:
        """The true states after the latest physics step."""
        if self._latest is None:
            raise RuntimeError("no physics step recorded yet")
        return TrueState(*self._latest)

    def history(self) -> TruthHistory:
        """Everything recorded so far, as arrays (empty if history is off)."""
        if not self._chunks:
            n = len(self.names)
            z = np.zeros((0, n, 3))
            return TruthHistory(self.names, np.zeros(0), z, np.zeros((0, n, 4)), z.copy(), z.copy())
        k = self._fill
        s = np.concatenate(self._chunks[:-1] + [self._chunks[-1][:k]])
        times = np.concatenate(self._chunk_times[:-1] + [self._chunk_times[-1][:k]])
        return TruthHistory(self.names, times, s[:, :, 0:3].copy(), s[:, :, 3:7].copy(),
                            s[:, :, 7:10].copy(), s[:, :, 10:13].copy())

    def collisions(self) -> list[ContactEvent]:
        """Contact episodes that count as collisions (see the module docstring)."""
        return [c for c in self.contacts if c.collision]

    def contacts_of(self, name: str) -> list[ContactEvent]:
        """Contact episodes involving body ``name``."""
        return [c for c in self.contacts if name in (c.body_a, c.body_b)]
