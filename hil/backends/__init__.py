"""The backends of the :class:`hil.interface.Fleet`, and their one registry.

``sim`` (the PyBullet lab in lockstep), ``ideal`` (point masses on perfect motion capture) and
``mavsdk`` (PX4 vehicles through MAVSDK); each module is imported only when its backend is made,
so nothing loads MAVSDK unless the MAVSDK backend is used.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable

from hil.interface import Fleet, MocapArrivals

if TYPE_CHECKING:
    from hil.run.config import Experiment
    from hil.run.loop import TruthProbe

__all__ = ["BACKENDS", "Backend", "make_backend"]

BACKENDS = ("sim", "ideal", "mavsdk")


@dataclass
class Backend:
    """A fleet, the truth of a simulated one (or None), and its pictures (or None)."""

    fleet: Fleet
    truth: TruthProbe | None
    pictures: Any | None  # an object with frame(t, exposure) and finish(out) -> dict
    close: Callable[[], None]
    # Every motion-capture sample that reached the ground since the previous call (None: none),
    # for the bag; None where the backend has no such tap (the recorder then polls poses()).
    mocap_arrivals: Callable[[], MocapArrivals | None] | None = None


def make_backend(exp: Experiment, backend: str, gui: bool = False) -> Backend:
    """The fleet of ``backend`` for ``exp``."""
    if backend == "ideal":
        from hil.backends.ideal import make_ideal

        return make_ideal(exp)
    if backend == "sim":
        from hil.backends.sim import make_sim

        return make_sim(exp, gui=gui)
    if backend == "mavsdk":
        from hil.backends.mavsdk import make_mavsdk

        return make_mavsdk(exp)
    raise ValueError(f"unknown backend {backend!r}; choose one of {', '.join(BACKENDS)}")
