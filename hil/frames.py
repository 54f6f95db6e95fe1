"""World ENU / body FLU (the project's frames) <-> PX4's local NED / body FRD.

This module is the only place in the code base where the frames change. Every other module
speaks the project's convention: world x, y horizontal and z up (ENU-like, as VICON reports),
body x forward, y left, z up (FLU), quaternions ``(x, y, z, w)`` rotating body to world.
PX4 and MAVSDK speak local NED (x north, y east, z down), body FRD (x forward, y right,
z down) and quaternions ``(w, x, y, z)``.

The world's x axis is taken as East and y as North, so

- a position or velocity ``(x, y, z)`` in ENU is ``(y, x, -z)`` in NED (the map is its own
  inverse);
- a body-to-world rotation ``R_enu_flu`` becomes ``R_ned_frd = T @ R_enu_flu @ B`` with
  ``T`` the ENU->NED axis swap (a rotation by pi about ``(1, 1, 0)/sqrt(2)``) and ``B`` the
  FRD->FLU flip (a rotation by pi about body x); as quaternions
  ``q_ned_frd = q_T * q_enu_flu * q_B``;
- a yaw (heading of body x, rad) ``psi_enu`` counter-clockwise from world x is
  ``psi_ned = pi/2 - psi_enu`` clockwise from north;
- a body rate ``(p, q, r)`` in FLU is ``(p, -q, -r)`` in FRD.

All functions take one vector or an ``(N, k)`` array and return the same shape.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "enu_to_ned",
    "ned_to_enu",
    "quat_enu_flu_to_ned_frd",
    "quat_ned_frd_to_enu_flu",
    "quat_multiply",
    "quat_to_matrix",
    "yaw_enu_to_ned",
    "yaw_ned_to_enu",
    "body_rates_flu_to_frd",
    "body_rates_frd_to_flu",
    "yaw_of_quat",
    "euler_from_quat_wxyz",
    "quat_wxyz_from_euler",
]

_S = np.sqrt(0.5)
# xyzw quaternions of the two fixed rotations (see the module docstring).
_Q_NED_ENU = np.array([_S, _S, 0.0, 0.0])
_Q_FLU_FRD = np.array([1.0, 0.0, 0.0, 0.0])


def _swap(v: np.ndarray) -> np.ndarray:
    a = np.asarray(v, dtype=float)
    if a.shape[-1] != 3:
        raise ValueError(f"expected vectors of length 3, got shape {a.shape}")
    return np.stack([a[..., 1], a[..., 0], -a[..., 2]], axis=-1)


def enu_to_ned(v: np.ndarray) -> np.ndarray:
    """World ENU position (m) or velocity (m/s) or acceleration to local NED; ``(..., 3)``."""
    return _swap(v)


def ned_to_enu(v: np.ndarray) -> np.ndarray:
    """Local NED position, velocity or acceleration to world ENU; ``(..., 3)``."""
    return _swap(v)


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` of xyzw quaternions (broadcasting over leading axes)."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        axis=-1,
    )


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` of unit xyzw quaternions ``(..., 4)``."""
    q = np.asarray(q, dtype=float)
    x, y, z, w = np.moveaxis(q, -1, 0)
    m = np.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
            2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
            2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    )
    return m.reshape(q.shape[:-1] + (3, 3))


def _check_quat(q: np.ndarray) -> np.ndarray:
    a = np.asarray(q, dtype=float)
    if a.shape[-1] != 4:
        raise ValueError(f"expected quaternions of length 4, got shape {a.shape}")
    return a


def quat_enu_flu_to_ned_frd(q_xyzw: np.ndarray) -> np.ndarray:
    """Project quaternion (xyzw, body FLU -> world ENU) to PX4's (wxyz, body FRD -> local NED)."""
    q = quat_multiply(quat_multiply(_Q_NED_ENU, _check_quat(q_xyzw)), _Q_FLU_FRD)
    return q[..., [3, 0, 1, 2]]


def quat_ned_frd_to_enu_flu(q_wxyz: np.ndarray) -> np.ndarray:
    """PX4 quaternion (wxyz, body FRD -> local NED) to the project's (xyzw, FLU -> ENU).

    Both fixed rotations are half turns, whose inverses are their negatives, so
    ``q_T^-1 * q * q_B^-1 = q_T * q * q_B``: the same sandwich, with the sign kept.
    """
    q = _check_quat(q_wxyz)[..., [1, 2, 3, 0]]
    return quat_multiply(quat_multiply(_Q_NED_ENU, q), _Q_FLU_FRD)


def _wrap(a: np.ndarray | float) -> np.ndarray | float:
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def yaw_enu_to_ned(yaw: np.ndarray | float) -> np.ndarray | float:
    """Yaw (rad) counter-clockwise from world x (East) to PX4 yaw clockwise from North, in [-pi, pi)."""
    return _wrap(np.pi / 2 - np.asarray(yaw, dtype=float))


def yaw_ned_to_enu(yaw: np.ndarray | float) -> np.ndarray | float:
    """PX4 yaw (rad, clockwise from North) to world yaw counter-clockwise from x, in [-pi, pi)."""
    return _wrap(np.pi / 2 - np.asarray(yaw, dtype=float))


def yaw_of_quat(q_xyzw: np.ndarray) -> np.ndarray:
    """Heading (rad) of body x projected on the horizontal plane, for xyzw quaternions."""
    q = _check_quat(q_xyzw)
    x, y, z, w = np.moveaxis(q, -1, 0)
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def body_rates_flu_to_frd(w: np.ndarray) -> np.ndarray:
    """Body angular rates (rad/s) FLU to FRD: ``(p, q, r) -> (p, -q, -r)``."""
    a = np.asarray(w, dtype=float)
    return a * np.array([1.0, -1.0, -1.0])


def body_rates_frd_to_flu(w: np.ndarray) -> np.ndarray:
    """Body angular rates (rad/s) FRD to FLU (the same flip)."""
    return body_rates_flu_to_frd(w)


def euler_from_quat_wxyz(q_wxyz: np.ndarray) -> np.ndarray:
    """Roll, pitch, yaw (rad, intrinsic z-y-x as MAVLink's ATTITUDE and VISION_POSITION_ESTIMATE)
    of PX4 wxyz quaternions; returns ``(..., 3)``."""
    q = _check_quat(q_wxyz)
    w, x, y, z = np.moveaxis(q, -1, 0)
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=-1)


def quat_wxyz_from_euler(rpy: np.ndarray) -> np.ndarray:
    """wxyz quaternions of roll, pitch, yaw (rad, z-y-x), the inverse of :func:`euler_from_quat_wxyz`."""
    a = np.asarray(rpy, dtype=float)
    if a.shape[-1] != 3:
        raise ValueError(f"expected (roll, pitch, yaw), got shape {a.shape}")
    cr, sr = np.cos(a[..., 0] / 2), np.sin(a[..., 0] / 2)
    cp, sp = np.cos(a[..., 1] / 2), np.sin(a[..., 1] / 2)
    cy, sy = np.cos(a[..., 2] / 2), np.sin(a[..., 2] / 2)
    return np.stack(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ],
        axis=-1,
    )
