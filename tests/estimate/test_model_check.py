"""The likelihood-ratio test of an articulated fit against free links (artsfm.estimate.model_check)."""

from dataclasses import replace

import numpy as np
import pytest
from scipy.stats import chi2

from artsfm.estimate.bundle import BundleOptions, adjust
from artsfm.estimate.initialize import MirrorStarts
from artsfm.estimate.model_check import f_p_value
from artsfm.result import rereference
from artsfm.simulate import SceneConfig, simulate_scene

MISSING40 = SceneConfig(n_links=3, noise_px=1.0, missing_fraction=0.4)


def _test_from(init, scene) -> dict:
    result, _ = adjust(init, scene.observations, scene.camera, scene.tree)
    assert result.ok, result.message
    return result.diagnostics["free_links_test"]


def _truth_start(scene, noise_px):
    truth = rereference(scene.truth, int(scene.observations.frames[0]))
    return replace(truth, diagnostics={"per_link_noise_px": noise_px})


def test_the_fit_in_the_basin_of_the_truth_passes():
    for seed in (13, 21):
        scene = simulate_scene(MISSING40, seed=seed)
        got = _test_from(_truth_start(scene, 1.0), scene)
        # 3 links x 20 frames: the free links add 5 numbers per joint and frame, less a few
        assert 150 < got["dof"] <= 5 * 2 * 18
        assert got["p_value"] > 1e-3 and got["reason"] is None
        # the statistic is chi-square(dof): within 5 sigma of its mean
        assert abs(got["statistic"] - got["dof"]) < 5 * np.sqrt(2 * got["dof"])
        # the noise estimate's: the inliers' residuals less the free links' parameters
        assert got["dof"] < got["residual_dof"] < 2 * len(scene.observations.frame)


def test_a_wrong_basin_fails():
    # seed 13: the links' own motions start the adjustment in a basin 8.6x the bound away
    scene = simulate_scene(MISSING40, seed=13)
    start = MirrorStarts(scene.observations, scene.camera, scene.tree).start(np.array([0, 0, 1]), "wrong")[0]
    got = _test_from(start, scene)
    assert got["p_value"] < 1e-6


def test_links_with_too_few_tracks_leave_the_test_undefined():
    scene = simulate_scene(SceneConfig(n_links=3, noise_px=1.0, points_per_link=(12, 3, 3)), seed=0)
    got = _test_from(_truth_start(scene, 1.0), scene)
    assert got["statistic"] is None and got["p_value"] is None
    assert got["reason"] == "link 'link1' has 3 tracks with points; a free link needs 4"


def test_an_exact_fit_leaves_the_test_undefined():
    # noise free: the free links' sigma would be the rounding's, and so the statistic
    scene = simulate_scene(SceneConfig(n_links=3, noise_px=0.0), seed=0)
    got = _test_from(_truth_start(scene, 1e-3), scene)
    assert got["statistic"] is None and got["p_value"] is None
    assert got["reason"].startswith("the fit is exact (residual RMS ")
    assert got["reason"].endswith("px, below 1e-06): there is no noise to test it against")


def test_a_joint_held_rigid_leaves_the_free_links_its_line_and_angles_to_add():
    """Held rigid, a joint has no line and no angles: the free links add 4 + one angle per
    non-reference frame more than against the fit turning it, and the true model of a joint
    that never turns passes (still-joint seed 37 failed at p 0.0005 with its angles counted)."""
    scene = simulate_scene(SceneConfig(n_links=3, still_joints=(2,)), 37)
    held = _test_from(_truth_start(scene, 1.0), scene)
    axis, point = scene.truth.joint_axis.copy(), scene.truth.joint_point.copy()
    axis[2], point[2] = (0.6, 0.0, 0.8), scene.truth.joint_point[1]
    angles = scene.truth.angles.copy()
    angles[1:, 2] = np.random.default_rng(0).normal(scale=0.01, size=len(angles) - 1)
    turning_start = replace(_truth_start(scene, 1.0), joint_axis=axis, joint_point=point, angles=angles,
                            joint_reason=(None,) * 3)
    turning, _ = adjust(turning_start, scene.observations, scene.camera, scene.tree, BundleOptions(hold_still=False))
    got = turning.diagnostics["free_links_test"]
    assert turning.joint_reason[2] is None
    assert held["dof"] - got["dof"] == 4 + 19
    assert held["p_value"] > 0.001


def _by_statistic(p_value, dof, residual_dof) -> dict:
    """A free-links test's dict whose chi-square p-value is ``p_value`` over ``dof``."""
    return {"statistic": chi2.isf(p_value, dof), "dof": dof, "p_value": p_value, "reason": None,
            "residual_dof": residual_dof}


def test_the_f_p_value_counts_the_noise_estimates_variance_and_tends_to_the_chi_squares():
    for dof, residual_dof in ((180, 950), (612, 2582)):
        f_p = f_p_value(_by_statistic(0.0011, dof, residual_dof))
        assert 0.0011 < f_p < 0.01
    assert f_p_value(_by_statistic(0.0011, 180, 10**9)) == pytest.approx(0.0011, rel=1e-3)
    assert f_p_value({"statistic": None, "dof": None, "p_value": None, "reason": "untested", "residual_dof": None}) == 1.0
