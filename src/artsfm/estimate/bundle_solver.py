"""Levenberg-Marquardt for articulated bundle adjustment, with the frames or the points eliminated.

The normal equations couple every frame's 6 + N parameters only to the structure (joint lines
and points), never to another frame, and every point only to the frames and joint lines,
never to another point (but through the gauge prior, of rank one). Either block diagonal is
eliminated and the reduced system solved densely, whichever is smaller: the frames on long
sequences (a reduced system over the structure), the points on a few frames of many tracks
(the keyframes: over the frames and joint lines). The global scale is fixed by a prior on the
mean depth of the points (the only gauge left once the reference frame is the identity).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp

from .bundle_model import (Layout, SortedRows, State, frame_pivots, line_bases, parameter_jacobians, point_jacobian,
                           projection, retract)
from .robust import cauchy


@dataclass(frozen=True)
class Observed:
    """The observations of the problem, sorted by nothing in particular.

    frame (n,) frame row, track (n,), link (n,), x (n, 2) normalized, whiten (n, 2, 2)
    """

    frame: np.ndarray
    track: np.ndarray
    link: np.ndarray
    x: np.ndarray
    whiten: np.ndarray

    @property
    def tuple(self):
        return self.frame, self.track, self.link, self.x

    def subset(self, keep) -> "Observed":
        return Observed(self.frame[keep], self.track[keep], self.link[keep], self.x[keep], self.whiten[keep])


@dataclass
class NormalEquations:
    """Gauss-Newton normal equations ``H delta = -g`` in blocks.

    a: (nF, fs, fs) frame blocks; b: (nF, fs, S) frame-structure coupling; c: (S, S) structure
    block; g_frame (nF, fs), g_struct (S,); cost: robust cost at the linearization point;
    prior_row: (S,) the gauge prior's Jacobian row, whose outer product c holds (the only
    coupling of one point to another)
    """

    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    g_frame: np.ndarray
    g_struct: np.ndarray
    cost: float
    prior_row: np.ndarray


# Below this, relative to the largest, an eigenvalue of the (reduced) information matrix is a
# direction the data do not hold (rounding of an exact null direction sits near 1e-15); the
# informative directions of the benchmark scenes sit above 1e-6.
COVARIANCE_RCOND = 1e-10


class _PointRows:
    """The sparse (3 P, 2 n) matrix ``JP^T`` of the point columns of the stacked Jacobian, whose
    pattern never changes: ``JP^T Z`` sums ``jp^T z`` over each point's observation rows in one
    sparse product, without forming the per-observation products.

    point_slot: (n,) point of each observation (-1: not free, left out); width: columns of the
    (n, 2, width) row array whose last 3 columns are jp (the values are gathered from it)
    """

    def __init__(self, point_slot, n_points: int, width: int):
        n = len(point_slot)
        obs = np.nonzero(point_slot >= 0)[0]
        obs = obs[np.argsort(point_slot[obs], kind="stable")]  # grouped by point, in row order
        slot = point_slot[obs]
        count = np.bincount(slot, minlength=n_points)
        start = np.concatenate([[0], np.cumsum(count)[:-1]])
        rank = np.arange(len(obs)) - start[slot]
        # entry (point p, column j, its t-th observation, row k) of row 3 p + j, at position
        # 6 start_p + 2 count_p j + 2 t + k; it holds jp[obs, k, j]
        j, k = np.meshgrid(np.arange(3), np.arange(2), indexing="ij")
        pos = (6 * start[slot] + 2 * rank)[:, None, None] + 2 * count[slot][:, None, None] * j + k
        order = np.empty(pos.size, np.int64)
        order[pos.ravel()] = np.arange(pos.size)  # pos is a permutation: its inverse is its sort
        self.gather = ((2 * obs[:, None, None] + k) * width + width - 3 + j).ravel()[order]
        indices = (2 * obs[:, None, None] + k + 0 * j).ravel()[order]
        indptr = np.concatenate([[0], np.cumsum(np.repeat(2 * count, 3))])
        # built (and checked) once; each product only puts in the values
        self._matrix = sp.csr_matrix((np.zeros(len(indices)), indices, indptr), shape=(3 * n_points, 2 * n))

    def matrix(self, rows) -> sp.csr_matrix:
        """JP^T with the values of ``rows`` (n, 2, width) (the same matrix object each call)."""
        self._matrix.data = np.take(rows.reshape(-1), self.gather)
        return self._matrix


def frame_grams(frame, z, n_frames) -> np.ndarray:
    """(n_frames, K, K) ``z_f^T z_f`` of each frame's rows of z (n, r, K) (r rows per
    observation), ``frame`` (n,) sorted.

    One BLAS product per frame: a loop over the frames, not over the observations."""
    rows = z.reshape(-1, z.shape[2])
    bounds = z.shape[1] * np.searchsorted(frame, np.arange(n_frames + 1))
    grams = np.zeros((n_frames, z.shape[2], z.shape[2]))
    for f in np.nonzero(bounds[1:] > bounds[:-1])[0]:
        block = rows[bounds[f]:bounds[f + 1]]
        np.matmul(block.T, block, out=grams[f])
    return grams


class Problem:
    """One bundle adjustment problem: layout, observations, robust scale and the depth prior."""

    def __init__(self, layout: Layout, observed: Observed, scale_px: float | None, depth_target: float,
                 prior_weight: float = 1e3):
        self.layout = layout
        self.observed = observed
        self.scale_px = scale_px  # None: plain least squares
        self.depth_target = depth_target
        self.prior_weight = prior_weight
        # The Jacobian is formed frame by frame: the observations sorted by frame, once.
        order = np.argsort(observed.frame, kind="stable")
        self._sorted = observed.subset(order)
        self.frame_slot = layout.frame_slot()[self._sorted.frame]
        self.point_slot = layout.point_slot()[self._sorted.track]
        self._free_points = np.nonzero(layout.free_points)[0]
        self._rows = SortedRows(layout.tree, self._sorted.frame, self._sorted.link, len(layout.free_frames),
                                np.nonzero(layout.free_lines[1:])[0] + 1)
        # the angle columns of the joints that are not free: a joint without a line holds its
        # link rigid to its parent (its angles stay where they are, 0), it does not turn the
        # link about whatever axis it was left with
        self._held_angles = 6 + np.nonzero(~layout.free_joints[1:])[0]
        self._smooth_rows = None if not layout.smooth_joint else layout.smooth_basis[self._sorted.frame]
        fs, nj = layout.frame_size, layout.n_joint_params
        self._width = fs + nj + 1 + 3  # the row array of normal_equations: [jf | jj | r | jp]
        self._point_rows = _PointRows(self.point_slot, layout.n_points, self._width)
        # where each observation's jf^T jp (fs, 3) goes in b (nF, fs, nj + 3 P), flattened; rows
        # of fixed frames or points go to a scratch frame nF past the end
        size = nj + 3 * layout.n_points
        scratch = (self.frame_slot < 0) | (self.point_slot < 0)
        f = np.where(scratch, layout.n_frames, self.frame_slot)[:, None, None]
        p = np.where(scratch, 0, self.point_slot)[:, None, None]
        self._b_index = ((f * fs + np.arange(fs)[:, None]) * size + nj + 3 * p + np.arange(3)).ravel()
        # where each point's (3, 3) block and the depth prior's (P, P) outer product go in c, flattened
        cols = nj + 3 * np.arange(layout.n_points)[:, None] + np.arange(3)
        self._point_cols = cols  # (P, 3)
        self._point_index = (cols[:, :, None] * size + cols[:, None, :]).ravel()
        self._depth_index = (cols[:, 2, None] * size + cols[None, :, 2]).ravel()
        # the multiply-adds of the two eliminations (the blocks' inverses applied, the reduced
        # matrix's rank-k update and its factorization); the points' batched 3 x 3 products cost
        # more per multiply-add than BLAS: timed on 20 frames, points-first took 0.55 of the
        # time at 0.26 of the multiply-adds (6 links x 30 tracks), 0.79 at 0.44 (3 x 30) and
        # 1.28 at 0.92 (6 x 12)
        n_free = int(layout.free_frames.sum())
        n_x = n_free * fs + nj
        frames_first = n_free * fs**2 * size + n_free * fs * size**2 / 2 + size**3 / 6
        points_first = 9 * n_x * layout.n_points + 3 * layout.n_points * n_x**2 / 2 + n_x**3 / 6
        self.points_first = n_x > 0 and points_first < 0.5 * frames_first
        # the projection of the last state whose cost was asked (Levenberg-Marquardt linearizes
        # next at an accepted one): (state, Projection) or None
        self._projected = None
        # the frame pivots and line bases of the last linearization (Levenberg-Marquardt
        # retracts from it): (state, pivots, basis) or None
        self._linearized = None

    def _robust(self, r):
        s = np.einsum("ni,ni->n", r, r)
        if self.scale_px is None:
            return s, None
        return cauchy(s, self.scale_px)

    def _prior(self, state: State):
        """Gauge residual: the mean log depth of the points, and its derivative by each depth.

        A mean of depths would let most points collapse onto the camera while one recedes.
        """
        z = state.xyz[self._free_points, 2]
        if self.prior_weight == 0.0:  # no prior (held poses fix the gauge), not 0 * log of a negative depth
            return 0.0, np.zeros(len(z))
        with np.errstate(invalid="ignore", divide="ignore"):  # a point at the camera: an infinite cost
            value = self.prior_weight * (np.log(z).sum() / len(z) - np.log(self.depth_target))
            slope = self.prior_weight / (len(z) * z)
        return (value if np.isfinite(value) else np.inf), slope

    def cost(self, state: State) -> float:
        """Robust cost at ``state``; its projection is kept for :meth:`normal_equations` of the
        same state object (a State is not changed in place), until :meth:`forget`."""
        obs = self._sorted
        p = projection(state, self.layout.tree, obs.tuple, obs.whiten, self._rows)
        if not np.isfinite(p.r).all():
            return np.inf
        self._projected = (state, p)
        rho, _ = self._robust(p.r)
        prior, _ = self._prior(state)
        return 0.5 * float(rho.sum() + prior**2)

    def forget(self):
        """Drop the projection kept by :meth:`cost` and the linearization's pivots and bases (a
        caller may change a state's arrays)."""
        self._projected = None
        self._linearized = None

    def retract(self, state: State, delta) -> State:
        """:func:`.bundle_model.retract`, with the pivots and bases of :meth:`normal_equations`
        where ``state`` is the one it was last asked for."""
        if self._linearized is not None and self._linearized[0] is state:
            return retract(state, self.layout, delta, self._linearized[1], self._linearized[2])
        return retract(state, self.layout, delta)

    def normal_equations(self, state: State) -> NormalEquations:
        # silent where a point sits (nearly) at a camera, as a start can triangulate one (seen:
        # missing40 seed 150): its Jacobian rows of ~1/z^2 overflow when squared, the matrices
        # are not finite, no step from them is taken (:meth:`solve`) and Levenberg-Marquardt
        # stays where it is
        with np.errstate(over="ignore", invalid="ignore"):
            return self._normal_equations(state)

    def _normal_equations(self, state: State) -> NormalEquations:
        lay, obs = self.layout, self._sorted
        if self._projected is not None and self._projected[0] is state:
            p = self._projected[1]
        else:
            p = projection(state, lay.tree, obs.tuple, obs.whiten, self._rows)
        self._projected = None
        rho, w = self._robust(p.r)
        # iteratively reweighted: the Jacobian and residual rows scaled by sqrt(w)
        sw = None if w is None else np.sqrt(w)
        j_y = point_jacobian(p, obs.whiten, sw)
        r = p.r if sw is None else p.r * sw[:, None]
        nf, fs, nj, npt = lay.n_frames, lay.frame_size, lay.n_joint_params, lay.n_points
        size = nj + 3 * npt
        # one array per observation row: [jf | jj | r | jp], column ranges as sliced below
        rows = np.empty((len(r), 2, self._width))
        pivots = frame_pivots(state, lay)
        basis = line_bases(state, self._rows.joints) if len(self._rows.joints) else None
        self._linearized = (state, pivots, basis)
        parameter_jacobians(state, lay, self._rows, j_y, p, out=rows, pivots=pivots, basis=basis)
        if lay.smooth_joint:  # its angles move by basis @ c: each coefficient's column, from the angle's
            rows[:, :, fs + nj - lay.n_smooth:fs + nj] = (rows[:, :, 5 + lay.smooth_joint, None]
                                                         * self._smooth_rows[:, None, :])
        rows[:, :, self._held_angles] = 0.0
        rows[:, :, fs + nj] = r
        # frames and joints: one Gram matrix of [jf | jj | r] per frame holds a, the frame-joint
        # coupling, the frame gradient and (summed over frames) the joint block and gradient
        grams = frame_grams(obs.frame, rows[:, :, :fs + nj + 1], len(lay.free_frames))
        free = grams[lay.free_frames]
        a, g_frame = free[:, :fs, :fs], free[:, :fs, -1]
        total = grams.sum(axis=0)
        # points: jp^T [jj | r | jp] summed over each point's rows, one sparse product
        by_point = (self._point_rows.matrix(rows) @ rows.reshape(-1, self._width)[:, fs:]).reshape(npt, 3, -1)
        # and each observation's own jf^T jp (fs, 3) in b
        b_scratch = np.zeros((nf + 1, fs, size))
        b_scratch.reshape(-1)[self._b_index] = (np.swapaxes(rows[:, :, :fs], 1, 2) @ rows[:, :, -3:]).reshape(-1)
        b = b_scratch[:nf]
        b[:, :, :nj] = free[:, :fs, fs:fs + nj]

        c = np.zeros((size, size))
        c[:nj, :nj] = total[fs:fs + nj, fs:fs + nj]
        c.reshape(-1)[self._point_index] = by_point[:, :, -3:].ravel()
        c[nj:, :nj] = by_point[:, :, :nj].reshape(3 * npt, nj)
        c[:nj, nj:] = c[nj:, :nj].T
        g_struct = np.zeros(size)
        g_struct[:nj] = total[fs:fs + nj, -1]
        g_struct[nj:] = by_point[:, :, nj].ravel()
        prior, dprior = self._prior(state)
        c.reshape(-1)[self._depth_index] += np.outer(dprior, dprior).ravel()
        g_struct[nj + 2::3] += dprior * prior
        prior_row = np.zeros(size)
        prior_row[nj + 2::3] = dprior
        return NormalEquations(np.ascontiguousarray(a), b, c, np.ascontiguousarray(g_frame), g_struct,
                               0.5 * float(rho.sum() + prior**2), prior_row)

    def solve(self, ne: NormalEquations, damping: float):
        """Step of ``(H + damping diag(H)) delta = -g``; None where the damped system is singular.

        The frames eliminated (:meth:`_frames_first`) or the points (:meth:`_points_first`),
        whichever costs fewer operations (``self.points_first``); the steps are the same.
        """
        fs = ne.a.shape[1]
        a = ne.a.copy()
        diagonal = a.reshape(len(a), fs * fs)[:, ::fs + 1]  # views of the diagonals (none without free frames)
        # silent on non-finite values (a point at the camera, :meth:`normal_equations`; a
        # damping grown past the float range), as LAPACK is: the step is not finite and
        # Levenberg-Marquardt rejects it
        with np.errstate(all="ignore"):
            diagonal += damping * diagonal + 1e-12
            c_damping = damping * np.diag(ne.c) + 1e-12
            if self.points_first:
                return self._points_first(ne, a, c_damping)
            c = np.array(ne.c, order="F")  # as BLAS wants it
            c.reshape(-1, order="F")[::c.shape[0] + 1] += c_damping
            return self._frames_first(ne, a, c)

    def _frames_first(self, ne: NormalEquations, a, c):
        """With the damped frame blocks ``a`` factored ``a = L L^T``, the reduced matrix is
        ``c - M^T M`` (c the damped structure block) with ``M = L^-1 b`` stacked over the
        frames: one symmetric rank-k update (half a product)."""
        fs, size = a.shape[1], c.shape[0]
        try:
            l_inv = np.linalg.inv(np.linalg.cholesky(a))  # (nF, fs, fs), lower triangular
        except np.linalg.LinAlgError:
            return None
        m = (l_inv @ ne.b).reshape(-1, size)  # (nF fs, S)
        m_g = (l_inv @ ne.g_frame[..., None]).reshape(-1)
        # upper triangle of c - m^T m; m.T is Fortran-ordered, as BLAS wants, without a copy
        reduced = sla.blas.dsyrk(-1.0, m.T, beta=1.0, c=c, trans=0, lower=0, overwrite_c=True)
        rhs = -ne.g_struct + m.T @ m_g
        # LAPACK directly: scipy's cho_factor/cho_solve wrappers cost more than a small factorization
        chol, info = sla.lapack.dpotrf(reduced, lower=False, overwrite_a=True, clean=False)
        if info != 0:
            return None
        d_struct, _ = sla.lapack.dpotrs(chol, rhs, lower=False)
        d_frame = -np.swapaxes(l_inv, 1, 2) @ (m_g + m @ d_struct).reshape(-1, fs, 1)
        return np.concatenate([d_frame.ravel(), d_struct])

    def _points_first(self, ne: NormalEquations, a, c_damping):
        """The points eliminated. Without the gauge prior's rank-one term ``u u^T`` the damped
        matrix couples no two points: with its point blocks factored ``V = L L^T`` (P, 3, 3)
        one by one, the reduced matrix over the frames and joint lines x is ``H_xx - M M^T``
        with ``M = H_xp L^-T`` (one symmetric rank-k update, as :meth:`_frames_first`). The
        prior comes back by Sherman-Morrison, ``(H0 + u u^T)^-1 = H0^-1 - H0^-1 u u^T H0^-1 /
        (1 + u^T H0^-1 u)``: one more right-hand side of the same factorization.
        c_damping: (S,) what the damping adds to the diagonal of the structure block"""
        n_free, fs = a.shape[:2]
        nj, n_points = self.layout.n_joint_params, self.layout.n_points
        n_frame_rows = n_free * fs
        cols = self._point_cols
        u_p = ne.prior_row[cols]
        v = ne.c[cols[:, :, None], cols[:, None, :]] - u_p[:, :, None] * u_p[:, None, :]
        v[:, np.arange(3), np.arange(3)] += c_damping[cols]
        try:
            l_inv = np.linalg.inv(np.linalg.cholesky(v))  # (P, 3, 3), lower triangular
        except np.linalg.LinAlgError:
            return None
        b = ne.b.reshape(n_frame_rows, len(ne.c))
        h_xp = np.concatenate([b[:, nj:], ne.c[:nj, nj:]])  # (n_x, 3 P)
        n_x = len(h_xp)
        # M per point: (P, n_x, 3) @ (P, 3, 3), batched over the points
        m = np.swapaxes(np.swapaxes(h_xp.reshape(n_x, n_points, 3), 0, 1) @ np.swapaxes(l_inv, 1, 2), 0, 1)
        m = m.reshape(n_x, 3 * n_points)
        h_xx = np.zeros((n_x, n_x), order="F")
        frame_rows = np.arange(n_frame_rows).reshape(n_free, fs)
        h_xx[frame_rows[:, :, None], frame_rows[:, None, :]] = a
        h_xx[:n_frame_rows, n_frame_rows:] = b[:, :nj]
        h_xx[n_frame_rows:, n_frame_rows:] = ne.c[:nj, :nj] + np.diag(c_damping[:nj])
        # upper triangle of H_xx - M M^T (m.T is Fortran-ordered, as BLAS wants)
        reduced = sla.blas.dsyrk(-1.0, m.T, beta=1.0, c=h_xx, trans=1, lower=0, overwrite_c=True)
        chol, info = sla.lapack.dpotrf(reduced, lower=False, overwrite_a=True, clean=False)
        if info != 0:
            return None
        # right-hand sides: -g, and the prior's row u (on the points only)
        rhs_x = np.stack([-np.concatenate([ne.g_frame.ravel(), ne.g_struct[:nj]]), np.zeros(n_x)], axis=1)
        rhs_p = np.stack([-ne.g_struct[nj:], ne.prior_row[nj:]], axis=1).reshape(n_points, 3, 2)
        q_p = (l_inv @ rhs_p).reshape(3 * n_points, 2)  # L^-1 rhs_p
        d_x, _ = sla.lapack.dpotrs(chol, rhs_x - m @ q_p, lower=False)
        d_p = np.swapaxes(l_inv, 1, 2) @ (q_p - m.T @ d_x).reshape(n_points, 3, 2)
        step, y = np.concatenate([d_x, d_p.reshape(3 * n_points, 2)]).T
        u = np.concatenate([np.zeros(n_frame_rows), ne.prior_row])
        return step - y * (u @ step) / (1.0 + u @ y)

    def covariance(self, state: State, rcond: float = COVARIANCE_RCOND):
        """Structure covariance (S, S) and per-frame covariance (nF, fs, fs) of (J^T J)^-1.

        The mean-depth prior fixes the scale, so this is the covariance in that gauge; axes and
        angles do not depend on the scale gauge. Pseudo-inverses cut at ``rcond`` relative to
        the largest eigenvalue: a direction the data do not hold (a point without parallax, the
        base points of a static base) gets no variance instead of inverted rounding noise, and
        the caller reports such quantities as undetermined.
        """
        cov_struct, cov_frame, _ = self.covariance_with_angles(state, rcond, angles=False)
        return cov_struct, cov_frame

    def covariance_with_angles(self, state: State, rcond: float = COVARIANCE_RCOND, angles: bool = True):
        """:meth:`covariance` and, with ``angles``, the covariance of each joint's angles across
        the free frames (N, nF, nF) (else None): frames are correlated through the structure
        they share, a joint's angles most through its own line."""
        ne = self.normal_equations(state)
        a_inv = np.linalg.pinv(ne.a, rcond=rcond, hermitian=True)
        a_inv_b = a_inv @ ne.b
        size = ne.b.shape[2]
        reduced = ne.c - ne.b.reshape(-1, size).T @ a_inv_b.reshape(-1, size)
        cov_struct = np.linalg.pinv(reduced, rcond=rcond, hermitian=True)
        # a_inv_b cov a_inv_b^T per frame: one product over all frames, then batched (fs, S) x (S, fs)
        spread = (a_inv_b.reshape(-1, size) @ cov_struct).reshape(a_inv_b.shape)
        cov_frame = a_inv + spread @ np.swapaxes(a_inv_b, 1, 2)
        if not angles:
            return cov_struct, cov_frame, None
        cols = slice(6, self.layout.frame_size)
        # frame f with frame g: a_inv_f delta_fg + (a_inv_b_f cov a_inv_b_g^T), per angle column
        across = np.swapaxes(spread[:, cols], 0, 1) @ np.transpose(a_inv_b[:, cols], (1, 2, 0))
        diagonal = np.einsum("fkk->kf", a_inv[:, cols, cols])
        across[:, np.arange(len(a_inv)), np.arange(len(a_inv))] += diagonal
        return cov_struct, cov_frame, across


