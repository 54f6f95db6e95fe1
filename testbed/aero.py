"""Rotor aerodynamic interactions of the lab: ground effect and downwash, as rotor-thrust factors.

:class:`Aerodynamics` gives, every physics step, a factor (N, 4) on each rotor's free-air thrust
``kf w^2``: above 1 near the floor, below 1 in another vehicle's wake. Both models are published
ones; their parameters are fields of the vehicle file (:class:`drones.model.QuadrotorModel`).

**Ground effect** (Cheeseman and Bennett, "The effect of the ground on a helicopter rotor in
forward flight", ARC R&M 3021, 1955; the model most multirotor simulators use, e.g. Sanchez-Cuevas
et al., "Characterization of the aerodynamic ground effect and its influence in multirotor
control", Int. J. Aerospace Eng. 2017): a rotor of radius ``R`` whose hub is ``z`` above the
floor gives ``T / T_free = 1 / (1 - k (R / z)^2)`` with ``k = 1/16`` (their ``(R / 4z)^2``);
``z / R`` is held at ``ground_effect_min_height_ratio`` below it (the formula diverges at
``z = R / 4`` and was fitted for ``z / R > 0.5``). At ``z = R`` a rotor gains 6.7 %, at ``2R``
1.6 %, at ``4R`` 0.4 %.

**Downwash** (momentum theory for the wake, a self-similar turbulent round jet for its decay and
spread, as in Jain, Fortune and Mueller, "Modeling of aerodynamic disturbances for proximity flight
of multirotors", ICUAS 2019, whose measured wakes are Gaussian jets whose peak falls as 1/distance):

- each rotor of thrust ``T`` (disc area ``A``) sheds a wake whose far-wake velocity is ``2 v_h``,
  ``v_h = sqrt(T / (2 rho A))`` (momentum theory, Leishman, *Principles of Helicopter
  Aerodynamics*, 2006, ch. 2), straight down (world -z) from its hub;
- at a distance ``x`` below the hub the wake's axial velocity is a Gaussian of half-width
  ``S x`` (``S = downwash_spread_rate``, 0.094 for a round jet: Pope, *Turbulent Flows*, 2000,
  Table 5.1) carrying the rotor's thrust as momentum flux, ``rho u_c^2 pi sigma^2 = T``, so
  ``u_c = sqrt(T / (rho pi sigma^2))``, capped at ``2 v_h`` (the wake's core just below the rotor);
- a rotor below sees the wake velocity averaged over its disc (the Gaussian widened by the disc's
  second moment, ``sigma^2 + R^2/4``), summed over every rotor above it;
- its thrust at a given rotor speed in that inflow ``w`` follows blade-element momentum theory of
  a fixed-pitch rotor (Leishman ch. 3, axial climb): with ``u = w / v_h`` (``v_h`` of its own
  free-air thrust), induced velocity ``x v_h`` and thrust ratio ``t``, momentum gives
  ``t = x (x + u)`` and the blade ``t = (kappa - x - u) / (kappa - 1)``, ``kappa`` the blade
  pitch over the hover inflow angle at 0.75 R (``blade_pitch_inflow_ratio``): ``t`` falls by
  ``u / (2 kappa - 1)`` for small ``u`` and reaches 0 at ``u = kappa``.

Documented figures (``tests/test_aero.py`` checks them, in flight too): a px4_250 hovering
0.5 m straight below another (same yaw) sees 9.5 m/s of downwash on each rotor (1.3 ``v_h``),
loses 24 % of its thrust at hover speed (it sinks at about 0.24 g) and needs 1.28 times the
free-air rotor "thrust" ``kf w^2`` to hold (+28 %); at 0.8 m +22 %, at 1.5 m +12 % (the wake
keeps its momentum: it widens rather than fades). Near the floor a px4_250 standing on its legs
(hubs 0.045 m up, ``z/R`` 0.7) needs 12.5 % less thrust, at 5 cm up 2.8 % less, at 0.2 m 0.6 %.
Not modelled: the floor's effect on a wake (it spreads sideways),
bars and walls, the lower vehicle's effect on the upper one, lateral forces of a wake's edge other
than through unequal rotor thrusts, wake tilt with the vehicle's motion.
"""

from __future__ import annotations

