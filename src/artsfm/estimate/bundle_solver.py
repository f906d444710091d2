"""Levenberg-Marquardt for articulated bundle adjustment, with the frames eliminated.

The normal equations couple every frame's 6 + N parameters only to the structure (joint lines
and points), never to another frame, so the frames are eliminated block by block and the
reduced system over the structure is solved densely; one BLAS product forms it. The global
scale is fixed by a prior on the mean depth of the points (the only gauge left once the
reference frame is the identity).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from .bundle_model import Layout, State, jacobian_blocks, residuals, retract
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
    block; g_frame (nF, fs), g_struct (S,); cost: robust cost at the linearization point
    """

    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    g_frame: np.ndarray
    g_struct: np.ndarray
    cost: float


# Below this, relative to the largest, an eigenvalue of the (reduced) information matrix is a
# direction the data do not hold (rounding of an exact null direction sits near 1e-15); the
# informative directions of the benchmark scenes sit above 1e-6.
COVARIANCE_RCOND = 1e-10


def _segment_sum(index, values, n_segments) -> np.ndarray:
    """Sum of ``values`` (n, ...) by ``index`` (n,) into (n_segments, ...), via a sparse product."""
    if len(index) == 0:
        return np.zeros((n_segments,) + values.shape[1:])
    ind = sp.csr_matrix((np.ones(len(index)), (index, np.arange(len(index)))), shape=(n_segments, len(index)))
    return (ind @ values.reshape(len(index), -1)).reshape((n_segments,) + values.shape[1:])


