"""Articulated bundle adjustment solver: the block normal equations, the reduced solve and the
covariance against dense linear algebra on the stacked Jacobian, and Levenberg-Marquardt's stop."""

import warnings
from dataclasses import replace

import numpy as np
import pytest

from artsfm.estimate import bundle_model as bm
from artsfm.estimate.bundle_solver import Observed, Problem, levenberg_marquardt
from artsfm.geometry import so3
from artsfm.model import KinematicTree


def _problem(seed, scale_px):
    """A small random problem: a tree of 4 links, 5 frames (frame 0 and 3 fixed), 12 points, one
    joint fixed, observations in random order with some frames seen more than others."""
    rng = np.random.default_rng(seed)
    tree = KinematicTree.from_parent_names([("b", None), ("a", "b"), ("c", "a"), ("d", "b")])
    n_frames, n_points = 5, 12
    axes = rng.normal(size=(4, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    state = bm.State(rot=so3.exp(0.2 * rng.normal(size=(n_frames, 3))), trans=0.2 * rng.normal(size=(n_frames, 3)),
                     angles=0.5 * rng.normal(size=(n_frames, 4)), axes=axes,
                     points_on_axis=0.5 * rng.normal(size=(4, 3)) + [0, 0, 5],
                     xyz=rng.normal(size=(n_points, 3)) + [0, 0, 5])
    layout = bm.Layout(tree, np.array([False, True, True, False, True]), np.array([False, True, False, True]),
                       np.ones(n_points, bool))
    point_link = rng.integers(0, 4, n_points)
    frame = np.repeat(np.arange(n_frames), n_points)
    track = np.tile(np.arange(n_points), n_frames)
    keep = rng.random(len(frame)) < 0.8
    order = rng.permutation(int(keep.sum()))
    frame, track = frame[keep][order], track[keep][order]
    y, _ = bm.project(state, tree, frame, track, point_link[track])
    x = y[:, :2] / y[:, 2:] + 0.01 * rng.normal(size=(len(frame), 2))
    whiten = np.tile(np.array([[500.0, 3.0], [0.0, 510.0]]), (len(frame), 1, 1))
    observed = Observed(frame, track, point_link[track], x, whiten)
    return Problem(layout, observed, scale_px, depth_target=5.0), state


def _dense(problem, state):
    """The stacked weighted Jacobian (rows: 2 per observation, then the prior) and residual."""
    lay, obs = problem.layout, problem.observed
    r, jf, jj, jp = bm.jacobian_blocks(state, lay, obs.tuple, obs.whiten)
    _, w = problem._robust(r)
    sw = np.ones(len(r)) if w is None else np.sqrt(w)
    fs, nf, nj, npt = lay.frame_size, lay.n_frames, lay.n_joint_params, lay.n_points
    jj = jj[:, :, np.repeat(lay.free_lines[1:], 4)]
    jf = jf.copy()
    jf[:, :, 6 + np.nonzero(~lay.free_joints[1:])[0]] = 0.0  # a joint without a line holds its angles
    n = len(r)
    jac = np.zeros((2 * n + 1, nf * fs + nj + 3 * npt))
    fslot, pslot = lay.frame_slot()[obs.frame], lay.point_slot()[obs.track]
    for o in range(n):
        rows = slice(2 * o, 2 * o + 2)
        if fslot[o] >= 0:
            jac[rows, fslot[o] * fs:(fslot[o] + 1) * fs] = sw[o] * jf[o]
        jac[rows, nf * fs:nf * fs + nj] = sw[o] * jj[o]
        jac[rows, nf * fs + nj + 3 * pslot[o]:nf * fs + nj + 3 * pslot[o] + 3] = sw[o] * jp[o]
    prior, dprior = problem._prior(state)
    jac[-1, nf * fs + nj + 2::3] = dprior
    res = np.concatenate([(sw[:, None] * r).ravel(), [prior]])
    return jac, res


def _assembled(ne):
    """The dense normal matrix of the block normal equations ``ne``."""
    nf, fs = ne.a.shape[:2]
    size = nf * fs + len(ne.c)
    blocks = np.zeros((size, size))
    for f in range(nf):
        blocks[f * fs:(f + 1) * fs, f * fs:(f + 1) * fs] = ne.a[f]
    blocks[:nf * fs, nf * fs:] = ne.b.reshape(nf * fs, -1)
    blocks[nf * fs:, :nf * fs] = ne.b.reshape(nf * fs, -1).T
    blocks[nf * fs:, nf * fs:] = ne.c
    return blocks


@pytest.mark.parametrize("points_first", [False, True])
@pytest.mark.parametrize("seed,scale_px,lines_held", [(0, None, False), (1, 2.0, False), (2, None, False),
                                                      (4, 2.0, True)])
def test_normal_equations_and_step_match_dense_linear_algebra(seed, scale_px, lines_held, points_first):
    problem, state = _problem(seed, scale_px)
    if lines_held:  # the free joints' angles free, their lines held (a local adjustment)
        problem = Problem(replace(problem.layout, lines_held=True), problem.observed, scale_px, depth_target=5.0)
        assert problem.layout.n_joint_params == 0 and problem.layout.free_joints.any()
    problem.points_first = points_first  # either elimination gives the same step
    jac, res = _dense(problem, state)
    h, g = jac.T @ jac, jac.T @ res
    ne = problem.normal_equations(state)
    blocks = _assembled(ne)
    np.testing.assert_allclose(blocks, h, rtol=0, atol=1e-10 * np.abs(h).max())
    np.testing.assert_allclose(np.concatenate([ne.g_frame.ravel(), ne.g_struct]), g, rtol=0,
                               atol=1e-10 * np.abs(g).max())
    damping = 1e-3
    damped = h + damping * np.diag(np.diag(h)) + 1e-12 * np.eye(len(h))
    np.testing.assert_allclose(problem.solve(ne, damping), np.linalg.solve(damped, -g), rtol=1e-8, atol=1e-12)
    cost = problem.cost(state)
    assert ne.cost == pytest.approx(cost, rel=1e-12)


def test_covariance_matches_the_dense_inverse():
    problem, state = _problem(3, None)
    jac, _ = _dense(problem, state)
    cov = np.linalg.pinv(jac.T @ jac, rcond=1e-12, hermitian=True)  # the held joint's angle columns are 0
    cov_struct, cov_frame = problem.covariance(state)
    nf, fs = cov_frame.shape[:2]
    np.testing.assert_allclose(cov_struct, cov[nf * fs:, nf * fs:], rtol=1e-6, atol=1e-9 * np.abs(cov).max())
    for f in range(nf):
        block = cov[f * fs:(f + 1) * fs, f * fs:(f + 1) * fs]
        np.testing.assert_allclose(cov_frame[f], block, rtol=1e-6, atol=1e-9 * np.abs(cov).max())
    # each joint's angles across the frames: the dense inverse's entries at its columns
    _, _, across = problem.covariance_with_angles(state)
    n_joints = fs - 6
    assert across.shape == (n_joints, nf, nf)
    for k in range(n_joints):
        cols = np.arange(nf) * fs + 6 + k
        np.testing.assert_allclose(across[k], cov[np.ix_(cols, cols)], rtol=1e-6, atol=1e-9 * np.abs(cov).max())


def test_levenberg_marquardt_stops_at_the_minimum():
    """From a perturbed state it reaches the minimum to within a tiny fraction of the noise:
    a further long run (to rounding) lowers the cost by far less than the noise variance."""
    problem, state = _problem(4, None)
    start = bm.retract(state, problem.layout, 1e-3 * np.random.default_rng(0).normal(size=_dense(problem, state)[0].shape[1]))
    sol = levenberg_marquardt(problem, start, 200)
    assert sol.converged and sol.iterations < 200
    polished = levenberg_marquardt(problem, sol.state, 200, tolerance=0.0)
    sigma2 = 2.0 * sol.cost / (2 * len(problem.observed.frame))
    assert sol.cost - polished.cost < 1e-4 * sigma2


def test_normal_equations_too_large_to_be_finite_stop_no_run_and_warn_nothing():
    """Rows of the Jacobian that overflow when squared (a point nearly at a camera, as a start
    can triangulate one; here an observation fitted exactly, whitened by 1e160) make normal
    equations that are not finite: the run takes no step from them, silently."""
    problem, state = _problem(4, None)
    obs = problem.observed
    k = int(np.nonzero(problem.layout.free_frames[obs.frame])[0][0])
    y, _ = bm.project(state, problem.layout.tree, obs.frame[k:k + 1], obs.track[k:k + 1], obs.link[k:k + 1])
    x, whiten = obs.x.copy(), obs.whiten.copy()
    x[k], whiten[k] = y[0, :2] / y[0, 2], 1e160 * np.eye(2)
    huge = Problem(problem.layout, Observed(obs.frame, obs.track, obs.link, x, whiten), None, depth_target=5.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ne = huge.normal_equations(state)
        sol = levenberg_marquardt(huge, state, 5)
    assert np.isfinite(ne.cost) and not np.isfinite(ne.a).all()
    np.testing.assert_array_equal(sol.state.xyz, state.xyz)


def test_a_joint_that_is_not_free_holds_its_angles():
    """A joint without a free line (undetermined, held rigid) keeps its angles in every frame:
    its link does not turn about the axis it was left with."""
    problem, state = _problem(3, None)
    assert not problem.layout.free_joints[2]
    start = bm.retract(state, problem.layout, 1e-2 * np.random.default_rng(2).normal(size=_dense(problem, state)[0].shape[1]))
    sol = levenberg_marquardt(problem, start, 50)
    np.testing.assert_array_equal(sol.state.angles[:, 2], start.angles[:, 2])
    assert np.abs(sol.state.angles[:, 1] - start.angles[:, 1]).max() > 0


def test_a_continued_run_is_the_longer_run():
    """Stopped after a few iterations and continued, a run ends exactly where one run of as many
    iterations does (the screens' successive halving relies on it)."""
    problem, state = _problem(2, 0.02)
    start = bm.retract(state, problem.layout, 1e-2 * np.random.default_rng(1).normal(size=_dense(problem, state)[0].shape[1]))
    whole = levenberg_marquardt(problem, start, 12)
    part = levenberg_marquardt(problem, start, 3)
    assert not part.converged
    rest = levenberg_marquardt(problem, start, 9, resume=part)
    assert rest.cost == whole.cost and rest.converged == whole.converged
    np.testing.assert_array_equal(rest.state.xyz, whole.state.xyz)
    np.testing.assert_array_equal(rest.state.angles, whole.state.angles)


@pytest.mark.parametrize("points_first", [False, True])
def test_a_problem_without_free_frames_steps_its_structure_alone(points_first):
    """Every frame held (a free link seen in too few frames to free one, as the free-links test
    can ask): the step is the dense one over the joints and points."""
    problem, state = _problem(5, None)
    layout = problem.layout
    held = Problem(bm.Layout(layout.tree, np.zeros_like(layout.free_frames), layout.free_joints, layout.free_points),
                   problem.observed, None, depth_target=5.0)
    held.points_first = points_first
    jac, res = _dense(held, state)
    ne = held.normal_equations(state)
    assert ne.a.shape[0] == 0
    h, g = jac.T @ jac, jac.T @ res
    damped = h + 1e-3 * np.diag(np.diag(h)) + 1e-12 * np.eye(len(h))
    np.testing.assert_allclose(held.solve(ne, 1e-3), np.linalg.solve(damped, -g), rtol=1e-8, atol=1e-12)


def test_held_lines_stay_where_they_are_and_the_angles_move():
    """A layout with its lines held (a local adjustment): the free joints' angles move, their
    lines do not, the held joint keeps its angles too."""
    problem, state = _problem(6, None)
    layout = replace(problem.layout, lines_held=True)
    held = Problem(layout, problem.observed, None, depth_target=5.0)
    start = bm.retract(state, layout, 1e-2 * np.random.default_rng(3).normal(size=_dense(held, state)[0].shape[1]))
    sol = levenberg_marquardt(held, start, 50)
    assert sol.cost < held.cost(start)
    np.testing.assert_array_equal(sol.state.axes, start.axes)
    np.testing.assert_array_equal(sol.state.points_on_axis, start.points_on_axis)
    np.testing.assert_array_equal(sol.state.angles[:, 2], start.angles[:, 2])
    assert np.abs(sol.state.angles[:, 1] - start.angles[:, 1]).max() > 0


def _smooth(problem, joint=1, n_terms=2, seed=4):
    """The problem with ``joint``'s angles moving along a random basis of ``n_terms`` columns."""
    lay = problem.layout
    basis = np.random.default_rng(seed).normal(size=(len(lay.free_frames), n_terms)) * lay.free_frames[:, None]
    layout = replace(lay, free_joints=lay.free_joints & (np.arange(len(lay.tree)) != joint), smooth_joint=joint,
                     smooth_basis=basis)
    return Problem(layout, problem.observed, problem.scale_px, depth_target=5.0)


@pytest.mark.parametrize("points_first", [False, True])
def test_a_smooth_joint_has_the_normal_equations_of_its_retraction_by_central_differences(points_first):
    """A joint whose angles move only along a basis (:mod:`artsfm.estimate.smooth_turn`): its
    line and its coefficients are parameters, and the normal equations and step are those of
    the residuals' Jacobian through :func:`bundle_model.retract`, by central differences."""
    problem, state = _problem(7, None)
    smooth = _smooth(problem)
    lay = smooth.layout
    assert lay.n_smooth == 2 and lay.n_joint_params == 4 * 2 + 2 and lay.free_lines[1] and not lay.free_joints[1]
    smooth.points_first = points_first
    obs = smooth.observed

    def stacked(s):
        return np.concatenate([bm.residuals(s, lay.tree, obs.tuple, obs.whiten).ravel(), [smooth._prior(s)[0]]])

    n, fs = lay.n_frames, lay.frame_size
    size = n * fs + lay.n_joint_params + 3 * lay.n_points
    step = 1e-6
    jac = np.stack([(stacked(bm.retract(state, lay, step * e)) - stacked(bm.retract(state, lay, -step * e))) / (2 * step)
                    for e in np.eye(size)], axis=1)
    held = (np.arange(n)[:, None] * fs + 6 + np.nonzero(~lay.free_joints[1:])[0]).ravel()
    jac[:, held] = 0.0  # a joint without free angles holds them: its frame slots are no parameters
    h, g = jac.T @ jac, jac.T @ stacked(state)
    ne = smooth.normal_equations(state)
    blocks = _assembled(ne)
    np.testing.assert_allclose(blocks, h, rtol=0, atol=1e-6 * np.abs(h).max())
    np.testing.assert_allclose(np.concatenate([ne.g_frame.ravel(), ne.g_struct]), g, rtol=0, atol=1e-6 * np.abs(g).max())
    damped = blocks + 1e-3 * np.diag(np.diag(blocks)) + 1e-12 * np.eye(len(h))
    g_exact = np.concatenate([ne.g_frame.ravel(), ne.g_struct])
    np.testing.assert_allclose(smooth.solve(ne, 1e-3), np.linalg.solve(damped, -g_exact), rtol=1e-7, atol=1e-12)


def test_a_smooth_joint_turns_along_its_basis_alone():
    """Adjusted, the smooth joint's angles change by a combination of its basis' columns (none
    in the frames that are not free), and the cost falls."""
    problem, state = _problem(8, None)
    smooth = _smooth(problem, n_terms=3, seed=5)
    sol = levenberg_marquardt(smooth, state, 50)
    assert sol.cost < smooth.cost(state)
    change = sol.state.angles[:, 1] - state.angles[:, 1]
    basis = smooth.layout.smooth_basis
    coefficients, *_ = np.linalg.lstsq(basis, change, rcond=None)
    np.testing.assert_allclose(basis @ coefficients, change, atol=1e-12)
    assert np.abs(change).max() > 1e-6
    np.testing.assert_array_equal(sol.state.angles[:, 2], state.angles[:, 2])