import numpy as np

from drones.model import QuadrotorModel

__all__ = ["AIR_DENSITY", "Aerodynamics", "ground_effect_factor", "inflow_thrust_ratio",
           "wake_velocity"]

AIR_DENSITY = 1.225  # kg/m^3, ISA sea level, 15 C

_FWHM = np.sqrt(2.0 * np.log(2.0))  # half-width at half maximum over the Gaussian's sigma
_MARGIN_M = 0.15  # Verlet-list margin of the pair search, m: rebuilt every 7.5 cm moved


def ground_effect_factor(model: QuadrotorModel, height_m: np.ndarray) -> np.ndarray:
    """Cheeseman-Bennett thrust ratio for rotor hubs ``height_m`` above the floor (any shape)."""
    r = model.prop_radius_m
    ratio = np.maximum(np.asarray(height_m, dtype=float) / r, model.ground_effect_min_height_ratio)
    return 1.0 / (1.0 - model.ground_effect_coefficient / (ratio * ratio))


def wake_velocity(model: QuadrotorModel, thrust_n: np.ndarray, below_m: np.ndarray,
                  offset_m: np.ndarray, disc_radius_m: float) -> np.ndarray:
    """Downward wake velocity, m/s, averaged over a disc of radius ``disc_radius_m`` whose centre
    is ``below_m`` (> 0) under and ``offset_m`` beside the hub of a rotor of ``model`` giving
    ``thrust_n`` (arrays broadcast together); 0 where ``below_m <= 0``."""
    area = np.pi * model.prop_radius_m**2
    t = np.maximum(thrust_n, 0.0)
    u_far = 2.0 * np.sqrt(t / (2.0 * AIR_DENSITY * area))
    sigma_core2 = area / (2.0 * np.pi)  # the contracted wake: u_far^2 pi sigma^2 = T / rho
    x = np.maximum(below_m, 0.0)
    sigma2 = np.maximum((model.downwash_spread_rate / _FWHM * x) ** 2, sigma_core2)
    u_c = np.minimum(np.sqrt(t / (AIR_DENSITY * np.pi * sigma2)), u_far)
    s2 = sigma2 + 0.25 * disc_radius_m**2
    u = u_c * (sigma2 / s2) * np.exp(-0.5 * offset_m * offset_m / s2)
    return np.where(below_m > 0.0, u, 0.0)


def inflow_thrust_ratio(u: np.ndarray, kappa: float) -> np.ndarray:
    """Thrust over free-air thrust of a fixed-pitch rotor at a given speed in an axial inflow of
    ``u`` times its hover induced velocity (blade-element momentum theory, see the module)."""
    u = np.maximum(u, 0.0)
    a = kappa - 1.0
    b = a * u + 1.0
    c = u - kappa
    x = (np.sqrt(b * b - 4.0 * a * c) - b) / (2.0 * a)
    return np.maximum(x * (x + u), 0.0)


