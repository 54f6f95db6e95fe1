"""An experiment described in one TOML file (``data/experiments/*.toml``), loaded and validated.

Every parameter is named with its unit (``_m``, ``_s``, ``_hz``, ``_rad``, ...). The sections,
each a frozen dataclass of the module that uses it:

- top level: ``name``, ``description``, ``mode`` (``"scp"``, ``"mpc_scp"`` or ``"psg_mpc"``),
  ``seed``, ``altitude_m``, ``setpoint_rate_hz``, ``settle_s``, ``time_limit_s``, and
  ``safety_margin_m``: the planner keeps ``rcol`` and ``obstacle_radius`` plus this margin, so
  that the vehicles' tracking errors do not eat into the radii the report checks;
- ``[room]`` bounds (:class:`testbed.world.RoomConfig`) and ``[[bars]]`` (the wooden bars,
  :class:`testbed.world.BarConfig`);
- ``[vehicles]`` model, names, start positions (or a random start), goals, MAVSDK URLs;
- ``[vicon]`` (:class:`testbed.vicon.ViconConfig`), ``[radio]`` (:class:`testbed.radio.RadioConfig`);
- ``[planner]`` (:class:`guidance.scp.ScpSettings`) and ``[mpc]`` (:class:`guidance.mpc.MpcSettings`);
- ``[psg]``: bins (:class:`guidance.bins.BinGrid`), formation, iterations, schedule of
  formation changes and damage (:class:`guidance.psg.Damage`), estimate settings;
- ``[outputs]``: camera, time-lapse and video settings;
- ``[hardware]``: the MAVSDK backend's VICON bridge port and MAVSDK settings;
- ``[verdict]``: what counts as reaching the goal (:class:`VerdictConfig`);
- ``[monitor]``: the safety monitor (:class:`hil.monitors.MonitorConfig`; its geofence is the
  room and its collision radius the planner's ``rcol``).

Mistakes (unknown key, missing key, wrong type, value out of range, inconsistent sections) raise
:class:`drones.config.ConfigError` naming the file, the dotted key and what is allowed.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from drones.config import ConfigError, data_path, from_table, load_toml, spec, toml_keys
from guidance.bins import BinGrid
from guidance.mpc import MpcSettings
from guidance.psg import Damage, PsgSettings
from guidance.scp import ScpSettings
from hil.backends.mavsdk_config import MavsdkConfig
from hil.mocap.config import MocapConfig
from hil.run.masks import (embed_formations, embedded_masks, formation_vector, mask_path,
                           shipped_formations)
from hil.run.monitors import MonitorConfig
from testbed.camera import CameraConfig
from testbed.faults import FaultsConfig
from testbed.radio import RadioConfig
from testbed.vicon import ViconConfig
from testbed.world import BarConfig, RoomConfig

__all__ = [
    "DEFAULT_EXPERIMENT",
    "Experiment",
    "FormationChange",
    "OutputsConfig",
    "PsgSection",
    "VehiclesConfig",
    "VerdictConfig",
    "experiment_path",
    "formation_vector",
    "list_experiments",
    "load_experiment",
    "mask_path",
    "shipped_formations",
    "upgrade_names",
]

DEFAULT_EXPERIMENT = "c_psg_mpc_quadrants"

log = logging.getLogger(__name__)

# The planner's settings are named without units in code (``rcol``); in a file every key carries
# its unit like the rest of the experiment (``rcol_m``). The old names are refused with a hint.
PLANNER_KEYS = dict(umax="umax_m_s2", vmax="vmax_m_s", rcol="rcol_m",
                    obstacle_radius="obstacle_radius_m", dt="dt_s", eps="eps_m",
                    room_lo="room_lo_m", room_hi="room_hi_m", goal_tolerance="goal_tolerance_m",
                    target_margin="target_margin_m", avoid_margin="avoid_margin_m",
                    vertical_radius="vertical_radius_m")
MPC_KEYS = dict(dt1="dt1_s", dt2="dt2_s", rcomm="rcomm_m", sensing_radius="sensing_radius_m",
                replan_period="replan_period_s", min_duration="min_duration_s")
toml_keys(ScpSettings, **PLANNER_KEYS)
toml_keys(MpcSettings, **MPC_KEYS)


@dataclass(frozen=True)
class VehiclesConfig:
    """The vehicles: model, names, start poses on the floor, goals (SCP modes), MAVSDK URLs.

    ``start = "given"`` uses ``start_positions_m``; ``"random"`` draws ``count`` floor positions
    uniformly over ``start_area_m`` (x0, y0, x1, y1), at least ``start_spacing_m`` apart.
    Names default to ``cf1 .. cfN``. ``goals_m`` (one per vehicle) are the targets of the
    ``scp`` and ``mpc_scp`` modes, reached within ``goal_tolerance_m``.
    """

    model: str = "px4_250"
    count: int = field(default=4, metadata=spec(ge=1, le=10_000))
    names: tuple[str, ...] = ()
    start: Literal["given", "random"] = "given"
    start_positions_m: tuple[tuple[float, float, float], ...] = ()
    start_area_m: tuple[float, float, float, float] = field(
        default=(-2.0, -2.0, 2.0, 2.0), metadata=spec(unit="m"))
    start_spacing_m: float = field(default=0.5, metadata=spec(ge=0.0, le=100.0, unit="m"))
    start_yaws_rad: tuple[float, ...] = ()
    goals_m: tuple[tuple[float, float, float], ...] = ()
    goal_tolerance_m: float = field(default=0.05, metadata=spec(gt=0.0, le=10.0, unit="m"))
    urls: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        n = self.count
        for key, seq in (("names", self.names), ("start_yaws_rad", self.start_yaws_rad),
                         ("goals_m", self.goals_m), ("urls", self.urls)):
            if seq and len(seq) != n:
                raise ValueError(f"{key} has {len(seq)} entries, expected count = {n}")
        if self.names and len(set(self.names)) != n:
            raise ValueError(f"names must be unique, got {self.names}")
        if self.start == "given" and len(self.start_positions_m) != n:
            raise ValueError(
                f"start = 'given' needs {n} start_positions_m, got {len(self.start_positions_m)}")
        x0, y0, x1, y1 = self.start_area_m
        if self.start == "random" and not (x1 > x0 and y1 > y0):
            raise ValueError(f"start_area_m {self.start_area_m} must be (x0, y0, x1, y1), x1 > x0, y1 > y0")

    @property
    def vehicle_names(self) -> tuple[str, ...]:
        return self.names or tuple(f"cf{i + 1}" for i in range(self.count))


@dataclass(frozen=True)
class FormationChange:
    """From PSG iteration ``iteration`` on (1-based), the desired formation is ``formation``."""

    iteration: int = field(metadata=spec(ge=1, le=1_000_000))
    formation: str


@dataclass(frozen=True)
class PsgSection:
    """PSG: the bins, the formation (a mask name in ``data/formations/``, or ``"uniform"``),
    how many iterations, the schedule, and how agents estimate the swarm distribution."""

    grid: BinGrid
    formation: str = "uniform"
    iterations: int = field(default=2, metadata=spec(ge=1, le=100_000))
    changes: tuple[FormationChange, ...] = ()
    damage: tuple[Damage, ...] = ()
    estimate: PsgSettings = PsgSettings()
    stop_below: float = field(default=-1.0, metadata=spec(
        ge=-1.0, le=1.0, doc="stop the PSG iterations once the Hellinger distance is <= this"))

    def __post_init__(self) -> None:
        for i, d in enumerate(self.damage):
            bad = [b for b in d.bins if not 0 <= b < self.grid.n_bins]
            if bad:
                raise ValueError(f"damage[{i}].bins {bad} outside 0..{self.grid.n_bins - 1}")


@dataclass(frozen=True)
class OutputsConfig:
    """What a run leaves besides report.json: figures, time-lapse, video, bag."""

    figures: bool = True
    timelapse: bool = True
    video: bool = True
    bag: bool = True
    camera: CameraConfig = CameraConfig(width=1280, height=720, rate_hz=5.0)  # fitted to the room
    video_speed: float = field(default=1.0, metadata=spec(gt=0.0, le=1000.0, doc=(
        "simulated seconds per video second: 1 plays the video at flight speed")))
    timelapse_exposures: int = field(default=8, metadata=spec(ge=2, le=100))


@dataclass(frozen=True)
class HardwareConfig:
    """The MAVSDK backend: the mocap source (``mocap``; ``type = "udp"`` reads the JSON
    datagrams of ``vicon_udp_port``), MAVSDK's settings, and whether the PX4 preflight checks
    run before arming (``preflight``)."""

    vicon_udp_port: int = field(default=51001, metadata=spec(ge=1, le=65535))
    mocap: MocapConfig = MocapConfig()
    preflight: bool = True
    mavsdk: MavsdkConfig = MavsdkConfig()


@dataclass(frozen=True)
class VerdictConfig:
    """``[verdict]``: what counts as reaching the goal in the run's verdict
    (:mod:`hil.report.verdict`)."""

    hellinger: float = field(default=0.2, metadata=spec(
        ge=0.0, le=1.0, doc="PSG: largest last Hellinger distance that counts as reached "
                            "(when psg.stop_below is not set)"))
    goal_error_m: float = field(default=0.2, metadata=spec(
        gt=0.0, le=10.0, unit="m", doc="SCP, MPC-SCP: largest distance from a goal at the end"))


@dataclass(frozen=True)
class Experiment:
    """One experiment, as loaded from its file (``source`` and ``text`` say where from)."""

    name: str
    mode: Literal["scp", "mpc_scp", "psg_mpc"]
    vehicles: VehiclesConfig
    description: str = ""
    seed: int = field(default=0, metadata=spec(ge=0, le=2**63 - 1))
    altitude_m: float = field(default=1.0, metadata=spec(gt=0.0, le=100.0, unit="m"))
    setpoint_rate_hz: float = field(default=50.0, metadata=spec(gt=1.0, le=500.0, unit="Hz"))
    safety_margin_m: float = field(default=0.05, metadata=spec(
        ge=0.0, le=1.0, unit="m", doc="added to rcol and obstacle_radius when planning"))
    settle_s: float = field(default=2.0, metadata=spec(ge=0.0, le=600.0, unit="s"))
    takeoff_timeout_s: float = field(default=15.0, metadata=spec(gt=0.0, le=600.0, unit="s"))
    time_limit_s: float = field(default=600.0, metadata=spec(gt=0.0, le=1e6, unit="s"))
    room: RoomConfig = RoomConfig()
    bars: tuple[BarConfig, ...] = ()
    vicon: ViconConfig = ViconConfig()
    radio: RadioConfig = RadioConfig()
    planner: ScpSettings = ScpSettings()
    mpc: MpcSettings = MpcSettings()
    psg: PsgSection | None = None
    outputs: OutputsConfig = OutputsConfig()
    hardware: HardwareConfig = HardwareConfig()
    monitor: MonitorConfig = MonitorConfig()
    faults: FaultsConfig = FaultsConfig()  # [faults]: rehearsal on the simulation backend
    verdict: VerdictConfig = VerdictConfig()
    source: str = field(default="<memory>", init=False, compare=False)
    text: str = field(default="", init=False, compare=False, repr=False)
    folder: str | None = field(default=None, init=False, compare=False, repr=False)
    masks: tuple[tuple[str, str], ...] = field(default=(), init=False, compare=False, repr=False)

    def __post_init__(self) -> None:
        if self.mode == "psg_mpc" and self.psg is None:
            raise ValueError("mode 'psg_mpc' needs a [psg] section")
        self.faults.check_vehicles(self.names)
        if self.mode in ("scp", "mpc_scp") and not self.vehicles.goals_m:
            raise ValueError(f"mode {self.mode!r} needs vehicles.goals_m (one goal per vehicle)")
        lo, hi = np.array(self.room.lo_m), np.array(self.room.hi_m)
        for i, bar in enumerate(self.bars):
            if not (lo[0] < bar.position_m[0] < hi[0] and lo[1] < bar.position_m[1] < hi[1]):
                raise ValueError(f"bars[{i}].position_m {bar.position_m} is outside the room "
                                 f"(room.lo_m {self.room.lo_m}, room.hi_m {self.room.hi_m})")
        if not lo[2] < self.altitude_m < hi[2]:
            raise ValueError(f"altitude_m {self.altitude_m} is outside the room's z range "
                             f"(room.lo_m[2] {lo[2]}, room.hi_m[2] {hi[2]})")
        for i, g in enumerate(self.vehicles.goals_m):
            if not (np.all(np.array(g) > lo) and np.all(np.array(g) < hi)):
                raise ValueError(f"vehicles.goals_m[{i}] {g} is outside the room "
                                 f"(room.lo_m {self.room.lo_m}, room.hi_m {self.room.hi_m})")
        for i, p in enumerate(self.vehicles.start_positions_m):
            if not (np.all(np.array(p[:2]) > lo[:2]) and np.all(np.array(p[:2]) < hi[:2])):
                raise ValueError(f"vehicles.start_positions_m[{i}] {p} is outside the room "
                                 f"(room.lo_m {self.room.lo_m}, room.hi_m {self.room.hi_m})")

    @property
    def names(self) -> tuple[str, ...]:
        return self.vehicles.vehicle_names

    def with_outputs(self, **changes) -> "Experiment":
        """This experiment with some ``[outputs]`` settings changed (same source and text)."""
        exp = dataclasses.replace(self, outputs=dataclasses.replace(self.outputs, **changes))
        object.__setattr__(exp, "source", self.source)
        object.__setattr__(exp, "text", self.text)
        return exp

    @property
    def bars_xy(self) -> np.ndarray:
        """(M, 2) bar axes, m, world frame."""
        return np.array([b.position_m for b in self.bars], dtype=float).reshape(-1, 2)

    def start_positions(self) -> np.ndarray:
        """(N, 3) start positions on the floor, m; a random start is drawn from the seed, clear
        of the bars and the walls (:func:`hil.run.starts.draw_starts`)."""
        from hil.run.starts import draw_starts

        v = self.vehicles
        floor = 0.0
        if v.start == "given":
            p = np.array(v.start_positions_m, dtype=float)
            p[:, 2] = np.maximum(p[:, 2], floor)
            return p
        draw = draw_starts(self)
        if draw.placed < v.count:
            raise ConfigError(self.source, "vehicles.count",
                              f"cannot place {v.count} vehicles {v.start_spacing_m} m apart "
                              f"in start_area_m {v.start_area_m} (placed {draw.placed})")
        return np.column_stack([draw.xy, np.full(v.count, floor)])

    def formation_at(self, iteration: int) -> str:
        """The formation in force at PSG iteration ``iteration`` (1-based), after the changes."""
        name = self.psg.formation
        for change in sorted(self.psg.changes, key=lambda c: c.iteration):
            if change.iteration <= iteration:
                name = change.formation
        return name

    def formation_pi(self, name: str) -> np.ndarray:
        """The desired distribution pi (n_bins,) of a formation of this experiment: ``"uniform"``,
        a mask embedded in the file (``[embedded_masks]``), a mask file (a relative path is
        resolved from the experiment file's folder) or a shipped mask's name."""
        from guidance.formations import parse_mask, uniform_formation

        grid = self.psg.grid
        if name == "uniform":
            return uniform_formation(grid)
        masks = dict(self.masks)
        if name in masks:
            return parse_mask(masks[name], grid, source=f"{self.source} [embedded_masks] {name}")
        return formation_vector(name, grid, self.folder)

    def start_yaws(self) -> np.ndarray:
        y = self.vehicles.start_yaws_rad
        return np.array(y, dtype=float) if y else np.zeros(self.vehicles.count)


def experiments_dir() -> Path:
    return data_path("experiments")


def list_experiments() -> list[str]:
    """Names of the shipped experiments."""
    return sorted(p.stem for p in experiments_dir().glob("*.toml"))


def experiment_path(name_or_path: str | Path) -> Path:
    """A shipped experiment's name, or a path to a TOML file."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        return p
    shipped = experiments_dir() / f"{name_or_path}.toml"
    if shipped.exists():
        return shipped
    raise ConfigError(str(name_or_path), "",
                      f"no such experiment; shipped: {', '.join(list_experiments())}")


def upgrade_names(table: dict) -> list[str]:
    """Rename, in place, the ``[planner]`` and ``[mpc]`` keys of an experiment written before
    they carried their units (e.g. one stored in an older bag); returns the keys renamed."""
    renamed = []
    for section, keys in (("planner", PLANNER_KEYS), ("mpc", MPC_KEYS)):
        sec = table.get(section)
        if not isinstance(sec, dict):
            continue
        for old, new in keys.items():
            if old in sec and new not in sec:
                sec[new] = sec.pop(old)
                renamed.append(f"{section}.{old}")
    return renamed


def load_experiment(name_or_path: str | Path, seed: int | None = None,
                    old_names: bool = False) -> Experiment:
    """Load and validate an experiment (a shipped name or a path); ``seed`` overrides the file's.

    ``old_names`` accepts the planner keys without units of older files (:func:`upgrade_names`),
    for replaying old bags; new files are refused with a hint instead."""
    path = experiment_path(name_or_path)
    table = load_toml(path)
    if old_names and (renamed := upgrade_names(table)):
        log.info("%s: old key names read as the new ones: %s", path, ", ".join(renamed))
    inline = "embedded_masks" in table
    embedded = embedded_masks(table.pop("embedded_masks", {}), str(path))
    for section, key in (("planner", "room_lo_m"), ("planner", "room_hi_m"),
                         ("planner", "room_lo"), ("planner", "room_hi"),
                         ("monitor", "geofence_lo_m"), ("monitor", "geofence_hi_m"),
                         ("monitor", "rcol_m")):
        if isinstance(table.get(section), dict) and key in table[section]:
            raise ConfigError(str(path), f"{section}.{key}",
                              "set from [room] (lo_m, hi_m) and planner.rcol_m, not here")
    exp = from_table(Experiment, table, str(path))
    if seed is not None:
        if seed < 0:
            raise ConfigError(str(path), "seed", f"--seed must be >= 0, got {seed}")
        exp = dataclasses.replace(exp, seed=seed)
    object.__setattr__(exp, "planner", dataclasses.replace(
        exp.planner, room_lo=exp.room.lo_m, room_hi=exp.room.hi_m))
    try:
        monitor = dataclasses.replace(
            exp.monitor, geofence_lo_m=exp.room.lo_m, geofence_hi_m=exp.room.hi_m,
            rcol_m=exp.planner.rcol,
            hard_limit_m=min(exp.monitor.hard_limit_m, 0.6 * exp.planner.rcol))
    except ValueError as exc:
        raise ConfigError(str(path), "monitor", f"{exc} (rcol_m is planner.rcol_m, "
                          f"{exp.planner.rcol!r})") from None
    object.__setattr__(exp, "monitor", monitor)
    object.__setattr__(exp, "source", str(path))
    object.__setattr__(exp, "text", path.read_text())
    object.__setattr__(exp, "folder", str(path.resolve().parent))
    object.__setattr__(exp, "masks", tuple(sorted(embedded.items())))
    if exp.psg is not None:
        embed_formations(exp, inline)
    _check_references(exp)
    _downwash_radius(exp)
    from hil.run.feasibility import check_flyable

    check_flyable(exp)
    return exp


def _downwash_radius(exp: Experiment) -> None:
    """``planner.separation = "ellipsoid"`` without a ``vertical_radius``: the vehicle model's
    ``downwash_radius_m`` (guidance.separation); the safety monitor uses the same metric."""
    if exp.planner.separation != "ellipsoid":
        return
    if exp.planner.vertical_radius > 0.0:
        object.__setattr__(exp, "monitor", dataclasses.replace(exp.monitor,
                                                               vertical_radius_m=exp.planner.rz))
        return
    from drones.model import load_vehicle

    rz = load_vehicle(exp.vehicles.model).downwash_radius_m
    if not rz > 0.0:
        raise ConfigError(exp.source, "planner.separation",
                          f"'ellipsoid' needs planner.vertical_radius or downwash_radius_m in "
                          f"vehicle model {exp.vehicles.model!r}")
    object.__setattr__(exp, "planner", dataclasses.replace(exp.planner, vertical_radius=rz))
    object.__setattr__(exp, "monitor", dataclasses.replace(exp.monitor,
                                                           vertical_radius_m=exp.planner.rz))


def _check_references(exp: Experiment) -> None:
    """Vehicles named or indexed by fault rehearsals and damage exist; the model exists."""
    from drones.model import vehicle_names

    names, n = exp.names, exp.vehicles.count
    if exp.vehicles.model not in vehicle_names():
        raise ConfigError(exp.source, "vehicles.model", f"no such vehicle model "
                          f"{exp.vehicles.model!r}; known: {', '.join(vehicle_names())}")
    for section, items in (("vicon.blackouts", exp.vicon.blackouts),
                           ("radio.outages", exp.radio.outages)):
        for i, item in enumerate(items):
            v = item.vehicle
            if (isinstance(v, str) and v not in names) or (isinstance(v, int) and not 0 <= v < n):
                raise ConfigError(exp.source, f"{section}[{i}].vehicle",
                                  f"{v!r} is not a vehicle: names {', '.join(names)} or "
                                  f"indices 0..{n - 1}")
    for i, d in enumerate(exp.psg.damage if exp.psg is not None else ()):
        bad = [a for a in d.agents if not 0 <= a < n]
        if bad:
            raise ConfigError(exp.source, f"psg.damage[{i}].agents",
                              f"{bad} outside 0..{n - 1}")
