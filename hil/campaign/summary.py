"""A campaign's results: one entry per run from its report, ``campaign.md`` and the figures.

Figures (PNG, in ``figures/``): for each safety or convergence figure of the runs
(``min_separation_m``, ``min_bar_clearance_m``, ``max_tracking_error_m``, ``final_hellinger``,
``iterations_to_converge``), its empirical CDF over the seeds, one line per sweep combination.
"""

from __future__ import annotations

import collections
import logging
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["run_entry", "iterations_to_converge", "write_markdown", "write_figures", "METRICS"]

log = logging.getLogger(__name__)

METRICS = {
    "min_separation_m": "closest approach between two vehicles (m)",
    "min_bar_clearance_m": "closest approach to a bar's axis (m)",
    "max_tracking_error_m": "largest tracking error (m)",
    "final_hellinger": "Hellinger distance at the end",
    "iterations_to_converge": "PSG iterations to reach the formation",
}


def iterations_to_converge(report: Mapping[str, Any], pi: np.ndarray | None) -> int | None:
    """First PSG iteration (1-based) whose bin counts are a best rounding of ``pi N`` for the
    agents then in the swarm (Hellinger at its floor: 0 when ``pi N`` is whole); None if never,
    or for a run without PSG."""
    from guidance.feedback import target_counts
    from guidance.markov import hellinger_distance

    if pi is None:
        return None
    for k, (h, counts) in enumerate(zip(report.get("hellinger", []),
                                        report.get("bin_counts", [])), start=1):
        c = np.asarray(counts, dtype=float)
        if c.sum() <= 0:
            continue
        floor = hellinger_distance(pi, target_counts(pi, c) / c.sum())
        if h <= floor + 1e-6:
            return k
    return None


def _number(v: Any) -> float | None:
    return None if v is None or (isinstance(v, float) and not math.isfinite(v)) else float(v)


def run_entry(report: Mapping[str, Any], pi: np.ndarray | None) -> dict[str, Any]:
    """The campaign.json fields of one finished run, from its report."""
    kinds = collections.Counter(e.get("kind", "?") for e in report.get("safety_events", []))
    if report.get("infeasible_events"):
        kinds["infeasible"] = len(report["infeasible_events"])
    hellinger = report.get("hellinger") or []
    return {
        "ended_by": report.get("ended_by"),
        "reason": report.get("reason"),
        "verdict": report.get("verdict"),
        "min_separation_m": _number(report.get("min_separation_m")),
        "min_bar_clearance_m": _number(report.get("min_bar_clearance_m")),
        "max_tracking_error_m": _number(report.get("max_tracking_error_m")),
        "final_hellinger": hellinger[-1] if hellinger else None,
        "iterations_to_converge": iterations_to_converge(report, pi),
        "psg_iterations": len(hellinger),
        "events": dict(sorted(kinds.items())),
        "duration_s": report.get("duration_s"),
    }


def _label(values: Mapping[str, Any], sweep: Mapping[str, Sequence[Any]]) -> str:
    return ", ".join(f"{k}={values[k]}" for k in sweep) or "all runs"


def _groups(runs: Sequence[Mapping[str, Any]], sweep: Mapping[str, Sequence[Any]]
            ) -> dict[str, list[Mapping[str, Any]]]:
    groups: dict[str, list[Mapping[str, Any]]] = {}
    for r in runs:
        groups.setdefault(_label(r.get("values", {}), sweep), []).append(r)
    return groups


def _stats(values: list[float]) -> str:
    if not values:
        return "-"
    a = np.asarray(values, dtype=float)
    return f"{np.min(a):.3f} / {np.median(a):.3f} / {np.max(a):.3f}"


