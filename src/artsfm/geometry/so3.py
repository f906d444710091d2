"""SO(3): skew matrices, exponential and logarithm (Rodrigues), left Jacobian, axis-angle.

All functions take float64 arrays batched on leading axes: vectors ``(..., 3)``, matrices
``(..., 3, 3)``. Rotation vectors ``w = theta * n`` follow the right-hand rule.
"""

from __future__ import annotations

import numpy as np

from ._checks import as_batch

# Below this angle the closed forms lose digits; their Taylor series are exact to float64 there.
_SMALL = 1e-4
# Above pi - this, sin(theta) is too small to recover the axis from the antisymmetric part.
_NEAR_PI = 1e-3


def skew(v) -> np.ndarray:
    """The cross-product matrix ``[v]x`` with ``skew(v) @ u == cross(v, u)`` (paper Eq. 7).

    v: (..., 3) -> (..., 3, 3)
    """
    v = as_batch(v, (3,), "v")
    out = np.zeros(v.shape + (3,))
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    out[..., 0, 1], out[..., 0, 2] = -z, y
    out[..., 1, 0], out[..., 1, 2] = z, -x
    out[..., 2, 0], out[..., 2, 1] = -y, x
    return out


def vee(m) -> np.ndarray:
    """Inverse of :func:`skew` for the antisymmetric part of ``m``.

    m: (..., 3, 3) -> (..., 3)
    """
    m = as_batch(m, (3, 3), "m")
    return 0.5 * np.stack(
        [m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], axis=-1
    )


def _sin_coefficients(theta: np.ndarray):
    """A = sin(t)/t and B = (1 - cos t)/t^2 = (sin(t/2) / (t/2))^2 / 2: neither form cancels at
    any t, so no series is needed (these run in the solvers' inner loops, on small arrays)."""
    half = 0.5 * theta
    sinc_half = np.sinc(half / np.pi)  # sin(t/2) / (t/2), 1 at 0
    return sinc_half * np.cos(half), 0.5 * sinc_half * sinc_half


def _third_coefficient(theta: np.ndarray):
    """C = (t - sin t)/t^3, its series where t is small (the closed form cancels there)."""
    t2 = theta * theta
    small = theta < _SMALL
    if small.all():
        return 1.0 / 6.0 - t2 / 120.0 + t2 * t2 / 5040.0
    safe = np.where(small, 1.0, theta)
    return np.where(small, 1.0 / 6.0 - t2 / 120.0 + t2 * t2 / 5040.0, (safe - np.sin(safe)) / safe**3)


def _rodrigues(w, t2, p, q) -> np.ndarray:
    """``I + p [w]x + q [w]x^2`` (..., 3, 3) for w (..., 3), t2 = |w|^2, p and q (...), with
    ``[w]x^2 = w w^T - |w|^2 I`` (an outer product, not a batched matrix product)."""
    out = p[..., None, None] * skew(w) + q[..., None, None] * (w[..., :, None] * w[..., None, :])
    diagonal = out.reshape(out.shape[:-2] + (9,))[..., ::4]  # a view: out is contiguous
    diagonal += (1.0 - q * t2)[..., None]
    return out


def exp(w) -> np.ndarray:
    """Rotation matrix of the rotation vector ``w`` (Rodrigues' formula).

    w: (..., 3) -> (..., 3, 3)

    >>> import numpy as np
    >>> np.round(exp([0.0, 0.0, np.pi / 2]) @ [1.0, 0.0, 0.0], 12)
    array([0., 1., 0.])
    """
    w = as_batch(w, (3,), "w")
    t2 = np.einsum("...i,...i->...", w, w)
    a, b = _sin_coefficients(np.sqrt(t2))
    return _rodrigues(w, t2, a, b)


def left_jacobian(w) -> np.ndarray:
    """Left Jacobian J(w) of SO(3): ``exp(w + d) ~= exp(J(w) d) exp(w)`` for small ``d``.

    w: (..., 3) -> (..., 3, 3)
    """
    w = as_batch(w, (3,), "w")
    t2 = np.einsum("...i,...i->...", w, w)
    theta = np.sqrt(t2)
    return _rodrigues(w, t2, _sin_coefficients(theta)[1], _third_coefficient(theta))


def log(r) -> np.ndarray:
    """Rotation vector of the rotation matrix ``r``, with angle in [0, pi].

    r: (..., 3, 3) -> (..., 3)

    Exact near 0 (series of theta / sin theta) and near pi (axis from the symmetric part, sign
    from the antisymmetric part). At exactly pi the sign of the axis is arbitrary.
    """
    r = as_batch(r, (3, 3), "r")
    anti = vee(r)  # sin(theta) * n
    s = np.linalg.norm(anti, axis=-1)
    c = np.clip(0.5 * (np.trace(r, axis1=-2, axis2=-1) - 1.0), -1.0, 1.0)
    theta = np.arctan2(s, c)
    small = theta < _SMALL
    safe_s = np.where(small, 1.0, s)
    factor = np.where(small, 1.0 + theta * theta / 6.0, theta / safe_s)
    w = factor[..., None] * anti

    near_pi = theta > np.pi - _NEAR_PI
    if np.any(near_pi):
        rp = r[near_pi]
        tp = theta[near_pi]
        sym = 0.5 * (rp + np.swapaxes(rp, -1, -2))
        nn = (sym - np.cos(tp)[:, None, None] * np.eye(3)) / (1.0 - np.cos(tp))[:, None, None]
        col = np.argmax(np.diagonal(nn, axis1=-2, axis2=-1), axis=-1)
        n = nn[np.arange(len(col)), :, col]
        n /= np.linalg.norm(n, axis=-1, keepdims=True)
        sign = np.where(np.einsum("ij,ij->i", n, anti[near_pi]) < 0.0, -1.0, 1.0)
        w[near_pi] = (sign * tp)[:, None] * n
    return w


def axis_angle(r) -> tuple[np.ndarray, np.ndarray]:
    """Unit rotation axis and angle in [0, pi] of ``r`` (the paper's axis(R) of Eq. 15).

    r: (..., 3, 3) -> axis (..., 3), angle (...)

    Where the angle is 0 the axis is undetermined and returned as NaN.
    """
    w = log(r)
    theta = np.linalg.norm(w, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        axis = np.where((theta > 0.0)[..., None], w / theta[..., None], np.nan)
    return axis, theta


def project_to_rotation(m) -> np.ndarray:
    """Nearest rotation matrix (Frobenius norm) to ``m``.

    m: (..., 3, 3) -> (..., 3, 3)
    """
    m = as_batch(m, (3, 3), "m")
    u, _, vt = np.linalg.svd(m)
    d = np.sign(np.linalg.det(u @ vt))
    u = u.copy()
    u[..., :, 2] *= d[..., None]
    return u @ vt


def cross(a, b, out=None) -> np.ndarray:
    """cross(a, b) over broadcast leading axes (..., 3), written into ``out`` where given;
    np.cross costs more than the products on small arrays, which the solvers' inner loops are."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    if out is None:
        out = np.empty(np.broadcast_shapes(np.shape(a), np.shape(b)))
    np.subtract(a1 * b2, a2 * b1, out=out[..., 0])
    np.subtract(a2 * b0, a0 * b2, out=out[..., 1])
    np.subtract(a0 * b1, a1 * b0, out=out[..., 2])
    return out
