"""A link with few tracks (even one) initialized through its joint from its parent's motion.

Two-view geometry needs 5 tracks on a link and a rigid factorization 4, but once the parent's
pose is known in every frame a revolute joint leaves the child only 4 numbers for the whole
sequence (its axis and a point on it) and one angle per frame (the paper's Sec. 5.2: six points
on the base and one or two on every other link can be enough). Seen in the parent's reference
coordinates, every point of the child turns on a circle about the joint axis; the camera ray
of its observation in frame t is a line there, which must meet the circle.

For a fixed axis direction n that condition is polynomial in the circle: the ray meets the
plane ``n.Z = s_j`` (the point's height along the axis) at ``Z = c + d (s_j - n.c) / (n.d)``,
and there it must lie at the distance ``rho_j`` from the axis. Multiplied out by ``(n.d)^2`` it is
linear in the lifted unknowns (the axis' point p across n; per track s_j, s_j^2, s_j p and
``|p|^2 - rho_j^2``), so one small least-squares problem per axis gives the whole circle of every
point, hence the points and the angle of every frame. Axis directions are sampled on the half
sphere ((n, theta) and (-n, -theta) are one motion), each one scored by the reprojection error
of the model it gives, and the best few refined by a robust Levenberg-Marquardt over the
axis, the point, the angles and the 3D points with the parent held fixed. A link with many tracks
(the fit is also a start for links that have their own motion, :mod:`.initialize`) is searched on
at most ``GRID_TRACKS`` of them, those seen in the most frames: a few already fix the circle's
axis, and every axis' model costs in proportion to its tracks; every track is triangulated on the
model found and the refinements take them all.

A joint whose fit does not explain the tracks significantly better than the link held rigid
to its parent (a chi-square test at the noise level) does not turn as far as the data can tell:
it is reported undetermined, with the reason, rather than given an axis fitted to the noise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2

from ..geometry import so3
from . import robust
from .bundle_model import across_basis
from .triangulate import triangulate_tracks

# Axis directions sampled on the half sphere (about 6 degrees apart).
N_AXES = 500
# Candidate axes refined in full, at least this far apart.
N_REFINED = 5
MIN_SEPARATION_DEG = 10.0
# Significance of the turn against the link held rigid to its parent.
TURN_SIGNIFICANCE = 0.999
MAX_ITERATIONS = 30
SHORT_ITERATIONS = 5
POLISH_ITERATIONS = 200
# Refined fits whose axes are closer than this are one.
DISTINCT_DEG = 3.0
# At most this many tracks in the search over the axes; of the refined candidates, this many
# are refined again with every track where there are more.
GRID_TRACKS = 6
N_FULL = 3


@dataclass(frozen=True)
class SparseLinkFit:
    """The child's joint and motion relative to a fixed parent.

    axis (3,) unit, point (3,) on the axis across it (reference coordinates); NaN where the
    joint is undetermined; angles (F,) per frame (0 at the reference, NaN where unknown);
    xyz (K,) points of the child's tracks, reference coordinates (NaN where undetermined);
    cost: robust reprojection cost (pixels^2); rigid_cost: the same with the link rigid to its
    parent; reason: why the joint is undetermined, else None
    """

    axis: np.ndarray
    point: np.ndarray
    angles: np.ndarray
    xyz: np.ndarray
    cost: float
    rigid_cost: float
    reason: str | None
    alternatives: tuple = ()
    rigid_xyz: np.ndarray | None = None


def half_sphere(n: int) -> np.ndarray:
    """(n, 3) nearly uniform unit vectors with z >= 0 (Fibonacci lattice)."""
    k = np.arange(n) + 0.5
    z = 1.0 - k / n
    phi = np.pi * (3.0 - np.sqrt(5.0)) * k
    r = np.sqrt(1.0 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=-1)


def _residuals(parent_rot, parent_trans, rays, seen, axis, point, angles, xyz, pixel_scale):
    """Pixel residuals (F, K, 2) (0 where unseen), camera points y (F, K, 3), the points turned
    about the axis rv (F, K, 3) and the turns rot (F, 3, 3)."""
    rot = so3.exp(axis * angles[:, None])  # (F, 3, 3)
    rv = (xyz - point)[None] @ np.swapaxes(rot, 1, 2)  # (F, K, 3)
    y = (rv + point) @ np.swapaxes(parent_rot, 1, 2) + parent_trans[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        x = y[..., :2] / y[..., 2:3]
    r = np.where(seen[..., None], (x - rays[..., :2]) * pixel_scale, 0.0)
    return r, y, rv, rot


def _cost(r, y, seen, scale):
    """Robust cost; an observation behind the camera costs as much as a 1000 px residual."""
    s = np.sum(r**2, axis=-1)
    ok = seen & (y[..., 2] > 0) & np.isfinite(s)
    rho = robust.cauchy(np.where(ok, s, 0.0), scale)[0]
    return float(np.sum(rho, where=ok) + _far_cost(scale) * np.count_nonzero(seen & ~ok))


def _far_cost(scale) -> float:
    """The robust cost of a 1000 px residual."""
    return float(robust.cauchy(np.array([1e6]), scale)[0][0])


def _grid_costs(parent_rot, parent_trans, rays, seen, axes, points, angles, xyz, pixel_scale, scale):
    """(N,) robust cost of the model of every axis: axes, points (N, 3), angles (N, F), xyz (N, K, 3)."""
    rot = so3.exp(axes[:, None] * angles[..., None])  # (N, F, 3, 3)
    rv = (xyz - points[:, None])[:, None] @ np.swapaxes(rot, 2, 3)  # (N, F, K, 3)
    y = (rv + points[:, None, None]) @ np.swapaxes(parent_rot, 1, 2) + parent_trans[None, :, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.where(seen[..., None], (y[..., :2] / y[..., 2:3] - np.nan_to_num(rays[..., :2])) * pixel_scale, 0.0)
    sq = np.sum(r**2, axis=-1)
    ok = seen & (y[..., 2] > 0) & np.isfinite(sq)
    rho = robust.cauchy(np.where(ok, sq, 0.0).ravel(), scale)[0].reshape(sq.shape)
    return np.sum(np.where(ok, rho, 0.0), axis=(1, 2)) + _far_cost(scale) * np.sum(seen & ~ok, axis=(1, 2))


def _lifted_circles(c, d, seen, axes):
    """For every axis (N, 3): the circle of every track from the lifted linear system.

    c: (F, 3) camera centres, d: (F, K, 3) unit ray directions, parent reference coordinates
    returns: p (N, 2) the axis' point in the across basis, s (N, K) heights, rho (N, K) radii
    """
    basis = across_basis(axes)  # (N, 3, 2)
    n_axes, (n_frames, n_tracks) = len(axes), seen.shape
    w = (axes @ d.reshape(-1, 3).T).reshape(n_axes, n_frames, n_tracks)
    e = axes @ c.T  # (N, F)
    bc = c @ basis  # (N, F, 2)
    bd = (d.reshape(-1, 3) @ basis).reshape(n_axes, n_frames, n_tracks, 2)
    alpha = w[..., None] * bc[:, :, None] - bd * e[:, :, None, None]  # (N, F, K, 2)
    beta = bd
    # w^2 (|u - p|^2 - rho^2) = |alpha + s beta - w p|^2 - w^2 rho^2 = 0; divided by |w| (the
    # residual's sensitivity to the ray) so that each observation weighs about the same
    weight = np.where(seen[None], 1.0 / np.maximum(np.abs(w), 0.05), 0.0)
    # the rows' coefficients of p (N, F, K, 2) and of each row's own track's unknowns (s, s^2,
    # s p, |p|^2 - rho^2) (N, F, K, 5): the normal equations are block-arrow, the tracks' blocks
    # eliminated one by one (a dense solve of all 2 + 5 K unknowns costs ~K^2 times as much)
    w_weight = w * weight
    g = -2.0 * w_weight[..., None] * alpha
    l = np.empty(w.shape + (5,))
    l[..., 0] = 2.0 * (alpha[..., 0] * beta[..., 0] + alpha[..., 1] * beta[..., 1]) * weight
    l[..., 1] = (beta[..., 0] ** 2 + beta[..., 1] ** 2) * weight
    l[..., 2:4] = -2.0 * w_weight[..., None] * beta
    l[..., 4] = w * w_weight
    b = -(alpha[..., 0] ** 2 + alpha[..., 1] ** 2) * weight
    g_t, l_t = np.moveaxis(g, 1, 3), np.moveaxis(l, 1, 3)  # (N, K, 2 | 5, F)
    g_rows = g.reshape(n_axes, -1, 2)
    u = np.swapaxes(g_rows, 1, 2) @ g_rows
    w_pk = g_t @ np.moveaxis(l_t, 2, 3)  # (N, K, 2, 5)
    v = l_t @ np.moveaxis(l_t, 2, 3)  # (N, K, 5, 5)
    rhs_p = (np.swapaxes(g_rows, 1, 2) @ b.reshape(n_axes, -1, 1))[..., 0]
    rhs_k = (l_t @ np.moveaxis(b, 1, 2)[..., None])[..., 0]  # (N, K, 5)
    # the small ridge of a dense solve, 1e-12 of the whole normal matrix's trace
    ridge = 1e-12 * (np.trace(u, axis1=1, axis2=2) + np.trace(v, axis1=2, axis2=3).sum(axis=1))
    u += ridge[:, None, None] * np.eye(2)
    v += ridge[:, None, None, None] * np.eye(5)
    v_inv_wt = np.linalg.solve(v, np.concatenate([np.moveaxis(w_pk, 2, 3), rhs_k[..., None]], axis=-1))  # (N, K, 5, 3)
    reduced = u - np.sum(w_pk @ v_inv_wt[..., :2], axis=1)
    p = np.linalg.solve(reduced, (rhs_p - np.sum(w_pk @ v_inv_wt[..., 2:], axis=1)[..., 0])[..., None])[..., 0]
    z_k = v_inv_wt[..., 2] - (v_inv_wt[..., :2] @ p[:, None, :, None])[..., 0]  # (N, K, 5)
    s = z_k[..., 0]
    rho2 = np.sum(p * p, axis=1)[:, None] - z_k[..., 4]
    return p, s, np.sqrt(np.maximum(rho2, 0.0)), basis


def _models_from_circles(c, d, seen, ref, axes, p, s, basis):
    """Angles (N, F) and points (N, K, 3) of the circle models of every axis."""
    w = (axes @ d.reshape(-1, 3).T).reshape((len(axes),) + seen.shape)  # (N, F, K)
    e = axes @ c.T  # (N, F)
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = (s[:, None, :] - e[:, :, None]) / w  # (N, F, K)
        z = c[None, :, None] + lam[..., None] * d[None]  # (N, F, K, 3)
    q = (basis @ p[..., None])[..., 0]  # (N, 3)
    u = ((z - q[:, None, None]).reshape(len(axes), -1, 3) @ basis).reshape(z.shape[:3] + (2,))  # (N, F, K, 2)
    phi = np.arctan2(u[..., 1], u[..., 0])
    ok = seen[None] & np.isfinite(phi) & (lam > 0)
    turn = np.exp(1j * (phi - phi[:, ref:ref + 1]))
    weight = (ok & ok[:, ref:ref + 1]).astype(float)
    angles = np.angle(np.sum(np.where(weight > 0, turn, 0.0) * weight, axis=2))
    angles[:, ref] = 0.0
    xyz = z[:, ref]  # on the reference ray at the height of the circle
    return angles, np.where(np.isfinite(xyz), xyz, 0.0), q


def _jacobian_blocks(parent_rot, seen, axis, angles, y, rv, rot, pixel_scale, basis, joint_free: bool = True):
    """The Jacobian of the residuals of :func:`_residuals` (y, rv, rot its outputs) by block (0
    on unseen rows): j_line (F, K, 2, 4) by the axis (a_1, a_2: n <- exp(B a) n) and the point
    (b_1, b_2: q <- q + B b), None where not ``joint_free``; j_angle (F, K, 2) by each row's
    own frame's angle; j_point (F, K, 2, 3) by each row's own track's point."""
    z = np.where(seen, y[..., 2], 1.0)
    x = y[..., :2] / z[..., None]
    j_y = np.zeros(seen.shape + (2, 3))
    j_y[..., 0, 0] = j_y[..., 1, 1] = pixel_scale / z
    j_y[..., :, 2] = -x * (pixel_scale / z)[..., None]
    j_y *= seen[..., None, None]
    jp = j_y @ parent_rot[:, None]  # (F, K, 2, 3): by the point in parent coordinates
    # angles: n x R v
    j_angle = (jp @ (rv @ so3.skew(axis).T)[..., None])[..., 0]
    if not joint_free:
        return None, j_angle, jp @ rot[:, None]
    j_line = np.empty(seen.shape + (2, 4))
    # axis n <- exp(B a) n: d(R v) = (J_l theta dn) x R v with dn = -[n]x B a
    jl = so3.left_jacobian(axis * angles[:, None])  # (F, 3, 3)
    m_axis = (jl @ (so3.skew(axis) @ basis)) * angles[:, None, None]  # (F, 3, 2): -dn / da
    d_axis = so3.skew(rv) @ m_axis[:, None]  # (F, K, 3, 2): (J theta dn) x rv = -[rv]x (J theta dn)
    np.matmul(jp, d_axis, out=j_line[..., :2])
    # point q <- q + B b: (I - R) B
    np.matmul(jp, ((np.eye(3) - rot) @ basis)[:, None], out=j_line[..., 2:])
    return j_line, j_angle, jp @ rot[:, None]


