"""Cramer-Rao bound: against a dense numerically differentiated Fisher matrix, and Monte Carlo."""

from dataclasses import replace

import numpy as np
import pytest

from artsfm.estimate import bundle, bundle_model as bm
from artsfm.estimate.bundle import BundleOptions
from artsfm.estimate.crb import cramer_rao, true_state
from artsfm.evaluate import evaluate
from artsfm.observations import Observations
from artsfm.simulate import SceneConfig, simulate_scene


def _dense_bound(sc, noise_px, h=1e-5):
    """Angle variances (F, N) and axis covariance traces (N,) from a dense Fisher matrix.

    The residuals are pixels through the camera's own projection (distortion included), the
    perturbations those of bundle_model.retract, the derivatives central differences; the scale
    gauge is fixed by adding the outer product of the gradient of the sum of log depths (any
    constraint across the scale direction leaves the bound of the scale-free angles and axes
    unchanged).
    """
    tree, obs, camera, truth = sc.tree, sc.observations, sc.camera, sc.truth
    state, frames, has_point = true_state(truth, obs, tree)
    free_frames = frames != truth.reference_frame
    layout = bm.Layout(tree, free_frames, np.arange(len(tree)) > 0, has_point)
    frame_row = np.searchsorted(frames, obs.frame)
    link = np.asarray(truth.point_links)[obs.track]

    def pixels(delta):
        s = bm.retract(state, layout, delta)
        pose = s.cam_from_ref_link(tree)[frame_row, link]
        y = np.einsum("nij,nj->ni", pose[:, :3, :3], s.xyz[obs.track]) + pose[:, :3, 3]
        return camera.project(y).ravel()

    def log_depths(delta):
        return np.sum(np.log(bm.retract(state, layout, delta).xyz[:, 2]))

    n = layout.n_frames * layout.frame_size + layout.n_joint_params + 3 * layout.n_points
    steps = np.eye(n) * h
    jac = np.stack([(pixels(e) - pixels(-e)) / (2 * h) for e in steps], axis=1)
    gauge = np.array([(log_depths(e) - log_depths(-e)) / (2 * h) for e in steps])
    fisher = jac.T @ jac / noise_px**2
    cov = np.linalg.inv(fisher + np.outer(gauge, gauge) * np.trace(fisher) / n)

    fs, n_joints = layout.frame_size, len(tree) - 1
    angle_var = np.zeros((len(frames), n_joints))
    for slot, f in enumerate(np.nonzero(free_frames)[0]):
        cols = slot * fs + 6 + np.arange(n_joints)
        angle_var[f] = np.diag(cov)[cols]
    base = layout.n_frames * fs
    axis_trace = np.array([np.trace(cov[base + 4 * k:base + 4 * k + 2, base + 4 * k:base + 4 * k + 2])
                           for k in range(n_joints)])
    return angle_var, axis_trace


@pytest.mark.parametrize("config", [
    SceneConfig(n_links=3, points_per_link=5, n_frames=5, missing_fraction=0.2,
                distortion=(-0.2, 0.05, 0.001, -0.001)),
    SceneConfig(n_links=4, topology=(-1, 0, 0, 2), points_per_link=(6, 3, 4, 3), n_frames=6),
])
def test_bound_equals_the_inverse_of_a_dense_numerical_fisher_matrix(config):
    sc = simulate_scene(config, 4)
    noise = 0.7
    bound = cramer_rao(sc.truth, sc.observations, sc.camera, sc.tree, noise)
    angle_var, axis_trace = _dense_bound(sc, noise)
    np.testing.assert_allclose(np.radians(bound.angle_std_deg[:, 1:]) ** 2, angle_var, rtol=1e-6, atol=1e-18)
    np.testing.assert_allclose(np.radians(bound.axis_error_deg[1:]) ** 2, axis_trace, rtol=1e-6)
    moving = bound.frames != bound.reference_frame
    assert bound.angle_rmse_deg == pytest.approx(np.degrees(np.sqrt(angle_var[moving].mean())), rel=1e-6)
    assert np.all(bound.angle_std_deg[~moving] == 0.0)


