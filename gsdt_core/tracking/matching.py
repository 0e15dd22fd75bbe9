"""Cost matrices and thresholded assignment for the three association stages (vectorised numpy)."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.optimize import linear_sum_assignment

from gsdt_core.tracking import kalman
from gsdt_core.tracking.boxes import iou_matrix


class Assignment(NamedTuple):
    """Result of :func:`linear_assignment` on an ``[N, M]`` cost matrix.

    matches: ``[K, 2] int64`` (row, column) pairs, rows ascending.
    unmatched_rows: ``[N - K] int64`` ascending. unmatched_cols: ``[M - K] int64`` ascending.
    """

    matches: np.ndarray
    unmatched_rows: np.ndarray
    unmatched_cols: np.ndarray


def linear_assignment(cost: np.ndarray, thresh: float) -> Assignment:
    """Minimum-cost matching in which a pair costing more than ``thresh`` is never chosen.

    Leaving a row and a column both unmatched costs ``thresh`` (each side ``thresh / 2``), the formulation
    of ``lap.lapjv(extend_cost=True, cost_limit=thresh)`` used by FairMOT/GSDT, so a cheaper real pair
    is always preferred and costs above the threshold are treated as unmatched. Solved exactly with
    ``scipy.optimize.linear_sum_assignment`` on the ``[N + M, N + M]`` extended matrix.

    Args:
        cost: ``[N, M]`` float costs; ``inf`` marks impossible pairs. NaN is an error.
        thresh: largest acceptable cost of a pair.
    """
    cost = np.asarray(cost, dtype=np.float64)
    if cost.ndim != 2:
        raise ValueError(f"linear_assignment: expected a 2-D cost matrix, got shape {list(cost.shape)}")
    if np.isnan(cost).any():
        raise ValueError("linear_assignment: cost matrix contains NaN; expected finite values or inf")
    n, m = cost.shape
    empty = np.zeros((0, 2), dtype=np.int64)
    if n == 0 or m == 0:
        return Assignment(empty, np.arange(n, dtype=np.int64), np.arange(m, dtype=np.int64))
    extended = np.full((n + m, n + m), thresh / 2.0)
    extended[n:, m:] = 0.0
    extended[:n, :m] = np.where(cost <= thresh, cost, np.inf)
    rows, cols = linear_sum_assignment(extended)
    real = (rows < n) & (cols < m)
    rows, cols = rows[real], cols[real]
    ok = cost[rows, cols] <= thresh
    rows, cols = rows[ok], cols[ok]
    matches = np.stack([rows, cols], axis=1).astype(np.int64) if rows.size else empty
    matched_rows = np.zeros(n, dtype=bool)
    matched_rows[rows] = True
    matched_cols = np.zeros(m, dtype=bool)
    matched_cols[cols] = True
    return Assignment(matches, np.flatnonzero(~matched_rows).astype(np.int64),
                      np.flatnonzero(~matched_cols).astype(np.int64))


def embedding_distance(track_embeddings: np.ndarray, det_embeddings: np.ndarray) -> np.ndarray:
    """Cosine distance ``max(0, 1 - <t, d>)`` between L2-normalised embeddings.

    Args:
        track_embeddings: ``[N, D]`` tracks' smoothed embeddings (unit norm).
        det_embeddings: ``[M, D]`` detections' embeddings (unit norm).

    Returns:
        ``[N, M] float64`` in [0, 2].
    """
    t = np.asarray(track_embeddings, dtype=np.float64)
    d = np.asarray(det_embeddings, dtype=np.float64)
    if t.ndim != 2 or d.ndim != 2 or (t.shape[0] and d.shape[0] and t.shape[1] != d.shape[1]):
        raise ValueError(f"embedding_distance: expected [N, D] and [M, D], got {list(t.shape)} and {list(d.shape)}")
    if t.shape[0] == 0 or d.shape[0] == 0:
        return np.zeros((t.shape[0], d.shape[0]))
    return np.maximum(0.0, 1.0 - t @ d.T)


def fuse_motion(cost: np.ndarray, mean: np.ndarray, cov: np.ndarray, measurements: np.ndarray,
                gating_threshold: float, appearance_weight: float) -> np.ndarray:
    """Fuse an appearance cost with Kalman motion (FairMOT ``fuse_motion``).

    ``fused = w * cost + (1 - w) * maha²``; pairs with ``maha² > gating_threshold`` get ``inf``.

    Args:
        cost: ``[N, M]`` appearance cost (e.g. :func:`embedding_distance`).
        mean: ``[N, 8]``, cov: ``[N, 8, 8]`` predicted Kalman states of the N tracks.
        measurements: ``[M, 4]`` detections as cx, cy, a, h.
        gating_threshold: squared Mahalanobis gate (chi-square 95 %, 4 dof: 9.4877).
        appearance_weight: ``w`` in [0, 1] (0.98).

    Returns:
        ``[N, M] float64`` (a new array).
    """
    cost = np.asarray(cost, dtype=np.float64)
    maha = kalman.gating_distance(mean, cov, measurements)
    if maha.shape != cost.shape:
        raise ValueError(f"fuse_motion: cost shape {list(cost.shape)} != gating shape {list(maha.shape)}")
    fused = appearance_weight * cost + (1.0 - appearance_weight) * maha
    fused[maha > gating_threshold] = np.inf
    return fused


def iou_distance(track_boxes: np.ndarray, det_boxes: np.ndarray) -> np.ndarray:
    """``1 - IoU``: ``[N, 4]`` and ``[M, 4]`` x1, y1, x2, y2 -> ``[N, M] float64`` in [0, 1]."""
    return 1.0 - iou_matrix(track_boxes, det_boxes)