def _normal_blocks(j_line, j_angle, j_point, weight, r, joint_free: bool, free_angles):
    """Weighted Gauss-Newton normal equations ``H d = -g`` split into the joint's unknowns u
    (its line, where ``joint_free``, then the ``free_angles`` (F,) frames' angles) and the
    points: H = [[U, W], [W^T, V]] with V block diagonal.

    weight (F, K), r (F, K, 2); returns U (n_u, n_u), W (n_u, K, 3), V (K, 3, 3), g_u (n_u,),
    g_point (K, 3)
    """
    n_tracks = weight.shape[1]
    n_free = int(free_angles.sum())
    # one Gram matrix per observation of its Jacobian row pair [line | angle | point]
    jac = np.concatenate(([j_line] if joint_free else []) + [j_angle[..., None], j_point], axis=-1)
    gram = np.swapaxes(jac * weight[..., None, None], 2, 3) @ jac  # (F, K, n, n)
    grad = np.einsum("fkri,fkr->fki", jac, weight[..., None] * r)  # (F, K, n)
    a = 4 if joint_free else 0  # the angle's column
    v = gram[..., a + 1:, a + 1:].sum(axis=0)
    g_point = grad[..., a + 1:].sum(axis=0)
    n_u = a + n_free
    u = np.zeros((n_u, n_u))
    u[a:, a:][np.diag_indices(n_free)] = gram[..., a, a].sum(axis=1)[free_angles]
    w = np.empty((n_u, n_tracks, 3))
    w[a:] = gram[free_angles, :, a, a + 1:]
    g = np.empty(n_u)
    g[a:] = grad[..., a].sum(axis=1)[free_angles]
    if joint_free:
        u[:4, :4] = gram[..., :4, :4].sum(axis=(0, 1))
        u[:4, 4:] = gram[free_angles, :, :4, 4].sum(axis=1).T
        u[4:, :4] = u[:4, 4:].T
        w[:4] = np.moveaxis(gram[..., :4, 5:].sum(axis=0), 1, 0)
        g[:4] = grad[..., :4].sum(axis=(0, 1))
    return u, w, v, g, g_point


