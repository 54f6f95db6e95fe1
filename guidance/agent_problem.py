"""One agent's Problem 2 on a time grid: what every QP of it shares, and what it avoids.

:class:`AgentProblem` holds what depends only on the grid (built once, shared by every agent):
the condensed prediction, the rows written lazily (room bounds, faces of the polytopes inscribed in
the norm balls, :func:`inner_ball_polytope`), the terminal rows, the inflation of the radii for
the continuous trajectory, and the QP's Hessian and cost. :class:`Obstacles` is what one agent
avoids on that grid, and :func:`true_violation` measures how far a plan falls short of it.
SI units, world frame; offsets in the scaled metric of :mod:`guidance.separation`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from guidance.dynamics import Prediction
from guidance.scp_types import ScpSettings
from guidance.separation import norm3

__all__ = ["inner_ball_polytope", "AgentProblem", "Obstacles", "true_violation",
           "SLACK_EPS"]

SLACK_EPS = 1.0  # quadratic weight on the QP's slacks, 1/m^2 (a positive-definite Hessian)


def inner_ball_polytope(faces: int, rings: int) -> tuple[np.ndarray, np.ndarray]:
    """Polytope ``{x : normals @ x <= offsets}`` inscribed in the unit ball (every point of it
    has ``||x|| <= 1``), with ``faces * rings`` faces. Returns unit normals (F, 3) and offsets (F,).

    In the plane (rho, z), with ``rho`` the gauge of the regular ``faces``-gon, a polygon with its
    ``rings + 1`` vertices on the ellipse ``(rho/cos(pi/faces))^2 + z^2 = 1`` (pole to pole); each of
    its edges gives ``faces`` faces, one per azimuth. The horizontal polygon touches the circle at
    its corners (loss ``cos(pi/faces)`` at worst); straight up or down there is none.
    """
    if faces < 3 or rings < 2:
        raise ValueError("need at least 3 faces per ring and 2 rings")
    c = math.cos(math.pi / faces)
    psi = -math.pi / 2 + np.arange(rings + 1) * math.pi / rings
    verts = np.stack([c * np.cos(psi), np.sin(psi)], axis=1)
    verts[0], verts[-1] = (0.0, -1.0), (0.0, 1.0)
    edge = verts[1:] - verts[:-1]
    nrm2 = np.stack([edge[:, 1], -edge[:, 0]], axis=1)
    nrm2 /= np.linalg.norm(nrm2, axis=1, keepdims=True)
    off2 = np.einsum("ij,ij->i", nrm2, verts[:-1])
    phi = 2.0 * math.pi * np.arange(faces) / faces
    az = np.stack([np.cos(phi), np.sin(phi)], axis=1)
    normals = np.concatenate([np.concatenate([a * az, np.full((faces, 1), b)], axis=1)
                              for a, b in nrm2])
    offsets = np.repeat(off2, faces)
    scale = np.linalg.norm(normals, axis=1)
    return normals / scale[:, None], offsets / scale


class AgentProblem:
    """The parts of Problem 2 that depend only on the time grid ``dts`` (T,) s, built once and
    shared by every agent: condensed prediction, polytope rows, room and terminal rows, inflation.
    ``zscale`` is ``R / Rz`` of the separation metric."""

    def __init__(self, dts: np.ndarray, settings: ScpSettings) -> None:
        s = self.settings = settings
        self.pred = pred = Prediction.build(dts, s.subsamples)
        t_count = self.T = pred.steps
        self.S = t_count * s.subsamples
        self.n_u = n_u = 3 * t_count
        self.zscale = s.rcol / s.rz
        nrm, off = inner_ball_polytope(s.faces, s.rings)
        self.nrm, self.nrm_t, self.face_off = nrm, np.ascontiguousarray(nrm.T), off
        f_count = nrm.shape[0]
        g_acc = np.zeros((t_count, f_count, t_count, 3))
        idx = np.arange(t_count)
        g_acc[idx, :, idx, :] = nrm[None]
        gv = pred.gv[1:t_count]  # velocity rows for k = 1..T-1 (v_T = 0 is an equality)
        g_vel = gv[:, None, :, None] * nrm[None, :, None, :]
        eye3 = np.eye(3)
        self.g_pos = (pred.gp[1:, None, :, None] * eye3[None, :, None, :]).reshape(3 * t_count,
                                                                                  n_u)
        # The rows written lazily, one bank: room above, room below, input faces, velocity faces.
        self.bank = np.vstack([self.g_pos, -self.g_pos, g_acc.reshape(-1, n_u),
                               g_vel.reshape(-1, n_u)])
        self.bank_room = np.zeros(self.bank.shape[0])
        self.bank_room[:6 * t_count] = -1.0  # the room slack's column on the room rows
        self.h_acc = np.tile(off * s.umax, t_count)
        self.h_vel = np.tile(off * s.vmax, t_count - 1)
        self.g_end = np.vstack([self.g_pos[-3:], -self.g_pos[-3:]])
        self.a_eq = (pred.gv[t_count][None, :, None] * eye3[:, None, :]).reshape(3, n_u)
        self.gv_inner = np.ascontiguousarray(gv)
        self.knot_t = pred.times[1:, None]
        h_sub = pred.dts / s.subsamples
        self.seg_step = np.repeat(np.arange(t_count), s.subsamples)
        a_agents = 2.0 * s.umax * max(1.0, self.zscale)
        self.infl_agent = (a_agents * h_sub**2 / 8.0)[self.seg_step]  # (S,) m
        self.infl_bar = (s.umax * h_sub**2 / 8.0)[self.seg_step]
        widest = np.maximum(np.append(pred.dts, 0.0), np.insert(pred.dts, 0, 0.0))[1:]
        shrink = np.repeat(s.umax * widest**2 / 8.0, 3)
        self.room_lo = np.tile(np.asarray(s.room_lo, float), t_count) + shrink
        self.room_hi = np.tile(np.asarray(s.room_hi, float), t_count) - shrink
        self.cost_u = np.repeat(pred.dts, 3)  # J = sum cost_u * U^2
        # Variables [U, tau, room, sigma_k...]: the Hessian diagonal and the linear cost, sliced.
        self.p_diag = np.concatenate([2.0 * self.cost_u, np.full(t_count + 2, 2.0 * SLACK_EPS)])
        self.q = np.concatenate([np.zeros(n_u), np.full(2, s.slack_penalty),
                                 np.full(t_count, 10.0 * s.slack_penalty)])
        self.seg_gp = np.stack([pred.sub_gp[:, :-1], pred.sub_gp[:, 1:]], axis=2).reshape(
            self.S, 2, t_count)
        self.seg_t = np.stack([pred.sub_t[:, :-1], pred.sub_t[:, 1:]], axis=2).reshape(self.S, 2)
        self.seg_flat = np.ascontiguousarray(self.seg_gp.reshape(2 * self.S, t_count))
        self.seg_t_flat = self.seg_t.reshape(-1, 1).copy()
        self.skip = np.zeros((self.S, 2), dtype=bool)
        self.skip[0, 0] = True  # the start itself is given

    def knots(self, x0: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Knot positions and velocities (T+1, 3)."""
        return self.pred.knots(x0, u)

    def points(self, x0: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Positions at the two ends of every segment (S, 2, 3)."""
        x0 = np.asarray(x0, dtype=float)
        flat = x0[:3] + self.seg_t_flat * x0[3:] + self.seg_flat @ np.asarray(u, dtype=float)
        return flat.reshape(self.S, 2, 3)

    def energy(self, u: np.ndarray) -> float:
        """``sum_k dt_k ||u_k||^2`` (m^2/s^3)."""
        return float(np.dot(self.cost_u, np.asarray(u).reshape(-1) ** 2))


@dataclass(frozen=True)
class Obstacles:
    """What one agent must avoid, on its problem's grid: check points ``pts`` (M, S, 2, 3) of the
    others (a bar: its axis at z = 0), required scaled distance ``radius`` (M, S) m (inflated; 0
    where nothing is required, e.g. past the horizon), offset ``scale`` (M, 3) (an agent:
    ``(1, 1, R/Rz)``, a bar: ``(1, 1, 0)``: only the vertical axis is scaled) and ``label`` (M,)
    (agent index, or ``-1 - bar``)."""

    pts: np.ndarray
    radius: np.ndarray
    scale: np.ndarray
    label: np.ndarray

    def __post_init__(self) -> None:
        if (self.scale[:, :2] != 1.0).any():
            raise ValueError("Obstacles.scale: the horizontal scale must be 1 (only z is scaled)")

    def offsets(self, own: np.ndarray) -> np.ndarray:
        """Scaled offsets (M, S, 2, 3) from the others to ``own`` check points (S, 2, 3)."""
        d = own[None] - self.pts
        d[..., 2] *= self.scale[:, 2, None, None]
        return d


def true_violation(prob: AgentProblem, own: np.ndarray, obst: Obstacles | None) -> np.ndarray:
    """Per step (T,): the largest shortfall (m) of the scaled distance at the check points of
    ``own`` (S, 2, 3) below the inflated radius (the start point excluded)."""
    out = np.zeros(prob.T)
    if obst is None or obst.pts.shape[0] == 0:
        return out
    dist = norm3(obst.offsets(own))  # (M, S, 2)
    dist[:, prob.skip] = np.inf
    short = np.maximum(obst.radius - dist.min(axis=2), 0.0).max(axis=0)  # (S,)
    return short.reshape(prob.T, -1).max(axis=1)  # the segments of a step are consecutive
