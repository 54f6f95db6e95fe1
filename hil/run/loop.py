"""The ground station's run loop, written once against :class:`hil.interface.Fleet`.

One loop for every backend: read the motion-capture poses; at each PSG iteration draw the
target bins; plan and re-plan with MPC-SCP from the measured states; stream setpoints at a fixed
rate; log everything as it goes; stop on completion, on a safety event or on Ctrl-C, cleanly
(the vehicles land and the outputs are written in every case).

The loop sees only what a real ground computer sees (poses through the fleet). Numbers that need
the truth (true separation, tracking error, physics contacts) come from an optional ``truth``
object that only simulated backends provide (:class:`TruthProbe`).
"""

from __future__ import annotations

import logging
import math
import time
from typing import Callable

import numpy as np

from guidance.bins import BinGrid
from guidance.consensus import consensus_estimate, exact_distribution
from guidance.markov import hellinger_distance
from guidance.mpc import MpcScp
from guidance.psg import psg_step
from guidance.scp import Target, plan as scp_plan
from guidance.slots import assign_slots
from guidance.trajectory import Trajectory
from hil.run.config import Experiment
from hil.run.feasibility import not_airborne
from hil.record.bag import NORMAL_EVENT_KINDS, BagRecorder, InfeasibleEvent
from hil.interface import Fleet, FleetError, SafetyEvent, SetpointBatch, WallClock
from hil.run.mocap_state import MocapState
from hil.run.outcome import RunResult, RunStopped, TruthProbe, twists
from hil.run.monitors import EmergencyStop, MonitorVerdict, SafetyMonitor
from hil.run.pacing import PacedClock, while_streaming
from hil.run.certified import descent
from hil.run.landing import land_all
from hil.run.replanning import PlanStream
from hil.record.runlog import RunLog

__all__ = ["RunResult", "RunStopped", "TruthProbe", "run_experiment"]

log = logging.getLogger(__name__)


