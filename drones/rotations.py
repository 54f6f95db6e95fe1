"""Rotations, vectorised: quaternions in (x, y, z, w) order, body to world, and SO(3) maps.

All functions take stacks: quaternions (N, 4), rotation matrices (N, 3, 3), vectors (N, 3).
"""

from __future__ import annotations

import numpy as np

__all__ = ["cross", "quat_to_matrix", "matrix_to_quat", "exp_so3", "log_so3", "hat", "yaw_of",
           "quat_from_yaw"]


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross products of two (N, 3) stacks (a lean ``np.cross`` for the hot loop)."""
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def _quadratic_form() -> np.ndarray:
    """(16, 10): the rotation matrix (row-major) of a unit quaternion q (xyzw) is
    ``(q q^T).ravel() @ _QQ[:, :9]``, each entry a quadratic form in q (one matrix product, not
    twenty small array operations); column 9 gives |q|^2."""
    x, y, z, w = range(4)
    terms = {  # entry of R: [(coefficient, i, j)] for q_i q_j
        (0, 0): [(1, w, w), (1, x, x), (-1, y, y), (-1, z, z)],
        (0, 1): [(2, x, y), (-2, w, z)], (0, 2): [(2, x, z), (2, w, y)],
        (1, 0): [(2, x, y), (2, w, z)],
        (1, 1): [(1, w, w), (-1, x, x), (1, y, y), (-1, z, z)],
        (1, 2): [(2, y, z), (-2, w, x)], (2, 0): [(2, x, z), (-2, w, y)],
        (2, 1): [(2, y, z), (2, w, x)],
        (2, 2): [(1, w, w), (-1, x, x), (-1, y, y), (1, z, z)],
    }
    m = np.zeros((16, 10))  # column 9: |q|^2, to normalise with
    for (r, c), ts in terms.items():
        for k, i, j in ts:
            m[4 * i + j, 3 * r + c] += k
    m[[0, 5, 10, 15], 9] = 1.0
    return m


_QQ = _quadratic_form()


def quat_to_matrix(q: np.ndarray, normalise: bool = True) -> np.ndarray:
    """Rotation matrices (N, 3, 3) of quaternions ``q`` (N, 4) xyzw (normalised here unless
    ``normalise`` is False, for quaternions known to be unit, e.g. from PyBullet)."""
    n = len(q)
    r = (q[:, :, None] * q[:, None, :]).reshape(n, 16) @ _QQ
    if normalise:  # R of a non-unit q is |q|^2 times the rotation
        return (r[:, :9] / r[:, 9:]).reshape(n, 3, 3)
    return r[:, :9].reshape(n, 3, 3)


def matrix_to_quat(r: np.ndarray) -> np.ndarray:
    """Unit quaternions (N, 4) xyzw with w >= 0 of rotation matrices ``r`` (N, 3, 3)."""
    n = len(r)
    q = np.empty((n, 4))
    tr = r[:, 0, 0] + r[:, 1, 1] + r[:, 2, 2]
    # Shepperd's method: pick the largest of w, x, y, z to divide by.
    cands = np.stack([tr, r[:, 0, 0], r[:, 1, 1], r[:, 2, 2]], axis=1)
    k = np.argmax(cands, axis=1)
    for case in range(4):
        m = k == case
        if not m.any():
            continue
        rr = r[m]
        if case == 0:
            s = np.sqrt(1.0 + tr[m]) * 2
            q[m] = np.column_stack([(rr[:, 2, 1] - rr[:, 1, 2]) / s, (rr[:, 0, 2] - rr[:, 2, 0]) / s,
                                    (rr[:, 1, 0] - rr[:, 0, 1]) / s, 0.25 * s])
        elif case == 1:
            s = np.sqrt(1.0 + rr[:, 0, 0] - rr[:, 1, 1] - rr[:, 2, 2]) * 2
            q[m] = np.column_stack([0.25 * s, (rr[:, 0, 1] + rr[:, 1, 0]) / s,
                                    (rr[:, 0, 2] + rr[:, 2, 0]) / s, (rr[:, 2, 1] - rr[:, 1, 2]) / s])
        elif case == 2:
            s = np.sqrt(1.0 + rr[:, 1, 1] - rr[:, 0, 0] - rr[:, 2, 2]) * 2
            q[m] = np.column_stack([(rr[:, 0, 1] + rr[:, 1, 0]) / s, 0.25 * s,
                                    (rr[:, 1, 2] + rr[:, 2, 1]) / s, (rr[:, 0, 2] - rr[:, 2, 0]) / s])
        else:
            s = np.sqrt(1.0 + rr[:, 2, 2] - rr[:, 0, 0] - rr[:, 1, 1]) * 2
            q[m] = np.column_stack([(rr[:, 0, 2] + rr[:, 2, 0]) / s, (rr[:, 1, 2] + rr[:, 2, 1]) / s,
                                    0.25 * s, (rr[:, 1, 0] - rr[:, 0, 1]) / s])
    q *= np.where(q[:, 3:4] < 0, -1.0, 1.0)
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def hat(v: np.ndarray) -> np.ndarray:
    """Skew-symmetric matrices (N, 3, 3) with ``hat(v) @ u == cross(v, u)``."""
    z = np.zeros(len(v))
    return np.stack([
        np.stack([z, -v[:, 2], v[:, 1]], axis=1),
        np.stack([v[:, 2], z, -v[:, 0]], axis=1),
        np.stack([-v[:, 1], v[:, 0], z], axis=1),
    ], axis=1)


def exp_so3(phi: np.ndarray) -> np.ndarray:
    """Rotation matrices (N, 3, 3) of rotation vectors ``phi`` (N, 3) rad, through the unit
    quaternion (sin(t/2) phi / t, cos(t/2)), t = |phi|."""
    n = len(phi)
    t2 = (phi * phi).sum(axis=1)
    if (t2.item() if n == 1 else t2.max()) < 0.01:
        # |phi| < 0.1 rad (an IMU step): the quaternion (tan(t/2) phi / t, 1), normalised in
        # quat_to_matrix, tan(t/2) / t to t^4: angle error below 2e-9 rad
        q = np.empty((n, 4))
        q[:, 3] = 1.0
        np.multiply(phi, ((t2 * (1.0 / 240.0) + (1.0 / 24.0)) * t2 + 0.5)[:, None], out=q[:, :3])
        return quat_to_matrix(q)
    q = np.empty((n, 4))
    th = np.sqrt(t2)
    small = th < 1e-6
    half = 0.5 * th
    q[:, 3] = np.cos(half)
    s = np.where(small, 0.5 - t2 / 48.0, np.sin(half) / np.where(small, 1.0, th))
    np.multiply(phi, s[:, None], out=q[:, :3])
    return quat_to_matrix(q, normalise=False)


def log_so3(r: np.ndarray) -> np.ndarray:
    """Rotation vectors (N, 3) rad of rotation matrices ``r`` (N, 3, 3) (angle in [0, pi))."""
    cos = np.clip((r[:, 0, 0] + r[:, 1, 1] + r[:, 2, 2] - 1.0) * 0.5, -1.0, 1.0)
    theta = np.arccos(cos)
    vee = np.column_stack([r[:, 2, 1] - r[:, 1, 2], r[:, 0, 2] - r[:, 2, 0], r[:, 1, 0] - r[:, 0, 1]])
    small = theta < 1e-6
    sin = np.sin(theta)
    scale = np.where(small, 0.5 + theta**2 / 12.0, theta / (2.0 * np.where(small, 1.0, sin)))
    out = scale[:, None] * vee
    near_pi = theta > np.pi - 1e-3
    if near_pi.any():
        # Axis from the symmetric part when sin(theta) vanishes.
        rr = r[near_pi]
        diag = np.stack([rr[:, 0, 0], rr[:, 1, 1], rr[:, 2, 2]], axis=1)
        axis = np.sqrt(np.maximum((diag + 1.0) * 0.5, 0.0))
        sign = np.sign(vee[near_pi])
        sign[sign == 0] = 1.0
        out[near_pi] = axis * sign * theta[near_pi, None]
    return out


def yaw_of(r: np.ndarray) -> np.ndarray:
    """Yaw (N,) rad of rotation matrices (N, 3, 3): heading of body x in the world x-y plane."""
    return np.arctan2(r[:, 1, 0], r[:, 0, 0])


def quat_from_yaw(yaw: np.ndarray) -> np.ndarray:
    """Quaternions (N, 4) xyzw of pure yaw rotations ``yaw`` (N,) rad."""
    yaw = np.asarray(yaw, dtype=float)
    z = np.zeros_like(yaw)
    return np.column_stack([z, z, np.sin(yaw / 2), np.cos(yaw / 2)])
