"""ENU/FLU <-> NED/FRD conversions: round trips and fixed physical cases."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from hil import frames

finite = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False)
vec3 = arrays(np.float64, (3,), elements=finite)
quat_raw = arrays(np.float64, (4,), elements=st.floats(-1, 1, allow_nan=False))

# Axis swap ENU->NED and FRD->FLU as matrices, written independently of the quaternions.
T = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
B = np.diag([1.0, -1.0, -1.0])


def _unit(q: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(q)
    return q / n


@given(vec3)
def test_position_round_trip(v):
    np.testing.assert_allclose(frames.ned_to_enu(frames.enu_to_ned(v)), v)


def test_position_fixed_cases():
    # 1 m east, 2 m north, 3 m up -> north 2, east 1, down -3.
    np.testing.assert_array_equal(frames.enu_to_ned([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0])
    batch = np.arange(12.0).reshape(4, 3)
    out = frames.enu_to_ned(batch)
    assert out.shape == (4, 3)
    np.testing.assert_array_equal(out[:, 2], -batch[:, 2])


@given(quat_raw)
@settings(max_examples=200)
def test_quaternion_round_trip_and_matrix(q):
    if np.linalg.norm(q) < 1e-3:
        return
    q = _unit(q)
    ned = frames.quat_enu_flu_to_ned_frd(q)
    back = frames.quat_ned_frd_to_enu_flu(ned)
    np.testing.assert_allclose(back, q, atol=1e-12)
    # The converted rotation is T R B, R from the project quaternion.
    r_ned = frames.quat_to_matrix(ned[[1, 2, 3, 0]])
    np.testing.assert_allclose(r_ned, T @ frames.quat_to_matrix(q) @ B, atol=1e-12)
    assert abs(np.linalg.norm(ned) - 1.0) < 1e-12


def test_quaternion_level_headings():
    # Level, nose along world x (East): PX4 sees yaw +90 deg (east of north).
    ned = frames.quat_enu_flu_to_ned_frd(np.array([0.0, 0.0, 0.0, 1.0]))
    yaw_ned = np.arctan2(2 * (ned[0] * ned[3] + ned[1] * ned[2]), 1 - 2 * (ned[2] ** 2 + ned[3] ** 2))
    assert np.isclose(yaw_ned, np.pi / 2)
    # Right wing down: a positive rotation about body x in FRD, and also in FLU (left wing up).
    roll = 0.3
    q_flu = np.array([np.sin(roll / 2), 0.0, 0.0, np.cos(roll / 2)])  # nose east
    r = frames.quat_to_matrix(frames.quat_enu_flu_to_ned_frd(q_flu)[[1, 2, 3, 0]])
    # The body y axis (right wing, FRD) points down in NED by sin(roll).
    assert np.isclose(r[2, 1], np.sin(roll))


@given(st.floats(-10, 10, allow_nan=False))
def test_yaw_round_trip(y):
    back = frames.yaw_ned_to_enu(frames.yaw_enu_to_ned(y))
    assert np.isclose(np.cos(back), np.cos(y)) and np.isclose(np.sin(back), np.sin(y))


def test_yaw_agrees_with_quaternion():
    yaws = np.linspace(-3.0, 3.0, 13)
    q = np.stack([np.zeros(13), np.zeros(13), np.sin(yaws / 2), np.cos(yaws / 2)], axis=1)
    np.testing.assert_allclose(frames.yaw_of_quat(q), yaws, atol=1e-12)
    ned = frames.quat_enu_flu_to_ned_frd(q)
    w, x, y, z = ned.T
    yaw_ned = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    d = np.angle(np.exp(1j * (yaw_ned - frames.yaw_enu_to_ned(yaws))))
    np.testing.assert_allclose(d, 0.0, atol=1e-12)


@given(vec3)
def test_body_rates_round_trip(w):
    np.testing.assert_allclose(frames.body_rates_frd_to_flu(frames.body_rates_flu_to_frd(w)), w)
    np.testing.assert_allclose(frames.body_rates_flu_to_frd(w), B @ w)


@given(quat_raw)
def test_euler_round_trip(q):
    if np.linalg.norm(q) < 1e-3:
        return
    q = _unit(q)
    rpy = frames.euler_from_quat_wxyz(q)
    if abs(abs(rpy[1]) - np.pi / 2) < 1e-3:  # gimbal lock: angles not unique
        return
    back = frames.quat_wxyz_from_euler(rpy)
    assert abs(abs(np.dot(back, q)) - 1.0) < 1e-9  # same rotation, up to sign


def test_bad_shapes_raise():
    import pytest

    with pytest.raises(ValueError):
        frames.enu_to_ned([1.0, 2.0])
    with pytest.raises(ValueError):
        frames.quat_enu_flu_to_ned_frd([1.0, 0.0, 0.0])
