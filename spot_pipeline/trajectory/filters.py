"""Cleaning a pose track: outlier frames rejected and bridged, and smoothing on SE(3)'s tangent space."""

from __future__ import annotations

import warnings

import numpy as np
from scipy.signal import savgol_coeffs
from scipy.spatial.transform import Rotation

from spot_pipeline.geometry import interpolate_trajectory


def _relative_rotvecs(R: np.ndarray, index: np.ndarray) -> np.ndarray:
    """log(R_iᵀ R_j) for every frame i and each j in its row of index (N, W): (N, W, 3)."""
    n, w = index.shape
    relative = np.swapaxes(R, -1, -2)[:, None] @ R[index]  # (N, W, 3, 3)
    return Rotation.from_matrix(relative.reshape(-1, 3, 3)).as_rotvec().reshape(n, w, 3)


def neighbour_deviation(X: np.ndarray, good: np.ndarray, half: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """How far each pose (N, 4, 4) lies from the median of the good poses within ±half frames:
    (metres (N,), radians (N,)). A spike stands out; steady motion, even fast, does not."""
    n = len(X)
    offsets = np.arange(-half, half + 1)
    index = np.clip(np.arange(n)[:, None] + offsets[None], 0, n - 1)  # (N, W)
    usable = good[index]  # (N, W)
    t = X[:, :3, 3]
    shift = np.where(usable[..., None], t[index] - t[:, None], np.nan)  # (N, W, 3)
    turn = np.where(usable[..., None], _relative_rotvecs(X[:, :3, :3], index), np.nan)
    with warnings.catch_warnings():
        # Rows without a good neighbour give NaN (read as 0): such frames are judged by their own flags.
        warnings.simplefilter("ignore", RuntimeWarning)
        metres = np.linalg.norm(np.nanmedian(shift, axis=1), axis=1)
        radians = np.linalg.norm(np.nanmedian(turn, axis=1), axis=1)
    return np.nan_to_num(metres), np.nan_to_num(radians)


def reject_outliers(
    X: np.ndarray,
    confidence: np.ndarray,
    trusted: np.ndarray,
    min_confidence: float,
    jump_m: float,
    jump_rad: float,
) -> np.ndarray:
    """(N,) bool: frames to keep — trusted by the tracker, confident, and not a jump away from their
    good neighbours (a physically impossible spike)."""
    good = trusted & (confidence >= min_confidence)
    if good.sum() < 3:
        return good
    metres, radians = neighbour_deviation(X, good)
    return good & (metres <= jump_m) & (radians <= jump_rad)


def bridge(X: np.ndarray, good: np.ndarray) -> np.ndarray:
    """Poses (N, 4, 4) with the frames that are not good replaced by SE(3) interpolation between the
    nearest good ones (held at the ends); unchanged when fewer than two frames are good."""
    kept = np.nonzero(good)[0]
    if len(kept) < 2:
        return X.copy()
    out = interpolate_trajectory(kept.astype(np.float64), X[kept], np.arange(len(X), dtype=np.float64))
    out[kept] = X[kept]
    return out


def _savgol_windows(n: int, window: int, order: int, deriv: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Per frame, the indices of its window (N, W) and the Savitzky–Golay weights on them (N, W); the
    first and last frames use one-sided windows (a fit, not padding)."""
    half = window // 2
    index = np.empty((n, window), np.int64)
    coeffs = np.empty((n, window))
    centre = savgol_coeffs(window, order, deriv=deriv, use="dot")
    for i in range(n):
        start = min(max(i - half, 0), n - window)
        index[i] = np.arange(start, start + window)
        if start == i - half:
            coeffs[i] = centre
        else:
            coeffs[i] = savgol_coeffs(window, order, deriv=deriv, pos=i - start, use="dot")
    return index, coeffs


def _usable_window(n: int, window: int, order: int) -> int | None:
    window = min(window, n if n % 2 else n - 1)
    return None if window < 3 or order >= window else window


def savgol_se3(X: np.ndarray, window: int = 9, order: int = 2) -> np.ndarray:
    """Savitzky–Golay smoothing of poses (N, 4, 4): translation directly, rotation on the tangent space
    at each frame (R_i · exp(Σ c_j log(R_iᵀ R_j)))."""
    window = _usable_window(len(X), window, order)
    if window is None:
        return X.copy()
    index, coeffs = _savgol_windows(len(X), window, order)
    out = X.copy()
    out[:, :3, 3] = np.einsum("nw,nwk->nk", coeffs, X[index, :3, 3])
    rotvec = np.einsum("nw,nwk->nk", coeffs, _relative_rotvecs(X[:, :3, :3], index))
    out[:, :3, :3] = X[:, :3, :3] @ Rotation.from_rotvec(rotvec).as_matrix()
    return out


def speeds(X: np.ndarray, fps: float, window: int = 9, order: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Linear (m/s) and angular (rad/s) speed (N,) of poses (N, 4, 4) sampled at fps, from the
    Savitzky–Golay derivative (the angular one on the tangent space at each frame)."""
    n = len(X)
    window = _usable_window(n, window, order)
    if window is None:
        step = np.linalg.norm(np.diff(X[:, :3, 3], axis=0), axis=1) * fps
        return np.r_[step, step[-1:]] if n > 1 else np.zeros(n), np.zeros(n)
    index, coeffs = _savgol_windows(n, window, order, deriv=1)
    linear = np.einsum("nw,nwk->nk", coeffs, X[index, :3, 3]) * fps
    angular = np.einsum("nw,nwk->nk", coeffs, _relative_rotvecs(X[:, :3, :3], index)) * fps
    return np.linalg.norm(linear, axis=1), np.linalg.norm(angular, axis=1)


def runs(mask: np.ndarray, start: int = 0) -> list[tuple[int, int]]:
    """The runs of True in a bool array (N,) from `start` on, as [begin, end) index pairs."""
    padded = np.concatenate([[False], np.asarray(mask[start:], bool), [False]])
    edges = np.flatnonzero(padded[1:] != padded[:-1]) + start
    return list(zip(edges[::2].tolist(), edges[1::2].tolist(), strict=True))


def settle_carried(
    X: np.ndarray, carried: np.ndarray, confidence: np.ndarray, seen_confidence: float
) -> np.ndarray:
    """Poses (N, 4, 4) with each run of carried frames (a hidden object following its hand) given the
    turn last seen with at least seen_confidence, through the frames in which it vanished: a hidden
    object's turn cannot be seen, and as it vanished it was judged on ever less of itself. (Where the
    hand let go, the tracker has already put the frames of the hand leaving back.)"""
    out = X.copy()
    for i, end in runs(carried):
        seen = np.nonzero((confidence[:i] >= seen_confidence) & ~carried[:i])[0]
        if len(seen):  # from then on, through the frames in which it vanished
            out[seen[-1] + 1 : end, :3, :3] = X[seen[-1], :3, :3]
    return out
