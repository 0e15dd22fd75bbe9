"""Constant-velocity Kalman filter on (cx, cy, a, h), as deep_sort; stateless and vectorised over tracks.

State: ``[N, 8] float64`` = ``cx, cy, a, h, vcx, vcy, va, vh`` (centre in original image pixels, aspect
``a = w / h``, height ``h`` in pixels, velocities per frame). Covariance: ``[N, 8, 8] float64``.
Measurement: ``[N, 4]`` = ``cx, cy, a, h``. Noise standard deviations are relative to the height
(position weight 1/20, velocity weight 1/160), except the aspect ratio's fixed ones.
"""

from __future__ import annotations

import numpy as np

from gsdt_core.affine import similarity_parts

STD_WEIGHT_POSITION = 1.0 / 20.0
STD_WEIGHT_VELOCITY = 1.0 / 160.0
NDIM = 4

# x_{t+1} = F x_t with dt = 1 frame; the measurement is the first four state entries (H = [I 0]).
_MOTION = np.eye(2 * NDIM)
_MOTION[np.arange(NDIM), NDIM + np.arange(NDIM)] = 1.0


def _as_means(mean: np.ndarray, cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    mean = np.asarray(mean, dtype=np.float64)
    cov = np.asarray(cov, dtype=np.float64)
    if mean.ndim != 2 or mean.shape[1] != 2 * NDIM:
        raise ValueError(f"Kalman mean: expected shape [N, 8], got {list(mean.shape)}")
    if cov.shape != (mean.shape[0], 2 * NDIM, 2 * NDIM):
        raise ValueError(f"Kalman covariance: expected shape [{mean.shape[0]}, 8, 8], got {list(cov.shape)}")
    return mean, cov


def _as_measurements(measurements: np.ndarray, name: str) -> np.ndarray:
    m = np.asarray(measurements, dtype=np.float64)
    if m.ndim != 2 or m.shape[1] != NDIM:
        raise ValueError(f"{name}: expected shape [N, 4] (cx, cy, a, h), got {list(m.shape)}")
    return m


def _diag(std: np.ndarray, n: int) -> np.ndarray:
    """``[N, n]`` standard deviations -> ``[N, n, n]`` diagonal covariances."""
    out = np.zeros((std.shape[0], n, n))
    idx = np.arange(n)
    out[:, idx, idx] = std * std
    return out


def initiate(measurements: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Start tracks from unassociated measurements.

    Args:
        measurements: ``[N, 4]`` cx, cy, a, h.

    Returns:
        mean ``[N, 8]`` (zero velocity) and covariance ``[N, 8, 8]`` (diagonal).
    """
    m = _as_measurements(measurements, "initiate measurements")
    n = m.shape[0]
    h = m[:, 3]
    wp, wv = STD_WEIGHT_POSITION, STD_WEIGHT_VELOCITY
    std = np.stack([2 * wp * h, 2 * wp * h, np.full(n, 1e-2), 2 * wp * h,
                    10 * wv * h, 10 * wv * h, np.full(n, 1e-5), 10 * wv * h], axis=1)
    mean = np.concatenate([m, np.zeros_like(m)], axis=1)
    return mean, _diag(std, 2 * NDIM)


def predict(mean: np.ndarray, cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One constant-velocity step: ``x = F x``, ``P = F P F^T + Q`` (``Q`` from the current height).

    Args:
        mean: ``[N, 8]``. cov: ``[N, 8, 8]``.

    Returns:
        predicted mean ``[N, 8]`` and covariance ``[N, 8, 8]`` (new arrays).
    """
    mean, cov = _as_means(mean, cov)
    n = mean.shape[0]
    h = mean[:, 3]
    wp, wv = STD_WEIGHT_POSITION, STD_WEIGHT_VELOCITY
    std = np.stack([wp * h, wp * h, np.full(n, 1e-2), wp * h,
                    wv * h, wv * h, np.full(n, 1e-5), wv * h], axis=1)
    new_mean = mean @ _MOTION.T
    new_cov = _MOTION @ cov @ _MOTION.T + _diag(std, 2 * NDIM)
    return new_mean, new_cov


def project(mean: np.ndarray, cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """State distribution -> measurement space: mean ``[N, 4]``, innovation covariance ``[N, 4, 4]``."""
    mean, cov = _as_means(mean, cov)
    n = mean.shape[0]
    h = mean[:, 3]
    wp = STD_WEIGHT_POSITION
    std = np.stack([wp * h, wp * h, np.full(n, 1e-1), wp * h], axis=1)
    return mean[:, :NDIM].copy(), cov[:, :NDIM, :NDIM] + _diag(std, NDIM)


def update(mean: np.ndarray, cov: np.ndarray, measurement: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Kalman correction of each track with its own measurement.

    Args:
        mean: ``[N, 8]``. cov: ``[N, 8, 8]``. measurement: ``[N, 4]`` cx, cy, a, h (row i for track i).

    Returns:
        corrected mean ``[N, 8]`` and covariance ``[N, 8, 8]`` (new arrays).
    """
    mean, cov = _as_means(mean, cov)
    z = _as_measurements(measurement, "update measurement")
    if z.shape[0] != mean.shape[0]:
        raise ValueError(f"update: expected one measurement per track ({mean.shape[0]}), got {z.shape[0]}")
    if mean.shape[0] == 0:
        return mean.copy(), cov.copy()
    proj_mean, s = project(mean, cov)
    ph_t = cov[:, :, :NDIM]  # P H^T, [N, 8, 4]
    # K = P H^T S^-1  <=>  S K^T = (P H^T)^T  (S symmetric)
    gain = np.linalg.solve(s, np.swapaxes(ph_t, 1, 2))  # K^T, [N, 4, 8]
    gain = np.swapaxes(gain, 1, 2)  # K, [N, 8, 4]
    innovation = z - proj_mean
    new_mean = mean + np.einsum("nij,nj->ni", gain, innovation)
    new_cov = cov - gain @ s @ np.swapaxes(gain, 1, 2)
    return new_mean, new_cov


def gating_distance(mean: np.ndarray, cov: np.ndarray, measurements: np.ndarray) -> np.ndarray:
    """Squared Mahalanobis distance between every track's projected state and every measurement.

    Args:
        mean: ``[N, 8]``. cov: ``[N, 8, 8]``. measurements: ``[M, 4]`` cx, cy, a, h.

    Returns:
        ``[N, M] float64``; compare with a chi-square quantile for 4 dof (95 %: 9.4877).
    """
    mean, cov = _as_means(mean, cov)
    z = _as_measurements(measurements, "gating measurements")
    n, m = mean.shape[0], z.shape[0]
    if n == 0 or m == 0:
        return np.zeros((n, m))
    proj_mean, s = project(mean, cov)
    chol = np.linalg.cholesky(s)  # [N, 4, 4] lower
    diff = z[None, :, :] - proj_mean[:, None, :]  # [N, M, 4]
    w = np.linalg.solve(chol, np.swapaxes(diff, 1, 2))  # L^-1 d, [N, 4, M]
    return np.sum(w * w, axis=1)


def warp(mean: np.ndarray, cov: np.ndarray, affine: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The states seen through a camera that moved: ``affine [2, 3]`` maps the previous frame's pixels to this
    frame's (``gsdt_core.camera_motion``). Centres move with it and velocities turn with it (BoT-SORT's
    camera-motion compensation), heights and their velocities scale, the aspect ratio stays.

    Args:
        mean: ``[N, 8]``. cov: ``[N, 8, 8]``. affine: ``[2, 3]`` a similarity (rotation, scale, translation).

    Returns:
        mean ``[N, 8]`` and covariance ``[N, 8, 8]`` (new arrays).
    """
    mean, cov = _as_means(mean, cov)
    rotation, shift, scale = similarity_parts(affine)
    m = np.eye(2 * NDIM)
    m[0:2, 0:2] = rotation
    m[4:6, 4:6] = rotation
    m[3, 3] = m[7, 7] = scale
    new_mean = mean @ m.T
    new_mean[:, 0:2] += shift
    return new_mean, m @ cov @ m.T
