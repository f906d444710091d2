"""SE(3) with 4x4 homogeneous matrices, twists ``xi = (v, omega)`` and products of exponentials.

Poses are ``(..., 4, 4)`` arrays ``b_from_a`` mapping a point in frame a to frame b. A revolute
joint with unit axis ``n`` through the point ``q`` has the twist ``xi = (-n x q, n)`` (paper
Eq. 18); its motion by the angle theta is ``exp(xi^ theta)`` (Eq. 19-21), which rotates points
about the line by the right-hand rule.
"""

from __future__ import annotations

import numpy as np

from . import so3
from ._checks import as_batch


def make(rotation, translation) -> np.ndarray:
    """Homogeneous matrix from a rotation (..., 3, 3) and translation (..., 3) -> (..., 4, 4)."""
    rotation = as_batch(rotation, (3, 3), "rotation")
    translation = as_batch(translation, (3,), "translation")
    shape = np.broadcast_shapes(rotation.shape[:-2], translation.shape[:-1])
    out = np.zeros(shape + (4, 4))
    out[..., :3, :3] = rotation
    out[..., :3, 3] = translation
    out[..., 3, 3] = 1.0
    return out


def inverse(g) -> np.ndarray:
    """Inverse of rigid motions g: (..., 4, 4) -> (..., 4, 4)."""
    g = as_batch(g, (4, 4), "g")
    rt = np.swapaxes(g[..., :3, :3], -1, -2)
    return make(rt, -np.einsum("...ij,...j->...i", rt, g[..., :3, 3]))


def apply(g, points) -> np.ndarray:
    """Apply rigid motions g (..., 4, 4) to points (..., 3) -> (..., 3), broadcasting."""
    g = as_batch(g, (4, 4), "g")
    points = as_batch(points, (3,), "points")
    return np.einsum("...ij,...j->...i", g[..., :3, :3], points) + g[..., :3, 3]


def hat(xi) -> np.ndarray:
    """The 4x4 matrix xi^ of a twist xi = (v, omega) (paper Eq. 20). xi: (..., 6) -> (..., 4, 4)."""
    xi = as_batch(xi, (6,), "xi")
    out = np.zeros(xi.shape[:-1] + (4, 4))
    out[..., :3, :3] = so3.skew(xi[..., 3:])
    out[..., :3, 3] = xi[..., :3]
    return out


def exp(xi) -> np.ndarray:
    """Exponential of twist coordinates xi = (v, omega): (..., 6) -> (..., 4, 4)."""
    xi = as_batch(xi, (6,), "xi")
    w = xi[..., 3:]
    return make(so3.exp(w), np.einsum("...ij,...j->...i", so3.left_jacobian(w), xi[..., :3]))


def log(g) -> np.ndarray:
    """Twist coordinates (v, omega) of rigid motions g: (..., 4, 4) -> (..., 6)."""
    g = as_batch(g, (4, 4), "g")
    w = so3.log(g[..., :3, :3])
    v = np.linalg.solve(so3.left_jacobian(w), g[..., :3, 3][..., None])[..., 0]
    return np.concatenate([v, w], axis=-1)


def revolute_twist(axis, point) -> np.ndarray:
    """Twist ``(-n x q, n)`` of the revolute joint with unit axis n through q (paper Eq. 18).

    axis, point: (..., 3) -> (..., 6)
    """
    axis = as_batch(axis, (3,), "axis")
    point = as_batch(point, (3,), "point")
    axis, point = np.broadcast_arrays(axis, point)
    return np.concatenate([-np.cross(axis, point), axis], axis=-1)


def revolute_exp(axis, point, angle) -> np.ndarray:
    """``exp(xi^ theta)`` for the revolute joint (n, q): rotation R about n, translation (I - R) q.

    axis, point: (..., 3); angle: (...) -> (..., 4, 4). Equal to ``exp(revolute_twist(n, q) * theta)``
    for unit ``n``.
    """
    axis = as_batch(axis, (3,), "axis")
    point = as_batch(point, (3,), "point")
    angle = np.asarray(angle, dtype=np.float64)
    r = so3.exp(axis * angle[..., None])
    return make(r, point - np.einsum("...ij,...j->...i", r, point))


def product_of_exponentials(base, axes, points, angles) -> np.ndarray:
    """``G = G_base exp(xi_1 theta_1) ... exp(xi_k theta_k)`` along one path (paper Eq. 23).

    base: (..., 4, 4); axes, points: (k, 3); angles: (..., k) -> (..., 4, 4)
    """
    g = as_batch(base, (4, 4), "base")
    axes = as_batch(axes, (3,), "axes")
    points = as_batch(points, (3,), "points")
    angles = np.asarray(angles, dtype=np.float64)
    if angles.shape[-1:] != axes.shape[:1] or axes.shape != points.shape:
        raise ValueError(f"angles {angles.shape} must end with the {len(axes)} joints of axes/points")
    for k in range(len(axes)):
        g = g @ revolute_exp(axes[k], points[k], angles[..., k])
    return g
