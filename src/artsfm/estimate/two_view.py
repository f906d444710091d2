"""Rigid relative motion of one link between two frames from its point tracks (OpenCV 5-point)."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..geometry import so3
from .epipolar import sampson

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
    return relative_motions([(xy_a, xy_b, seed)], threshold)[0]


def relative_motions(pairs, threshold: float) -> list[TwoViewMotion]:
    """:func:`relative_motion` of every (xy_a (n, 2), xy_b (n, 2), seed) in ``pairs``, the
    polish of all of them solved as one batch."""
    motions, found = [], []
    for xy_a, xy_b, seed in pairs:
        motion = _essential_motion(xy_a, xy_b, threshold, seed)
        motions.append(motion)
        if motion.ok:
            found.append(len(motions) - 1)
    if not found:
        return motions
    rays_a, rays_b, group = [], [], []
    for g, k in enumerate(found):
        xy_a, xy_b, _ = pairs[k]
        inliers = motions[k].inliers
        for rays, xy in ((rays_a, xy_a), (rays_b, xy_b)):
            xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)[inliers]
            rays.append(np.column_stack([xy, np.ones(len(xy))]))
        group.append(np.full(int(inliers.sum()), g))
    rot, trans, residual = polish_many(np.stack([motions[k].rotation for k in found]),
                                       np.stack([motions[k].translation for k in found]),
                                       np.concatenate(rays_a), np.concatenate(rays_b), np.concatenate(group))
    group = np.concatenate(group)
    for g, k in enumerate(found):
        r = residual[group == g]
        count = len(r)
        noise = float(np.sqrt(r @ r / (count - MIN_POINTS))) if count > MIN_POINTS else np.nan
        motions[k] = TwoViewMotion(True, rot[g], trans[g], motions[k].inliers, noise=noise)
    return motions


def _essential_motion(xy_a, xy_b, threshold: float, seed: int) -> TwoViewMotion:
    """The unpolished motion of :func:`relative_motion` (its inliers the pose's)."""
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
    return TwoViewMotion(True, r, t / np.linalg.norm(t), mask_k.ravel() > 0)


def polish(rotation, translation, rays_a, rays_b):
    """The motion minimizing the Sampson distances of the inliers, from the RANSAC estimate.

    MAGSAC returns the model of its best minimal sample; with a loose threshold every point is an
    inlier and that model can be degrees off (seen: 20-40 deg on exact data). Parameters: a left
    rotation increment and a step across the unit translation (the distance ignores |t|).
    returns: rotation (3, 3), unit translation (3,), Sampson residuals (n,)
    """
    rot, trans, residual = polish_many(np.asarray(rotation, np.float64)[None], np.asarray(translation, np.float64)[None],
                                       rays_a, rays_b, np.zeros(len(rays_a), np.int64))
    return rot[0], trans[0], residual


def polish_many(rotations, translations, rays_a, rays_b, group, max_iterations: int = 100,
                tolerance: float = 1e-10):
    """:func:`polish` of G motions at once, each its own Levenberg-Marquardt (5 parameters,
    Marquardt's scaling by the diagonal) with its own damping and stop.

    rotations (G, 3, 3), translations (G, 3); rays_a, rays_b (m, 3) the inliers of all motions,
    those of each motion contiguous and ``group`` (m,) its index (every motion has some).
    A motion stops when a step lowers its squared residuals by less than ``tolerance`` of
    them, or no step lowers them.
    returns: rotations (G, 3, 3), unit translations (G, 3), Sampson residuals (m,)
    """
    n = len(rotations)
    rotations = np.array(rotations, dtype=np.float64)
    translations = translations / np.linalg.norm(translations, axis=1, keepdims=True)

    def tangent(trans):  # (k, 3, 2) orthonormal across the unit translations
        return np.swapaxes(np.linalg.svd(trans[:, None, :])[2][:, 1:], 1, 2)

    def evaluate(rot, trans, rows):
        """Residuals (m',) and derivatives (m', 3), (m', 3) by a left rotation increment and the
        translation, of the ``rows`` (m,) bool under the motions (G, 3, 3), (G, 3); and the
        squared residuals of each motion they cover."""
        g = group[rows]
        res, d_omega, d_trans = sampson(rot[g], trans[g], rays_a[rows], rays_b[rows])
        starts = np.concatenate([[0], np.nonzero(np.diff(g))[0] + 1])
        return res, d_omega, d_trans, np.add.reduceat(res ** 2, starts)

    # every step is taken from the current motion (a rotation increment on its left, a step in
    # the plane across its translation), which then moves: a tangent plane kept at the start
    # would flatten as the translation turns, and slow the steps (seen: hundreds of steps from
    # starts 20-40 deg off on exact data)
    across = tangent(translations)
    res, d_omega, d_trans, cost = evaluate(rotations, translations, np.ones(len(group), bool))
    damping, nu = np.full(n, 1e-3), np.full(n, 2.0)
    active = np.ones(n, bool)
    for _ in range(max_iterations):
        if not active.any():
            break
        # only the motions still moving are evaluated: most stop within a few steps
        rows = active[group]
        a = np.nonzero(active)[0]
        j = np.concatenate([d_omega[rows], np.einsum("mi,mij->mj", d_trans[rows], across[group[rows]])], axis=1)
        r = res[rows]
        starts = np.concatenate([[0], np.nonzero(np.diff(group[rows]))[0] + 1])
        jtj = np.add.reduceat(j[:, :, None] * j[:, None, :], starts)  # (A, 5, 5)
        grad = np.add.reduceat(j * r[:, None], starts)
        diag = np.einsum("gii->gi", jtj)
        floor = 1e-12 * diag.max(axis=1, keepdims=True) + 1e-300
        lhs = jtj + (damping[a, None] * np.maximum(diag, floor))[:, :, None] * np.eye(5)
        step = -np.linalg.solve(lhs, grad[..., None])[..., 0]  # (A, 5)
        t_rot, t_trans = rotations.copy(), translations.copy()
        t_rot[a] = so3.exp(step[:, :3]) @ rotations[a]
        moved_t = translations[a] + np.einsum("gij,gj->gi", across[a], step[:, 3:])
        t_trans[a] = moved_t / np.linalg.norm(moved_t, axis=1, keepdims=True)
        t_res, t_omega, t_d_trans, t_cost = evaluate(t_rot, t_trans, rows)
        better = t_cost < cost[a]
        done = better & (cost[a] - t_cost <= tolerance * cost[a])
        # the decrease the linear model predicts, -g.d + damping d.D d, for the gain ratio
        predicted = -np.sum(grad * step, axis=1) + damping[a] * np.sum(np.maximum(diag, floor) * step ** 2, axis=1)
        gain = np.where(predicted > 0, (cost[a] - t_cost) / np.where(predicted > 0, predicted, 1.0), 0.0)
        keep = np.repeat(better, np.diff(np.append(starts, len(r))))  # per row of the active motions
        moved = np.nonzero(rows)[0][keep]
        res[moved], d_omega[moved], d_trans[moved] = t_res[keep], t_omega[keep], t_d_trans[keep]
        b = a[better]
        rotations[b], translations[b] = t_rot[b], t_trans[b]
        across[b] = tangent(translations[b])
        cost[b] = t_cost[better]
        # Nielsen's update, as in :func:`.bundle_solver.levenberg_marquardt`
        damping[a] = np.where(better, np.maximum(damping[a] * np.maximum(1.0 / 3.0, 1.0 - (2.0 * gain - 1.0) ** 3), 1e-12),
                              damping[a] * nu[a])
        nu[a] = np.where(better, 2.0, 2.0 * nu[a])
        active[a] = ~done & (damping[a] < 1e16)
    return rotations, translations, res