class Aerodynamics:
    """Ground effect and downwash of N vehicles of one model (see the module docstring)."""

    def __init__(self, model: QuadrotorModel, n: int, ground_effect: bool = True,
                 downwash: bool = True) -> None:
        self.model = model
        self.n = int(n)
        self.ground_effect = bool(ground_effect) and model.ground_effect_coefficient > 0.0
        self.downwash = bool(downwash) and self.n > 1
        self._rotors = np.ascontiguousarray(model.rotor_positions.T)  # (3, 4) body frame
        self._area = np.pi * model.prop_radius_m**2
        # Ground effect below 0.1 % is not computed: z / R beyond sqrt(k / 0.001).
        self._ge_height = model.prop_radius_m * np.sqrt(model.ground_effect_coefficient / 1e-3)
        self._reach = model.arm_length_m + model.prop_radius_m
        self._hub_centre = self._rotors.mean(axis=1)  # (3,) body frame
        self._inflow_on = False  # last_inflow has non-zero entries
        self.last_inflow = np.zeros((self.n, 4))  # m/s, downwash on each rotor at the last call
        self._built: np.ndarray | None = None  # positions at the last Verlet-list build
        self._cand: tuple[np.ndarray, np.ndarray] = (np.zeros(0, int), np.zeros(0, int))

    def thrust_factors(self, positions: np.ndarray, rotations: np.ndarray,
                       thrusts: np.ndarray) -> np.ndarray | None:
        """(N, 4) factors on the free-air rotor ``thrusts`` (N, 4) N of vehicles at ``positions``
        (N, 3) world m with ``rotations`` (N, 3, 3) body to world; None when every factor is 1."""
        low = self.ground_effect and np.count_nonzero(positions[:, 2] < self._ge_height + self._reach) > 0
        if not (low or self.downwash):
            return None
        pairs = None
        if self.downwash:  # the pair search needs only the hubs' centre: position + R c
            pairs = self._pairs(positions + rotations @ self._hub_centre)
            if len(pairs[0]) == 0:
                pairs = None
                if self._inflow_on:
                    self.last_inflow[:] = 0.0
                    self._inflow_on = False
        if not low and pairs is None:
            return None
        hubs = positions[:, :, None] + rotations @ self._rotors  # (N, 3, 4) world
        factor = None
        if low:
            factor = ground_effect_factor(self.model, hubs[:, 2, :])
        if pairs is not None:
            d = self._downwash(hubs, thrusts, *pairs)
            factor = d if factor is None else factor * d
        return factor

    def _near(self, positions: np.ndarray, up: np.ndarray | None, lo: np.ndarray | None,
              margin: float) -> tuple[np.ndarray, np.ndarray]:
        """(upper, lower) pairs among ``up``/``lo`` (all pairs if None) with the upper one above
        and the lower one within three wake sigmas (plus both footprints) of its axis, every
        distance ``margin`` m in their favour."""
        if up is None:
            d = positions[:, None, :] - positions[None, :, :]  # [j, i]: j above i
            dx, dy, dz = d[..., 0], d[..., 1], d[..., 2]
        else:
            d = np.take(positions, up, axis=0) - np.take(positions, lo, axis=0)
            dx, dy, dz = d[:, 0], d[:, 1], d[:, 2]
        reach = (3.0 * self.model.downwash_spread_rate / _FWHM) * (dz + margin) + (
            2.0 * self._reach + margin)
        near = (dz > -margin) & (dx * dx + dy * dy < reach * reach)
        if up is None:
            return np.nonzero(near)
        return up[near], lo[near]

    def _pairs(self, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pairs a wake may reach now, from a Verlet list: the candidates within a margin,
        rebuilt (all pairs) when a vehicle has moved half the margin, then checked exactly
        among themselves each step (no candidates, as in a spread-out hover: nothing to do)."""
        if self._built is None or float(
                ((positions - self._built) ** 2).sum(axis=1).max()) > (0.5 * _MARGIN_M) ** 2:
            self._built = positions.copy()
            up, lo = self._near(positions, None, None, _MARGIN_M)
            self._cand = (up[up != lo], lo[up != lo])  # a vehicle is no wake pair of itself
        if len(self._cand[0]) == 0:
            return self._cand
        return self._near(positions, *self._cand, 0.0)

    def _downwash(self, hubs: np.ndarray, thrusts: np.ndarray, up: np.ndarray,
                  lo: np.ndarray) -> np.ndarray:
        src = np.take(hubs, up, axis=0)  # (P, 3, 4): the upper vehicle's rotor hubs
        dst = np.take(hubs, lo, axis=0)
        # (P, 4 sources, 4 receivers)
        below = src[:, 2, :, None] - dst[:, 2, None, :]
        ox = src[:, 0, :, None] - dst[:, 0, None, :]
        oy = src[:, 1, :, None] - dst[:, 1, None, :]
        u = wake_velocity(self.model, thrusts[up][:, :, None], below, np.sqrt(ox * ox + oy * oy),
                          self.model.prop_radius_m)
        inflow = np.zeros((self.n, 4))
        np.add.at(inflow, lo, u.sum(axis=1))
        self.last_inflow = inflow
        self._inflow_on = True
        hit = np.unique(lo)
        v_h = np.sqrt(np.maximum(thrusts[hit], 1e-9) / (2.0 * AIR_DENSITY * self._area))
        factor = np.ones((self.n, 4))
        factor[hit] = inflow_thrust_ratio(inflow[hit] / v_h, self.model.blade_pitch_inflow_ratio)
        return factor
