"""The epipolar constraint of a rigid motion, Sampson-weighted, with its derivatives."""

from __future__ import annotations

import numpy as np

from ..geometry import so3


def sampson(rot, trans, rays_a, rays_b):
    """Sampson-weighted epipolar residual of ``E = [T]x R`` and its derivatives.

    rot: (m, 3, 3) or (3, 3), trans: (m, 3) or (3,), rays_a, rays_b: (m, 3)
    returns: residual (m,) ``P'^T E P / |grad|``, where |grad| is the norm of the derivative of
        ``P'^T E P`` with respect to the four image coordinates, so the residual is the first-order
        distance to the epipolar constraint in normalized image units and does not depend on the
        arbitrary scale of E (unweighted, least squares shrinks T towards the degenerate E = 0);
        d_omega (m, 3) and d_trans (m, 3): derivatives for ``dR = [omega]x R`` and ``dT``.
    """
    one_motion = np.ndim(rot) == 2
    trans = np.broadcast_to(trans, (len(rays_a), 3))
    a = rays_a @ rot.T if one_motion else np.einsum("mij,mj->mi", rot, rays_a)
    u = so3.cross(trans, a)  # E P
    b = so3.cross(rays_b, trans)
    w = b @ rot if one_motion else np.einsum("mji,mj->mi", rot, b)  # E^T P'
    r = np.einsum("mi,mi->m", rays_b, u)
    s = np.sqrt(u[:, 0] ** 2 + u[:, 1] ** 2 + w[:, 0] ** 2 + w[:, 1] ** 2)
    s = np.maximum(s, 1e-300)
    ta = np.einsum("mi,mi->m", trans, a)
    pa = np.einsum("mi,mi->m", rays_b, a)
    dr_omega = ta[:, None] * rays_b - pa[:, None] * trans
    dr_trans = so3.cross(a, rays_b)
    # du/domega = (T.a) I - a T^T ; du/dT = -[a]x ; dw/domega = R^T [b]x ; dw/dT = R^T [P']x
    u2, w2 = u.copy(), w.copy()
    u2[:, 2] = 0.0
    w2[:, 2] = 0.0
    rw = w2 @ rot.T if one_motion else np.einsum("mij,mj->mi", rot, w2)  # w2 . R^T(x) = (R w2) . x
    ds_omega = (ta[:, None] * u2 - np.einsum("mi,mi->m", u2, a)[:, None] * trans + so3.cross(rw, b)) / s[:, None]
    ds_trans = (so3.cross(a, u2) + so3.cross(rw, rays_b)) / s[:, None]
    res = r / s
    return res, (dr_omega - res[:, None] * ds_omega) / s[:, None], (dr_trans - res[:, None] * ds_trans) / s[:, None]