def test_outliers_and_wrong_labels_do_not_change_the_clean_bound():
    clean = simulate_scene(SceneConfig(n_links=3, points_per_link=8, n_frames=8), 5)
    dirty = simulate_scene(SceneConfig(n_links=3, points_per_link=8, n_frames=8, outlier_fraction=0.1,
                                       mislabel_fraction=0.1), 5)
    assert dirty.truth.diagnostics["outlier_tracks"]
    a = cramer_rao(clean.truth, clean.observations, clean.camera, clean.tree, 1.0)
    b = cramer_rao(dirty.truth, dirty.observations, dirty.camera, dirty.tree, 1.0)
    assert b.angle_rmse_deg == pytest.approx(a.angle_rmse_deg, rel=1e-9)
    fewer = cramer_rao(dirty.truth, dirty.observations, dirty.camera, dirty.tree, 1.0, exclude=dirty.outlier)
    assert fewer.n_observations == a.n_observations - dirty.outlier.sum()
    assert fewer.angle_rmse_deg > a.angle_rmse_deg
    assert cramer_rao(clean.truth, clean.observations, clean.camera, clean.tree, 2.0).angle_rmse_deg == \
        pytest.approx(2.0 * a.angle_rmse_deg, rel=1e-12)


def test_least_squares_attains_the_bound_in_monte_carlo():
    """Plain least squares from the truth over 30 noise draws on one scene: its angle RMSE is
    within 25% of the bound (maximum likelihood is efficient at small noise)."""
    sc = simulate_scene(SceneConfig(n_links=3, points_per_link=10, n_frames=10), 7)
    noise = 1.0
    bound = cramer_rao(sc.truth, sc.observations, sc.camera, sc.tree, noise)
    rng = np.random.default_rng(0)
    squared = []
    for _ in range(30):
        uv = sc.uv_clean + rng.normal(scale=noise, size=sc.uv_clean.shape)
        obs = Observations(sc.observations.frame, sc.observations.track, uv, sc.observations.track_ids,
                           sc.observations.track_links)
        result, _ = bundle.adjust(sc.truth, obs, sc.camera, sc.tree, BundleOptions(robust=False))
        ev = evaluate(result, sc.truth)
        assert not ev.missing_frames
        sign = np.array([-1.0 if j.flipped else 1.0 for j in ev.joints])
        moving = result.frames != result.reference_frame
        err = result.angles[moving, 1:] * sign - sc.truth.angles[moving, 1:]
        squared.append(np.mean(err**2))
    rmse = np.degrees(np.sqrt(np.mean(squared)))
    assert rmse == pytest.approx(bound.angle_rmse_deg, rel=0.25)


def test_an_angle_no_frame_observation_holds_has_no_bound():
    sc = simulate_scene(SceneConfig(n_links=3, points_per_link=8, n_frames=6), 2)
    obs = sc.observations
    link = np.asarray(sc.truth.point_links)[obs.track]
    keep = ~((obs.frame == 3) & (link == 2))
    blind = Observations(obs.frame[keep], obs.track[keep], obs.uv[keep], obs.track_ids, obs.track_links)
    bound = cramer_rao(sc.truth, blind, sc.camera, sc.tree, 1.0)
    assert np.isnan(bound.angle_std_deg[3, 2]) and not bound.observable[3, 2]
    assert np.isfinite(bound.angle_std_deg[3, 1]) and bound.observable[3, 1]
    assert np.isfinite(bound.angle_rmse_deg) and np.isfinite(bound.joint_angle_rmse_deg[1:]).all()
    assert bound.observable.sum() == 5 * 2 - 1


def test_a_joint_the_truth_holds_rigid_has_no_bound_and_leaves_the_others_no_looser():
    sc = simulate_scene(SceneConfig(n_links=3, n_frames=8, still_joints=(2,)), 4)
    held = cramer_rao(sc.truth, sc.observations, sc.camera, sc.tree, 1.0)
    assert not held.observable[:, 2].any() and np.isnan(held.axis_error_deg[2])
    assert np.all(held.angle_std_deg[:, 2] == 0.0) and np.isfinite(held.joint_angle_rmse_deg[1])
    # the same scene with the still joint's angles (all 0) and an axis left unknown: parameters
    # added can only loosen the bound of the rest
    axis, point = sc.truth.joint_axis.copy(), sc.truth.joint_point.copy()
    axis[2], point[2] = (0.0, 0.6, 0.8), sc.truth.joint_point[1]
    free = replace(sc.truth, joint_axis=axis, joint_point=point, joint_reason=(None,) * 3)
    loose = cramer_rao(free, sc.observations, sc.camera, sc.tree, 1.0)
    assert held.joint_angle_rmse_deg[1] <= loose.joint_angle_rmse_deg[1] * (1 + 1e-9)
    assert held.axis_error_deg[1] <= loose.axis_error_deg[1] * (1 + 1e-9)