class _Run:
    def __init__(self, exp: Experiment, fleet: Fleet, truth: TruthProbe | None,
                 recorder: BagRecorder | None, frame_hook: Callable[..., None] | None,
                 progress: Callable[[float, str], None] | None, stop: Callable[[], bool],
                 emergency: EmergencyStop | None = None, realtime: bool = False) -> None:
        self.exp = exp
        self.fleet = fleet
        self.clock = fleet.clock
        self.truth = truth
        self.rec = recorder
        self.record_reads = recorder is not None and not recorder.watches(fleet)  # a watch records them itself
        self.frame_hook = frame_hook
        self.progress = progress
        self.stop = stop
        self.names = fleet.names
        n = len(self.names)
        self.rng = np.random.default_rng(exp.seed)
        self.mocap = MocapState(n)
        self.active = np.ones(n, dtype=bool)
        self.yaws = exp.start_yaws()
        self.log = RunLog(self.names, exp.planner.rcol, exp.bars_xy,
                          vertical_radius=exp.monitor.vertical_radius_m)
        self.period = 1.0 / exp.setpoint_rate_hz
        self.hold_positions: np.ndarray | None = None
        self.ground_z = np.full(n, float(exp.room.lo_m[2]))  # m: where each vehicle lands
        self.t0 = self.clock.now()
        # Plan with the radii grown by the safety margin, so that tracking errors do not eat into
        # the separations the experiment asks for (the report checks those, on the truth).
        m = exp.safety_margin_m
        self.plan_settings = exp.planner.grown(m)
        self.mpc = MpcScp(self.plan_settings, exp.mpc, len(self.names))
        # Every streamed plan is certified with half the margin: the planner keeps the whole
        # margin, the other half is left for tracking errors.
        self.stream = PlanStream(
            n, self.mpc, exp.bars_xy, exp.planner.rcol + 0.5 * m,
            None if exp.planner.separation == "sphere" else exp.planner.rz + 0.5 * m,  # downwash
            exp.planner.obstacle_radius + 0.5 * m, realtime, self.log, self._note_events,
            self._record_plans, poll_s=self.period)
        self.flying_plans = False  # the stream's plans are flown (after take-off)
        self.emergency = emergency
        self.monitor = SafetyMonitor(exp.monitor, self.names, emergency)
        self.monitoring = False
        self.landing = False  # in finish(): the monitor reports, it no longer stops the run

    # ------------------------------------------------------------------ ticking
    def _read(self) -> None:
        snap = self.fleet.poses()
        rows = self.mocap.update(snap.positions, snap.capture_times, snap.valid)
        if self.record_reads and len(rows):
            self.rec.record_mocap(snap)
        for ev in self.fleet.events():
            self._event(ev)
        self.monitoring = self.monitoring or bool(np.all(snap.valid))
        if self.monitoring:  # from the first pose of every vehicle on (before: pre-flight waits)
            self._act(self.monitor.check(self.clock.now(), snap, self.active))
        if self.frame_hook is not None:  # every read, so the video covers take-off and landing
            self.frame_hook(self.clock.now(), False)

    def _act(self, verdict: MonitorVerdict) -> None:
        """Carry out the safety monitor's verdict: report, hold, land, or stop the run."""
        if verdict.quiet:
            return
        for ev in verdict.events:
            self._event(ev)
        for names, command, lands in ((verdict.land, self.fleet.land, True),
                                      (verdict.hold, self.fleet.hold, False)):
            if names:
                command(tuple(names))
                self._leave([self.names.index(nm) for nm in names], landing=lands)
        if verdict.stop and not self.landing:
            raise RunStopped("safety monitor: " + (verdict.events[-1].kind if verdict.events
                                                   else "no vehicle left to fly"))

    def _event(self, ev: SafetyEvent) -> None:
        entry = {"time": ev.time, "vehicle": ev.vehicle, "kind": ev.kind, "detail": ev.detail}
        self.log.safety_events.append(entry)
        level = logging.INFO if ev.kind in NORMAL_EVENT_KINDS else logging.WARNING
        log.log(level, "event at %.2f s: %s %s %s", ev.time, ev.vehicle, ev.kind, ev.detail)
        if self.rec is not None:
            self.rec.record_event(ev)
        if ev.kind in ("link_lost", "vehicle_lost"):
            i = self.names.index(ev.vehicle) if ev.vehicle in self.names else None
            if i is not None and self.active[i]:
                self._leave([i], landing=False)  # last seen there: held (or its failsafe)
                if ev.kind == "vehicle_lost" and self.exp.mode == "psg_mpc":
                    log.warning("%s lost: PSG goes on without it", ev.vehicle)
                    return  # the swarm repairs the formation without the lost agent
                others = tuple(nm for j, nm in enumerate(self.names) if self.active[j])
                if others:
                    self.fleet.hold(others)
                raise RunStopped(f"{ev.vehicle} lost: the others hold")

    def _leave(self, idx, landing: bool) -> None:
        """Vehicles ``idx`` stop flying our plans (held, landing, lost): each is certified, and
        avoided by the planner, as what it does from now: a hold where it was last measured, or
        a landing descent from there (:meth:`PlanStream.fix`)."""
        t = self.clock.now()
        for i in idx:
            self.active[i] = False
            p = self.mocap.p[i]
            if not np.all(np.isfinite(p)):  # never seen or lost: where its plan has it now
                if not self.stream.trajectories:
                    continue
                p = self.stream.trajectories[i].state(t)[:3]
            tr = descent(t, p, self.ground_z[i]) if landing else Trajectory.hold(t, p)
            self.stream.fix(t, int(i), tr, self.active)

    def _wait(self, condition: Callable[[], bool], timeout: float, what: str) -> None:
        deadline = self.clock.now() + timeout
        while not condition():
            if self.stop():
                raise KeyboardInterrupt
            if self.clock.now() > deadline:
                raise RunStopped(f"timed out after {timeout:.1f} s waiting for {what}")
            self.clock.sleep(0.05)
            self._read()

    def _sample(self, t: float) -> SetpointBatch:
        if self.flying_plans:
            p, v, a = self.stream.sample(t)
        else:
            p = self.hold_positions
            v = np.zeros_like(p)
            a = np.zeros_like(p)
        return SetpointBatch(p, v, a, self.yaws, mask=self.active.copy())

    def _tick(self, t: float) -> None:
        batch = self._sample(t)
        self.fleet.send_setpoints(batch)
        self._read()
        if self.rec is not None:
            self.rec.record_setpoints(t, self.names, batch)
        observed = self.mocap.p
        if self.truth is not None:
            observed = np.asarray(self.truth.positions(), dtype=float)
            if self.rec is not None:
                self.rec.record_truth(t, self.names, observed, self.truth.quaternions(), *twists(self.truth))
        self.log.tick(t, batch.positions, observed, self.active)

    def _stream_once(self) -> None:
        """One tick of the committed plans (while a plan is computed in the background)."""
        t = self.clock.now()
        self._tick(t)
        self.clock.sleep_until(t + self.period)

    def _fly(self, duration: float, label: str, replanning: bool = False) -> None:
        """Stream setpoints for ``duration`` s; with ``replanning``, the MPC re-plans on the
        stream's schedule (see :class:`hil.run.replanning.PlanStream`)."""
        t_start = self.clock.now()
        t_end = t_start + duration
        k = 0
        while True:
            t = self.clock.now()
            if t >= t_end - 1e-9:
                break
            if self.emergency is not None and self.emergency.requested:
                raise RunStopped("emergency stop")
            if self.stop():
                raise KeyboardInterrupt
            if t - self.t0 > self.exp.time_limit_s:
                raise RunStopped(f"time limit {self.exp.time_limit_s} s reached")
            if replanning:
                self.stream.step(t, self.clock.now, self.mocap.state, self.active)
                t = self.clock.now()
            self._tick(t)
            if self.progress is not None and k % max(1, int(round(1.0 / self.period))) == 0:
                self.progress(t - self.t0, label)
            k += 1
            self.clock.sleep_until(t_start + k * self.period)

    # ------------------------------------------------------------------ planning
    def _record_plans(self, t: float, trajs: list[Trajectory], accepted: np.ndarray) -> None:
        """The committed plans (bag: those newly accepted), and agent 0's for the figures."""
        if self.rec is not None:
            for i, tr in enumerate(trajs):
                if self.active[i] and accepted[i]:
                    self.rec.record_plan(t, self.names[i], tr)
        self.log.replans.append({
            "time": t,
            "position": self.mocap.p[0].copy(),
            "plan": np.asarray(trajs[0].positions).copy(),
        })

    def _note_events(self, events) -> None:
        for ev in events:
            entry = {"time": float(getattr(ev, "time", math.nan)),
                     "agent": self.names[int(ev.agent)] if int(ev.agent) < len(self.names) else str(ev.agent),
                     "kind": str(getattr(ev, "kind", "")),
                     "detail": str(getattr(ev, "detail", ""))}
            self.log.infeasible_events.append(entry)
            if self.rec is not None:
                self.rec.record_event(InfeasibleEvent(entry["time"], entry["agent"], self.exp.mode,
                                                      entry["kind"], entry["detail"]))

    def _targets_points(self, goals: np.ndarray) -> list[Target]:
        tol = self.exp.vehicles.goal_tolerance_m
        return [Target.point(g, tol) for g in goals]

    def _adopt(self, t: float, trajs: list[Trajectory]) -> None:
        """Fly whole plans computed at once (SCP) from ``t``: certified from when they start to
        be flown (a plan computed on the wall clock arrives late; agents at rest wait for it)."""
        self.stream.adopt(t, self.clock.now(), trajs, self.active, tol=0.5 * self.period)
        self.flying_plans = True

    # ------------------------------------------------------------------ phases
    def prepare(self) -> None:
        self._read()
        self._wait(lambda: bool(np.all(np.isfinite(self.mocap.p))), 5.0, "motion capture of every vehicle")
        self.ground_z = self.mocap.p[:, 2].copy()
        self._wait(lambda: all(s.healthy for s in self.fleet.status()), 5.0,
                   "every vehicle's pre-flight checks")
        self.fleet.arm()
        self.fleet.takeoff(self.exp.altitude_m)
        floor = 0.0
        target_z = floor + self.exp.altitude_m

        settled_since = [math.inf]

        def airborne() -> bool:
            st = self.fleet.status()
            z = self.mocap.p[:, 2]
            ok = all(s.in_air and s.mode != "takeoff" for s, a in zip(st, self.active) if a) and \
                bool(np.all(np.abs(z[self.active] - target_z) < 0.05))
            now = self.clock.now()
            settled_since[0] = min(settled_since[0], now) if ok else math.inf
            return now - settled_since[0] >= 0.5

        try:
            self._wait(airborne, self.exp.takeoff_timeout_s, "take-off of every vehicle")
        except RunStopped as exc:
            why = not_airborne(self.exp, self.fleet.status(), self.mocap.p[:, 2], self.active,
                               target_z)
            raise RunStopped(f"{exc}: {why}") from None
        self.hold_positions = self.mocap.p.copy()
        self.hold_positions[:, 2] = target_z
        self.stream.reset(self.clock.now(), self.hold_positions)
        self.flying_plans = True
        self.log.iteration_start()

    def fly_scp(self) -> None:
        goals = np.array(self.exp.vehicles.goals_m, dtype=float)
        t = self.clock.now()
        state = self.mocap.state(t)
        wall = time.perf_counter()
        result = while_streaming(self.stream.realtime, self._stream_once, scp_plan, state,
                                 self._targets_points(goals), self.exp.bars_xy,
                                 self.plan_settings, t0=t)
        self.log.replan_wall_s.append(time.perf_counter() - wall)
        self._note_events(result.events)
        self.log.replan_count += 1
        self._adopt(t, list(result.trajectories))
        duration = max(tr.t_end for tr in self.stream.trajectories) - self.clock.now()
        self._fly(duration + self.exp.settle_s, "scp")
        self.log.iteration_end(self.clock.now())

    def fly_mpc(self) -> None:
        goals = np.array(self.exp.vehicles.goals_m, dtype=float)
        targets = self._targets_points(goals)
        duration = self.exp.planner.steps * self.exp.planner.dt
        final = self.clock.now() + duration
        self.stream.begin(self.clock.now(), targets, final)
        self._fly(duration + self.exp.settle_s, "mpc-scp", replanning=True)
        self.stream.end()
        self.log.iteration_end(self.clock.now())

    def fly_psg(self) -> None:
        """PSG iterations (Method 1, then MPC-SCP to the drawn bins). An agent outside every
        bin (a start area wider than the grid, or pushed out) is not counted in the swarm
        distribution ``f`` (that is over the agents in bins, as are the Hellinger distances
        reported); it draws its target bin from ``pi`` itself (``guidance.psg.psg_step``) and
        flies into the grid."""
        psg = self.exp.psg
        grid: BinGrid = psg.grid
        distances = grid.step_distances()
        pi = self.exp.formation_pi(psg.formation)
        changes = {c.iteration: c.formation for c in psg.changes}
        damage = {d.iteration: d for d in psg.damage}
        duration = self.exp.planner.steps * self.exp.planner.dt
        for it in range(1, psg.iterations + 1):
            if it in changes:
                pi = self.exp.formation_pi(changes[it])
            t = self.clock.now()
            current = grid.bin_of(self.mocap.p)
            scattered = (self._damage(damage[it], current) if it in damage
                         else np.zeros(len(self.names), dtype=bool))
            idx = np.flatnonzero(self.active)
            cur_active = current[idx]
            estimate = None  # exact: every agent knows the swarm distribution
            if psg.estimate.estimate == "consensus":  # each agent's own, from its neighbours
                cons = consensus_estimate(cur_active, grid.n_bins, self.mocap.p[idx],
                                          psg.estimate.comm_radius, psg.estimate.rounds)
                estimate = cons.estimates
                self.log.consensus_errors.append(cons.max_error)
                if not cons.within(psg.estimate.eps_consensus):
                    log.info("PSG iteration %d: consensus error %.3f above eps %.3f", it,
                             cons.max_error, psg.estimate.eps_consensus)
            targets_active, _ = psg_step(cur_active, pi, distances, self.rng, estimate=estimate,
                                         homogeneous=psg.estimate.homogeneous,
                                         variant=psg.estimate.variant)
            targets = np.full(len(self.names), -1)
            targets[idx] = targets_active
            targets[scattered] = self.rng.integers(0, grid.n_bins, int(scattered.sum()))
            if self.frame_hook is not None:  # the pictures show the iteration and the targets
                aim = grid.centres()[np.maximum(targets, 0)]
                aim[targets < 0] = np.nan
                self.frame_hook(t, False, iteration=it, iterations=psg.iterations, targets=aim, pi=pi)
            xi = _xi(pi, cur_active)
            if self.rec is not None:
                self.rec.record_psg(t, it, xi, current, targets)
            boxes = self._bin_targets(grid, current, targets)
            self.stream.begin(t, boxes, t + duration)
            self._fly(duration + self.exp.settle_s, f"PSG iteration {it}/{psg.iterations}",
                      replanning=True)
            self.stream.end()
            idx = np.flatnonzero(self.active)  # without the agents lost during the iteration
            end_bins = grid.bin_of(self.mocap.p[idx])
            counts = np.bincount(end_bins[end_bins >= 0], minlength=grid.n_bins)
            # all three together: the figures plot them against one iteration axis
            self.log.bin_counts.append(counts)
            self.log.transitions.append(int(np.sum(end_bins != current[idx])))
            self.log.hellinger.append(_xi(pi, end_bins))
            self.log.iteration_end(self.clock.now())
            if self.frame_hook is not None:
                self.frame_hook(self.clock.now(), True)
            log.info("PSG iteration %d: Hellinger %.3f, %d transitions", it,
                     self.log.hellinger[-1], self.log.transitions[-1])
            # reached: as close as the active agents can get (fewer after a loss)
            if psg.stop_below >= 0 and self.log.hellinger[-1] <= max(
                    psg.stop_below, _best_hellinger(pi, len(idx)) + 1e-9):
                log.info("formation reached after %d iterations", it)
                break

    def _bin_targets(self, grid: BinGrid, current: np.ndarray, targets: np.ndarray) -> list[Target]:
        """Where each agent flies this iteration, ending at the flight altitude (one layer: no
        vehicle ends above another, so that landing straight down is safe), each at its own
        terminal slot in its bin (:func:`guidance.slots.assign_slots`: an agent that stays keeps
        its place, arrivals take free slots at least the collision radius inside the new bin, two
        radii apart); an inactive agent holds."""
        out = []
        z = float(np.clip(self.exp.altitude_m, grid.z_band[0], grid.z_band[1]))
        edge = self.plan_settings.rcol
        for i, b in enumerate(targets):
            if b < 0 or not self.active[i]:
                out.append(Target.point(self.mocap.p[i].copy(), 0.05))
                continue
            lo, hi = grid.box(int(b))
            lo[2] = hi[2] = z
            if b != current[i]:  # keep arrivals off the edges shared with the neighbour bins
                inset = np.minimum(edge, 0.25 * (hi - lo))
                inset[2] = 0.0
                lo, hi = lo + inset, hi - inset
            out.append(Target.box(lo, hi))
        # Terminal slots inside each bin, assigned here at the hand-off (guidance.slots).
        lo = np.array([t.lo for t in out])
        hi = np.array([t.hi for t in out])
        tol = self.exp.vehicles.goal_tolerance_m
        r = self.plan_settings.rcol
        groups = np.where(targets >= 0, targets, -1 - np.arange(len(targets)))
        slots, got = assign_slots(self.mocap.p, lo, hi, 2.0 * r, 1.25 * r, tol, groups)
        return [Target.point(slots[i], tol) if got[i] else t for i, t in enumerate(out)]

    def _damage(self, d, current: np.ndarray) -> np.ndarray:
        """Apply a scheduled disturbance; returns the agents it pushes to random bins (N,) bool.

        ``remove``: the agents hit land and leave the swarm. ``scatter``: this iteration they fly
        to bins drawn uniformly at random instead of their PSG draw (a gust, a prank)."""
        hit = np.isin(current, d.bins) | np.isin(np.arange(len(self.names)), d.agents)
        hit &= self.active
        names = tuple(self.names[i] for i in np.flatnonzero(hit))
        if not names:
            return np.zeros(len(self.names), dtype=bool)
        t = self.clock.now()
        self._event(SafetyEvent(t, ",".join(names), "damage", f"{d.mode} {len(names)} agents"))
        if d.mode == "remove":
            self.fleet.land(names)
            self._leave(np.flatnonzero(hit), landing=True)
            return np.zeros(len(self.names), dtype=bool)
        return hit

    def finish(self) -> None:
        """Land every vehicle and wait (bounded) for it (:func:`hil.run.landing.land_all`)."""
        land_all(self)


