"""IoU, cosine distance and thresholded assignment."""

import numpy as np
import pytest

from gsdt_core.tracking.boxes import iou_matrix, xyah_to_xyxy, xyxy_to_xyah
from gsdt_core.tracking.matching import embedding_distance, iou_distance, linear_assignment


def test_iou_matrix_hand_values():
    a = np.array([[0, 0, 10, 10], [100, 100, 110, 120]], np.float32)
    b = np.array([[5, 0, 15, 10], [0, 0, 10, 10], [200, 200, 210, 210]], np.float32)
    iou = iou_matrix(a, b)
    np.testing.assert_allclose(iou, [[50 / 150, 1.0, 0.0], [0.0, 0.0, 0.0]])
    np.testing.assert_allclose(iou_distance(a, b), 1.0 - iou)
    assert iou_matrix(np.zeros((0, 4)), b).shape == (0, 3)


def test_box_format_round_trip():
    boxes = np.array([[10, 20, 60, 140], [0.5, 1.5, 3.0, 9.0]])
    xyah = xyxy_to_xyah(boxes)
    np.testing.assert_allclose(xyah[0], [35, 80, 50 / 120, 120])
    np.testing.assert_allclose(xyah_to_xyxy(xyah), boxes)


def test_embedding_distance_is_one_minus_cosine_clipped():
    t = np.array([[1.0, 0.0], [0.0, 1.0]], np.float32)
    d = np.array([[1.0, 0.0], [-1.0, 0.0], [0.6, 0.8]], np.float32)
    np.testing.assert_allclose(embedding_distance(t, d), [[0.0, 2.0, 0.4], [1.0, 1.0, 0.2]], atol=1e-6)


def test_assignment_leaves_pairs_above_threshold_unmatched():
    cost = np.array([[0.1, 0.9], [0.95, 0.8]])
    r = linear_assignment(cost, 0.7)
    np.testing.assert_array_equal(r.matches, [[0, 0]])
    np.testing.assert_array_equal(r.unmatched_rows, [1])
    np.testing.assert_array_equal(r.unmatched_cols, [1])


def test_assignment_prefers_cheap_pair_over_more_pairs_as_lapjv_cost_limit():
    # two matches cost 0.5 + 0.5 = 1.0; one match 0.1 plus a row and a column left (0.7) costs 0.8
    cost = np.array([[0.1, 0.5], [0.5, np.inf]])
    r = linear_assignment(cost, 0.7)
    np.testing.assert_array_equal(r.matches, [[0, 0]])
    np.testing.assert_array_equal(r.unmatched_rows, [1])
    np.testing.assert_array_equal(r.unmatched_cols, [1])
    # with a looser threshold leaving pairs costs more, so both are matched
    r = linear_assignment(cost, 1.0)
    np.testing.assert_array_equal(r.matches, [[0, 1], [1, 0]])


def test_assignment_rectangular_and_empty():
    r = linear_assignment(np.array([[0.3, 0.2, 0.9]]), 0.5)
    np.testing.assert_array_equal(r.matches, [[0, 1]])
    np.testing.assert_array_equal(r.unmatched_cols, [0, 2])
    r = linear_assignment(np.zeros((0, 3)), 0.5)
    assert r.matches.shape == (0, 2) and r.unmatched_rows.size == 0
    np.testing.assert_array_equal(r.unmatched_cols, [0, 1, 2])


def test_assignment_rejects_nan():
    with pytest.raises(ValueError, match="NaN"):
        linear_assignment(np.array([[np.nan]]), 0.5)
