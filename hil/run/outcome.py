"""What a run returns and how it stops: the run loop's public types."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from hil.record.runlog import RunLog

__all__ = ["RunResult", "RunStopped", "TruthProbe", "twists"]


class RunStopped(Exception):
    """The run was stopped before completion (safety event or operator)."""


class TruthProbe(Protocol):
    """Ground truth of a simulated run, for reports only (never fed to guidance)."""

    def positions(self) -> np.ndarray:
        """(N, 3) true positions now, m, world frame, fleet order."""
        ...

    def quaternions(self) -> np.ndarray:
        """(N, 4) true attitudes now, xyzw, body to world."""
        ...

    def contacts(self) -> list[dict]:
        """Physics contacts so far: dicts with ``time`` s and ``bodies`` (two names)."""
        ...


def twists(truth: TruthProbe) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The true velocities (N, 3) m/s and angular velocities (N, 3) rad/s, world frame, of a
    truth that knows them (its optional ``velocities()`` / ``angular_velocities()``), else None:
    what the bag's truth Odometry carries."""
    out = []
    for name in ("velocities", "angular_velocities"):
        get = getattr(truth, name, None)
        out.append(None if get is None else np.asarray(get(), dtype=float))
    return out[0], out[1]


@dataclass
class RunResult:
    """How a run ended and what it logged."""

    log: RunLog
    ended_by: str  # "completed", "safety", "interrupted", "error"
    reason: str
    duration_s: float
    contacts: list[dict]
