"""Wrongly labelled tracks and gross outliers in the robust refinement of bundle adjustment."""

import warnings

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from artsfm.estimate import robust, track_labels
from artsfm.estimate.bundle import BundleOptions, adjust
from artsfm.estimate.crb import cramer_rao
from artsfm.evaluate import evaluate
from artsfm.simulate import SceneConfig, simulate_scene


def test_inlier_scale_ignores_gross_outliers():
    rng = np.random.default_rng(3)
    r = rng.normal(scale=1.5, size=(20000, 2))
    r[:2000] = rng.uniform(-500.0, 500.0, size=(2000, 2))  # 10% gross outliers
    # the median absolute deviation is pulled up by them; the estimate within the test is not
    assert robust.noise_scale(r) > 1.1 * 1.5
    assert robust.inlier_scale(r) == pytest.approx(1.5, rel=0.03)


@pytest.mark.parametrize("seed", [0, 3])
def test_wrong_labels_relabelled_and_outliers_flagged_from_the_truth(seed):
    config = SceneConfig(n_links=3, noise_px=1.0, outlier_fraction=0.1, mislabel_fraction=0.05)
    scene = simulate_scene(config, seed)
    obs = scene.observations
    result, _ = adjust(scene.truth, obs, scene.camera, scene.tree, BundleOptions())
    d = result.diagnostics
    moved = {m["track"]: m["to"] for m in d["relabelled_tracks"]}
    truth_links = {t: scene.tree.names[k] for t, k in zip(scene.truth.point_tracks, scene.truth.point_links)}
    assert set(moved) == set(scene.truth.diagnostics["outlier_tracks"])
    assert all(truth_links[t] == to for t, to in moved.items())
    flagged = {(f, t) for f, t in d["outlier_observation_ids"]}
    true = {(int(f), obs.track_ids[k]) for f, k in zip(obs.frame[scene.outlier], obs.track[scene.outlier])}
    # the uniform outliers are hundreds of pixels off: all found; at the 99.9% test about one in
    # a thousand good observations is flagged, allow a few
    assert true <= flagged
    assert len(flagged - true) <= 5
    # on the inliers, with the right labels, the adjustment is near the bound of the clean scene
    # (the per-seed RMSE of an efficient estimator scatters by ~+-30% about it)
    bound = cramer_rao(scene.truth, obs, scene.camera, scene.tree, config.noise_px).angle_rmse_deg
    assert evaluate(result, scene.truth).angle_rmse_deg < 1.5 * bound
    assert d["noise_px"] == pytest.approx(1.0, rel=0.1)


def _one_link_problem(rng, n_frames=5, n_tracks=4):
    from artsfm.geometry import se3, so3

    poses = se3.make(so3.exp(rng.normal(scale=0.3, size=(n_frames, 3))),
                     rng.normal(scale=0.1, size=(n_frames, 3)) + [0.0, 0.0, 5.0])
    xyz = rng.normal(scale=0.5, size=(n_tracks, 3))
    x = rng.normal(scale=0.1, size=(n_frames, n_tracks, 2))
    whiten = rng.normal(size=(n_frames, n_tracks, 2, 2)) + 800.0 * np.eye(2)
    return poses, xyz, x, whiten


def test_point_jacobian_matches_central_differences():
    poses, xyz, x, whiten = _one_link_problem(np.random.default_rng(11))
    _, jac = track_labels.point_residuals(poses, xyz, x, whiten)
    h = 1e-6
    for k in range(3):
        step = np.zeros(3)
        step[k] = h
        plus, _ = track_labels.point_residuals(poses, xyz + step, x, whiten)
        minus, _ = track_labels.point_residuals(poses, xyz - step, x, whiten)
        np.testing.assert_allclose(jac[..., k], (plus - minus) / (2 * h), rtol=1e-6, atol=1e-6)


@given(st.integers(1, 6), st.integers(1, 5), st.integers(0, 2**32 - 1))
def test_median_over_frames_is_the_nanmedian(n_frames, n_tracks, seed):
    rng = np.random.default_rng(seed)
    values = rng.normal(size=(n_frames, n_tracks))
    ok = rng.random((n_frames, n_tracks)) < 0.6
    got = track_labels.median_over_frames(values, ok)
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        want = np.nanmedian(np.where(ok, values, np.nan), axis=0)
    np.testing.assert_array_equal(np.isnan(got), np.isnan(want))
    np.testing.assert_allclose(got[~np.isnan(want)], want[~np.isnan(want)])


def test_robust_point_ignores_a_gross_outlier():
    rng = np.random.default_rng(12)
    poses, xyz, _, _ = _one_link_problem(rng, n_frames=8, n_tracks=3)
    cam = np.einsum("fij,pj->fpi", poses[:, :3, :3], xyz) + poses[:, None, :3, 3]
    x = cam[..., :2] / cam[..., 2:]
    x[0, :] += 0.2  # 160 px off in the first frame
    whiten = np.broadcast_to(800.0 * np.eye(2), x.shape[:2] + (2, 2))
    got = track_labels.robust_points(poses, xyz + 0.05, x, whiten, scale=1.0)
    np.testing.assert_allclose(got, xyz, atol=1e-3)