def _iterations(its: list[int | None]) -> str:
    """median / p90 / never of iterations to converge; "never" counts above every iteration."""
    if not its or all(i is None for i in its):
        return f"- / - / {len(its)}" if its else "-"
    big = 1 + max(i for i in its if i is not None)
    a = np.array([big if i is None else i for i in its], dtype=float)
    med, p90 = (np.percentile(a, q, method="lower") for q in (50, 90))
    show = (lambda v: "never" if v >= big else f"{v:.0f}")
    return f"{show(med)} / {show(p90)} / {sum(i is None for i in its)}"


def write_markdown(campaign: Mapping[str, Any], path: Path) -> None:
    """``campaign.md``: per sweep combination, runs, outcomes and min / median / max of each
    figure; iterations to converge as median, 90th percentile and never; failed runs with their
    errors."""
    sweep = campaign["sweep"]
    runs = campaign["runs"]
    lines = [f"# Campaign: {campaign['experiment']} on {campaign['backend']}", "",
             f"Status: **{campaign['status']}**; {len(runs)} of {campaign['planned_runs']} runs "
             f"recorded; engine {campaign['engine']['name']} {campaign['engine']['version']} "
             f"({campaign['engine']['workers']} workers); wall time "
             f"{campaign['wall_time_s']:.1f} s.", ""]
    if sweep:
        lines += ["Sweep: " + "; ".join(f"`{k}` = {v}" for k, v in sweep.items()), ""]
    header = ["combination", "runs", "completed", "verdict passed", "failed (error)"] + [
        f"{m} (min / median / max)" for m in METRICS if m != "iterations_to_converge"] + [
        "iterations to converge (median / p90 / never)"]
    lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for label, group in _groups(runs, sweep).items():
        done = [r for r in group if not r.get("error")]
        row = [label, str(len(group)), str(sum(r.get("ended_by") == "completed" for r in done)),
               str(sum(r.get("verdict") == "passed" for r in done)), str(len(group) - len(done))]
        for m in METRICS:
            if m == "iterations_to_converge":
                continue
            row.append(_stats([r[m] for r in done if r.get(m) is not None]))
        its = [r.get("iterations_to_converge") for r in done]
        row.append(_iterations(its))
        lines.append("| " + " | ".join(row) + " |")
    failed = [r for r in runs if r.get("error")]
    if failed:
        lines += ["", "## Failed runs", ""]
        lines += [f"- seed {r['seed']} {_label(r.get('values', {}), sweep)} (`{r['run_dir']}`): "
                  f"{r['error'].strip().splitlines()[-1]}" for r in failed]
    if campaign.get("figures"):
        lines += ["", "## Figures", ""] + [f"![{f}]({f})" for f in campaign["figures"]]
    path.write_text("\n".join(lines) + "\n")


def write_figures(campaign: Mapping[str, Any], out: Path) -> list[str]:
    """One CDF per figure of :data:`METRICS` with data, one line per sweep combination; the
    file names relative to the campaign folder."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = _groups([r for r in campaign["runs"] if not r.get("error")], campaign["sweep"])
    names = []
    (out / "figures").mkdir(parents=True, exist_ok=True)
    for metric, title in METRICS.items():
        data = {label: [r[metric] for r in g if r.get(metric) is not None]
                for label, g in groups.items()}
        if not any(data.values()):
            continue
        fig, ax = plt.subplots(figsize=(6.4, 4.0))
        for label, values in data.items():
            group = groups[label]
            if not values:
                continue
            v = np.sort(np.asarray(values, dtype=float))
            # the CDF over every run of the combination: runs that never converged stay off it
            frac = np.arange(1, v.size + 1) / len(group)
            ax.step(np.r_[v[0], v], np.r_[0.0, frac], where="post",
                    label=f"{label} ({len(values)}/{len(group)})")
        ax.set_xlabel(title)
        ax.set_ylabel("fraction of runs")
        ax.set_ylim(0.0, 1.02)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
        ax.set_title(f"{campaign['experiment']}: {metric}", fontsize=10)
        name = f"figures/{metric}.png"
        fig.tight_layout()
        fig.savefig(out / name, dpi=110)
        plt.close(fig)
        names.append(name)
    return names
