"""Rigid relative motion of one link between two frames from its point tracks (OpenCV 5-point)."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..geometry import so3
from .epipolar import sampson
from .solve import levenberg_marquardt

MIN_POINTS = 5


@dataclass(frozen=True)
class TwoViewMotion:
    """Motion ``x_b ~ R x_a + t`` of a rigid set of points; ``t`` has unit length (scale unknown).

    ok: False when it could not be estimated; ``reason`` then says why and R, t are NaN.
    inliers: (n,) bool mask of the correspondences consistent with the motion.
    noise: estimated image noise, normalized units: RMS Sampson residual of the inliers
        corrected for the 5 degrees of freedom of the fit.
    """

    ok: bool
    rotation: np.ndarray
    translation: np.ndarray
    inliers: np.ndarray
    reason: str = ""
    noise: float = np.nan


def _failure(n: int, reason: str) -> TwoViewMotion:
    return TwoViewMotion(False, np.full((3, 3), np.nan), np.full(3, np.nan), np.zeros(n, bool), reason)


def relative_motion(xy_a, xy_b, threshold: float, seed: int = 0) -> TwoViewMotion:
    """Essential matrix (USAC MAGSAC, 5-point) and the pose that puts the points in front.

    xy_a, xy_b: (n, 2) undistorted normalized coordinates of the same points in two frames
    threshold: inlier distance in normalized units (pixels / focal length)
    """
    xy_a = np.ascontiguousarray(xy_a, dtype=np.float64).reshape(-1, 2)
    xy_b = np.ascontiguousarray(xy_b, dtype=np.float64).reshape(-1, 2)
    n = len(xy_a)
    if n < MIN_POINTS:
        return _failure(n, f"{n} correspondences; the 5-point method needs {MIN_POINTS}")
    cv2.setRNGSeed(seed)
    eye = np.eye(3)
    e, mask = cv2.findEssentialMat(xy_a, xy_b, eye, method=cv2.USAC_MAGSAC, prob=0.999, threshold=threshold)
    if e is None or e.shape[0] < 3:
        e, mask = cv2.findEssentialMat(xy_a, xy_b, eye, method=cv2.RANSAC, prob=0.999, threshold=threshold)
    if e is None or e.shape[0] < 3:
        return _failure(n, "no essential matrix fits the correspondences")
    best = None
    for k in range(e.shape[0] // 3):
        mask_k = None if mask is None else mask.copy()
        count, r, t, mask_k = cv2.recoverPose(e[3 * k:3 * k + 3], xy_a, xy_b, eye, mask=mask_k)
        if best is None or count > best[0]:
            best = (count, r, t.ravel(), mask_k)
    count, r, t, mask_k = best
    if count < MIN_POINTS:
        return _failure(n, f"only {count} correspondences are consistent with one motion")
    inliers = mask_k.ravel() > 0
    rays = [np.column_stack([xy[inliers], np.ones(count)]) for xy in (xy_a, xy_b)]
    r, t, residual = polish(r, t.ravel() / np.linalg.norm(t), *rays)
    noise = float(np.sqrt(residual @ residual / (count - MIN_POINTS))) if count > MIN_POINTS else np.nan
    return TwoViewMotion(True, r, t, inliers, noise=noise)


def polish(rotation, translation, rays_a, rays_b):
    """The motion minimizing the Sampson distances of the inliers, from the RANSAC estimate.

    MAGSAC returns the model of its best minimal sample; with a loose threshold every point is an
    inlier and that model can be degrees off (seen: 20-40 deg on exact data). Parameters: a left
    rotation increment and a step across the unit translation (the distance ignores |t|).
    returns: rotation (3, 3), unit translation (3,), Sampson residuals (n,)
    """
    across = np.linalg.svd(translation[None, :])[2][1:].T  # (3, 2)

    def fun(x):
        res, d_omega, d_trans = sampson(so3.exp(x[:3]) @ rotation, translation + across @ x[3:], rays_a, rays_b)
        return res, np.column_stack([d_omega @ so3.left_jacobian(x[:3]), d_trans @ across])

    fit = levenberg_marquardt(fun, np.zeros(5), max_nfev=100)
    t = translation + across @ fit.x[3:]
    return so3.exp(fit.x[:3]) @ rotation, t / np.linalg.norm(t), fit.fun
