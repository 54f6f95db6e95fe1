"""Simulated radio link from the ground computer to the vehicles: latency, jitter and packet loss.

Every packet the ground sends (setpoints, commands, forwarded motion-capture poses) goes through a
:class:`RadioLink`. A packet sent at ``t`` to vehicle ``i`` is either lost or delivered at
``t + latency_s + u``, ``u`` uniform on ``[-jitter_s, +jitter_s]`` (so the mean latency is exactly
``latency_s``). Losses come from three causes:

- random loss, independent per packet (``loss_probability``);
- loss bursts per vehicle (interference, a vehicle behind an obstacle): a Poisson process of
  ``burst_rate_hz`` with exponentially distributed durations of mean ``burst_mean_s``, during which
  every packet to that vehicle is lost (a Gilbert-Elliott channel in continuous time);
- scheduled ``outages`` of one vehicle's link for fault rehearsal (start inclusive, end exclusive);
- scheduled loss windows of a :class:`testbed.faults.RadioFaults` given as ``faults`` (which
  also delays and reorders the packets sent in its reorder windows); it has its own generator.

Order: a real link to one vehicle (one radio address, one serial stream, one UDP socket over a
single WiFi hop) delivers packets in the order sent, so by default a packet never overtakes an
earlier one to the same vehicle: its delivery time is ``max(own, previous delivery to that
vehicle)``. ``reorder = true`` drops that clamp (fault injection: a UDP path that reorders), and
the jitter then reorders packets sent less than ``2 * jitter_s`` apart.

Defaults: a PX4-class vehicle on WiFi/UDP MAVLink through an onboard computer (as the PX4 motion
capture guide recommends) or a Crazyradio PA at 2 Mbit/s: a few ms one way, with queueing in the
radio and the autopilot's MAVLink task; 10 ms +/- 2 ms and 0.5 % random loss are on the
conservative side of both. Bursts are off by default (a clear channel in a lab).

API::

    radio = RadioLink(RadioConfig(), n_vehicles=4, rng=np.random.default_rng(seed))
    radio.send(t, vehicle, payload) -> bool        # False when the packet is lost
    radio.send_many(t, vehicles, payloads) -> (K,) bool
    for d in radio.deliver(t):                     # pops packets due by t, in delivery order
        d.vehicle, d.payload, d.sent_time, d.delivery_time
    d = radio.deliver_arrays(t)                    # the same as arrays (Deliveries): vehicle,
                                                   # payloads, sent_time, delivery_time

Queued packets are kept as one batch per send call (arrays sorted by delivery time), so a
call to 200 vehicles costs a few numpy calls, not 200 queue operations.

``payload`` is any Python object, passed through untouched (not copied). Randomness only from the
Generator given (give each link its own, e.g. ``rng.spawn``).
"""

from __future__ import annotations

import heapq
import logging
import math
from dataclasses import dataclass, field
from typing import Any, NamedTuple, Sequence

import numpy as np

from drones.config import spec

__all__ = ["RadioConfig", "RadioOutage", "RadioLink", "Delivery", "Deliveries"]

log = logging.getLogger(__name__)

_EPS_T = 1e-9  # s
_BLOCK = 1024  # uniforms drawn at once


@dataclass(frozen=True)
class RadioOutage:
    """The link to one vehicle is down for ``start_s <= t < end_s`` (fault rehearsal).

    ``vehicle`` is an index, or a name when the :class:`RadioLink` is given names.
    """

    vehicle: int | str
    start_s: float = field(metadata=spec(ge=0.0, unit="s"))
    end_s: float = field(metadata=spec(ge=0.0, unit="s"))

    def __post_init__(self) -> None:
        if not self.end_s > self.start_s:
            raise ValueError(f"outage end_s ({self.end_s}) must be after start_s ({self.start_s})")
        if isinstance(self.vehicle, int) and self.vehicle < 0:
            raise ValueError(f"outage vehicle index must be >= 0, got {self.vehicle}")


