"""Wrongly labelled tracks and gross outliers in the robust refinement of bundle adjustment."""

import numpy as np
import pytest

from artsfm.estimate import robust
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
