"""Articulated bundle adjustment: Jacobian, exactness, robustness, uncertainty."""

from dataclasses import replace

import numpy as np
import pytest
from scipy.stats import chi2

from artsfm.estimate import bundle, bundle_fit, bundle_model as bm, bundle_search, bundle_select, robust
from artsfm.estimate.bundle import BundleOptions, reconstruct_ba
from artsfm.estimate.bundle_solver import Problem, levenberg_marquardt
from artsfm.estimate.keyframes import interpolated
from artsfm.estimate.model_check import FREE_LINKS_P
from artsfm.estimate.paper import reconstruct_paper
from artsfm.estimate.sparse_links import TURN_SIGNIFICANCE
from artsfm.evaluate import evaluate
from artsfm.geometry import so3
from artsfm.model import KinematicTree
from artsfm.observations import Observations
from artsfm.result import Result
from artsfm.simulate import SceneConfig, simulate_paper, simulate_scene


def _random_problem(seed):
    rng = np.random.default_rng(seed)
    tree = KinematicTree.from_parent_names([("b", None), ("a", "b"), ("c", "a"), ("d", "b")])
    n_frames, n_points = 4, 10
    axes = rng.normal(size=(4, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    state = bm.State(rot=so3.exp(0.2 * rng.normal(size=(n_frames, 3))), trans=0.2 * rng.normal(size=(n_frames, 3)),
                     angles=0.5 * rng.normal(size=(n_frames, 4)), axes=axes,
                     points_on_axis=0.5 * rng.normal(size=(4, 3)) + [0, 0, 5], xyz=rng.normal(size=(n_points, 3)) + [0, 0, 5])
    layout = bm.Layout(tree, np.array([False, True, True, True]), np.array([False, True, True, True]), np.ones(n_points, bool))
    n = 30
    obs = (rng.integers(0, n_frames, n), rng.integers(0, n_points, n), rng.integers(0, 4, n), 0.1 * rng.normal(size=(n, 2)))
    whiten = np.tile(np.array([[500.0, 3.0], [0.0, 510.0]]), (n, 1, 1))
    return tree, state, layout, obs, whiten


@pytest.mark.parametrize("seed", range(3))
def test_jacobian_matches_central_differences(seed):
    tree, state, layout, obs, whiten = _random_problem(seed)
    _, jf, jj, jp = bm.jacobian_blocks(state, layout, obs, whiten)
    fs, nf, nj = layout.frame_size, layout.n_frames, layout.n_joint_params
    slot = layout.frame_slot()
    n = len(obs[0])
    jac = np.zeros((2 * n, nf * fs + nj + 3 * layout.n_points))
    for o in range(n):
        rows = slice(2 * o, 2 * o + 2)
        if slot[obs[0][o]] >= 0:
            jac[rows, slot[obs[0][o]] * fs:(slot[obs[0][o]] + 1) * fs] = jf[o]
        jac[rows, nf * fs:nf * fs + nj] = jj[o]
        p = nf * fs + nj + 3 * obs[1][o]
        jac[rows, p:p + 3] = jp[o]
    h = 1e-6

    def f(d):
        return bm.residuals(bm.retract(state, layout, d), tree, obs, whiten).ravel()

    num = np.stack([(f(e) - f(-e)) / (2 * h) for e in np.eye(jac.shape[1]) * h], axis=1)
    np.testing.assert_allclose(jac, num, atol=1e-6 * np.abs(num).max())


def test_robust_helpers():
    rng = np.random.default_rng(0)
    r = rng.normal(scale=2.0, size=(20000, 2))
    assert robust.noise_scale(r) == pytest.approx(2.0, rel=0.03)
    track = np.repeat(np.arange(4), 5)
    out = np.zeros(20, bool)
    out[15:18] = True  # track 3: 3 of 5 outliers
    np.testing.assert_array_equal(robust.outlier_tracks(track, out, 5), [False, False, False, True, False])


@pytest.mark.parametrize("scene", ["paper", "chain", "tree"])
def test_noise_free_scenes_are_recovered_exactly(scene):
    sc = {"paper": lambda: simulate_paper(0, structure_noise_px=0.0, motion_noise_px=0.0),
          "chain": lambda: simulate_scene(SceneConfig(n_links=3, noise_px=0.0), 0),
          "tree": lambda: simulate_scene(SceneConfig(n_links=5, topology="tree", noise_px=0.0, n_frames=10), 1)}[scene]()
    result = reconstruct_ba(sc.observations, sc.camera, sc.tree)
    assert result.ok, result.message
    ev = evaluate(result, sc.truth)
    assert not ev.missing_frames
    assert np.deg2rad(ev.angle_rmse_deg) < 1e-7
    assert max(j.axis_error_deg for j in ev.joints) < 1e-5
    assert result.diagnostics["outlier_observations"] == 0
    assert result.diagnostics["reprojection_rmse_px"] < 1e-6
    assert result.diagnostics["competing_fits"] == []  # noise free: any other fit costs many noise variances more
    # no start can end below an exact fit: none of the top-down starts, refits or reversals is made
    assert result.diagnostics["free_links_test"]["p_value"] is None
    assert not any(word in name for name in result.diagnostics["initializations_tried"]
                   for word in ("top-down", "refit", "reversal"))


@pytest.mark.parametrize("seed", range(3))
def test_bundle_adjustment_beats_the_paper_method_on_its_protocol(seed):
    sc = simulate_paper(seed)
    ba = evaluate(reconstruct_ba(sc.observations, sc.camera, sc.tree), sc.truth)
    paper = evaluate(reconstruct_paper(sc.observations, sc.camera, sc.tree), sc.truth)
    assert ba.angle_rmse_deg < paper.angle_rmse_deg


def _perturbed_truth(sc, seed):
    """The truth moved off by a few degrees and percent: a start inside the right basin."""
    rng = np.random.default_rng(seed)
    truth = sc.truth
    axes = truth.joint_axis.copy()
    axes[1:] = np.einsum("lij,lj->li", so3.exp(0.03 * rng.normal(size=(len(axes) - 1, 3))), axes[1:])
    return replace(truth, joint_axis=axes,
                   angles=truth.angles + np.where(np.arange(len(truth.frames))[:, None] > 0, 0.03, 0.0),
                   points=truth.points * (1 + 0.02 * rng.normal(size=truth.points.shape)))


def test_gross_outliers_are_found_and_do_not_pull_the_solution():
    clean = simulate_scene(SceneConfig(n_links=3, noise_px=1.0, points_per_link=20), 3)
    dirty = simulate_scene(SceneConfig(n_links=3, noise_px=1.0, points_per_link=20, outlier_fraction=0.1), 3)
    options = BundleOptions()
    r_clean, _ = bundle.adjust(_perturbed_truth(clean, 0), clean.observations, clean.camera, clean.tree, options)
    r_dirty, _ = bundle.adjust(_perturbed_truth(dirty, 0), dirty.observations, dirty.camera, dirty.tree, options)
    injected = int(dirty.outlier.sum())
    found = r_dirty.diagnostics["outlier_observations"]
    assert 0.8 * injected <= found <= 1.3 * injected
    e_clean, e_dirty = evaluate(r_clean, clean.truth), evaluate(r_dirty, dirty.truth)
    assert e_dirty.angle_rmse_deg < 2.0 * e_clean.angle_rmse_deg + 0.2


def test_the_final_least_squares_runs_to_convergence_past_the_robust_runs_cap():
    sc = simulate_scene(SceneConfig(n_links=3, noise_px=1.0, points_per_link=10), 0)
    start = _perturbed_truth(sc, 0)
    capped, _ = bundle.adjust(start, sc.observations, sc.camera, sc.tree, BundleOptions(max_iterations=1, final_iterations=1))
    assert not capped.diagnostics["converged"]
    going_on = BundleOptions(max_iterations=1, final_iterations=500)
    full, _ = bundle.adjust(start, sc.observations, sc.camera, sc.tree, going_on)
    assert full.diagnostics["converged"]
    usual, _ = bundle.adjust(start, sc.observations, sc.camera, sc.tree)
    assert usual.diagnostics["converged"]
    # the same minimum as from robust runs of the usual length (their inliers the same here)
    assert full.diagnostics["inlier_observations"] == usual.diagnostics["inlier_observations"]
    np.testing.assert_allclose(full.angles, usual.angles, atol=1e-5)
    # a fit far above the noise the per-link fits saw is in a wrong basin: not gone on with
    noisier = replace(start, diagnostics={**start.diagnostics, "per_link_noise_px": 0.01})
    left, _ = bundle.adjust(noisier, sc.observations, sc.camera, sc.tree, going_on)
    assert not left.diagnostics["converged"] and left.diagnostics["noise_px"] > 2 * 0.01


def test_the_answer_is_continued_to_its_minimum_on_what_it_keeps(monkeypatch):
    sc = simulate_scene(SceneConfig(n_links=3, noise_px=1.0, points_per_link=10, outlier_fraction=0.05), 0)
    obs = sc.observations
    start = _perturbed_truth(sc, 0)
    capped, _ = bundle.adjust(start, obs, sc.camera, sc.tree, BundleOptions(max_iterations=2, final_iterations=2))
    d = capped.diagnostics
    assert not d["converged"] and d["outlier_observations"] > 0
    d["initialization"] = "a start"  # the search's report stays as it was
    done = bundle._converged(capped, obs, sc.camera, sc.tree, BundleOptions())
    dd = done.diagnostics
    assert dd["converged"] and dd["iterations"] > d["iterations"] and dd["initialization"] == "a start"
    # no robust run: the observations it left out stay out, none more
    assert dd["outlier_observation_ids"] == d["outlier_observation_ids"]
    assert dd["inlier_observations"] == d["inlier_observations"]
    assert dd["noise_px"] < d["noise_px"]
    # the minimum of plain least squares over what it keeps
    kept = bundle._kept_by(capped, obs)
    plain, _ = bundle.adjust(start, kept, sc.camera, sc.tree, BundleOptions(robust=False, final_iterations=500))
    assert plain.diagnostics["converged"]
    np.testing.assert_allclose(done.angles, plain.angles, atol=1e-5)
    np.testing.assert_allclose(done.angles_std, plain.angles_std, rtol=1e-3)
    assert bundle._converged(capped, obs, sc.camera, sc.tree, BundleOptions(answer_iterations=50)) is capped
    assert bundle._converged(plain, kept, sc.camera, sc.tree, BundleOptions()) is plain
    # the search's answer is what reconstruct_ba continues
    monkeypatch.setattr(bundle, "_searched", lambda *args, **kwargs: capped)
    np.testing.assert_array_equal(reconstruct_ba(obs, sc.camera, sc.tree).angles, done.angles)
    # a continuation that pushes points the answer kept out of the data's reach is not taken
    pushed = replace(done, diagnostics={**dd, "depth_not_observable": [capped.point_tracks[0]]})
    monkeypatch.setattr(bundle, "_adjusted_or_none", lambda *args: (pushed, None, None))
    assert bundle._converged(capped, obs, sc.camera, sc.tree, BundleOptions()) is capped


def test_points_pushed_far_in_depth_are_left_out_of_the_answer_in_its_gauge():
    sc = simulate_scene(SceneConfig(n_links=3, noise_px=1.0, points_per_link=10), 0)
    truth = replace(sc.truth, diagnostics={"depth_not_observable": ["x"]}, point_std=np.full(3, 0.01))
    assert bundle._without_receded(truth) is truth
    points = truth.points.copy()
    far = int(np.nonzero(truth.point_links == 2)[0][0])
    points[far] *= 1e4  # along its ray from the reference camera: the same images
    out = bundle._without_receded(replace(truth, points=points))
    keep = np.arange(len(points)) != far
    assert out.diagnostics["depth_not_observable"] == ["x", truth.point_tracks[far]]
    assert out.point_tracks == tuple(np.array(truth.point_tracks)[keep])
    np.testing.assert_array_equal(out.point_links, truth.point_links[keep])
    assert np.median(out.points[:, 2]) == pytest.approx(1.0)
    factor = np.median(out.points[:, 2]) / np.median(truth.points[keep, 2])
    np.testing.assert_allclose(out.points, truth.points[keep] * factor)
    np.testing.assert_allclose(out.base_translation, truth.base_translation * factor)
    np.testing.assert_allclose(out.point_std, 0.01 * factor)
    np.testing.assert_array_equal(out.angles, truth.angles)
    # the joint point of the link that lost a point: on its axis, across from its kept points' centre
    n, q = truth.joint_axis[2], out.joint_point[2] / factor
    np.testing.assert_allclose(np.cross(q - truth.joint_point[2], n), 0.0, atol=1e-12)
    assert (truth.points[keep & (truth.point_links == 2)].mean(axis=0) - q) @ n == pytest.approx(0.0, abs=1e-12)
    np.testing.assert_allclose(out.joint_point[1], truth.joint_point[1] * factor)


def test_angle_uncertainty_is_calibrated():
    """About 68% of the angle errors inside one standard deviation (Gaussian noise, from a start
    in the right basin so the test is about the covariance, not the initialization)."""
    z = []
    for seed in range(4):
        sc = simulate_scene(SceneConfig(n_links=3, noise_px=1.0, points_per_link=15), 10 + seed)
        result, _ = bundle.adjust(_perturbed_truth(sc, seed), sc.observations, sc.camera, sc.tree,
                                   BundleOptions(robust=False))
        ev = evaluate(result, sc.truth)
        sign = np.array([-1.0 if j.flipped else 1.0 for j in ev.joints])
        moving = np.arange(1, len(result.frames))
        err = result.angles[moving, 1:] * sign - sc.truth.angles[moving, 1:]
        z.append((err / result.angles_std[moving, 1:]).ravel())
    inside = np.mean(np.abs(np.concatenate(z)) < 1.0)
    assert 0.5 < inside < 0.85


def test_a_joint_that_never_moves_is_reported_undetermined():
    sc = simulate_scene(SceneConfig(n_links=3, noise_px=0.5), 2)
    truth = sc.truth
    frozen = truth.angles.copy()
    frozen[:, 2] = 0.0
    # re-render the observations with the last joint frozen

    still = replace(truth, angles=frozen)
    poses = still.link_poses()
    frames, uv = sc.observations.dense()
    link = truth.point_links
    g = poses[:, link]
    y = np.einsum("fpij,pj->fpi", g[..., :3, :3], truth.points) + g[..., :3, 3]
    rng = np.random.default_rng(0)
    uv_new = sc.camera.project(y) + rng.normal(scale=0.5, size=y.shape[:2] + (2,))
    order = [sc.observations.track_ids.index(t) for t in truth.point_tracks]
    dense = np.full_like(uv, np.nan)
    dense[:, order] = np.where(np.isfinite(uv[:, order]), uv_new, np.nan)
    obs = Observations.from_dense(frames, dense, sc.observations.track_ids, sc.observations.track_links)
    result, _ = bundle.adjust(still, obs, sc.camera, sc.tree, BundleOptions())
    assert np.isnan(result.joint_axis[2]).all()
    assert "not determined" in result.joint_reason[2]
    assert np.isfinite(result.joint_axis[1]).all()
    # not held where asked (an extension over some frames leaves it to the adjustment over all)
    wobbly = frozen.copy()
    wobbly[1:, 2] = rng.normal(scale=0.02, size=len(wobbly) - 1)
    free, _ = bundle.adjust(replace(still, angles=wobbly), obs, sc.camera, sc.tree, BundleOptions(hold_still=False))
    assert free.joint_reason[2] is None and np.isfinite(free.joint_axis[2]).all()
    assert np.nanmax(np.abs(free.angles[:, 2])) < np.radians(5.0)


def test_a_still_joint_fitted_turning_by_an_offset_is_held_by_the_angles_covariance_across_frames():
    """A joint that never turns, started turning by a common offset about a wrong axis: each
    angle alone is several sigmas from 0, all of them together, through the line they share,
    are not (still-joint seed 2: the Wald test on the diagonal alone kept it turning, 2-7 deg)."""
    sc = simulate_scene(SceneConfig(n_links=3, still_joints=(2,)), 2)
    truth = sc.truth
    axis, point = truth.joint_axis.copy(), truth.joint_point.copy()
    axis[2], point[2] = (0.6, 0.0, 0.8), truth.joint_point[1]
    angles = truth.angles.copy()
    angles[1:, 2] = np.radians(3.0)
    start = replace(truth, joint_axis=axis, joint_point=point, angles=angles, joint_reason=(None,) * 3)
    result, _ = bundle.adjust(start, sc.observations, sc.camera, sc.tree)
    assert np.isnan(result.joint_axis[2]).all() and "Wald statistic" in result.joint_reason[2]
    assert result.joint_reason[1] is None
    assert set(result.diagnostics["turn_test"]) == {"link1"}  # the joints it turns
    test = result.diagnostics["turn_test"]["link1"]
    assert test["statistic"] > 10 * test["threshold"]


def test_a_turning_joint_the_wald_test_would_hold_is_kept_turning_by_its_cost():
    # 4 px of noise, joint 1 turning 28 deg: the Wald statistic of its angles is 37.9 against 43.8,
    # but held, the fit costs more than the joint's turn threshold
    sc = simulate_scene(SceneConfig(n_links=3, noise_px=4.0), 18)
    result, _ = bundle.adjust(sc.truth, sc.observations, sc.camera, sc.tree)
    assert result.joint_reason == (None, None, None)
    assert np.ptp(result.angles[:, 1]) > np.radians(15.0)


def test_the_cost_of_holding_joints_is_tested_against_their_parameters():
    r_turning = np.ones((100, 2))
    threshold = chi2.ppf(TURN_SIGNIFICANCE, 24)  # 4 + 20 angles
    assert not bundle_fit._turn_shows(np.sqrt(1.0 + (threshold - 1.0) / 200.0) * r_turning, r_turning, 1.0, 24)
    assert bundle_fit._turn_shows(np.sqrt(1.0 + (threshold + 1.0) / 200.0) * r_turning, r_turning, 1.0, 24)


def test_an_angle_no_inlier_observation_holds_is_nan_and_listed():
    """Frames where no track of link2 is seen: its joint's angle there is NaN, never a guess,
    and diagnostics.angles_not_observed says which frames."""
    sc = simulate_scene(SceneConfig(n_links=3, points_per_link=8, n_frames=10, noise_px=0.5), 4)
    obs = sc.observations
    link2 = np.array([obs.track_links[t] == "link2" for t in obs.track])
    keep = ~(link2 & np.isin(obs.frame, [5, 6, 7]))
    cut = Observations(obs.frame[keep], obs.track[keep], obs.uv[keep], obs.track_ids, obs.track_links)
    result, _ = bundle.adjust(sc.truth, cut, sc.camera, sc.tree)
    j = result.tree.index("link2")
    rows = np.isin(result.frames, [5, 6, 7])
    assert np.isnan(result.angles[rows, j]).all() and np.isfinite(result.angles[~rows, j]).all()
    assert result.diagnostics["angles_not_observed"] == {"link2": [5, 6, 7]}


def test_a_start_far_above_the_best_is_left_after_its_first_robust_run():
    sc = simulate_scene(SceneConfig(n_links=3, noise_px=1.0, n_frames=10), 4)
    start = bundle_fit._prepare(_perturbed_truth(sc, 0), sc.observations, sc.camera, sc.tree)
    attempts = []
    bundle_search._run("first", start, sc.observations, BundleOptions(), attempts)
    (_, result, cost), = attempts
    assert result is not None
    # a later start is compared with the best finished one: far above it, it is left
    bundle_search._run("later", start, sc.observations, BundleOptions(), attempts, best_cost=cost / 10.0)
    name, left, why = attempts[-1]
    assert name == "later" and left is None
    assert why.startswith("left after its first robust run") and "1.5 times the best start's" in why
    # within the ratio it runs to the end, and without a ratio always
    for options, best in ((BundleOptions(), cost), (BundleOptions(abandon_ratio=None), cost / 10.0)):
        bundle_search._run("again", start, sc.observations, options, attempts, best_cost=best)
        assert attempts[-1][1] is not None


def test_a_start_clearly_above_the_limit_is_left_in_its_first_robust_run(monkeypatch):
    sc = simulate_scene(SceneConfig(n_links=3, noise_px=1.0, n_frames=10), 4)
    wrong = 0.4 * np.random.default_rng(2).normal(size=sc.truth.angles.shape)
    start = bundle_fit._prepare(replace(sc.truth, angles=sc.truth.angles + np.where(np.arange(10)[:, None] > 0, wrong, 0.0)),
                            sc.observations, sc.camera, sc.tree)
    scale = robust.noise_scale(bm.residuals(start.state, sc.tree, start.observed.tuple, start.observed.whiten))

    def problem():
        return Problem(start.layout, start.observed, scale, start.depth)

    whole = levenberg_marquardt(problem(), start.state, 50, bundle_fit.ROBUST_TOLERANCE)
    assert whole.converged and whole.iterations > 4
    monkeypatch.setattr(bundle_fit, "EARLY_CHECK_FROM", 2)
    monkeypatch.setattr(bundle_fit, "EARLY_CHECK_EVERY", 1)
    # checked on the way, the run is the uninterrupted one
    checked = bundle_fit._first_run(start, problem(), start.state, start.observed, 50, np.inf)
    assert checked.iterations == whole.iterations and checked.cost == whole.cost
    assert np.array_equal(checked.state.angles, whole.state.angles) and np.array_equal(checked.state.xyz, whole.state.xyz)
    # above the margin times the limit after 2 iterations it is left there, below it goes on
    two = levenberg_marquardt(problem(), start.state, 2, bundle_fit.ROBUST_TOLERANCE)
    at_two = bundle_fit._robust_cost(start, two.state, start.observed)
    final = bundle_fit._robust_cost(start, whole.state, start.observed)
    assert at_two > 2.0 * final
    with pytest.raises(bundle_fit._Abandoned) as left:
        bundle_fit._first_run(start, problem(), start.state, start.observed, 50, 0.99 * at_two / bundle_fit.EARLY_ABANDON_MARGIN)
    assert left.value.iterations == 2 and left.value.cost == pytest.approx(at_two)
    assert bundle_fit._first_run(start, problem(), start.state, start.observed, 50, at_two).cost == whole.cost
    # through a full adjustment, with why
    attempts = []
    bundle_search._run("later", start, sc.observations, BundleOptions(), attempts,
                best_cost=0.99 * at_two / bundle_fit.EARLY_ABANDON_MARGIN / 1.5)
    assert attempts[-1][1] is None
    assert attempts[-1][2].startswith("left after 2 iterations of its first robust run: robust cost")
    assert "above 1.3 x 1.5 times the best start's" in attempts[-1][2]


def test_the_starts_left_out_are_listed_with_why():
    sc = simulate_scene(SceneConfig(n_links=3, noise_px=1.0, n_frames=10), 4)
    result = reconstruct_ba(sc.observations, sc.camera, sc.tree, options=BundleOptions(adjusted_starts=1))
    d = result.diagnostics
    assert d["initializations_tried"] == [d["initialization"]]
    left = d["initializations_left"]
    assert left, "the scene has several closed-form starts"
    # (the depth reversals of the answer are adjusted whatever their screened cost, and left
    # after their first robust run where it is above the answer's)
    assert all(item["why"].startswith("left after " if "depth reversal" in item["initialization"]
                                      else "left out: a higher cost") for item in left)
    assert d["initialization"] not in [item["initialization"] for item in left]


def _tested(p_value):
    result = Result.failure(KinematicTree(("b", "a"), (-1, 0)), 0, "stand-in")
    result.diagnostics["free_links_test"] = {"p_value": p_value}
    return result


def test_the_cheapest_fit_the_free_links_test_accepts_is_chosen_else_the_cheapest():
    attempts = [("wrong", _tested(1e-9), 10.0), ("left", None, "why"), ("right", _tested(0.2), 12.0),
                ("dearer", _tested(0.5), 15.0)]
    assert bundle_select._accepted(attempts, {})[0] == "right"
    # a fit the test cannot be made on (links too sparsely tracked) is not taken for accepted
    assert bundle_select._accepted([("untested", _tested(None), 11.0)] + attempts, {})[0] == "right"
    assert bundle_select._accepted([("untested", _tested(None), 11.0), ("dearer", _tested(None), 12.0)], {})[0] == "untested"
    rejected = [("wrong", _tested(1e-9), 10.0), ("worse", _tested(1e-12), 9.0)]
    assert bundle_select._accepted(rejected, {})[0] == "worse"


@pytest.mark.parametrize("p_value", [1e-9, 0.5])
def test_the_cheapest_fit_over_every_track_is_chosen(p_value):
    """A fit's own robust cost is over the tracks it has a point of: one that lost a link's
    tracks and turns its joint off the truth is not taken for it, given the observations to
    compare the fits over, whether the test accepts both fits (static-base seed 101) or
    neither (outliers seed 50)."""
    sc = simulate_scene(SceneConfig(n_links=3, noise_px=1.0, n_frames=10), 0)
    right = reconstruct_ba(sc.observations, sc.camera, sc.tree)
    keep = np.asarray(right.point_links) != 2
    angles = right.angles.copy()
    angles[:, 1] += 0.05
    wrong = replace(right, angles=angles, point_tracks=tuple(np.asarray(right.point_tracks)[keep]),
                    point_links=right.point_links[keep], points=right.points[keep],
                    diagnostics=dict(right.diagnostics))
    for r in (right, wrong):
        r.diagnostics["free_links_test"] = {"p_value": p_value}
    attempts = [("wrong", wrong, 10.0), ("right", right, 12.0)]
    assert bundle_select._accepted(attempts, {})[0] == "wrong"
    assert bundle_select._accepted(attempts, {}, (sc.observations, sc.camera, sc.tree))[0] == "right"
    costs = bundle.charged_costs([wrong, right], sc.observations, sc.camera, sc.tree)
    assert costs[0] > costs[1]


def test_where_the_test_accepts_no_fit_one_that_leaves_angles_undetermined_loses(monkeypatch):
    """Outliers seed 143: the fit of least charged cost had rejected every observation of a
    link in a frame (2 angles NaN; 28.6 times the bound); one that determines every angle the
    others do ranks first, then the charged cost."""
    sc = simulate_scene(SceneConfig(n_links=3, noise_px=1.0, n_frames=6), 0)
    determined = replace(sc.truth, diagnostics={"free_links_test": {"p_value": 1e-9}})
    angles = sc.truth.angles.copy()
    angles[3, 1:] = np.nan
    undetermined = replace(determined, angles=angles, diagnostics=dict(determined.diagnostics))
    assert bundle_select._undetermined_angles([undetermined, determined], 0) == 2
    assert bundle_select._undetermined_angles([undetermined, determined], 1) == 0
    monkeypatch.setattr(bundle_select, "charged_costs", lambda results, *over: [10.0, 20.0, 5.0][:len(results)])
    attempts = [("undetermined", undetermined, 1.0), ("determined", determined, 2.0)]
    assert bundle_select._accepted(attempts, {}, ("observations", "camera", "tree"))[0] == "determined"
    # among fits that determine as many angles, the charged cost decides
    other = replace(determined, diagnostics=dict(determined.diagnostics))
    assert bundle_select._accepted(attempts + [("other", other, 3.0)], {}, ("o", "c", "t"))[0] == "other"


def test_a_receded_point_is_fitted_alone_before_the_cost_is_taken():
    """The robust cost of a fit is taken with the points it left out as receding fitted to its
    final poses: only those points move, and their residuals drop to what a fitted point has."""
    sc = simulate_scene(SceneConfig(n_links=3, noise_px=1.0, n_frames=10), 0)
    init = reconstruct_ba(sc.observations, sc.camera, sc.tree)
    start = bundle_fit._prepare(init, sc.observations, sc.camera, sc.tree)
    _, _, (state, layout, observed) = bundle_fit._adjust(start, sc.observations, BundleOptions(), check=False)
    far = np.zeros(len(layout.free_points), bool)
    far[np.nonzero(layout.free_points)[0][3]] = True
    moved = replace(state, xyz=np.where(far[:, None], state.xyz + [0.05, -0.03, 0.2], state.xyz))
    fitted = bundle_fit._receded_points_fitted(moved, layout, observed, far, start.depth)
    mine = observed.subset(far[observed.track])

    def rss(s):
        return float(np.sum(bm.residuals(s, sc.tree, mine.tuple, mine.whiten) ** 2))

    assert rss(moved) > 100 * rss(state)
    assert rss(fitted) <= rss(state) * (1 + 1e-6)
    np.testing.assert_array_equal(fitted.xyz[~far], state.xyz[~far])
    for key in ("rot", "trans", "angles", "axes", "points_on_axis"):
        np.testing.assert_array_equal(getattr(fitted, key), getattr(state, key), err_msg=key)
    assert bundle_fit._receded_points_fitted(state, layout, observed, np.zeros_like(far), start.depth) is state


def test_an_angle_the_start_does_not_know_starts_from_the_nearest_frame():
    # a Result reports NaN for an angle nothing it kept showed; its observations stay in the adjustment
    sc = simulate_scene(SceneConfig(n_links=3, n_frames=8), 0)
    angles = sc.truth.angles.copy()
    angles[5, 2] = np.nan
    start = bundle_fit._prepare(replace(sc.truth, angles=angles), sc.observations, sc.camera, sc.tree)
    assert start.behind == 0 and len(start.observed.frame) == len(sc.observations.frame)
    assert np.isfinite(start.state.angles).all()
    assert start.state.angles[5, 2] in (sc.truth.angles[4, 2], sc.truth.angles[6, 2])


def _outliers_scene(seed=65):
    """The benchmark's outliers scenario: 10% random-pixel observations, 5% wrongly labelled tracks."""
    return simulate_scene(SceneConfig(n_links=3, noise_px=1.0, outlier_fraction=0.10, mislabel_fraction=0.05), seed)


def test_a_fit_misled_by_outliers_is_mended_by_solving_again_without_them(monkeypatch):
    """Outliers seed 65: the first fit finds every outlier and both wrong labels but ends in a
    basin near the right one (4.4 times the bound, benchmarks/search_cases.py); solved again
    without them, about 1. (Its fit fails the test against free links, and refitting its dense
    links through their joints mends it as well: the refits are left to the sparse links here.)"""
    from artsfm.estimate import basins
    from artsfm.estimate.crb import cramer_rao

    monkeypatch.setattr(bundle_search, "refit_choices", lambda *args: basins.refit_choices(*args[:5]))
    sc = _outliers_scene()
    bound = cramer_rao(sc.truth, sc.observations, sc.camera, sc.tree, 1.0)
    result = reconstruct_ba(sc.observations, sc.camera, sc.tree)
    assert evaluate(result, sc.truth).angle_rmse_deg < 1.5 * bound.angle_rmse_deg
    again = result.diagnostics["solved_again_without"]
    assert again["relabelled_tracks"] == 2 and again["outlier_observations"] >= int(sc.outlier.sum())
    assert result.diagnostics["outlier_observations"] >= 0.9 * sc.outlier.sum()


def test_the_search_again_is_made_without_the_tracks_the_first_fit_relabelled():
    """Outliers seed 169: the first fit, in a wrong basin (it fails the test against free
    links), moved 4 tracks to other links; the search again with them on their new links
    ended at 2.27 times the bound, without them about 0.9."""
    from artsfm.estimate.crb import cramer_rao

    sc = _outliers_scene(169)
    bound = cramer_rao(sc.truth, sc.observations, sc.camera, sc.tree, 1.0)
    result = reconstruct_ba(sc.observations, sc.camera, sc.tree)
    assert "solved_again_without" in result.diagnostics
    assert evaluate(result, sc.truth).angle_rmse_deg < 1.5 * bound.angle_rmse_deg


def test_where_no_start_can_be_adjusted_the_top_down_starts_are_tried():
    """Outliers seed 133: link2's rigid reconstructions are 150-180 deg off in both mirror
    images, and every closed-form start and the paper's put points behind the camera; the
    top-down start (link2 through its joint) gives a fit (4.2 times the bound, the first search's
    in benchmarks/search_cases.py), which the searches again without its outliers take to 1.06."""
    from artsfm.estimate.crb import cramer_rao

    sc = _outliers_scene(133)
    bound = cramer_rao(sc.truth, sc.observations, sc.camera, sc.tree, 1.0)
    result = reconstruct_ba(sc.observations, sc.camera, sc.tree)
    assert evaluate(result, sc.truth).angle_rmse_deg < 1.5 * bound.angle_rmse_deg


def _with_sigmas(result, sigma_deg):
    """``result`` with joint-angle sigmas ``sigma_deg`` in frame 1 (frame 0 the reference)."""
    return replace(result, angles_std=np.radians(np.array([[0.0, 0.0], [0.0, sigma_deg]])))


def test_a_fit_the_test_accepts_at_a_low_p_value_or_cannot_test_for_a_sparse_link_with_uncertain_angles_is_doubtful():
    uncertain = np.degrees(bundle_select.DOUBT_SIGMA) * 1.01
    assert [bundle_select._doubtful(_with_sigmas(_tested(p), uncertain))
            for p in (None, 1e-4, FREE_LINKS_P, 0.05, bundle_select.DOUBT_P, 0.5)] == [
        False, False, True, True, False, False]
    # untested for a link of too few tracks
    assert bundle_select._doubtful(_with_sigmas(_tested(None), uncertain), sparse=True)
    assert not bundle_select._doubtful(_with_sigmas(_tested(None), np.degrees(bundle_select.DOUBT_SIGMA) * 0.99), sparse=True)
    # angles known to better than DOUBT_SIGMA: no wrong basin was found accepted so near
    assert not bundle_select._doubtful(_with_sigmas(_tested(0.05), np.degrees(bundle_select.DOUBT_SIGMA) * 0.99))
    assert not bundle_select._doubtful(_tested(0.05))  # no sigmas at all
    # accepted with an F p-value below DOUBT_CERTAIN_P: doubted whatever its sigmas
    known = np.degrees(bundle_select.DOUBT_SIGMA) * 0.5
    assert [bundle_select._doubtful(_with_sigmas(_tested_by_statistic(p, dof, residual_dof), known))
            for p, dof, residual_dof in ((5e-4, 180, 950), (0.0011, 180, 950), (0.009, 612, 2582))] == [
        False, True, False]  # chain3-2px seed 114's first fit, then chain8 seed 48's: F p 0.003, 0.017
    assert bundle_select._doubtful(_tested_by_statistic(0.0011, 180, 950))  # no sigmas at all


def _tested_by_statistic(p_value, dof, residual_dof):
    """A stand-in fit whose free-links test has chi-square p-value ``p_value`` over ``dof``."""
    result = _tested(p_value)
    result.diagnostics["free_links_test"].update(statistic=chi2.isf(p_value, dof), dof=dof, residual_dof=residual_dof)
    return result


def test_the_angle_sigma_is_the_rms_over_the_turning_joints_and_estimated_frames():
    result = replace(_tested(0.05), angles_std=np.array([[0.0, 0.0, np.nan], [0.0, 0.03, np.nan], [0.0, 0.04, np.nan]]))
    assert bundle_select._angle_sigma(result) == pytest.approx(np.sqrt((0.03 ** 2 + 0.04 ** 2) / 2))
    held = replace(result, angles_std=np.full((3, 3), np.nan))
    assert bundle_select._angle_sigma(held) == 0.0


def test_a_refit_where_the_fit_is_doubted_may_not_hold_a_joint_the_doubted_fit_turns():
    tree = KinematicTree(("b", "a"), (-1, 0))
    turning = replace(_tested(0.05), joint_reason=(None, None))
    holding = replace(_tested(0.05), joint_reason=(None, "held rigid"))
    attempts = [("turning", turning, 10.0), ("holding", holding, 9.0)]
    bundle_search._leave_out_if_held(attempts, turning, tree)
    assert attempts[-1][1] is None and "holds joint(s) a rigid" in attempts[-1][2]
    attempts = [("turning", turning, 10.0)]
    bundle_search._leave_out_if_held(attempts, holding, tree)
    assert attempts[-1][1] is turning


def test_where_the_test_accepts_the_cheapest_fit_at_a_low_p_value_the_top_down_starts_are_tried():
    """Chain3-2px seed 134: the fit of the links' own motions the test accepts at p 0.03 is
    11 deg off in joint 1 (3.1 times the bound, benchmarks/search_cases.py: the search without
    the doubt's starts, as the windows of a sequence of short tracks are searched); a top-down
    start reaches the truth's basin (0.6)."""
    from artsfm.estimate.crb import cramer_rao

    sc = simulate_scene(SceneConfig(n_links=3, noise_px=2.0), 134)
    result = reconstruct_ba(sc.observations, sc.camera, sc.tree)
    assert "top-down" in result.diagnostics["initialization"]
    bound = cramer_rao(sc.truth, sc.observations, sc.camera, sc.tree, 2.0)
    assert evaluate(result, sc.truth).angle_rmse_deg < 1.5 * bound.angle_rmse_deg


def test_where_the_fit_is_doubted_every_link_is_refitted_through_its_joint():
    """Chain3-2px seed 161: the fit of the links' own motions, accepted at p 0.086 with angle
    sigmas of 2.4 deg, is 8.3 times the bound; the top-down fit 2.2, and link2 refitted through
    its joint from that fit's poses of link1 reaches the truth's basin (0.93). Without the doubt's
    starts and refits: benchmarks/search_cases.py."""
    from artsfm.estimate.crb import cramer_rao

    sc = simulate_scene(SceneConfig(n_links=3, noise_px=2.0), 161)
    result = reconstruct_ba(sc.observations, sc.camera, sc.tree)
    bound = cramer_rao(sc.truth, sc.observations, sc.camera, sc.tree, 2.0)
    assert result.diagnostics["initialization"].startswith("joint refit of link2")
    assert evaluate(result, sc.truth).angle_rmse_deg < 1.5 * bound.angle_rmse_deg


def test_where_the_fit_is_doubted_more_top_down_starts_and_refits_are_adjusted_in_full():
    """Chain3-2px seed 168: with 2 of them adjusted in full, as elsewhere, the answer is 4.6
    times the bound (benchmarks/search_cases.py); the top-down start of the truth's basin is
    ranked lower (1.06)."""
    from artsfm.estimate.crb import cramer_rao

    sc = simulate_scene(SceneConfig(n_links=3, noise_px=2.0), 168)
    bound = cramer_rao(sc.truth, sc.observations, sc.camera, sc.tree, 2.0).angle_rmse_deg
    result = reconstruct_ba(sc.observations, sc.camera, sc.tree)
    assert "top-down" in result.diagnostics["initialization"]
    assert evaluate(result, sc.truth).angle_rmse_deg < 1.3 * bound


def test_a_fit_accepted_at_an_f_p_value_below_the_certain_doubt_level_is_doubted_whatever_its_sigmas():
    """Chain3-2px seed 114: the fit of the links' own motions, accepted at p 0.0011 (F p 0.003)
    with angle sigmas of 0.95 deg (under DOUBT_SIGMA), is 18.8 deg off (5.5 times the bound on
    the AMD EPYC; benchmarks/search_cases.py); doubted, a refit of link1 from a top-down fit
    reaches the truth's basin (1.18)."""
    from artsfm.estimate.crb import cramer_rao

    sc = simulate_scene(SceneConfig(n_links=3, noise_px=2.0), 114)
    bound = cramer_rao(sc.truth, sc.observations, sc.camera, sc.tree, 2.0).angle_rmse_deg
    result = reconstruct_ba(sc.observations, sc.camera, sc.tree)
    assert "top-down" in result.diagnostics["initialization"]
    assert evaluate(result, sc.truth).angle_rmse_deg < 1.5 * bound


def test_where_the_test_cannot_be_made_the_fit_is_doubted():
    """Sparse3 seed 26 (3 tracks on each non-base link: no link can be fitted alone): 6.97
    times the bound without the doubt's top-down starts and refits (benchmarks/search_cases.py),
    0.53 with them."""
    from artsfm.estimate.crb import cramer_rao

    sc = simulate_scene(SceneConfig(n_links=3, points_per_link=(12, 3, 3), noise_px=1.0), 26)
    bound = cramer_rao(sc.truth, sc.observations, sc.camera, sc.tree, 1.0).angle_rmse_deg
    result = reconstruct_ba(sc.observations, sc.camera, sc.tree)
    assert result.diagnostics["free_links_test"]["p_value"] is None
    assert evaluate(result, sc.truth).angle_rmse_deg < 1.3 * bound


def test_a_fit_is_charged_for_the_frames_another_solved_and_it_dropped():
    """Chain3-1px seed 106: a fit without frame 15 cost less over the frames both solved
    (1049.5 against 1057.4) and was taken, at 1.67 times the bound against 1.57. Dropping a
    frame costs what the observations there would at the outlier threshold."""
    sc = simulate_scene(SceneConfig(n_links=3, noise_px=1.0, n_frames=10), 0)
    right = reconstruct_ba(sc.observations, sc.camera, sc.tree)
    dropped = interpolated(right, np.delete(right.frames, 4))
    costs = bundle_select._compared_costs([dropped, right], sc.observations, sc.camera, sc.tree)
    noise = right.diagnostics["noise_px"]
    at_threshold = robust.cauchy(np.array([(robust.CHI_2DOF_999 * noise) ** 2]), noise)[0][0]
    in_frame = np.sum(sc.observations.frame == right.frames[4])
    assert costs[0] - costs[1] == pytest.approx(in_frame * at_threshold, rel=1e-9)


def test_where_no_fit_passes_the_free_links_test_every_link_is_refitted_through_its_joint(monkeypatch):
    """Missing40 seed 127: no start of the links' own motions or top-down gives a fit the test
    against free links accepts (the one taken without refits p 1.6e-6, 2.99 times the bound,
    benchmarks/search_cases.py);
    link2 refitted through its joint from a fit's own base and link1 poses reaches the truth's
    basin (0.72). The same with OpenBLAS's Haswell, Sandybridge and Nehalem kernels, whose
    rounding differs (seed 90, the example before, took other paths with two of them)."""
    from artsfm.estimate import basins
    from artsfm.estimate.crb import cramer_rao

    sc = simulate_scene(SceneConfig(n_links=3, noise_px=1.0, missing_fraction=0.4), 127)
    bound = cramer_rao(sc.truth, sc.observations, sc.camera, sc.tree, 1.0).angle_rmse_deg
    refitted = []
    choices = basins.refit_choices
    monkeypatch.setattr(bundle_search, "refit_choices", lambda *a: refitted.append(a[-1]) or choices(*a))
    result = reconstruct_ba(sc.observations, sc.camera, sc.tree)
    assert refitted[0] == [1, 2]  # both joints, though neither link is sparse
    assert result.diagnostics["initialization"].startswith("joint refit of link2")
    assert evaluate(result, sc.truth).angle_rmse_deg < 1.5 * bound


def test_where_the_test_cannot_be_made_on_the_fit_taken_every_link_is_refitted(monkeypatch):
    """Static-base seed 188: the base's depths are not observable, the fit taken has one base
    track with a point and the test against free links cannot be made on it (6.1 times the
    bound); link1 refitted through its joint from a fit's own base poses reaches the truth's
    basin (0.6)."""
    from artsfm.estimate import basins
    from artsfm.estimate.crb import cramer_rao

    sc = simulate_scene(SceneConfig(n_links=3, noise_px=1.0, static_base=True), 188)
    refitted = []
    choices = basins.refit_choices
    monkeypatch.setattr(bundle_search, "refit_choices", lambda *a: refitted.append(a[-1]) or choices(*a))
    result = reconstruct_ba(sc.observations, sc.camera, sc.tree)
    bound = cramer_rao(sc.truth, sc.observations, sc.camera, sc.tree, 1.0)
    assert refitted[0] == [1, 2]
    assert result.diagnostics["initialization"].startswith("joint refit of link1")
    assert evaluate(result, sc.truth).angle_rmse_deg < 1.5 * bound.angle_rmse_deg


def test_a_depth_reversal_competes_by_cost_where_the_test_passes_it_cannot_be_made_or_rejects_it_less():
    competes = bundle_search._reversal_competes
    assert competes(0.2, 1e-9) and competes(FREE_LINKS_P, None)  # passes
    assert competes(None, 0.5) and competes(None, None)  # the test cannot be made on it
    assert competes(9e-4, 7e-11)  # rejected, by less than the fit taken (missing40 seed 88)
    assert not competes(7e-11, 9e-4) and not competes(1e-5, 1e-5)  # rejected by as much or more
    assert not competes(9e-4, None)  # rejected, against a fit the test cannot be made on


def test_where_no_fit_passes_the_free_links_test_the_answer_is_the_truths_basin():
    """Missing40 seed 88: no fit passes the test against free links, and the truth's basin
    fails it too. Its answer, 0.78 times the bound, is reached by three paths under three
    roundings (OpenBLAS's Haswell kernel: a refit of link1; Sandybridge: a top-down start's
    link1 fit; Nehalem: a refit of link2; on the machine before them the depth reversal of the
    fit taken, at p 9e-4 against 7e-11, :func:`.bundle_search._reversal_competes`). Two refits
    adjusted in full: with the default 8 a third refit, in a basin beside the truth's (1.43
    times the bound, the truth's 28 cheaper), passed the test and was taken."""
    from artsfm.estimate.crb import cramer_rao

    sc = simulate_scene(SceneConfig(n_links=3, noise_px=1.0, missing_fraction=0.4), 88)
    result = reconstruct_ba(sc.observations, sc.camera, sc.tree, options=BundleOptions(doubted_starts=2))
    bound = cramer_rao(sc.truth, sc.observations, sc.camera, sc.tree, 1.0)
    assert result.diagnostics["free_links_test"]["p_value"] < FREE_LINKS_P
    assert evaluate(result, sc.truth).angle_rmse_deg < 1.5 * bound.angle_rmse_deg


# the diagnostics of a fit that left nothing out
KEPT_ALL = {"outlier_observations": 0, "outlier_observation_ids": [], "outlier_tracks": [], "relabelled_tracks": []}


def _misled(sc):
    """The truth dressed as a fit that left out observations, a track and relabelled one."""
    obs = sc.observations
    rows = np.nonzero(obs.frame == obs.frames[3])[0][:2]
    ids = [[int(obs.frame[k]), obs.track_ids[obs.track[k]]] for k in rows]
    out_track, moved = obs.track_ids[5], obs.track_ids[-1]
    assert obs.track_links[-1] != "base"
    d = {"outlier_observations": 60, "outlier_observation_ids": ids, "outlier_tracks": [out_track],
         "relabelled_tracks": [{"track": moved, "from": obs.track_links[-1], "to": "base"}], "noise_px": 1.0}
    return replace(sc.truth, diagnostics=d), rows, out_track, moved


def test_the_search_again_runs_on_what_the_fit_kept_and_is_taken_where_it_costs_less(monkeypatch):
    sc = simulate_scene(SceneConfig(n_links=3, n_frames=8), 0)
    first, rows, out_track, moved = _misled(sc)
    searched = []
    again = replace(sc.truth, diagnostics={"initialization": "again", "initializations_tried": ["again"],
                                           "initializations_left": [], "iterations": 5})

    def search(observations, camera, tree, reference_frame=None, options=BundleOptions()):
        searched.append((observations, options))
        return again

    monkeypatch.setattr(bundle, "_searched", search)
    monkeypatch.setattr(bundle, "_adjusted_or_none", lambda init, *args, **kwargs: (
        replace(init, diagnostics={"iterations": 3, "noise_px": 1.0, **KEPT_ALL}), 0.0, None))
    monkeypatch.setattr(bundle, "_grow", lambda result, *args, **kwargs: result)
    for costs, taken in (([500.0, 480.0], "again"), ([480.0, 500.0], "first")):
        monkeypatch.setattr(bundle_select, "_compared_costs", lambda results, *args, c=costs: list(c))
        out = bundle._or_without_outliers(first, sc.observations, sc.camera, sc.tree, None, BundleOptions())
        assert (out is first) == (taken == "first")
    monkeypatch.setattr(bundle_select, "_compared_costs", lambda *args: [500.0, 480.0])
    out_taken = bundle._or_without_outliers(first, sc.observations, sc.camera, sc.tree, None, BundleOptions())
    d = out_taken.diagnostics
    assert d["initialization"] == "again" and d["iterations"] == 8
    obs = sc.observations
    n_out = int(np.sum(obs.track == obs.track_ids.index(out_track)))
    assert d["solved_again_without"] == {"outlier_observations": 2 + n_out, "outlier_tracks": 1, "relabelled_tracks": 1,
                                         "searches": 1}
    kept, options = searched[0]
    assert options.again_without_outliers is False
    # the second search adjusts more starts in full and leaves none early
    assert options.adjusted_starts == BundleOptions().again_starts and options.abandon_ratio is None
    # without the outliers, the outlier track and the track the first fit relabelled
    n_moved = int(np.sum(obs.track == obs.track_ids.index(moved)))
    assert len(kept.frame) == len(obs.frame) - 2 - n_out - n_moved
    assert not np.any(kept.track == obs.track_ids.index(out_track))
    assert not np.any(kept.track == obs.track_ids.index(moved))
    pairs = set(zip(kept.frame.tolist(), kept.track.tolist()))
    assert not any((int(obs.frame[k]), int(obs.track[k])) in pairs for k in rows)
    assert obs.track_links[obs.track_ids.index(moved)] != "base"  # the caller's observations unchanged


def test_the_search_again_must_also_beat_the_first_fit_adjusted_once_more(monkeypatch):
    sc = simulate_scene(SceneConfig(n_links=3, n_frames=8), 0)
    first, *_ = _misled(sc)
    again = replace(sc.truth, diagnostics={"initialization": "again", "initializations_tried": ["again"],
                                           "initializations_left": [], "iterations": 5})
    monkeypatch.setattr(bundle, "_searched", lambda *args, **kwargs: again)
    from_first = []  # the objects themselves: an id() of a freed object can be reused

    def adjusted(init, *args, **kwargs):
        out = replace(init, diagnostics={"iterations": 3, "noise_px": 1.0, **KEPT_ALL})
        if init is first:
            from_first.append(out)
        return out, 0.0, None

    def is_first_adjusted(r):
        return any(r is f for f in from_first)

    monkeypatch.setattr(bundle, "_adjusted_or_none", adjusted)
    monkeypatch.setattr(bundle, "_grow", lambda result, *args, **kwargs: result)
    # the first fit as it is costs 500, the second 480, the first adjusted once more 470 or 490
    for first_again, taken in ((470.0, False), (490.0, True)):
        def costs(results, *args, c=first_again):
            return [500.0 if r is first else c if is_first_adjusted(r) else 480.0 for r in results]

        monkeypatch.setattr(bundle_select, "_compared_costs", costs)
        out = bundle._or_without_outliers(first, sc.observations, sc.camera, sc.tree, None, BundleOptions())
        assert (out is not first) == taken
        assert not is_first_adjusted(out)  # the first fit adjusted again only decides, it is not returned


@pytest.mark.parametrize("grows, searches", [(True, bundle.AGAIN_SEARCHES), (False, 1)])
def test_the_search_again_is_made_from_each_fit_taken_while_it_keeps_other_observations(monkeypatch, grows, searches):
    sc = simulate_scene(SceneConfig(n_links=3, n_frames=8), 0)
    first, *_ = _misled(sc)
    obs = sc.observations
    again = replace(sc.truth, diagnostics={"initialization": "again", "initializations_tried": ["again"],
                                           "initializations_left": [], "iterations": 5})
    searched = []
    monkeypatch.setattr(bundle, "_searched", lambda observations, *args, **kwargs: searched.append(observations) or again)

    def adjusted(init, *args, **kwargs):
        # each fit taken leaves out one more observation than the last, or what the first did
        d = dict(first.diagnostics, iterations=3)
        if grows:
            rows = np.nonzero(obs.frame == obs.frames[4])[0][:len(searched)]
            d["outlier_observation_ids"] = d["outlier_observation_ids"] + [
                [int(obs.frame[k]), obs.track_ids[obs.track[k]]] for k in rows]
        return replace(init, diagnostics=d), 0.0, None

    monkeypatch.setattr(bundle, "_adjusted_or_none", adjusted)
    monkeypatch.setattr(bundle, "_grow", lambda result, *args, **kwargs: result)
    monkeypatch.setattr(bundle_select, "_compared_costs", lambda *args: [500.0, 480.0])
    out = bundle._or_without_outliers(first, sc.observations, sc.camera, sc.tree, None, BundleOptions())
    assert len(searched) == searches and out.diagnostics["solved_again_without"]["searches"] == searches


def test_a_fit_that_kept_everything_is_not_solved_again(monkeypatch):
    sc = simulate_scene(SceneConfig(n_links=3, n_frames=8), 0)
    clean = replace(sc.truth, diagnostics={"outlier_observations": 1, "outlier_observation_ids": [],
                                           "outlier_tracks": [], "relabelled_tracks": []})
    monkeypatch.setattr(bundle, "_searched", lambda *args, **kwargs: pytest.fail("searched again"))
    assert bundle._or_without_outliers(clean, sc.observations, sc.camera, sc.tree, None, BundleOptions()) is clean
    first, *_ = _misled(sc)
    off = BundleOptions(again_without_outliers=False)
    assert bundle._or_without_outliers(first, sc.observations, sc.camera, sc.tree, None, off) is first


def test_a_search_again_that_fails_or_solves_fewer_frames_is_not_taken(monkeypatch):
    from artsfm.estimate.keyframes import interpolated

    sc = simulate_scene(SceneConfig(n_links=3, n_frames=8), 0)
    first, *_ = _misled(sc)
    monkeypatch.setattr(bundle_select, "_compared_costs", lambda *args: [1e9, 0.0])
    monkeypatch.setattr(bundle, "_grow", lambda result, *args, **kwargs: result)
    failed = Result.failure(sc.tree, 0, "no start", {"method": "ba"})
    monkeypatch.setattr(bundle, "_searched", lambda *args, **kwargs: failed)
    assert bundle._or_without_outliers(first, sc.observations, sc.camera, sc.tree, None, BundleOptions()) is first
    fewer = replace(interpolated(sc.truth, sc.truth.frames[:-1]), diagnostics={"iterations": 1, "noise_px": 1.0})
    monkeypatch.setattr(bundle, "_searched", lambda *args, **kwargs: fewer)
    monkeypatch.setattr(bundle, "_adjusted_or_none", lambda init, *args, **kwargs: (init, 0.0, None))
    assert bundle._or_without_outliers(first, sc.observations, sc.camera, sc.tree, None, BundleOptions()) is first
    monkeypatch.setattr(bundle, "_adjusted_or_none", lambda *args, **kwargs: None)
    monkeypatch.setattr(bundle, "_searched", lambda *args, **kwargs: sc.truth)
    assert bundle._or_without_outliers(first, sc.observations, sc.camera, sc.tree, None, BundleOptions()) is first


def test_a_fit_without_residual_degrees_of_freedom_is_no_fit():
    """Two points seen in one frame are met exactly whatever the noise: the adjustment raises
    instead of reporting a noise of 0, and the searches drop such a fit as one that broke down."""
    sc = simulate_scene(SceneConfig(n_links=3, n_frames=8), 0)
    ref = int(sc.truth.frames[0])
    two = np.isin(sc.observations.track, [0, 1]) & (sc.observations.frame == ref)
    part = sc.observations.subset(two)
    start = interpolated(sc.truth, part.frames)
    with pytest.raises(ValueError, match=r"4 residual coordinates for \d+ parameters: no degree of freedom"):
        bundle.adjust(start, part, sc.camera, sc.tree)
    assert bundle_fit._adjusted_or_none(start, part, sc.camera, sc.tree, BundleOptions()) is None


def test_joints_whose_angles_are_uncertain_or_whose_links_are_sparse_are_tried_held_rigid(monkeypatch):
    """The fit taken is adjusted again with a turning joint held rigid where its angles are
    known to worse than HOLD_SIGMA or its link has too few tracks to be fitted alone; the start
    holds that joint with its reason, the others as the fit does. Where no fit adjusted has such
    a joint, the fit taken is not even chosen."""
    sc = simulate_scene(SceneConfig(n_links=4, n_frames=6), 0)
    sigmas = np.tile(np.radians([0.0, 1.0, 1.0, 1.0]), (6, 1))
    sigmas[:, 2] = bundle_search.HOLD_SIGMA * 1.01
    starts, runs, chosen = [], [], []
    monkeypatch.setattr(bundle_search, "_usable_start",
                        lambda name, init, *args: starts.append((name, init.joint_reason)) or (name, init))
    monkeypatch.setattr(bundle_search, "_run", lambda name, *args, **kw: runs.append(name))

    def run_holds(taken):
        monkeypatch.setattr(bundle_search, "_accepted", lambda *args: chosen.append(taken) or ("fit", taken))
        bundle_search._run_holds([("fit", taken, 1.0), ("failed", None, "why")], {}, sc.observations, sc.camera,
                                 sc.tree, BundleOptions(), sparse=[3])

    taken = replace(sc.truth, angles_std=sigmas, joint_reason=(None, None, None, None))
    run_holds(taken)
    assert runs == ["fit, joint link2 held rigid", "fit, joint link3 held rigid"]
    assert [reasons[1] for _, reasons in starts] == [None, None]
    assert "does not turn" in starts[0][1][2] and starts[0][1][3] is None
    assert starts[1][1][2] is None and "does not turn" in starts[1][1][3]
    # a joint the fit already holds, or a fit without sigmas: nothing to try
    runs.clear()
    chosen.clear()
    run_holds(replace(taken, joint_reason=(None, None, "held", "held")))
    run_holds(replace(taken, angles_std=None))
    assert runs == [] and chosen == []
    # a joint whose turn its Wald statistic shows weakly, its angles known well: tried held rigid,
    # the statistic in the reason; one it shows strongly is not
    sigmas = np.tile(np.radians([0.0, 1.0, 1.0, 1.0]), (6, 1))
    factor = bundle_search.HOLD_WALD_FACTOR
    tests = {"link1": {"statistic": (factor + 0.1) * 20.0, "threshold": 20.0},
             "link2": {"statistic": (factor - 0.1) * 20.0, "threshold": 20.0},
             "link3": {"statistic": 50.0 * factor * 20.0, "threshold": 20.0}}
    weak = replace(taken, angles_std=sigmas, diagnostics={"turn_test": tests})
    assert [j for j, _ in bundle_search._to_hold(weak, sc.tree, sparse=[])] == [2]
    starts.clear()
    run_holds(weak)
    assert runs == ["fit, joint link2 held rigid", "fit, joint link3 held rigid"]  # link3: sparse
    assert f"Wald statistic {(factor - 0.1) * 20.0:.1f} against 0 (threshold 20.0)" in starts[0][1][2]


def test_a_joint_refit_is_left_by_its_cost_only_beside_a_fit_the_test_does_not_reject():
    """Beside a fit taken in a wrong basin (the test against free links rejects it), a joint
    refit runs to its end whatever its cost on the way; beside one the test accepts, or cannot
    be made on, it is left above the best cost so far, as every start is."""
    truth = simulate_scene(SceneConfig(n_links=3, n_frames=6), 0).truth

    def tested(p_value):
        return replace(truth, diagnostics={"free_links_test": {"p_value": p_value}})

    attempts = [("a", tested(0.5), 287.0), ("b", None, "why"), ("c", tested(1e-14), 300.0)]
    assert bundle_search._refit_bar(tested(1e-14), attempts) is None
    assert bundle_search._refit_bar(tested(FREE_LINKS_P), attempts) == 287.0
    assert bundle_search._refit_bar(tested(None), attempts) == 287.0


def test_a_start_that_broke_down_neither_counts_as_adjusted_nor_leaves_the_next_out(monkeypatch):
    """The screened starts adjusted in full: the best two, not one above 1.5 times the best
    adjusted one's screened cost; one whose adjustment broke down is not counted and not the
    measure (outliers seed 135 failed so: its best start broke down and the next was left out)."""
    def fake_run(name, start, observations, options, attempts, *args):
        attempts.append((name, None, "the adjustment broke down (singular)") if start == "breaks" else
                        (name, object(), 1.0))

    monkeypatch.setattr(bundle_search, "_run", fake_run)

    def adjusted(ranked):
        attempts = []
        bundle_search._adjust_ranked([(cost, (name, start)) for cost, name, start in ranked], None, BundleOptions(),
                                     attempts, {})
        return [(name, why if result is None else "adjusted") for name, result, why in attempts]

    out = adjusted([(10.0, "a", "breaks"), (20.0, "b", "fits"), (25.0, "c", "fits"), (26.0, "d", "fits")])
    assert out[0] == ("a", "the adjustment broke down (singular)")
    assert out[1:3] == [("b", "adjusted"), ("c", "adjusted")] and out[3] == ("d", bundle_search.LEFT_OUT)
    out = adjusted([(10.0, "a", "fits"), (14.0, "b", "fits"), (16.0, "c", "fits")])
    assert out == [("a", "adjusted"), ("b", "adjusted"), ("c", bundle_search.LEFT_OUT)]
    out = adjusted([(10.0, "a", "fits"), (16.0, "b", "fits"), (17.0, "c", "breaks")])
    assert out[0] == ("a", "adjusted") and all("above 1.5 times the best start's" in why for _, why in out[1:])


@pytest.mark.parametrize("taken_p, grown_p, searches", [(None, 1e-9, 2), (None, 0.3, 1), (0.3, 1e-9, 1)])
def test_a_fit_taken_untested_that_fails_the_test_once_grown_is_searched_again_doubted(monkeypatch, taken_p, grown_p,
                                                                                        searches):
    """Outliers seed 194: the fit taken holds joint 1 rigid with 2 of link1's tracks given points,
    so the test cannot be made on it; grown to every track, it fails it at p 5e-19 (7.6 times the
    bound). The search made again with its first fit doubted reaches 1.3."""
    sc = simulate_scene(SceneConfig(n_links=3, n_frames=8), 0)
    options_seen = []

    def starts(observations, camera, tree, reference_frame, options):
        options_seen.append(options)
        return [("start", _tested(taken_p), 1.0)], {}

    monkeypatch.setattr(bundle, "_adjusted_starts", starts)
    monkeypatch.setattr(bundle, "_accepted", lambda attempts, fits, over: attempts[0][:2])
    monkeypatch.setattr(bundle, "_grow", lambda result, *args, **kwargs: _tested(grown_p))
    monkeypatch.setattr(bundle, "competing_among", lambda *args: [])
    monkeypatch.setattr(bundle, "_or_without_outliers", lambda result, *args: result)
    bundle._searched(sc.observations, sc.camera, sc.tree, None, BundleOptions(windows=False, keyframes=None))
    assert [o.doubt_first_fit for o in options_seen] == [False, True][:searches]


def test_a_first_fit_doubted_by_option_gets_the_top_down_starts_and_every_link_refitted(monkeypatch):
    from artsfm.estimate import basins

    sc = simulate_scene(SceneConfig(n_links=3, n_frames=8), 0)  # its first fit passes the test
    refitted, top_down = [], []
    choices, starts = basins.refit_choices, bundle_search.MirrorStarts.top_down_starts
    monkeypatch.setattr(bundle_search, "refit_choices", lambda *a: refitted.append(a[-1]) or choices(*a))
    monkeypatch.setattr(bundle_search.MirrorStarts, "top_down_starts", lambda self: top_down.append(1) or starts(self))
    for doubt in (False, True):
        refitted.clear()
        top_down.clear()
        result = reconstruct_ba(sc.observations, sc.camera, sc.tree, options=BundleOptions(doubt_first_fit=doubt))
        assert result.ok and result.diagnostics["free_links_test"]["p_value"] > 0.1
        assert (refitted[0] == [1, 2] and len(top_down) == 1) == doubt
