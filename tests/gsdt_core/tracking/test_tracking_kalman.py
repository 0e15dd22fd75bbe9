"""Kalman filter against hand-computed values (h = 100: position std 5, velocity std 0.625)."""

import numpy as np
import pytest

from gsdt_core.tracking import kalman
from gsdt_core.tracking.config import CHI2_95_4DOF
from gsdt_core.tracking.matching import fuse_motion

MEAS = np.array([[100.0, 200.0, 0.5, 100.0]])  # cx, cy, a, h


def test_initiate_zero_velocity_and_deep_sort_std():
    mean, cov = kalman.initiate(MEAS)
    assert mean.shape == (1, 8) and cov.shape == (1, 8, 8)
    np.testing.assert_array_equal(mean[0], [100, 200, 0.5, 100, 0, 0, 0, 0])
    # std: 2 * h / 20 = 10 (pos), 1e-2 (aspect), 10 * h / 160 = 6.25 (vel), 1e-5 (aspect vel)
    np.testing.assert_allclose(np.diag(cov[0]), [100, 100, 1e-4, 100, 39.0625, 39.0625, 1e-10, 39.0625])
    assert np.count_nonzero(cov[0] - np.diag(np.diag(cov[0]))) == 0


def test_predict_hand_computed():
    mean, cov = kalman.initiate(MEAS)
    mean[0, 4] = 3.0  # vx = 3 px / frame
    pm, pc = kalman.predict(mean, cov)
    np.testing.assert_allclose(pm[0], [103, 200, 0.5, 100, 3, 0, 0, 0])
    # P00 = P00 + P44 + (h/20)^2 = 100 + 39.0625 + 25; P04 = P44; P44 = 39.0625 + (h/160)^2
    assert pc[0, 0, 0] == pytest.approx(164.0625)
    assert pc[0, 0, 4] == pytest.approx(39.0625)
    assert pc[0, 4, 0] == pytest.approx(39.0625)
    assert pc[0, 4, 4] == pytest.approx(39.453125)
    assert pc[0, 2, 2] == pytest.approx(1e-4 + 1e-10 + 1e-4)


def test_update_hand_computed():
    mean, cov = kalman.initiate(MEAS)
    pm, pc = kalman.predict(mean, cov)
    z = np.array([[110.0, 200.0, 0.5, 100.0]])  # 10 px to the right
    um, uc = kalman.update(pm, pc, z)
    s = 164.0625 + 25.0  # innovation variance of cx (R = (h/20)^2)
    assert um[0, 0] == pytest.approx(100.0 + 10.0 * 164.0625 / s)
    assert um[0, 4] == pytest.approx(10.0 * 39.0625 / s)
    np.testing.assert_allclose(um[0, [1, 2, 3, 5, 6, 7]], [200, 0.5, 100, 0, 0, 0], atol=1e-12)
    assert uc[0, 0, 0] == pytest.approx(164.0625 - 164.0625**2 / s)
    assert uc[0, 4, 4] == pytest.approx(39.453125 - 39.0625**2 / s)


def test_vectorised_equals_one_by_one():
    meas = np.array([[100.0, 200.0, 0.5, 100.0], [300.0, 50.0, 0.4, 80.0], [10.0, 10.0, 1.0, 20.0]])
    mean, cov = kalman.initiate(meas)
    mean[:, 4:6] = [[1.0, -2.0], [0.5, 0.0], [3.0, 1.0]]
    pm, pc = kalman.predict(mean, cov)
    z = meas + np.array([[2.0, 1.0, 0.01, 1.0], [-3.0, 0.0, 0.0, -2.0], [1.0, 1.0, 0.0, 0.5]])
    um, uc = kalman.update(pm, pc, z)
    gd = kalman.gating_distance(pm, pc, z)
    assert gd.shape == (3, 3)
    for i in range(3):
        m1, c1 = kalman.predict(mean[i:i + 1], cov[i:i + 1])
        u1, v1 = kalman.update(m1, c1, z[i:i + 1])
        np.testing.assert_allclose(u1[0], um[i], rtol=1e-12)
        np.testing.assert_allclose(v1[0], uc[i], rtol=1e-12)
        np.testing.assert_allclose(kalman.gating_distance(m1, c1, z)[0], gd[i], rtol=1e-12)


def test_gating_distance_and_inf_beyond_chi2_gate():
    mean, cov = kalman.initiate(MEAS)
    # projected variance of cx: 100 + 25 = 125 -> maha^2 = dx^2 / 125; gate at dx = sqrt(9.4877 * 125) = 34.4
    dets = np.array([[130.0, 200.0, 0.5, 100.0], [140.0, 200.0, 0.5, 100.0]])
    gd = kalman.gating_distance(mean, cov, dets)
    np.testing.assert_allclose(gd[0], [900 / 125, 1600 / 125])
    fused = fuse_motion(np.array([[0.1, 0.1]]), mean, cov, dets, CHI2_95_4DOF, 0.98)
    assert fused[0, 0] == pytest.approx(0.98 * 0.1 + 0.02 * 900 / 125)
    assert np.isinf(fused[0, 1])


def test_shape_errors_name_expected_and_got():
    mean, cov = kalman.initiate(MEAS)
    with pytest.raises(ValueError, match=r"expected shape \[N, 4\].*got \[1, 3\]"):
        kalman.initiate(np.zeros((1, 3)))
    with pytest.raises(ValueError, match="one measurement per track"):
        kalman.update(mean, cov, np.zeros((2, 4)))
