"""Kalman filter against hand-computed values (h = 100: position std 5, velocity std 0.625)."""

from pathlib import Path

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter

from gsdt_core.io.mot import read_mot_ground_truth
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


# ---------------------------------------------------------------------------------------------------------------
# filterpy's KalmanFilter as the reference, step for step, over real tracks of TUD-Stadtmitte's ground truth.

TUD_GT = Path(__file__).resolve().parents[2] / "data" / "TUD-Stadtmitte" / "gt" / "gt.txt"
WP, WV = 1.0 / 20.0, 1.0 / 160.0  # deep_sort's std weights (position, velocity), relative to the box height


def _tud_tracks(min_length: int) -> tuple[list[int], np.ndarray]:
    """Ids and measurements ``[T, N, 4]`` (cx, cy, a, h) of the first ``min_length`` boxes of every TUD
    ground-truth track at least that long (boxes ``left, top, width, height`` in the file)."""
    gt = read_mot_ground_truth(TUD_GT)
    ids = [int(i) for i in np.unique(gt.ids) if np.count_nonzero(gt.ids == i) >= min_length]
    per_track = []
    for track_id in ids:
        rows = np.flatnonzero(gt.ids == track_id)
        rows = rows[np.argsort(gt.frames[rows], kind="stable")][:min_length]
        left, top, width, height = gt.boxes[rows].T
        per_track.append(np.stack([left + width / 2, top + height / 2, width / height, height], axis=1))
    return ids, np.stack(per_track, axis=1)


def _reference_filter(z0: np.ndarray) -> KalmanFilter:
    """A filterpy filter started as deep_sort starts a track from measurement ``z0`` (cx, cy, a, h)."""
    kf = KalmanFilter(dim_x=8, dim_z=4)
    kf.F = np.eye(8)
    kf.F[:4, 4:] = np.eye(4)  # constant velocity, dt = 1 frame
    kf.H = np.eye(4, 8)
    kf.x = np.concatenate([z0, np.zeros(4)]).reshape(8, 1)
    h = z0[3]
    kf.P = np.diag(np.square([2 * WP * h, 2 * WP * h, 1e-2, 2 * WP * h, 10 * WV * h, 10 * WV * h, 1e-5, 10 * WV * h]))
    return kf


def _q(height: float) -> np.ndarray:
    """Process noise for one step, from the height of the state before the step (deep_sort)."""
    return np.diag(np.square([WP * height, WP * height, 1e-2, WP * height, WV * height, WV * height, 1e-5,
                              WV * height]))


def _r(height: float) -> np.ndarray:
    """Measurement noise, from the height of the predicted state (deep_sort's project)."""
    return np.diag(np.square([WP * height, WP * height, 1e-1, WP * height]))


