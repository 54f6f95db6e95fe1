"""Real-time factor of the simulated lab (simulated seconds per wall second), headless.

For 1, 4, 10, 50 and 200 vehicles hovering in the PyBullet lab with everything on (simulated
VICON at 100 Hz with latency, noise and dropouts; poses forwarded and setpoints streamed at 50 Hz
over the radio; IMU; onboard software multi-rate as PX4's: estimator, modes and position control
at 120 Hz, attitude and rate control and mixer at 240 Hz, one decision per 240 Hz physics step;
contact monitor; truth recorded every step), it measures:

- ``lab``: the Lab as configured by default (wrench force mode, ground effect and downwash,
  accelerometer bias, exact latencies: everything on);
- ``lab_cam``: the default Lab plus a 640x480 TinyRenderer room camera at 1 frame per simulated
  second (``testbed.camera``);
- peer ``rotorpy``: RotorPy (Folk et al. 2023; PyPI ``rotorpy``), N ``Multirotor`` + ``SE3Control``
  instances hovering, its default aerodynamics (rotor drag, induced inflow) and ``solve_ivp``
  integration, stepped and controlled at 240 Hz like the lab, no sensors or latency (less work
  than the lab does); ``lab/rotorpy`` is the lab's speed over it, in the same run;
- ``--per-rotor`` adds ``lab_per_rotor`` (forces at each rotor: twice the PyBullet calls);
- baseline ``physics``: PyBullet alone in the same run, same bodies, the same force and torque
  calls (wrench mode) and state reads every step, nothing else: the floor no Python replica on PyBullet can go below.
  ``lab/physics`` is the share of that speed the whole lab keeps.
- ``onboard x``: the onboard software alone, vectorised over N vehicles, against N one-vehicle
  instances stepped in a Python loop (the per-drone controller pattern of gym-pybullet-drones),
  over the same IMU input: how much vectorising buys.

Each figure is the median of ``--repeats`` runs of ``--seconds`` simulated seconds (after an
untimed take-off), the variants interleaved run by run; each is given per wall second and, in
brackets, per CPU second of this process (steadier when other work shares the cores: on an idle
machine the two agree). Ratios are medians of the per-run ratios of CPU figures.

Reference, measured on this kind of machine with gym-pybullet-drones (see FIELD-NOTES; not on
PyPI in a usable form, so not measured here): 7.2 / 0.57 / 0.11 / 0.034 for 1 / 10 / 50 / 200
drones with 240 Hz control. Figures of this script: README, "Benchmarks" (``--repeats 2``:
medians of 2 runs at every size).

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


def lab_rtf(n: int, seconds: float, rotor_forces: str = "wrench", camera: bool = False,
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


def rotorpy_rtf(n: int, seconds: float) -> tuple[float, float]:
    """RotorPy peer: ``n`` independent Crazyflie ``Multirotor`` + ``SE3Control`` hovering, 240 Hz."""
    from rotorpy.controllers.quadrotor_control import SE3Control
    from rotorpy.trajectories.hover_traj import HoverTraj
    from rotorpy.vehicles.crazyflie_params import quad_params
    from rotorpy.vehicles.multirotor import Multirotor

    dt = 1.0 / 240.0
    hover = float(np.sqrt(quad_params["mass"] * 9.81 / (4 * quad_params["k_eta"])))
    side = int(np.ceil(np.sqrt(n)))
    vehicles, controllers, trajs, states = [], [], [], []
    for i in range(n):
        x0 = np.array([0.6 * (i % side), 0.6 * (i // side), 1.0])
        state = {"x": x0, "v": np.zeros(3), "q": np.array([0.0, 0.0, 0.0, 1.0]), "w": np.zeros(3),
                 "wind": np.zeros(3), "rotor_speeds": np.full(4, hover)}
        vehicles.append(Multirotor(quad_params, initial_state=state))
        controllers.append(SE3Control(quad_params))
        trajs.append(HoverTraj(x0=x0))
        states.append(state)
    steps = max(1, int(round(seconds / dt)))
    with _Timer() as tm:
        for k in range(steps):
            t = k * dt
            for i in range(n):
                u = controllers[i].update(t, states[i], trajs[i].update(t))
                states[i] = vehicles[i].step(states[i], u, dt)
    if not np.allclose(states[0]["x"], trajs[0].update(0.0)["x"], atol=0.05):
        raise RuntimeError("the RotorPy peer did not hover")
    return steps * dt / tm.wall, steps * dt / tm.cpu


def physics_rtf(n: int, seconds: float) -> tuple[float, float]:
    """PyBullet alone: the same bodies, a resultant force and torque applied in body axes (the
    lab's default wrench mode) and states read every step, no sensors and no onboard software."""
    starts, room = _starts(n)
    world = World(WorldConfig(vehicles=starts, room=room))
    try:
        cid = world.client_id
        bodies = world.bodies
        f = world.model.weight_n / 4 * 1.02
        steps = int(round(seconds / world.dt))
        apply_force, apply_torque = p.applyExternalForce, p.applyExternalTorque
        get_pose, get_vel = p.getBasePositionAndOrientation, p.getBaseVelocity
        lf = p.LINK_FRAME
        tm = _Timer().__enter__()
        for _ in range(steps):
            for b in bodies:
                apply_force(b, -1, (0.0, 0.0, 4.0 * f), (0.0, 0.0, 0.0), lf, physicsClientId=cid)
                apply_torque(b, -1, (0.0, 0.0, 0.0), lf, physicsClientId=cid)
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
    ap.add_argument("--per-rotor", action="store_true", help="also the per-rotor force mode")
    ap.add_argument("--no-camera", action="store_true", help="skip the camera variant")
    args = ap.parse_args(argv)
    print(f"real-time factor (simulated s per wall s; in brackets per CPU s of this process), "
          f"median of {args.repeats} interleaved runs of {args.seconds} s; 240 Hz physics, onboard "
          "attitude control at 240 Hz and filter at 120 Hz, 100 Hz VICON, 50 Hz setpoints; ratios are medians of per-run ratios "
          "of CPU figures")
    names = ["physics", "lab", "rotorpy"] + ([] if args.no_camera else ["lab_cam"]) + (
        ["lab_per_rotor"] if args.per_rotor else [])
    print(f"{'N':>4} " + " ".join(f"{nm:>15}" for nm in names)
          + f" {'lab/phys':>9} {'lab/rotorpy':>11} {'onboard st/s':>13} {'vec x loop':>11}")
    med = statistics.median
    for n in args.sizes:
        seconds = args.seconds if n <= 50 else max(args.seconds / 2, 0.5)
        rp_seconds = seconds if n <= 4 else max(0.1, seconds * 4 / n)  # RotorPy: ~5 ms a vehicle
        runs = []
        for r in range(args.repeats):  # interleaved, so that a busy spell hits every variant
            run = {"physics": physics_rtf(n, seconds), "lab": lab_rtf(n, seconds, seed=r),
                   "rotorpy": rotorpy_rtf(n, rp_seconds)}
            if not args.no_camera:
                run["lab_cam"] = lab_rtf(n, max(seconds, 2.0), camera=True, seed=r)
            if args.per_rotor:
                run["lab_per_rotor"] = lab_rtf(n, seconds, "per_rotor", seed=r)
            runs.append(run)
        cells = [f"{med(x[nm][0] for x in runs):6.2f} ({med(x[nm][1] for x in runs):6.2f})"
                 for nm in names]
        lab_phys = med(x["lab"][1] / x["physics"][1] for x in runs)
        lab_rp = med(x["lab"][1] / x["rotorpy"][1] for x in runs)
        ob_rate, ob_x = onboard_speedup(n)
        print(f"{n:>4} " + " ".join(f"{c:>15}" for c in cells)
              + f" {lab_phys:>9.3f} {lab_rp:>11.1f} {ob_rate:>13.0f} {ob_x:>11.1f}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
