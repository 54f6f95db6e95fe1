"""Real-time factor of the simulated lab (simulated seconds per wall second), headless.

For 1, 4, 10, 50 and 200 vehicles hovering in the PyBullet lab with everything on (simulated
VICON at 100 Hz with latency, noise and dropouts; poses forwarded and setpoints streamed at 50 Hz
over the radio; IMU; onboard estimator, modes and SE(3) controller at 240 Hz, one decision per
240 Hz physics step; contact monitor; truth recorded every step), it measures:

- ``lab``: the Lab as configured by default (per-rotor forces: 4 thrusts + drag + torque per
  vehicle and step);
- ``lab_wrench``: the same with ``rotor_forces = "wrench"`` (identical motion, fewer PyBullet calls);
- ``lab_cam``: the default Lab plus a 640x480 TinyRenderer room camera at 1 frame per simulated
  second (``testbed.camera``);
- baseline ``physics``: PyBullet alone in the same run, same bodies, same per-rotor force calls and
  state reads every step, nothing else: the floor no Python replica on PyBullet can go below.
  ``lab/physics`` is the share of that speed the whole lab keeps.
- ``onboard x``: the onboard software alone, vectorised over N vehicles, against N one-vehicle
  instances stepped in a Python loop (the per-drone controller pattern of gym-pybullet-drones),
  over the same IMU input: how much vectorising buys.

Each figure is the median of ``--repeats`` runs of ``--seconds`` simulated seconds (after an
untimed take-off), the variants interleaved run by run; each is given per wall second and, in
brackets, per CPU second of this process (steadier when other work shares the cores: on an idle
machine the two agree). Ratios are medians of the per-run ratios of CPU figures.

Reference, measured on this kind of machine with gym-pybullet-drones (see FIELD-NOTES): 31.8 /
8.6 / 3.5 / 0.71 for 1 / 4 / 10 / 50 drones with 48 Hz control and 7.8 / 2.1 / 0.85 / 0.17 with
240 Hz control. Measured here (2 shared cores, load 2-3, CPU figures): lab
7.6 / 5.1 / 5.7 / 3.2 / 0.97 for 1 / 4 / 10 / 50 / 200 vehicles; with the camera 6.2 / 5.3 /
4.1 / 2.6 / 0.91; PyBullet alone 559 / 165 / 67 / 13 / 2.9.

Run: ``python bench/testbed.py`` (a few minutes on 2 busy cores); ``--sizes 1 4`` for a quick look.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import pybullet as p

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from drones.control import load_controller  # noqa: E402
from drones.model import load_vehicle  # noqa: E402
from drones.onboard import Onboard  # noqa: E402
from testbed.camera import CameraConfig  # noqa: E402
from testbed.lab import Lab, LabConfig  # noqa: E402
from testbed.world import RoomConfig, VehicleStart, World, WorldConfig  # noqa: E402


def _starts(n: int) -> tuple[tuple[VehicleStart, ...], RoomConfig]:
    side = int(np.ceil(np.sqrt(n)))
    spacing = 0.6
    starts = tuple(VehicleStart(f"v{i:03d}", ((i % side) * spacing, (i // side) * spacing, 0.0))
                   for i in range(n))
    hi = max(side * spacing, 1.0)
    return starts, RoomConfig((-1.0, -1.0, 0.0), (hi + 1.0, hi + 1.0, 3.0))


class _Timer:
    """Wall and process-CPU time of a block (CPU time is steady on a shared, busy machine)."""

    def __enter__(self) -> "_Timer":
        self.wall0, self.cpu0 = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc) -> None:
        self.wall = time.perf_counter() - self.wall0
        self.cpu = time.process_time() - self.cpu0


def lab_rtf(n: int, seconds: float, rotor_forces: str = "per_rotor", camera: bool = False,
            seed: int = 0) -> tuple[float, float]:
    """Real-time factor (wall, CPU) of a Lab of ``n`` hovering vehicles over ``seconds``."""
    starts, room = _starts(n)
    cams = (CameraConfig(position=(-3.0, -3.0, 3.0), target=(room.hi_m[0] / 2, room.hi_m[1] / 2, 0.5),
                         width=640, height=480, rate_hz=1.0),) if camera else ()
    cfg = LabConfig(world=WorldConfig(vehicles=starts, room=room, rotor_forces=rotor_forces),
                    cameras=cams)
    lab = Lab(cfg, seed=seed)
    lab.keep_vicon_samples = False
    try:
        lab.advance_to(0.2)
        lab.arm()
        lab.takeoff(1.0)
        lab.advance_to(2.0)
        hold = lab.poses().positions
        steps = int(round(seconds / lab.dt))
        every = int(round(1.0 / (50.0 * lab.dt)))  # setpoints at 50 Hz (about: 48 Hz at 240 Hz)
        with _Timer() as tm:
            for k in range(steps):
                if k % every == 0:
                    lab.send_setpoints(hold)
                lab.step()
        lab.frames()
        return seconds / tm.wall, seconds / tm.cpu
    finally:
        lab.close()


def physics_rtf(n: int, seconds: float) -> tuple[float, float]:
    """PyBullet alone: the same bodies, per-rotor forces, drag and torque applied and states read
    every step, no sensors and no onboard software."""
    starts, room = _starts(n)
    world = World(WorldConfig(vehicles=starts, room=room))
    try:
        cid = world.client_id
        bodies = world.bodies
        rp = [tuple(r) for r in world.model.rotor_positions.tolist()]
        f = world.model.weight_n / 4 * 1.02
        steps = int(round(seconds / world.dt))
        apply_force, apply_torque = p.applyExternalForce, p.applyExternalTorque
        get_pose, get_vel = p.getBasePositionAndOrientation, p.getBaseVelocity
        link, wf = p.LINK_FRAME, p.WORLD_FRAME
        tm = _Timer().__enter__()
        for _ in range(steps):
            for b in bodies:
                for j in range(4):
                    apply_force(b, -1, (0.0, 0.0, f), rp[j], link, physicsClientId=cid)
                apply_force(b, -1, (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), wf, physicsClientId=cid)
                apply_torque(b, -1, (0.0, 0.0, 0.0), wf, physicsClientId=cid)
            p.stepSimulation(physicsClientId=cid)
            for b in bodies:
                get_pose(b, physicsClientId=cid)
                get_vel(b, physicsClientId=cid)
        tm.__exit__()
        return seconds / tm.wall, seconds / tm.cpu
    finally:
        world.close()


def onboard_speedup(n: int, steps: int = 240) -> tuple[float, float]:
    """(vectorised steps per CPU s, speed-up over a per-vehicle loop) of the onboard software."""
    model = load_vehicle("px4_250")
    ctrl = load_controller("px4_250")
    dt = 1 / 240
    rng = np.random.default_rng(0)
    gyro = rng.normal(0, 0.01, (steps, n, 3))
    accel = np.array([0.0, 0.0, 9.80665]) + rng.normal(0, 0.02, (steps, n, 3))
    q = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))

    def prime(ob: Onboard, m: int) -> None:
        for k in range(-4, 1):  # a few poses make the estimator healthy, then arm and take off
            ob.receive_mocap(np.arange(m), np.full(m, k * dt), np.zeros((m, 3)), q[:m])
            ob.step(k * dt, np.zeros((m, 3)), np.tile([0.0, 0.0, 9.80665], (m, 1)))
        if ob.arm() or ob.takeoff(1.0):
            raise RuntimeError("the onboard software refused to take off")

    vec = Onboard(model, n, dt, ctrl)
    prime(vec, n)
    t0 = time.process_time()
    for k in range(steps):
        t = (k + 1) * dt
        if k % 2 == 0:
            vec.receive_mocap(np.arange(n), np.full(n, t), np.zeros((n, 3)), q)
        vec.step(t, gyro[k], accel[k])
    t_vec = time.process_time() - t0
    singles = [Onboard(model, 1, dt, ctrl) for _ in range(n)]
    for ob in singles:
        prime(ob, 1)
    zero = np.zeros((1, 3))
    t0 = time.process_time()
    for k in range(steps):
        t = (k + 1) * dt
        for i, ob in enumerate(singles):
            if k % 2 == 0:
                ob.receive_mocap(np.zeros(1, dtype=int), np.full(1, t), zero, q[:1])
            ob.step(t, gyro[k, i:i + 1], accel[k, i:i + 1])
    t_loop = time.process_time() - t0
    return steps / t_vec, t_loop / t_vec


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1, 4, 10, 50, 200])
    ap.add_argument("--seconds", type=float, default=2.0, help="simulated seconds per timed run")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    print(f"real-time factor (simulated s per wall s; in brackets per CPU s of this process), "
          f"median of {args.repeats} interleaved runs of {args.seconds} s; 240 Hz physics, 240 Hz "
          "onboard control, 100 Hz VICON, 50 Hz setpoints; ratios are medians of per-run ratios")
    print(f"{'N':>4} {'physics':>15} {'lab':>13} {'lab/phys':>9} {'lab_wrench':>13} "
          f"{'lab_cam':>13} {'cam/lab':>8} {'onboard st/s':>13} {'vec x loop':>11}")
    med = statistics.median
    for n in args.sizes:
        seconds = args.seconds if n <= 50 else max(args.seconds / 2, 0.5)
        runs = []
        for r in range(args.repeats):  # interleaved, so that a busy spell hits every variant
            runs.append((physics_rtf(n, seconds), lab_rtf(n, seconds, seed=r),
                         lab_rtf(n, seconds, "wrench", seed=r),
                         lab_rtf(n, max(seconds, 2.0), camera=True, seed=r)))
        col = [[run[k] for run in runs] for k in range(4)]
        wall = [med(x[0] for x in c) for c in col]
        cpu = [med(x[1] for x in c) for c in col]
        lab_phys = med(run[1][1] / run[0][1] for run in runs)
        cam_lab = med(run[3][1] / run[1][1] for run in runs)
        ob_rate, ob_x = onboard_speedup(n)
        fmt = [f"{w:6.2f} ({c:6.2f})" for w, c in zip(wall, cpu)]
        print(f"{n:>4} {fmt[0]:>15} {fmt[1]:>13} {lab_phys:>9.3f} {fmt[2]:>13} {fmt[3]:>13} "
              f"{cam_lab:>8.2f} {ob_rate:>13.0f} {ob_x:>11.1f}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