@dataclass(frozen=True)
class RadioConfig:
    """Ground-to-vehicle link parameters (see the module docstring)."""

    latency_s: float = field(default=0.010, metadata=spec(ge=0.0, le=5.0, unit="s",
                             doc="mean one-way latency"))
    jitter_s: float = field(default=0.002, metadata=spec(ge=0.0, le=5.0, unit="s",
                            doc="half-width of the uniform latency jitter, per packet"))
    loss_probability: float = field(default=0.005, metadata=spec(ge=0.0, le=1.0,
                                    doc="chance a packet is lost"))
    burst_rate_hz: float = field(default=0.0, metadata=spec(ge=0.0, le=100.0, unit="Hz",
                                 doc="loss bursts per vehicle per second"))
    burst_mean_s: float = field(default=0.2, metadata=spec(gt=0.0, le=60.0, unit="s",
                                doc="mean duration of a loss burst"))
    reorder: bool = field(default=False, metadata=spec(
        doc="let jitter reorder packets to one vehicle (fault injection)"))
    outages: tuple[RadioOutage, ...] = field(default=(), metadata=spec())

    def __post_init__(self) -> None:
        if self.jitter_s > self.latency_s:
            raise ValueError(
                f"jitter_s ({self.jitter_s} s) must not exceed latency_s ({self.latency_s} s): "
                "a packet cannot arrive before it was sent"
            )


class Delivery(NamedTuple):
    """A packet delivered to ``vehicle``: its payload, send time and delivery time, s."""

    vehicle: int
    payload: Any
    sent_time: float
    delivery_time: float


@dataclass(frozen=True)
class Deliveries:
    """Packets delivered, in delivery order (ties in send order), as arrays of M rows:
    ``vehicle`` (M,) int; ``payloads`` the M payloads (rows of the array given to
    :meth:`RadioLink.send_many`, or a list); ``sent_time``, ``delivery_time`` (M,) s."""

    vehicle: np.ndarray
    payloads: Any
    sent_time: np.ndarray
    delivery_time: np.ndarray

    def __len__(self) -> int:
        return len(self.vehicle)


_NONE = Deliveries(np.zeros(0, dtype=np.intp), (), np.zeros(0), np.zeros(0))
for _a in (_NONE.vehicle, _NONE.sent_time, _NONE.delivery_time):
    _a.flags.writeable = False


@dataclass
class _Batch:
    """The packets of one send call still in flight, sorted by delivery time (``last`` the
    latest, s); packet ``k`` is the call's ``rows[k]``-th (None: the k-th), sequence number
    ``base + rows[k]``; ``cursor`` is the first not yet delivered."""

    when: np.ndarray
    base: int
    rows: np.ndarray | None
    vehicle: np.ndarray
    sent: np.ndarray
    payloads: Any
    last: float
    cursor: int = 0

    def seq(self, k: int) -> int:
        """Sequence number of packet ``k``."""
        return self.base + (k if self.rows is None else int(self.rows[k]))


