"""What a run leaves in its folder: ``report.json``, ``report.md`` and the figures.

:func:`summarise` turns a run's log into the report's numbers, :func:`write_report` writes them
and the figures. Separations and clearances come from the truth when the backend has one (the
simulation: true positions sampled at every ground tick) and from motion capture otherwise; the
report says which in ``measured_from``.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from hil import figures
from hil.experiment import NEAR_MISS_FACTORS, RunResult
from hil.experiment_config import Experiment

__all__ = ["summarise", "write_report", "write_figures"]

log = logging.getLogger(__name__)


def _stack(rows: list[np.ndarray], n: int) -> np.ndarray:
    return np.array(rows, dtype=float).reshape(-1, n, 3) if rows else np.zeros((0, n, 3))


def _airborne_mask(positions: np.ndarray, floor: float, active: np.ndarray) -> np.ndarray:
    """(K, N) True where the vehicle is an active member of the swarm and off the floor."""
    return active & (positions[:, :, 2] > floor + 0.2)


def min_separation(positions: np.ndarray, mask: np.ndarray) -> float:
    """Smallest distance between two masked vehicles over all ticks, m (inf if never two)."""
    best = np.inf
    for p, m in zip(positions, mask):
        idx = np.flatnonzero(m & np.all(np.isfinite(p), axis=1))
        if len(idx) < 2:
            continue
        d, _ = cKDTree(p[idx]).query(p[idx], k=2)
        best = min(best, float(d[:, 1].min()))
    return best


def min_bar_clearance(positions: np.ndarray, mask: np.ndarray, bars_xy: np.ndarray) -> float:
    """Smallest horizontal distance from a masked vehicle to a bar axis, m (inf without bars)."""
    if len(bars_xy) == 0 or positions.size == 0:
        return float("inf")
    d = np.linalg.norm(positions[:, :, None, :2] - bars_xy[None, None, :, :], axis=-1).min(axis=-1)
    d = np.where(mask, d, np.inf)
    return float(np.nanmin(d))


def summarise(exp: Experiment, result: RunResult, backend: str) -> dict[str, Any]:
    """The numbers of ``report.json`` (see the README for each field)."""
    lg = result.log
    n = len(lg.names)
    sp = _stack(lg.setpoints, n)
    measured = _stack(lg.measured, n)
    true = _stack(lg.true, n)
    observed = true if len(true) else measured
    active = np.array(lg.active, dtype=bool).reshape(-1, n)
    floor = 0.0
    flying = _airborne_mask(observed, floor, active) if len(observed) else np.zeros((0, n), bool)
    # After the first iteration only: the paper's Fig. 3 counts overlaps of the random start.
    err = np.linalg.norm(observed - sp, axis=-1) if len(sp) else np.zeros((0, n))
    err = np.where(flying, err, np.nan)
    finite = err[np.isfinite(err)]
    sep = min_separation(observed, flying)
    clear = min_bar_clearance(observed, flying, lg.bars_xy)
    final = observed[-1] if len(observed) else np.full((n, 3), np.nan)
    report: dict[str, Any] = {
        "experiment": exp.name,
        "source": exp.source,
        "backend": backend,
        "seed": exp.seed,
        "mode": exp.mode,
        "ended_by": result.ended_by,
        "reason": result.reason,
        "duration_s": round(float(result.duration_s), 4),
        "measured_from": "truth" if len(true) else "motion_capture",
        "vehicles": list(lg.names),
        "rcol_m": exp.planner.rcol,
        "min_separation_m": _num(sep),
        "min_bar_clearance_m": _num(clear),
        "contacts": result.contacts,
        "max_tracking_error_m": _num(float(finite.max()) if finite.size else float("nan")),
        "rms_tracking_error_m": _num(float(np.sqrt(np.mean(finite**2))) if finite.size else float("nan")),
        "hellinger": [round(float(h), 6) for h in lg.hellinger],
        "transitions": [int(x) for x in lg.transitions],
        "bin_counts": [c.astype(int).tolist() for c in lg.bin_counts],
        "near_miss_factors": list(NEAR_MISS_FACTORS),
        "near_misses": lg.near_misses,
        "infeasible_events": lg.infeasible_events,
        "safety_events": lg.safety_events,
        "replans": lg.replan_count,
        "replan_wall_s_median": _num(float(np.median(lg.replan_wall_s)) if lg.replan_wall_s else float("nan")),
        "missed_deadlines": lg.missed_deadlines,
        "first_plan_bar_clearance_m": _num(lg.first_plan_bar_clearance),
        "final_positions_m": np.round(final, 4).tolist(),
    }
    if exp.mode in ("scp", "mpc_scp") and len(observed):
        goals = np.array(exp.vehicles.goals_m, dtype=float)
        last_flying = observed[_last_airborne_index(flying)]
        report["goal_errors_m"] = np.round(np.linalg.norm(last_flying - goals, axis=1), 4).tolist()
    return report


def _last_airborne_index(flying: np.ndarray) -> int:
    rows = np.flatnonzero(flying.any(axis=1))
    return int(rows[-1]) if len(rows) else -1


def _num(x: float) -> float | None:
    """JSON has no inf or NaN: those become null."""
    return round(float(x), 6) if np.isfinite(x) else None


def write_figures(exp: Experiment, result: RunResult, out: Path) -> list[Path]:
    """The figures of this kind of run (see :mod:`hil.figures`)."""
    lg = result.log
    n = len(lg.names)
    paths: list[Path] = []
    sp = _stack(lg.setpoints, n)
    flown = _stack(lg.true, n) if lg.true else _stack(lg.measured, n)
    clearance = exp.planner.obstacle_radius
    bin_lines = None
    if exp.psg is not None:
        g = exp.psg.grid
        bin_lines = (g.origin[0] + g.cell[0] * np.arange(g.cols + 1),
                     g.origin[1] + g.cell[1] * np.arange(g.rows + 1))
    if n <= 12 and len(sp):
        paths.append(figures.plot_trajectories(
            lg.names, [sp[:, i] for i in range(n)], [flown[:, i] for i in range(n)],
            lg.bars_xy, clearance, out / "trajectories.png", title=exp.name, bin_lines=bin_lines))
    if lg.hellinger:
        paths.append(figures.plot_convergence(lg.hellinger, lg.transitions, out / "convergence.png"))
        g = exp.psg.grid
        k = len(lg.bin_counts)
        picks = sorted({0, k // 4, k // 2, k - 1})
        paths.append(figures.plot_bin_counts(np.array(lg.bin_counts), picks, g.rows, g.cols,
                                             out / "bin_counts.png"))
    if lg.near_misses:
        paths.append(figures.plot_near_misses(np.array(lg.near_misses), NEAR_MISS_FACTORS,
                                              exp.planner.rcol, out / "near_misses.png"))
    if exp.mode == "mpc_scp" and lg.replans:
        paths.append(figures.plot_replans(
            [r["time"] for r in lg.replans], [r["position"] for r in lg.replans],
            [r["plan"] for r in lg.replans], exp.mpc.sensing_radius, lg.bars_xy, clearance,
            out / "replans.png"))
    return paths


def write_report(exp: Experiment, result: RunResult, backend: str, out: Path,
                 extra: dict[str, Any] | None = None, with_figures: bool = True) -> dict[str, Any]:
    """Write ``report.json``, ``report.md`` and the figures into ``out``; return the report."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    report = summarise(exp, result, backend)
    if extra:
        report.update(extra)
    if with_figures:
        try:
            report["figures"] = [p.name for p in write_figures(exp, result, out)]
        except Exception:  # a figure must never cost the report
            log.exception("figures failed")
            report["figures"] = []
    (out / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    (out / "report.md").write_text(_markdown(report))
    return report


def _markdown(r: dict[str, Any]) -> str:
    def mm(x: float | None) -> str:
        return "n/a" if x is None else f"{1000 * x:.0f} mm"

    lines = [
        f"# Run of `{r['experiment']}` on the {r['backend']} backend",
        "",
        f"- ended by: **{r['ended_by']}** {r['reason']}",
        f"- seed {r['seed']}, {r['duration_s']:.1f} s simulated/flown, measured from {r['measured_from']}",
        f"- minimum separation: {mm(r['min_separation_m'])} (Rcol {mm(r['rcol_m'])})",
        f"- minimum bar clearance (to the axis): {mm(r['min_bar_clearance_m'])}",
        f"- tracking error: max {mm(r['max_tracking_error_m'])}, RMS {mm(r['rms_tracking_error_m'])}",
        f"- physics contacts: {len(r['contacts'])}",
        f"- re-plans: {r['replans']} (median {r['replan_wall_s_median']} s wall), "
        f"missed deadlines: {r['missed_deadlines']}",
        f"- infeasibility events: {len(r['infeasible_events'])}, safety events: {len(r['safety_events'])}",
    ]
    if r["hellinger"]:
        lines += ["", "| PSG iteration | Hellinger | transitions | near misses (1, 1.01, 1.1, 2 Rcol) |",
                  "|---|---|---|---|"]
        for i, (h, tr, nm) in enumerate(zip(r["hellinger"], r["transitions"], r["near_misses"])):
            lines.append(f"| {i + 1} | {h:.3f} | {tr} | {nm} |")
    for ev in r["safety_events"][:50]:
        lines.append(f"- safety event at {ev['time']:.2f} s: {ev['vehicle']} {ev['kind']} {ev['detail']}")
    if r.get("figures"):
        lines += [""] + [f"![{f}]({f})" for f in r["figures"]]
    return "\n".join(lines) + "\n"
