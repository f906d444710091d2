"""The residuals of the paper's two least-squares systems and their analytic Jacobians.

Rotations are parameterized as ``R = exp(delta) R_init`` so the parameters stay small and away
from the singularity of the rotation vector at pi; ``d(R x)/d(delta) = -[R x]x J_l(delta)``.
All point arrays are homogeneous normalized rays (x/z, y/z, 1).
"""

from __future__ import annotations

import numpy as np

from ..geometry import se3, so3
from ..model import KinematicTree, forward_kinematics
from .epipolar import sampson


# --- Eq. 14: joint structure of two links over two frames -----------------------------------

def eq14_unpack(x, rot_parent_init, rot_child_init):
    """params (12,) = (delta_parent, delta_child, j, j') -> R_parent, R_child, j, j'."""
    return (so3.exp(x[0:3]) @ rot_parent_init, so3.exp(x[3:6]) @ rot_child_init, x[6:9], x[9:12])


def _epipolar_joint(rot, delta, j, j2, rays_a, rays_b):
    """Residual of ``P'^T ([j']x R - R [j]x) P = 0`` (Eq. 5 and 8) and its Jacobian (m, 3+3+3).

    ``[j']x R - R [j]x = [T]x R`` with the link's translation ``T = j' - R j``; the residual is
    Sampson-weighted (:func:`sampson`).
    """
    lj = so3.left_jacobian(delta)
    rj = rot @ j
    r, d_omega, d_trans = sampson(rot, j2 - rj, rays_a, rays_b)
    # dT = dj' - R dj + [R j]x J d(delta); omega = J d(delta)
    d_delta = (d_omega + d_trans @ so3.skew(rj)) @ lj
    return r, d_delta, -d_trans @ rot, d_trans


def _degeneracy(rot, delta, j, j2, sigma):
    """``1 - t^2 / (sigma^2 + t^2)`` with ``t = |j' x R j|`` (Eq. 12-13) and its Jacobian."""
    rj = rot @ j
    u = np.cross(j2, rj)
    t2 = u @ u
    f = sigma**2 / (sigma**2 + t2)
    df_du = -2.0 * sigma**2 / (sigma**2 + t2) ** 2 * u
    d_delta = df_du @ (so3.skew(j2) @ (-so3.skew(rj) @ so3.left_jacobian(delta)))
    d_j = df_du @ (so3.skew(j2) @ rot)
    d_j2 = -df_du @ so3.skew(rj)
    return f, d_delta, d_j, d_j2


def eq14(x, rays, rot_init, z0, c, sigma):
    """Residuals of the system of Eq. 14 and their Jacobian.

    x: (12,) parameters (see :func:`eq14_unpack`)
    rays: ((Pa, Pa'), (Ca, Ca')) rays (m, 3) of the parent's and the child's tracks in the
        reference and the second frame
    rot_init: (R_parent_init, R_child_init)
    z0, c: gauge of Eq. 9 and Eq. 10 (the fourth line of Eq. 14 is read as j_x^2 + j_y^2 - c)
    sigma: width of the degeneracy term of Eq. 13
    returns: residuals (2m + 4,), Jacobian (2m + 4, 12)
    """
    rots = (so3.exp(x[0:3]) @ rot_init[0], so3.exp(x[3:6]) @ rot_init[1])
    deltas = (x[0:3], x[3:6])
    j, j2 = x[6:9], x[9:12]
    res, jac = [], []
    for link in (0, 1):
        r, d_delta, d_j, d_j2 = _epipolar_joint(rots[link], deltas[link], j, j2, *rays[link])
        block = np.zeros((len(r), 12))
        block[:, 3 * link:3 * link + 3] = d_delta
        block[:, 6:9], block[:, 9:12] = d_j, d_j2
        res.append(r)
        jac.append(block)
    gauge = np.zeros((2, 12))
    gauge[0, 8] = 1.0
    gauge[1, 6:8] = 2.0 * j[:2]
    res.append(np.array([j[2] - z0, j[0] ** 2 + j[1] ** 2 - c]))
    jac.append(gauge)
    for link in (0, 1):
        f, d_delta, d_j, d_j2 = _degeneracy(rots[link], deltas[link], j, j2, sigma)
        row = np.zeros((1, 12))
        row[0, 3 * link:3 * link + 3] = d_delta
        row[0, 6:9], row[0, 9:12] = d_j, d_j2
        res.append(np.array([f]))
        jac.append(row)
    return np.concatenate(res), np.concatenate(jac)


# --- Eq. 26: 6 + N motion parameters of one frame -------------------------------------------

def motion_unpack(x, tree: KinematicTree, rot_base_init):
    """params (6 + N,) = (delta_base, T_base, theta_1..theta_N) -> cam_from_ref_base, angles (L,)."""
    base = se3.make(so3.exp(x[0:3]) @ rot_base_init, x[3:6])
    angles = np.concatenate([[0.0], x[6:]])
    return base, angles


def eq26(x, tree, axes, points, rot_base_init, rays_ref, rays_cur, link, moves):
    """Epipolar residuals of every link in one frame (Eq. 25-26) and their Jacobian.

    ``E_i = [T_i]x R_i`` from the product of exponentials, Sampson-weighted (:func:`sampson`):
    unweighted, the residuals all vanish at the trivial motion T_base = 0, theta = 0.

    x: (6 + N,) parameters (see :func:`motion_unpack`)
    axes, points: (L, 3) joint axes and points in reference coordinates
    rays_ref, rays_cur: (m, 3) rays of the observations in the reference and this frame
    link: (m,) link index of each observation; moves: (L, L) from :meth:`KinematicTree.moved_by`
    returns: residuals (m,), Jacobian (m, 6 + N)
    """
    base, angles = motion_unpack(x, tree, rot_base_init)
    g = forward_kinematics(tree, base, axes, points, angles)  # (L, 4, 4)
    rot, trans = g[link, :3, :3], g[link, :3, 3]
    r, d_omega, d_trans = sampson(rot, trans, rays_ref, rays_cur)
    jac = np.zeros((len(r), len(x)))
    # base rotation: omega = J d(delta), dT = omega x (T - T_base); base translation: dT = dT_base
    jac[:, 0:3] = (d_omega + np.cross(trans - base[:3, 3], d_trans)) @ so3.left_jacobian(x[0:3])
    jac[:, 3:6] = d_trans
    # joint k: omega = n' d(theta), dT = n' x (T - q') d(theta), with the joint line (n', q') now
    parent = np.array([max(p, 0) for p in tree.parents])
    axis_now = np.einsum("lij,lj->li", g[parent, :3, :3], axes)  # (L, 3)
    point_now = se3.apply(g[parent], points)  # (L, 3)
    d_theta = np.einsum("mi,li->ml", d_omega, axis_now) + np.einsum(
        "mi,mli->ml", d_trans, np.cross(axis_now[None], trans[:, None, :] - point_now[None]))
    jac[:, 6:] = (d_theta * moves[link])[:, 1:]
    return r, jac