@dataclass(frozen=True)
class Solution:
    """state, cost and iterations of a run; converged: it stopped at the minimum (not at its
    iteration limit); damping, nu, ne: where it stands, so that :func:`levenberg_marquardt`
    given them continues it exactly as one longer run would have (None: not to be continued)."""

    state: State
    cost: float
    iterations: int
    converged: bool
    damping: float = 1e-4
    nu: float = 2.0
    ne: NormalEquations | None = None


def predicted_decrease(ne: NormalEquations, delta, damping: float) -> float:
    """Decrease of the cost the Gauss-Newton model predicts for the step ``delta`` of damping
    ``damping``: ``-g.d - d.H d / 2``, which with ``(H + damping D) d = -g`` is
    ``(-g.d + damping d.D d) / 2`` (no product with H needed)."""
    diag = np.concatenate([np.einsum("fii->fi", ne.a).ravel(), np.diag(ne.c)])
    g = np.concatenate([ne.g_frame.ravel(), ne.g_struct])
    return 0.5 * float(-g @ delta + damping * delta @ (diag * delta))


def levenberg_marquardt(problem: Problem, state: State, max_iterations: int = 100,
                        tolerance: float = 1e-6, resume: Solution | None = None) -> Solution:
    """Minimize the problem's cost from ``state``, or continue the unconverged run ``resume``
    of the same problem (its state, damping and linearization; ``state`` is then ignored) for
    up to ``max_iterations`` more iterations: a run of k iterations continued by m is the run
    of k + m (rankings by short runs can stop the poor ones early, :mod:`.bundle`).

    Stops (converged) at an accepted step whose actual and predicted decrease of the cost are
    both below ``tolerance`` times the noise variance per residual (``2 cost / m``, m residual
    coordinates): near the minimum, with the information matrix ``H / sigma^2``, any
    estimate's distance to the minimum in its own standard deviations is at most
    ``sqrt(2 (cost - min) / sigma^2)``, so the stop leaves ~``sqrt(2 tolerance)`` standard
    deviations at worst (and much less for most quantities), while a criterion relative to the
    cost would tighten as the number of observations grows. Also stops when no step decreases
    the cost (rounding).

    The damping follows Nielsen: scaled by ``max(1/3, 1 - (2 rho - 1)^3)`` after a step with
    gain ratio rho (actual over predicted decrease), so it settles where the model holds
    instead of cycling down by 3 and back up by rejected steps.
    """
    try:
        return _levenberg_marquardt(problem, state, max_iterations, tolerance, resume)
    finally:
        problem.forget()  # the caller owns the states now