def _damped_step(u, w, v, g_u, g_point, damping: float):
    """Step of ``(H + damping (diag(H) + 1e-9)) d = -g`` (:func:`_normal_blocks`' H), the points
    eliminated block by block: (d_u (n_u,), d_point (K, 3))."""
    u, v = u.copy(), v.copy()
    u.flat[::len(u) + 1] += damping * (np.diagonal(u) + 1e-9)
    v.reshape(len(v), 9)[:, ::4] += damping * (np.diagonal(v, axis1=1, axis2=2) + 1e-9)
    v_inv = np.linalg.inv(v)
    if not len(u):  # only the points move
        return np.zeros(0), -(v_inv @ g_point[..., None])[..., 0]
    w_v_inv = (w[:, :, None] @ v_inv).reshape(len(u), -1)  # (n_u, K 3)
    reduced = u - w_v_inv @ w.reshape(len(u), -1).T
    d_u = -np.linalg.solve(reduced, g_u - w_v_inv @ g_point.ravel())
    d_point = -(v_inv @ (g_point + (d_u @ w.reshape(len(u), -1)).reshape(-1, 3))[..., None])[..., 0]
    return d_u, d_point


def _refine(parent_rot, parent_trans, rays, seen, ref, axis, point, angles, xyz, pixel_scale, scale,
            joint_free: bool = True, iterations: int = MAX_ITERATIONS, tolerance: float = 1e-6):
    """Robust Levenberg-Marquardt (Cauchy, iteratively reweighted) from one model.

    joint_free: False holds the axis, point and angles (the link rigid to its parent when the
    angles are 0): only the points move. returns axis, point, angles, xyz, cost
    """
    free_angles = np.zeros(seen.shape[0], bool)
    if joint_free:
        free_angles = seen.any(axis=1)
        free_angles[ref] = False
    n_line = 4 if joint_free else 0
    state = (axis, point, angles, xyz)

    def evaluate(st):
        r, y, rv, rot = _residuals(parent_rot, parent_trans, rays, seen, *st, pixel_scale)
        return (r, y, rv, rot), _cost(r, y, seen, scale)

    residuals, cost = evaluate(state)
    damping = 1e-3
    c2 = (robust.CAUCHY_C * max(scale, robust.MIN_SCALE_PX)) ** 2
    for _ in range(iterations):
        ax, pt, an, pts = state
        basis = across_basis(ax[None])[0]
        r, y, rv, rot = residuals
        # a point at a camera's centre (depth 0: a circle model through the reference camera, or
        # a parent's poses far off) has no finite residual there; it costs the far cost whatever
        # the step, so it takes no part in the step
        rows = seen & np.isfinite(r).all(axis=-1)
        r = np.where(rows[..., None], r, 0.0)
        blocks = _jacobian_blocks(parent_rot, rows, ax, an, y, rv, rot, pixel_scale, basis, joint_free)
        weight = rows / (1.0 + np.sum(r**2, axis=-1) / c2)
        normal = _normal_blocks(*blocks, weight, r, joint_free, free_angles)
        improved = False
        for _ in range(10):
            d_u, d_point = _damped_step(*normal, damping)
            d_line = d_u[:n_line] if joint_free else np.zeros(4)
            new_axis = so3.exp(basis @ d_line[0:2]) @ ax
            new_point = pt + basis @ d_line[2:4]
            new_point = new_point - new_axis * (new_point @ new_axis)
            new_angles = an.copy()
            new_angles[free_angles] += d_u[n_line:]
            trial = (new_axis, new_point, new_angles, pts + d_point)
            residuals_t, cost_t = evaluate(trial)
            if cost_t < cost:
                done = cost - cost_t < tolerance * max(cost, 1e-3)
                state, residuals, cost = trial, residuals_t, cost_t
                damping = max(damping / 3.0, 1e-9)
                improved = True
                break
            damping *= 10.0
        if not improved or done:
            break
    return (*state, cost)