def _xi(pi: np.ndarray, bins: np.ndarray) -> float:
    """The Hellinger distance of the swarm to ``pi`` (eq. 1), the swarm distribution taken
    over the agents that are in a bin (bin -1: outside the grid, not counted); 1 when no
    agent is in a bin."""
    if not np.any(bins >= 0):
        return 1.0
    return float(hellinger_distance(pi, exact_distribution(bins, len(pi))))
def _best_hellinger(pi: np.ndarray, n: int) -> float:
    """The smallest Hellinger distance to ``pi`` that ``n`` agents can reach (0 for n -> inf;
    3 agents in 4 uniform bins: 0.366): the best counts, one agent at a time to the bin of the
    largest gain of sum sqrt(pi c) (optimal for that separable concave sum)."""
    counts = np.zeros(len(pi))
    if n <= 0:
        return 1.0
    for _ in range(min(n, 10 * len(pi))):  # beyond that the bound is ~0 anyway
        counts[np.argmax(np.sqrt(pi * (counts + 1)) - np.sqrt(pi * counts))] += 1
    if n > 10 * len(pi):
        return 0.0
    return float(hellinger_distance(pi, counts / n))


def run_experiment(exp: Experiment, fleet: Fleet, truth: TruthProbe | None = None,
                   recorder: BagRecorder | None = None,
                   frame_hook: Callable[..., None] | None = None,
                   progress: Callable[[float, str], None] | None = None,
                   stop: Callable[[], bool] = lambda: False,
                   emergency: EmergencyStop | None = None,
                   realtime: bool | None = None) -> RunResult:
    """Fly ``exp`` on ``fleet``; always ends with the vehicles landed (or landing).

    ``stop()`` True asks for a clean stop (land, write everything); ``emergency`` (triggered
    from the keyboard or the API) stops the run at once after the fleet's emergency stop.
    ``realtime``: plan in the background against deadlines while streaming (default: when the
    fleet's clock is the wall clock or paced to it).
    """
    if realtime is None:
        realtime = isinstance(fleet.clock, (PacedClock, WallClock))
    run = _Run(exp, fleet, truth, recorder, frame_hook, progress, stop, emergency, realtime)
    ended_by, reason = "completed", ""
    try:
        run.prepare()
        {"scp": run.fly_scp, "mpc_scp": run.fly_mpc, "psg_mpc": run.fly_psg}[exp.mode]()
    except RunStopped as exc:
        ended_by, reason = "safety", str(exc)
        if emergency is not None and emergency.requested:
            ended_by, reason = "emergency_stop", emergency.reason
        log.warning("run stopped: %s", exc)
    except KeyboardInterrupt:
        ended_by, reason = "interrupted", "operator interrupt"
        if emergency is not None and emergency.requested:
            ended_by, reason = "emergency_stop", emergency.reason
        log.warning("run stopped by the operator (%s)", reason)
    except FleetError as exc:
        ended_by, reason = "safety", str(exc)
        log.error("fleet refused: %s", exc)
    except Exception as exc:  # a bug or a backend failure: land, and keep what was logged
        ended_by, reason = "error", f"{type(exc).__name__}: {exc}"
        log.exception("run failed; landing")
    finally:
        try:
            run.finish()
        except Exception:  # landing must not mask the first error
            log.exception("landing failed")
        run.stream.close(wait=True)
    if emergency is not None and emergency.requested:  # also when it came during the landing
        ended_by, reason = "emergency_stop", emergency.reason
    contacts = list(truth.contacts()) if truth is not None else []
    return RunResult(run.log, ended_by, reason, run.clock.now() - run.t0, contacts)
