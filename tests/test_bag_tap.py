"""The simulated lab's motion-capture tap: the bag gets every VICON sample the ground station
received, without polling the fleet, and exactly what the polling recorder wrote.

Experiment A flown twice on the PyBullet lab (deterministic: the same seed, the same physics), one
bag recorded through the backend's ``mocap_arrivals`` tap and one by polling ``poses()`` at every
physics step (the recorder without a tap): their ``/vicon/`` contents (and truth) are equal to
the last bit, and the tap was drained far less often than the physics stepped. The truth goes on
``/truth/<name>/odom`` as Odometry with the lab's true velocities.
"""

from __future__ import annotations

import numpy as np

from hil.backends import make_backend
from hil.record.bag import BagRecorder, read_bag
from hil.record.scene import scene_of
from hil.run.config import load_experiment
from hil.run.loop import run_experiment


def _fly(tmp_path, tap: bool):
    exp = load_experiment("a_scp_four_bars")
    be = make_backend(exp, "sim")
    drains = []
    arrivals = None
    if tap:
        def arrivals():
            got = be.mocap_arrivals()
            drains.append(0 if got is None else len(got.vehicle))
            return got
    try:
        rec = BagRecorder(tmp_path / ("tap" if tap else "poll"), be.fleet.names, experiment_name=exp.name,
                          experiment_text=exp.text, seed=exp.seed, backend="sim", simulated=True,
                          clock=be.fleet.clock, clock_step_s=be.fleet.clock.dt, handle_signals=False,
                          scene=scene_of(exp))
        with rec:
            result = run_experiment(exp, rec.watch(be.fleet, arrivals=arrivals), truth=be.truth,
                                    recorder=rec)
        steps = round(be.fleet.clock.now() / be.fleet.clock.dt)
    finally:
        be.fleet.close()
        be.close()
    assert result.ended_by == "completed"
    return read_bag(rec.path), drains, steps


def test_the_tap_records_what_polling_recorded_without_polling(tmp_path):
    tapped, drains, steps = _fly(tmp_path, tap=True)
    polled, _, _ = _fly(tmp_path, tap=False)
    for n in tapped.names:
        a, b = tapped.mocap[n], polled.mocap[n]
        assert len(a.capture_times) > 1000
        for f in ("capture_times", "arrival_times", "positions", "quaternions"):
            np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f"{n} {f}")
        np.testing.assert_array_equal(tapped.truth[n].positions, polled.truth[n].positions)
        tr = tapped.truth[n]  # truth as Odometry with the lab's true twists
        assert np.isfinite(tr.velocities).all() and np.isfinite(tr.angular_velocities).all()
        speed = np.linalg.norm(np.diff(tr.positions, axis=0), axis=1) / np.diff(tr.times)
        assert abs(np.median(np.linalg.norm(tr.velocities[1:], axis=1)) - np.median(speed)) < 0.02
        assert np.linalg.norm(tr.velocities, axis=1).max() > 0.3  # it flew
    # every sample once: the tap handed out as many as the bag holds (some before the first read)
    assert sum(drains) >= sum(len(tapped.mocap[n].capture_times) for n in tapped.names)
    assert len(drains) < steps / 2  # drained every 0.1 s and at the run's reads, not every 240 Hz step