class Problem:
    """One bundle adjustment problem: layout, observations, robust scale and the depth prior."""

    def __init__(self, layout: Layout, observed: Observed, scale_px: float | None, depth_target: float,
                 prior_weight: float = 1e3):
        self.layout = layout
        self.observed = observed
        self.scale_px = scale_px  # None: plain least squares
        self.depth_target = depth_target
        self.prior_weight = prior_weight
        self.frame_slot = layout.frame_slot()[observed.frame]
        self.point_slot = layout.point_slot()[observed.track]
        free_joint_columns = np.repeat(layout.free_joints[1:], 4)
        self.joint_columns = np.nonzero(free_joint_columns)[0]

    def _robust(self, r):
        s = np.einsum("ni,ni->n", r, r)
        if self.scale_px is None:
            return s, np.ones_like(s)
        return cauchy(s, self.scale_px)

    def _prior(self, state: State):
        """Gauge residual: the mean log depth of the points, and its derivative by each depth.

        A mean of depths would let most points collapse onto the camera while one recedes.
        """
        z = state.xyz[self.layout.free_points, 2]
        with np.errstate(invalid="ignore", divide="ignore"):
            value = self.prior_weight * (np.mean(np.log(z)) - np.log(self.depth_target))
        return (value if np.isfinite(value) else np.inf), self.prior_weight / (len(z) * z)

    def cost(self, state: State) -> float:
        r = residuals(state, self.layout.tree, self.observed.tuple, self.observed.whiten)
        if not np.isfinite(r).all():
            return np.inf
        rho, _ = self._robust(r)
        prior, _ = self._prior(state)
        return 0.5 * float(rho.sum() + prior**2)

    def normal_equations(self, state: State) -> NormalEquations:
        lay, obs = self.layout, self.observed
        r, jf, jj, jp = jacobian_blocks(state, lay, obs.tuple, obs.whiten)
        rho, w = self._robust(r)
        sw = np.sqrt(w)[:, None, None]
        r, jf, jj, jp = r * sw[:, :, 0], jf * sw, jj[:, :, self.joint_columns] * sw, jp * sw
        nf, fs, nj, npt = lay.n_frames, lay.frame_size, lay.n_joint_params, lay.n_points
        size = nj + 3 * npt
        in_frame = self.frame_slot >= 0
        fslot, pslot = self.frame_slot[in_frame], self.point_slot[in_frame]
        jf_, jj_, jp_, r_ = jf[in_frame], jj[in_frame], jp[in_frame], r[in_frame]
        a = _segment_sum(fslot, np.einsum("nki,nkj->nij", jf_, jf_), nf)
        g_frame = _segment_sum(fslot, np.einsum("nki,nk->ni", jf_, r_), nf)
        b = np.zeros((nf, fs, size))
        b[:, :, :nj] = _segment_sum(fslot, np.einsum("nki,nkj->nij", jf_, jj_), nf)
        b_points = b[:, :, nj:].reshape(nf, fs, npt, 3)
        b_points[fslot, :, pslot, :] = np.einsum("nki,nkj->nij", jf_, jp_)
        b[:, :, nj:] = b_points.reshape(nf, fs, 3 * npt)

        c = np.zeros((size, size))
        jj_all = jj.reshape(jj.shape[0] * jj.shape[1], nj)  # nj may be 0: a rigid problem
        c[:nj, :nj] = jj_all.T @ jj_all
        cp = _segment_sum(self.point_slot, np.einsum("nki,nkj->nij", jp, jp), npt)  # (P, 3, 3)
        idx = nj + 3 * np.arange(npt)[:, None] + np.arange(3)
        c[idx[:, :, None], idx[:, None, :]] = cp
        cjp = _segment_sum(self.point_slot, np.einsum("nki,nkj->nij", jp, jj), npt)  # (P, 3, nj)
        c[nj:, :nj] = cjp.reshape(3 * npt, nj)
        c[:nj, nj:] = c[nj:, :nj].T
        g_struct = np.zeros(size)
        g_struct[:nj] = np.einsum("nki,nk->i", jj, r)
        g_struct[nj:] = _segment_sum(self.point_slot, np.einsum("nki,nk->ni", jp, r), npt).ravel()
        prior, dprior = self._prior(state)
        z_cols = nj + 3 * np.arange(npt) + 2
        c[np.ix_(z_cols, z_cols)] += np.outer(dprior, dprior)
        g_struct[z_cols] += dprior * prior
        return NormalEquations(a, b, c, g_frame, g_struct, 0.5 * float(rho.sum() + prior**2))

    def solve(self, ne: NormalEquations, damping: float):
        """Step of ``(H + damping diag(H)) delta = -g``; None where the damped system is singular."""
        fs = ne.a.shape[1]
        a = ne.a + damping * np.einsum("fii->fi", ne.a)[:, :, None] * np.eye(fs) + 1e-12 * np.eye(fs)
        c = ne.c + damping * np.diag(np.diag(ne.c)) + 1e-12 * np.eye(len(ne.c))
        try:
            a_inv_b = np.linalg.solve(a, ne.b)  # (nF, fs, S)
            a_inv_g = np.linalg.solve(a, ne.g_frame[..., None])[..., 0]
            flat_b = ne.b.reshape(-1, ne.b.shape[2])
            reduced = c - flat_b.T @ a_inv_b.reshape(-1, ne.b.shape[2])
            rhs = -ne.g_struct + np.einsum("fks,fk->s", ne.b, a_inv_g)
            chol = np.linalg.cholesky(reduced)
        except np.linalg.LinAlgError:
            return None
        d_struct = np.linalg.solve(chol.T, np.linalg.solve(chol, rhs))
        d_frame = -a_inv_g - np.einsum("fks,s->fk", a_inv_b, d_struct)
        return np.concatenate([d_frame.ravel(), d_struct])

    def covariance(self, state: State, rcond: float = COVARIANCE_RCOND):
        """Structure covariance (S, S) and per-frame covariance (nF, fs, fs) of (J^T J)^-1.

        The mean-depth prior fixes the scale, so this is the covariance in that gauge; axes and
        angles do not depend on the scale gauge. Pseudo-inverses cut at ``rcond`` relative to
        the largest eigenvalue: a direction the data do not hold (a point without parallax, the
        base points of a static base) gets no variance instead of inverted rounding noise, and
        the caller reports such quantities as undetermined.
        """
        ne = self.normal_equations(state)
        a_inv = np.linalg.pinv(ne.a, rcond=rcond, hermitian=True)
        a_inv_b = a_inv @ ne.b
        size = ne.b.shape[2]
        reduced = ne.c - ne.b.reshape(-1, size).T @ a_inv_b.reshape(-1, size)
        cov_struct = np.linalg.pinv(reduced, rcond=rcond, hermitian=True)
        cov_frame = a_inv + np.einsum("fis,st,fjt->fij", a_inv_b, cov_struct, a_inv_b)
        return cov_struct, cov_frame


@dataclass(frozen=True)
class Solution:
    state: State
    cost: float
    iterations: int
    converged: bool


def levenberg_marquardt(problem: Problem, state: State, max_iterations: int = 100,
                        tolerance: float = 1e-10) -> Solution:
    """Minimize the problem's cost from ``state``; stops when the relative decrease < tolerance."""
    damping, nu = 1e-4, 2.0
    ne = problem.normal_equations(state)
    cost = ne.cost
    for it in range(1, max_iterations + 1):
        delta = problem.solve(ne, damping)
        if delta is None:
            damping *= nu
            nu *= 2.0
            continue
        candidate = retract(state, problem.layout, delta)
        new_cost = problem.cost(candidate)
        if new_cost < cost:
            decrease = (cost - new_cost) / max(cost, 1e-300)
            state, cost = candidate, new_cost
            damping, nu = max(damping / 3.0, 1e-12), 2.0
            if decrease < tolerance:
                return Solution(state, cost, it, True)
            ne = problem.normal_equations(state)
        else:
            damping *= nu
            nu *= 2.0
            if damping > 1e12:
                return Solution(state, cost, it, True)
    return Solution(state, cost, max_iterations, False)