def _grid_tracks(seen, usable, most: int) -> np.ndarray:
    """(K,) bool: all ``usable`` tracks, or where there are more than ``most``, that many of
    them: each time the one that adds the most frames not yet seen by those taken, then the
    most frames (every frame with a track keeps an angle, and long tracks fix the circle)."""
    if usable.sum() <= most:
        return usable.copy()
    taken = np.zeros(len(usable), bool)
    covered = np.zeros(len(seen), bool)
    frames_seen = seen.sum(axis=0)
    for _ in range(most):
        gain = np.where(usable & ~taken, (seen & ~covered[:, None]).sum(axis=0) * len(seen) + frames_seen, -1)
        k = int(np.argmax(gain))
        taken[k] = True
        covered |= seen[:, k]
    return taken


def _triangulated(parent_rot, parent_trans, rays, axis, point, angles, fallback) -> np.ndarray:
    """(K, 3) points of the child's tracks triangulated on the model (axis, point, angles (F,)),
    ``fallback`` (K, 3) where a track's rays do not determine one."""
    rot = so3.exp(axis * np.nan_to_num(angles)[:, None])  # (F, 3, 3) parent_from_child
    child_rot = parent_rot @ rot
    child_trans = np.einsum("fij,fj->fi", parent_rot, point - np.einsum("fij,j->fi", rot, point)) + parent_trans
    poses = np.zeros((len(angles), 1, 4, 4))
    poses[:, 0, :3, :3], poses[:, 0, :3, 3], poses[:, 0, 3, 3] = child_rot, child_trans, 1.0
    xyz, _ = triangulate_tracks(rays, np.zeros(rays.shape[1], dtype=np.int64), poses)
    return np.where(np.isfinite(xyz).all(axis=1)[:, None], xyz, fallback)


