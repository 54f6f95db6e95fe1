"""Simulated radio link: latency, jitter, loss, loss bursts, outages, ordering, determinism."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drones.config import ConfigError, from_table
from testbed.radio import RadioConfig, RadioLink, RadioOutage

CLEAN = dict(loss_probability=0.0)


def stream(link: RadioLink, duration: float, rate_hz: float, n: int):
    """Send a numbered packet to each of ``n`` vehicles at ``rate_hz``; deliver as time goes."""
    got = []
    steps = int(round(duration * rate_hz))
    for k in range(steps):
        t = k / rate_hz
        for i in range(n):
            link.send(t, i, (i, k))
        for d in link.deliver(t):
            assert d.delivery_time <= t + 1e-9
            got.append(d)
    got.extend(link.deliver(duration + 100.0))
    return got


@pytest.mark.parametrize("latency, jitter", [(0.010, 0.002), (0.050, 0.0), (0.020, 0.010)])
def test_latency_mean_equals_configured(latency, jitter):
    link = RadioLink(RadioConfig(latency_s=latency, jitter_s=jitter, **CLEAN), 2,
                     np.random.default_rng(1))
    got = stream(link, 20.0, 50.0, 2)
    assert len(got) == 2000
    delay = np.array([d.delivery_time - d.sent_time for d in got])
    assert delay.mean() == pytest.approx(latency, abs=max(4 * jitter / np.sqrt(3 * 2000), 1e-12))
    assert delay.min() >= latency - jitter - 1e-12 and delay.max() <= latency + jitter + 1e-12


def test_in_order_per_vehicle_by_default_and_reordered_when_configured():
    # packets 2 ms apart with +/- 10 ms jitter: order is kept only by the link's FIFO rule
    for reorder in (False, True):
        cfg = RadioConfig(latency_s=0.020, jitter_s=0.010, reorder=reorder, **CLEAN)
        link = RadioLink(cfg, 3, np.random.default_rng(2))
        got = stream(link, 2.0, 500.0, 3)
        inversions = 0
        for i in range(3):
            seq = [d.payload[1] for d in got if d.vehicle == i]
            assert sorted(seq) == list(range(1000))  # nothing lost, nothing duplicated
            inversions += int(np.count_nonzero(np.diff(seq) < 0))
        if reorder:
            assert inversions > 100
        else:
            assert inversions == 0
        assert np.all(np.diff([d.delivery_time for d in got]) >= 0)


def test_batched_queue_delivers_in_time_order_ties_in_send_order():
    """Packets queued one batch per send call come out exactly as one queue of single packets
    would give them: by delivery time, ties in send order, whatever batch they were sent in
    and however many batches a delivery spans; deliver_arrays() gives the same rows."""
    for jitter in (0.004, 0.0):  # 0: every packet of a call ties with the others
        cfg = RadioConfig(latency_s=0.010, jitter_s=jitter, reorder=True, loss_probability=0.1)
        links = [RadioLink(cfg, 5, np.random.default_rng(4)) for _ in range(2)]
        rng = np.random.default_rng(5)
        sent, got, got_arrays = [], [], []
        t, serial = 0.0, 0
        for k in range(400):
            t += float(rng.choice([0.0, 0.001, 0.003]))  # several calls at one time, or close
            vehicles = rng.integers(0, 5, int(rng.integers(1, 8)))  # repeats: one call, two packets
            payloads = np.arange(serial, serial + len(vehicles), dtype=float)[:, None]
            serial += len(vehicles)
            for link in links:
                ok = link.send_many(t, vehicles, payloads)
            sent.extend((float(p[0]), float(t)) for p in payloads[ok])
            if k % 3 == 0:  # deliveries span several calls' batches
                got.extend(links[0].deliver(t))
                d = links[1].deliver_arrays(t)
                got_arrays.extend(zip(np.asarray(d.payloads)[:, 0].tolist(), d.delivery_time.tolist())
                                  if len(d) else [])
        got.extend(links[0].deliver(t + 1.0))
        d = links[1].deliver_arrays(t + 1.0)
        got_arrays.extend(zip(np.asarray(d.payloads)[:, 0].tolist(), d.delivery_time.tolist()))
        assert links[0].in_flight == links[1].in_flight == 0
        assert sorted(g.payload[0] for g in got) == [s for s, _ in sent]  # each once
        order = sorted(got, key=lambda g: (g.delivery_time, g.payload[0]))
        assert [g.payload[0] for g in got] == [g.payload[0] for g in order]
        assert [(g.payload[0], g.delivery_time) for g in got] == got_arrays


def test_loss_fraction():
    p = 0.05
    link = RadioLink(RadioConfig(loss_probability=p), 4, np.random.default_rng(3))
    got = stream(link, 50.0, 50.0, 4)
    sent = 4 * 2500
    assert link.sent.sum() == sent and link.lost.sum() == sent - len(got)
    assert abs((sent - len(got)) / sent - p) < 4 * np.sqrt(p * (1 - p) / sent)


def test_loss_bursts():
    rate, mean_s = 0.5, 0.4
    cfg = RadioConfig(burst_rate_hz=rate, burst_mean_s=mean_s, **CLEAN)
    link = RadioLink(cfg, 10, np.random.default_rng(4))
    got = stream(link, 200.0, 50.0, 10)
    lost = 1.0 - len(got) / (10 * 200 * 50)
    assert lost == pytest.approx(rate * mean_s / (1 + rate * mean_s), rel=0.1)
    # the losses come in runs (bursts), not scattered: mean run about mean_s * 50 packets
    runs = []
    for i in range(10):
        k = np.zeros(10000, dtype=bool)
        k[[d.payload[1] for d in got if d.vehicle == i]] = True
        padded = np.concatenate(([False], ~k, [False]))
        runs.append(np.flatnonzero(padded[:-1] & ~padded[1:]) -
                    np.flatnonzero(~padded[:-1] & padded[1:]))
    runs = np.concatenate(runs)
    assert runs.mean() / 50.0 == pytest.approx(mean_s + 0.01, rel=0.15)


def test_outage_cuts_one_vehicle_only():
    cfg = RadioConfig(outages=(RadioOutage("b", 1.0, 1.5),), **CLEAN)
    link = RadioLink(cfg, 2, np.random.default_rng(5), names=("a", "b"))
    got = stream(link, 3.0, 100.0, 2)
    sent_b = np.array([d.sent_time for d in got if d.vehicle == 1])
    assert not np.any((sent_b >= 1.0 - 1e-9) & (sent_b < 1.5 - 1e-9))
    assert np.count_nonzero(sent_b >= 1.5 - 1e-9) == 150  # back at once
    assert len([d for d in got if d.vehicle == 0]) == 300


def test_same_seed_same_link_different_seed_different():
    cfg = RadioConfig(loss_probability=0.1, burst_rate_hz=1.0)
    runs = [stream(RadioLink(cfg, 3, np.random.default_rng(s)), 5.0, 50.0, 3)
            for s in (8, 8, 9)]
    assert runs[0] == runs[1]
    assert runs[0] != runs[2]


def test_querying_the_link_does_not_change_what_is_lost():
    cfg = RadioConfig(burst_rate_hz=2.0, burst_mean_s=0.1, loss_probability=0.05)
    a = stream(RadioLink(cfg, 3, np.random.default_rng(6)), 3.0, 50.0, 3)
    nosy = RadioLink(cfg, 3, np.random.default_rng(6))
    got = []
    for k in range(150):
        t = k / 50.0
        nosy.link_down(t, (k * 7) % 3)  # someone asks about one vehicle, now
        for i in range(3):
            nosy.send(t, i, (i, k))
        got.extend(nosy.deliver(t))
    got.extend(nosy.deliver(100.0))
    assert got == a


def test_payload_passes_through_untouched():
    link = RadioLink(RadioConfig(**CLEAN), 1, np.random.default_rng(0))
    payload = {"position": np.array([1.0, 2.0, 3.0])}
    assert link.send(0.0, 0, payload)
    assert link.deliver(0.005) == [] and link.in_flight == 1
    (d,) = link.deliver(1.0)
    assert d.payload is payload and d.sent_time == 0.0


def test_send_many_and_bad_vehicle():
    link = RadioLink(RadioConfig(**CLEAN), 3, np.random.default_rng(0))
    ok = link.send_many(0.0, [2, 0, 1], ["c", "a", "b"])
    assert ok.all()
    got = link.deliver(1.0)
    assert sorted((d.vehicle, d.payload) for d in got) == [(0, "a"), (1, "b"), (2, "c")]
    with pytest.raises(IndexError):
        link.send(0.0, 3, "x")
    link.send(2.0, 0, "late")
    with pytest.raises(ValueError, match="backwards"):
        link.send(1.0, 0, "early")


def test_config_errors():
    with pytest.raises(ConfigError, match=r"radio.loss_probability: 1.5 is out of range"):
        from_table(RadioConfig, {"loss_probability": 1.5}, "exp.toml", "radio")
    with pytest.raises(ConfigError, match="jitter_s"):
        from_table(RadioConfig, {"latency_s": 0.001, "jitter_s": 0.01}, "exp.toml", "radio")
    cfg = from_table(RadioConfig, {"reorder": True, "outages": [{"vehicle": 1, "start_s": 0,
                                                                 "end_s": 1}]}, "e.toml", "radio")
    assert cfg.reorder and cfg.outages == (RadioOutage(1, 0.0, 1.0),)
    with pytest.raises(ValueError, match="vehicle 4"):
        RadioLink(cfg.__class__(outages=(RadioOutage(4, 0.0, 1.0),)), 2, np.random.default_rng(0))


# ---- property tests -----------------------------------------------------------------------


@st.composite
def radio_configs(draw, n: int = 3):
    latency = draw(st.floats(0.0, 0.2))
    outages = draw(st.lists(st.builds(
        lambda v, s, d: RadioOutage(v, s, s + d), st.integers(0, n - 1), st.floats(0.0, 1.0),
        st.floats(0.01, 0.5)), max_size=3))
    return RadioConfig(
        latency_s=latency, jitter_s=draw(st.floats(0.0, 1.0)) * latency,
        loss_probability=draw(st.floats(0.0, 1.0)), burst_rate_hz=draw(st.floats(0.0, 5.0)),
        burst_mean_s=draw(st.floats(0.001, 1.0)), reorder=draw(st.booleans()),
        outages=tuple(outages),
    )


def as_table(obj) -> dict:
    def conv(v):
        if dataclasses.is_dataclass(v):
            return as_table(v)
        return [conv(x) for x in v] if isinstance(v, tuple) else v
    return {f.name: conv(getattr(obj, f.name)) for f in dataclasses.fields(obj)}


@settings(max_examples=60, deadline=None)
@given(cfg=radio_configs(), seed=st.integers(0, 2**32 - 1),
       sends=st.lists(st.tuples(st.floats(0.0, 0.05), st.integers(0, 2)), min_size=1,
                      max_size=200))
def test_property_every_packet_is_delivered_once_or_counted_lost(cfg, seed, sends):
    def one_run():
        link = RadioLink(cfg, 3, np.random.default_rng(seed))
        t, got = 0.0, []
        for k, (dt, v) in enumerate(sends):
            t += dt
            link.send(t, v, k)
            out = link.deliver(t)
            assert all(d.delivery_time <= t + 1e-9 for d in out)
            got.extend(out)
        got.extend(link.deliver(np.inf))
        return link, got
    link, got = one_run()
    assert one_run()[1] == got
    keys = [d.payload for d in got]
    assert len(set(keys)) == len(keys)  # never duplicated
    assert len(got) + int(link.lost.sum()) == len(sends) == int(link.sent.sum())
    assert link.in_flight == 0
    for d in got:
        assert cfg.latency_s - cfg.jitter_s - 1e-12 <= d.delivery_time - d.sent_time
        assert not any(v == d.vehicle and s <= d.sent_time < e for v, s, e in
                       [(o.vehicle, o.start_s, o.end_s) for o in cfg.outages])
        if cfg.reorder:  # no queueing: the delay is the jittered latency itself
            assert d.delivery_time - d.sent_time <= cfg.latency_s + cfg.jitter_s + 1e-12
    if not cfg.reorder:
        for v in range(3):
            seq = [d.payload for d in got if d.vehicle == v]
            assert seq == sorted(seq)  # in send order per vehicle


@settings(max_examples=60, deadline=None)
@given(cfg=radio_configs())
def test_property_config_round_trips_through_a_toml_table(cfg):
    assert from_table(RadioConfig, as_table(cfg), "exp.toml", "radio") == cfg