def _levenberg_marquardt(problem: Problem, state: State, max_iterations: int, tolerance: float,
                         resume: Solution | None) -> Solution:
    if resume is not None and resume.ne is not None:
        state, cost, damping, nu, ne = resume.state, resume.cost, resume.damping, resume.nu, resume.ne
    else:
        damping, nu = 1e-4, 2.0
        ne = problem.normal_equations(state)
        cost = ne.cost
    n_residuals = 2 * len(problem.observed.frame)
    for it in range(1, max_iterations + 1):
        delta = problem.solve(ne, damping)
        if delta is None:
            damping *= nu
            nu *= 2.0
            continue
        candidate = problem.retract(state, delta)
        new_cost = problem.cost(candidate)
        if new_cost < cost:
            predicted = predicted_decrease(ne, delta, damping)
            gain = (cost - new_cost) / predicted if predicted > 0 else 0.0
            small = tolerance * 2.0 * cost / max(n_residuals, 1)
            done = cost - new_cost < small and predicted < small
            state, cost = candidate, new_cost
            damping, nu = max(damping * max(1.0 / 3.0, 1.0 - (2.0 * gain - 1.0) ** 3), 1e-12), 2.0
            if done:
                return Solution(state, cost, it, True, damping, nu)
            ne = problem.normal_equations(state)
        else:
            damping *= nu
            nu *= 2.0
            if damping > 1e12:
                return Solution(state, cost, it, True, damping, nu)
    return Solution(state, cost, max_iterations, False, damping, nu, ne)
