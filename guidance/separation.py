"""The separation metric between two vehicles: the paper's sphere, or a downwash ellipsoid.

A vehicle's rotor wash reaches much farther below it than beside it, so two vehicles one above the
other need more room than two side by side (Preiss et al., "Crazyswarm: a large nano-quadcopter
swarm", ICRA 2017, plan with an ellipsoid of 0.12 m horizontal and 0.3 m vertical radius for a
Crazyflie). Two vehicles with relative position ``d`` (world frame, m) are apart when

    rho(d) = sqrt((dx^2 + dy^2) / R^2 + dz^2 / Rz^2) >= 1

with ``R`` the horizontal radius (the planner's ``rcol``) and ``Rz`` the vertical one; ``Rz = R`` is
the sphere. The *scaled separation* ``R * rho(d)`` (m) is the Euclidean distance after the vertical
axis is scaled by ``R / Rz``: it is what the planner, the certificate, the safety monitor and the
report compare with ``R``. In scaled coordinates the ellipsoid is a ball, so the planner's
linearised half-spaces stay linear in the positions.
"""

from __future__ import annotations

import numpy as np

__all__ = ["axis_scale", "norm3", "scaled_separation", "vertical_radius_for"]


def vertical_radius_for(separation: str, radius: float, downwash_radius: float | None) -> float:
    """The vertical radius (m) for a separation setting: ``radius`` for ``"sphere"``, the vehicle's
    ``downwash_radius`` (never less than ``radius``) for ``"ellipsoid"``."""
    if separation == "sphere":
        return float(radius)
    if separation != "ellipsoid":
        raise ValueError(f"separation must be 'sphere' or 'ellipsoid', got {separation!r}")
    if downwash_radius is None or not downwash_radius > 0.0:
        raise ValueError("an ellipsoid separation needs the vehicle's downwash radius (m)")
    return max(float(radius), float(downwash_radius))


def axis_scale(radius: float, vertical_radius: float | None = None) -> np.ndarray:
    """The diagonal (3,) that maps world offsets to scaled ones: ``(1, 1, R / Rz)``."""
    rz = radius if vertical_radius is None else vertical_radius
    if not (radius > 0.0 and rz > 0.0):
        raise ValueError(f"radii must be positive, got {radius} m and {rz} m")
    return np.array([1.0, 1.0, float(radius) / float(rz)])


def norm3(x: np.ndarray) -> np.ndarray:
    """Euclidean norm over a last axis of length 3 (m for offsets); several times faster than
    ``np.linalg.norm`` on the small arrays of the planner's inner loop."""
    sq = x * x
    return np.sqrt(sq[..., 0] + sq[..., 1] + sq[..., 2])


def scaled_separation(d: np.ndarray, radius: float, vertical_radius: float | None = None
                      ) -> np.ndarray:
    """Scaled separation ``R * rho(d)`` (m) of offsets ``d`` (..., 3), world frame."""
    return np.linalg.norm(np.asarray(d, dtype=float) * axis_scale(radius, vertical_radius),
                          axis=-1)