def nearest_index(good) -> np.ndarray:
    """(F,) index of the nearest ``good`` (F,) entry of each (itself where good; all of them
    where none is)."""
    index = np.nonzero(good)[0]
    if len(index) == 0:
        return np.arange(len(good))
    return index[np.argmin(np.abs(np.arange(len(good))[:, None] - index[None, :]), axis=1)]


def fill_nearest(values) -> np.ndarray:
    """(F,) NaN entries replaced by the nearest finite one (all NaN: zeros)."""
    if not np.isfinite(values).any():
        return np.zeros_like(values)
    return values[nearest_index(np.isfinite(values))]


def fill_nearest_columns(values) -> np.ndarray:
    """(F, L) each column of ``values`` (F, L) with its NaN entries filled as :func:`fill_nearest` fills them."""
    return np.stack([fill_nearest(column) for column in values.T], axis=1)


def turn_threshold(n_angles: int, noise_px: float) -> float:
    """Least drop of the cost (pixels^2, sum of squares) that shows a joint turning: the
    ``TURN_SIGNIFICANCE`` quantile of chi-square with the joint's 4 + ``n_angles`` parameters."""
    return float(chi2.ppf(TURN_SIGNIFICANCE, 4 + n_angles)) * noise_px**2


def fit_sparse_link(parent_poses, rays, ref: int, pixel_scale: float, noise_px: float,
                    n_axes: int = N_AXES, n_refined: int = N_REFINED, always_turn: bool = False) -> SparseLinkFit:
    """The joint, angles and points of a child link from its parent's poses (module docstring).

    parent_poses: (F, 4, 4) cam_from_ref of the parent (NaN rows where unknown; identity at
    ``ref``); rays: (F, K, 3) normalized rays of the child's tracks, NaN where unobserved;
    pixel_scale: pixels per normalized unit; noise_px: per-coordinate image noise (the loss
    scale and the significance test of the turn); always_turn: the turning fit even where the
    turn is not significant (for a caller that tests it over more frames)
    """
    n_frames, n_tracks = rays.shape[:2]
    nan3 = np.full(3, np.nan)
    known = np.isfinite(parent_poses).all(axis=(1, 2))
    seen = np.isfinite(rays).all(axis=-1) & known[:, None]
    noise_px = float(noise_px) if np.isfinite(noise_px) and noise_px > 0 else 1.0

    def undetermined(reason, angles=None, xyz=None, cost=np.nan, rigid=np.nan):
        return SparseLinkFit(nan3, nan3.copy(), np.full(n_frames, np.nan) if angles is None else angles,
                             np.full((n_tracks, 3), np.nan) if xyz is None else xyz, cost, rigid, reason)

    frames_seen = seen.sum(axis=0)
    if not seen[ref].any() or n_tracks == 0:
        return undetermined("none of its tracks is seen in the reference frame")
    usable = seen[ref] & (frames_seen >= 2)
    if not usable.any():
        return undetermined("none of its tracks is seen in another frame with the parent's pose known")
    seen = seen & usable[None]
    rays_in = np.where(seen[..., None], rays, np.nan)
    n_obs = int(seen.sum())
    n_params = 4 + int(seen.any(axis=1).sum()) - 1 + 3 * int(usable.sum())
    if 2 * n_obs < n_params:
        return undetermined(f"its tracks give {2 * n_obs} coordinates for {n_params} unknowns of its joint, "
                            "angles and points")

    safe = np.where(known[:, None, None], parent_poses, np.eye(4))
    prot, ptrans = safe[:, :3, :3], safe[:, :3, 3]
    # the rays in the parent's reference coordinates
    c = -np.einsum("fji,fj->fi", prot, ptrans)
    d = np.einsum("fji,fkj->fki", prot, np.nan_to_num(rays_in))
    d /= np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-300)

    axes = half_sphere(n_axes)
    grid = _grid_tracks(seen, usable, GRID_TRACKS)
    p, s, _, basis = _lifted_circles(c, d[:, grid], seen[:, grid], axes)
    angles, xyz, q = _models_from_circles(c, d[:, grid], seen[:, grid], ref, axes, p, s, basis)
    # frames no grid track sees take the angle of the nearest one that does
    angles = angles[:, nearest_index(seen[:, grid].any(axis=1))]
    scores = _grid_costs(prot, ptrans, rays_in[:, grid], seen[:, grid], axes, q, angles, xyz, pixel_scale, noise_px)
    order = np.argsort(scores)
    picked = []
    cos_min = np.cos(np.radians(MIN_SEPARATION_DEG))
    for k in order:
        if all(abs(axes[k] @ axes[j]) < cos_min for j in picked):
            picked.append(k)
        if len(picked) == n_refined:
            break

    def every_track(grid_xyz):
        """(K, 3) the grid's points (K_grid, 3) among all tracks (zeros elsewhere)."""
        out = np.zeros((n_tracks, 3))
        out[grid] = grid_xyz
        return out

    def on_all_tracks(axis, point, angles, grid_xyz):
        """(K, 3) every track's point on the model, the grid's own where one is not determined."""
        return _triangulated(prot, ptrans, rays_in, axis, point, angles, every_track(grid_xyz))

    # the link rigid to its parent: the baseline a turning joint must beat
    rigid_xyz = on_all_tracks(axes[0], np.zeros(3), np.zeros(n_frames), xyz[order[0]])
    *_, rigid_xyz, rigid_cost = _refine(prot, ptrans, rays_in, seen, ref, axes[0], np.zeros(3), np.zeros(n_frames),
                                        rigid_xyz, pixel_scale, noise_px, joint_free=False)
    # a short run from every candidate (on the grid's tracks), then the distinct ones (many fall
    # into one basin) in full, on every track
    short = sorted((_refine(prot, ptrans, rays_in[:, grid], seen[:, grid], ref, axes[k], q[k], angles[k], xyz[k],
                            pixel_scale, noise_px, iterations=SHORT_ITERATIONS) for k in picked),
                   key=lambda fit: fit[-1])
    distinct = []
    for fit in short:
        if all(abs(fit[0] @ other[0]) < np.cos(np.radians(DISTINCT_DEG)) for other in distinct):
            distinct.append(fit)
    if grid.sum() < usable.sum():
        # the best few in full with every track, whose valley is narrow
        fits = sorted((_refine(prot, ptrans, rays_in, seen, ref, a, q_, an, on_all_tracks(a, q_, an, x), pixel_scale,
                               noise_px) for a, q_, an, x, _ in distinct[:N_FULL]), key=lambda fit: fit[-1])
    else:
        fits = sorted((_refine(prot, ptrans, rays_in, seen, ref, a, q_, an, every_track(x), pixel_scale, noise_px)
                       for a, q_, an, x, _ in distinct), key=lambda fit: fit[-1])
        # the best polished to convergence (a link with one track has a long, flat valley)
        fits[0] = _refine(prot, ptrans, rays_in, seen, ref, *fits[0][:4], pixel_scale, noise_px,
                          iterations=POLISH_ITERATIONS, tolerance=1e-10)
    axis, point, angles, points, cost = fits[0]

    # (rigid - joint) / sigma^2 is chi-square with the joint's extra parameters under no turn
    threshold = turn_threshold(int(seen.any(axis=1).sum()) - 1, noise_px)
    rigid_points = np.where(usable[:, None], rigid_xyz, np.nan)
    if not np.isfinite(cost) or (rigid_cost - cost < threshold and not always_turn):
        return undetermined(
            f"the joint does not turn as far as its tracks can tell: held rigid to its parent the link fits them "
            f"within the noise ({max(rigid_cost - cost, 0.0):.1f} px^2 more than turning; a turn shows above "
            f"{threshold:.1f})",
            angles=np.where(seen.any(axis=1) | (np.arange(n_frames) == ref), 0.0, np.nan),
            xyz=rigid_points, cost=cost, rigid=rigid_cost)
    if axis[np.argmax(np.abs(axis))] < 0:  # one sign of the (n, theta) ambiguity
        axis, angles = -axis, -angles
    observed = seen.any(axis=1)
    observed[ref] = True
    alternatives = tuple(
        SparseLinkFit(a, q_, np.where(observed, an, np.nan), np.where(usable[:, None], x, np.nan), c_, rigid_cost, None)
        for a, q_, an, x, c_ in fits[1:])
    return SparseLinkFit(axis, point, np.where(observed, angles, np.nan), np.where(usable[:, None], points, np.nan),
                         cost, rigid_cost, None, alternatives, rigid_points)