def test_batched_filter_matches_filterpy_step_for_step_on_real_tracks() -> None:
    ids, z = _tud_tracks(min_length=60)
    steps, n = z.shape[:2]
    assert n >= 5, f"expected at least 5 TUD tracks of 60 boxes, got {ids}"
    mean, cov = kalman.initiate(z[0])
    refs = [_reference_filter(z[0, i]) for i in range(n)]
    for i, kf in enumerate(refs):
        np.testing.assert_allclose(mean[i], kf.x[:, 0], rtol=1e-12)
        np.testing.assert_allclose(cov[i], kf.P, rtol=1e-12)
    for t in range(1, steps):
        heights = mean[:, 3].copy()
        mean, cov = kalman.predict(mean, cov)
        for i, kf in enumerate(refs):
            kf.predict(Q=_q(heights[i]))
            np.testing.assert_allclose(mean[i], kf.x[:, 0], rtol=1e-10, atol=1e-9, err_msg=f"predict t={t} id={ids[i]}")
            np.testing.assert_allclose(cov[i], kf.P, rtol=1e-10, atol=1e-9, err_msg=f"predict t={t} id={ids[i]}")
        # some steps update only every other track (the rest coast on prediction, as missed tracks do)
        rows = np.arange(n) if t % 7 != 3 else np.arange(0, n, 2)
        gate = kalman.gating_distance(mean[rows], cov[rows], z[t, rows])
        _, s = kalman.project(mean[rows], cov[rows])
        new_mean, new_cov = kalman.update(mean[rows], cov[rows], z[t, rows])
        for j, i in enumerate(rows):
            kf = refs[i]
            kf.update(z[t, i].reshape(4, 1), R=_r(kf.x[3, 0]))
            what = f"update t={t} id={ids[i]}"
            np.testing.assert_allclose(s[j], kf.S, rtol=1e-10, atol=1e-9, err_msg=what)
            # filterpy's own mahalanobis property calls float() on a 1x1 array, which numpy 2 refuses
            assert gate[j, j] == pytest.approx((kf.y.T @ kf.SI @ kf.y).item(), rel=1e-8), what
            np.testing.assert_allclose(new_mean[j], kf.x[:, 0], rtol=1e-9, atol=1e-8, err_msg=what)
            np.testing.assert_allclose(new_cov[j], kf.P, rtol=1e-7, atol=1e-8, err_msg=what)
        mean[rows], cov[rows] = new_mean, new_cov
    # the comparison covered real motion (people walking tens of pixels), not a filter at rest
    travelled = np.abs(z[-1, :, 0] - z[0, :, 0])
    assert np.count_nonzero(travelled > 20) >= n // 2, travelled
    assert np.count_nonzero(np.abs(mean[:, 4]) > 0.3) >= n // 2, mean[:, 4]


def test_warp_moves_centres_turns_velocities_and_scales_heights():
    mean, cov = kalman.initiate(MEAS)
    mean[0, 4:6] = [3.0, 0.0]  # moving right 3 px a frame
    # a quarter turn about the origin, zoom x2, then a shift of (10, 20)
    affine = np.array([[0.0, -2.0, 10.0], [2.0, 0.0, 20.0]])
    wm, wc = kalman.warp(mean, cov, affine)
    np.testing.assert_allclose(wm[0], [-2 * 200 + 10, 2 * 100 + 20, 0.5, 200, 0, 6, 0, 0], atol=1e-12)
    np.testing.assert_allclose(wc[0], wc[0].T)
    assert np.all(np.linalg.eigvalsh(wc[0]) > 0)
    np.testing.assert_allclose(np.diag(wc[0])[[0, 1, 3]], 4 * np.diag(cov[0])[[1, 0, 3]])  # x2 in std
    same_mean, same_cov = kalman.warp(mean, cov, np.array([[1.0, 0, 0], [0, 1.0, 0]]))
    np.testing.assert_array_equal(same_mean, mean)
    np.testing.assert_array_equal(same_cov, cov)


@pytest.mark.parametrize("affine", [np.eye(3), np.full((2, 3), np.nan), np.zeros(6)])
def test_warp_refuses_what_is_not_a_finite_2x3_matrix(affine):
    mean, cov = kalman.initiate(MEAS)
    with pytest.raises(ValueError, match=r"expected a finite \[2, 3\] affine matrix"):
        kalman.warp(mean, cov, affine)


def test_warp_boxes_maps_centres_and_scales_sizes():
    from gsdt_core.tracking.boxes import warp_boxes

    boxes = np.array([[10, 20, 30, 60], [0, 0, 4, 8]], dtype=np.float32)
    out = warp_boxes(boxes, np.array([[1.0, 0.0, -5.0], [0.0, 1.0, 7.0]]))
    assert out.dtype == np.float32
    np.testing.assert_allclose(out, boxes + np.array([-5, 7, -5, 7], dtype=np.float32))
    zoomed = warp_boxes(boxes[:1], np.array([[2.0, 0.0, 0.0], [0.0, 2.0, 0.0]]))
    np.testing.assert_allclose(zoomed, [[20, 40, 60, 120]])  # centre (20, 40) -> (40, 80), 20 x 40 -> 40 x 80
