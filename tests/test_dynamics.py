"""Double integrator and condensed prediction (guidance.dynamics)."""

import numpy as np
import pytest

from guidance.dynamics import Prediction, simulate, zoh_matrices


def test_zoh_step_is_exact_constant_acceleration():
    # ALGORITHMS.md section 2: B = [dt^2/2 I; dt I] (the paper's eq. (20) swaps the blocks).
    dt = 0.37
    a, b = zoh_matrices(dt)
    x0 = np.array([1.0, -2.0, 0.5, 0.3, 0.1, -0.4])
    u = np.array([0.7, -1.1, 2.0])
    x1 = a @ x0 + b @ u
    np.testing.assert_allclose(x1[:3], x0[:3] + dt * x0[3:] + 0.5 * dt**2 * u, atol=1e-15)
    np.testing.assert_allclose(x1[3:], x0[3:] + dt * u, atol=1e-15)


def test_zoh_rejects_bad_step():
    with pytest.raises(ValueError):
        zoh_matrices(0.0)


def test_condensed_prediction_matches_recursion_on_uneven_grid():
    rng = np.random.default_rng(3)
    dts = np.array([0.2] * 6 + [0.5, 0.45, 0.45])
    pred = Prediction.build(dts, subsamples=3)
    x0 = rng.normal(size=6)
    u = rng.normal(size=(dts.size, 3))
    ref = simulate(x0, u, dts)
    p, v = pred.knots(x0, u)
    np.testing.assert_allclose(p, ref[:, :3], atol=1e-12)
    np.testing.assert_allclose(v, ref[:, 3:], atol=1e-12)
    np.testing.assert_allclose(pred.times[-1], dts.sum())
    # Points inside the steps follow constant acceleration from the knot.
    sub = pred.subsample_positions(x0, u)
    assert sub.shape == (dts.size, 4, 3)
    k, q = 7, 2
    tau = pred.taus[k, q]
    np.testing.assert_allclose(sub[k, q], p[k] + tau * v[k] + 0.5 * tau**2 * u[k], atol=1e-12)
    np.testing.assert_allclose(sub[:, -1], p[1:], atol=1e-12)


def test_prediction_rejects_bad_grid():
    with pytest.raises(ValueError):
        Prediction.build(np.array([0.2, -0.1]))
    with pytest.raises(ValueError):
        Prediction.build(np.array([0.2]), subsamples=0)