class RadioLink:
    """Packets from the ground to ``n_vehicles`` vehicles (see the module docstring)."""

    def __init__(self, config: RadioConfig, n_vehicles: int, rng: np.random.Generator,
                 names: Sequence[str] | None = None, faults=None) -> None:
        if n_vehicles < 1:
            raise ValueError(f"n_vehicles must be >= 1, got {n_vehicles}")
        if names is not None and len(names) != n_vehicles:
            raise ValueError(f"{len(names)} names given for {n_vehicles} vehicles")
        self.config = config
        self.n_vehicles = int(n_vehicles)
        self.names = tuple(names) if names is not None else None
        self._rng = rng
        # each vehicle's bursts on its own stream: queries never shift any other draw
        self._burst_rngs = rng.spawn(self.n_vehicles) if config.burst_rate_hz > 0.0 else []
        # one entry per send call still in flight: (next delivery time, its sequence number, batch)
        self._heap: list[tuple[float, int, _Batch]] = []
        self._next_seq = 0  # packets sent so far: the sequence number of the next
        self._queued = 0
        self._last_delivery = np.full(self.n_vehicles, -math.inf)
        self._last_send = -math.inf
        self._outages = [self._resolve(o) for o in config.outages]
        self.faults = faults if faults is not None and faults.active else None
        self._burst_start = np.full(self.n_vehicles, math.inf)
        self._burst_end = np.full(self.n_vehicles, math.inf)
        if config.burst_rate_hz > 0.0:
            for i, g in enumerate(self._burst_rngs):
                self._burst_start[i] = g.exponential(1.0 / config.burst_rate_hz)
                self._burst_end[i] = self._burst_start[i] + g.exponential(config.burst_mean_s)
        self.sent = np.zeros(self.n_vehicles, dtype=np.int64)
        self.lost = np.zeros(self.n_vehicles, dtype=np.int64)
        self._u_block = np.zeros(0)
        self._u_next = 0

    def _resolve(self, o: RadioOutage) -> tuple[int, float, float]:
        if isinstance(o.vehicle, str):
            if self.names is None or o.vehicle not in self.names:
                raise ValueError(f"outage of unknown vehicle {o.vehicle!r}; known: {self.names}")
            return self.names.index(o.vehicle), o.start_s, o.end_s
        if not 0 <= o.vehicle < self.n_vehicles:
            raise ValueError(f"outage of vehicle {o.vehicle}, but there are "
                             f"{self.n_vehicles} vehicles")
        return o.vehicle, o.start_s, o.end_s

    def link_down(self, t: float, vehicle: int) -> bool:
        """True when vehicle ``vehicle``'s link is in a loss burst or an outage at ``t``.

        A query of the present (non-decreasing times); each vehicle's bursts have their own
        random stream, so asking never changes what is lost."""
        if self.config.burst_rate_hz > 0.0:
            while self._burst_end[vehicle] <= t:
                g = self._burst_rngs[vehicle]
                self._burst_start[vehicle] = self._burst_end[vehicle] + g.exponential(
                    1.0 / self.config.burst_rate_hz)
                self._burst_end[vehicle] = self._burst_start[vehicle] + g.exponential(
                    self.config.burst_mean_s)
            if self._burst_start[vehicle] <= t < self._burst_end[vehicle]:
                return True
        if self.faults is not None and self.faults.down(t, vehicle):
            return True
        return any(v == vehicle and s <= t < e for v, s, e in self._outages)

    def send(self, t: float, vehicle: int, payload: Any) -> bool:
        """Send ``payload`` to vehicle ``vehicle`` at ``t`` s (non-decreasing); False if lost."""
        return bool(self.send_many(t, (vehicle,), (payload,))[0])

    def send_many(self, t: float | np.ndarray, vehicles: Sequence[int] | np.ndarray,
                  payloads: Sequence[Any]) -> np.ndarray:
        """Send ``payloads[k]`` to ``vehicles[k]`` at ``t`` (one time, or (K,) non-decreasing
        times), in that order; (K,) bool sent. The random draws of the K packets are made at
        once (K loss draws, then K jitter draws)."""
        v = np.asarray(vehicles, dtype=np.intp).reshape(-1)
        k = len(v)
        if k != len(payloads):
            raise ValueError(f"{k} vehicles for {len(payloads)} payloads")
        if k == 0:
            return np.zeros(0, dtype=bool)
        n = self.n_vehicles
        vl = v.tolist()  # small batches: Python's min, max and set beat numpy's reductions
        if min(vl) < 0 or max(vl) >= n:
            bad = next(i for i in vl if not 0 <= i < n)
            raise IndexError(f"vehicle {bad} out of range 0..{n - 1}")
        if isinstance(t, float) or np.ndim(t) == 0:
            first = last = float(t)
            tl = [first] * k
        else:
            ta = np.asarray(t, dtype=float).reshape(-1)
            if len(ta) not in (1, k):
                raise ValueError(f"{len(ta)} send times for {k} packets")
            if len(ta) > 1 and np.any(np.diff(ta) < -_EPS_T):
                raise ValueError(f"time went backwards: send at {ta.min()} s after {ta[0]} s")
            tl = ta.tolist() if len(ta) == k else ta.tolist() * k
            first, last = tl[0], tl[-1]
        if first < self._last_send - _EPS_T:
            raise ValueError(f"time went backwards: send at {first} s after {self._last_send} s")
        self._last_send = last
        cfg = self.config
        unique = k == 1 or len(set(vl)) == k  # one packet per vehicle (the usual case)
        if k == 1:
            self.sent[vl[0]] += 1
        elif unique:
            self.sent[v] += 1
        else:
            np.add.at(self.sent, v, 1)
        # fixed draw order per call, lost or not: K loss uniforms, then K jitter uniforms
        u = self._uniforms(2 * k)
        ok = u[:k] >= cfg.loss_probability
        sent = np.array(tl)
        when = sent + cfg.latency_s
        if cfg.jitter_s > 0.0:
            when += -cfg.jitter_s + (cfg.jitter_s + cfg.jitter_s) * u[k:]
        faults = self.faults
        if cfg.burst_rate_hz > 0.0 or faults is not None or self._outages:
            for j in range(k):
                if ok[j] and (self.link_down(tl[j], vl[j]) or
                              (faults is not None and faults.lose(tl[j], vl[j]))):
                    ok[j] = False
        keep = ok
        if faults is not None:
            extra = np.array([faults.extra_delay(tj) for tj in tl])
            when = when + extra
            keep = ok & (extra <= 0.0)  # a reorder window: late, free to overtake or be overtaken
        n_ok = int(np.count_nonzero(ok))
        all_ok = n_ok == k
        if not all_ok:
            np.add.at(self.lost, v[~ok], 1)
        if not cfg.reorder and (n_ok if keep is ok else np.count_nonzero(keep)):
            if unique and all_ok and keep is ok:
                when = np.maximum(when, self._last_delivery[v])
                self._last_delivery[v] = when
            elif unique:
                vk = v[keep]
                when[keep] = np.maximum(when[keep], self._last_delivery[vk])
                self._last_delivery[vk] = when[keep]
            else:
                for j in np.flatnonzero(keep):
                    when[j] = max(when[j], self._last_delivery[v[j]])
                    self._last_delivery[v[j]] = when[j]
        self._queue_batch(v, payloads, sent, when, None if all_ok else np.flatnonzero(ok))
        return ok

    def _queue_batch(self, v: np.ndarray, payloads: Sequence[Any], sent: np.ndarray,
                     when: np.ndarray, rows: np.ndarray | None) -> None:
        """Queue the packets ``rows`` (None: all) of one call as one batch sorted by delivery
        time, ties in send order (the order a per-packet queue would give)."""
        base = self._next_seq
        self._next_seq += len(v)
        if rows is None and len(v) > 1:
            rows = np.argsort(when, kind="stable")
        elif rows is not None:
            if len(rows) == 0:
                return
            rows = rows[np.argsort(when[rows], kind="stable")]
        if rows is None:  # a single packet
            b = _Batch(when, base, None, v, sent, payloads, float(when[0]))
        else:
            pl = payloads[rows] if isinstance(payloads, np.ndarray) else [payloads[j] for j in rows.tolist()]
            b = _Batch(when[rows], base, rows, v[rows], sent[rows], pl, float(when[rows[-1]]))
        heapq.heappush(self._heap, (float(b.when[0]), base + (0 if rows is None else int(rows[0])), b))
        self._queued += len(b.when)

    def _uniforms(self, m: int) -> np.ndarray:
        """The next ``m`` uniforms on [0, 1) of this link's generator, drawn ahead in blocks
        and consumed in order: the same doubles, in the same order, as one ``random`` call
        per need (``uniform(a, b)`` is ``a + (b - a) * random()``), at one generator call per
        few hundred packets."""
        i = self._u_next
        if i + m > len(self._u_block):
            self._u_block = np.concatenate((self._u_block[i:], self._rng.random(max(_BLOCK, m))))
            i = 0
        self._u_next = i + m
        return self._u_block[i:i + m]

    def deliver(self, t: float) -> list[Delivery]:
        """Pop every packet due by ``t`` s, in delivery order (ties in send order)."""
        d = self.deliver_arrays(t)
        return [Delivery(*row) for row in zip(d.vehicle.tolist(), d.payloads, d.sent_time.tolist(),
                                              d.delivery_time.tolist())]

    def deliver_arrays(self, t: float) -> "Deliveries":
        """:meth:`deliver` as arrays (no object per packet): the packets due by ``t`` s."""
        heap = self._heap
        if not heap or heap[0][0] > t + _EPS_T:
            return _NONE
        parts = []
        due = t + _EPS_T
        while heap and heap[0][0] <= due:
            b = heapq.heappop(heap)[2]
            c = b.cursor
            j = len(b.when) if b.last <= due else c + int(b.when[c:].searchsorted(due, side="right"))
            parts.append((b, c, j))
            if j < len(b.when):
                b.cursor = j
                heapq.heappush(heap, (float(b.when[j]), b.seq(j), b))
        self._queued -= sum(j - c for _, c, j in parts)
        if len(parts) == 1:
            b, c, j = parts[0]
            return Deliveries(b.vehicle[c:j], b.payloads[c:j], b.sent[c:j], b.when[c:j])
        when = np.concatenate([b.when[c:j] for b, c, j in parts])
        seq = np.concatenate([b.base + (np.arange(c, j) if b.rows is None else b.rows[c:j])
                              for b, c, j in parts])
        order = np.lexsort((seq, when))
        if all(isinstance(b.payloads, np.ndarray) for b, _, _ in parts):
            pl = np.concatenate([b.payloads[c:j] for b, c, j in parts])[order]
        else:
            flat = [x for b, c, j in parts for x in b.payloads[c:j]]
            pl = [flat[i] for i in order.tolist()]
        return Deliveries(np.concatenate([b.vehicle[c:j] for b, c, j in parts])[order], pl,
                          np.concatenate([b.sent[c:j] for b, c, j in parts])[order], when[order])

    @property
    def in_flight(self) -> int:
        """Packets sent and not yet delivered."""
        return self._queued
