"""The closed-form starts of the bundle adjustment (artsfm.estimate.initialize), and the top-down
starts the adjustment asks for where its fit fails the test against free links, and in its
thorough search (BundleOptions.top_down) always."""

from dataclasses import replace

import numpy as np
import pytest

from artsfm.estimate import bundle, bundle_search
from artsfm.estimate.crb import cramer_rao
from artsfm.estimate.initialize import MirrorStarts
from artsfm.evaluate import evaluate, rereference
from artsfm.simulate import SceneConfig, simulate_scene

# 40% of the observations missing: each link's rigid reconstruction alone is degrees off in
# every frame (seed 13: 2-3 deg on the base, 4-9 deg on the children with either image)
MISSING40 = SceneConfig(n_links=3, noise_px=1.0, missing_fraction=0.4)


def _angle_rmse_deg(result, scene) -> float:
    ev = evaluate(result, scene.truth)
    errors = []
    for j in scene.tree.joints:
        joint = ev.joint(scene.tree.names[j])
        sign = -1.0 if joint.flipped else 1.0
        errors.append(sign * result.angles[1:, j] - scene.truth.angles[1:, j])
    return float(np.degrees(np.sqrt(np.mean(np.concatenate(errors) ** 2))))


def test_top_down_starts_take_every_image_of_the_base():
    scene = simulate_scene(MISSING40, seed=13)
    starts = MirrorStarts(scene.observations, scene.camera, scene.tree)
    top_down = [r for r in starts.top_down_starts() if r.ok]
    labels = {r.diagnostics["method"].split("top-down")[0] for r in top_down}
    assert labels == {"closed-form, rigid links (base image 1, ", "closed-form, rigid links (base image 2, "}
    # every link but the base was fitted through its joint
    assert all(r.diagnostics["joint_fits"] == ["link1", "link2"] for r in top_down)


def test_a_fit_that_fails_the_free_links_test_tries_the_top_down_starts(monkeypatch):
    # seed 13: this start of the links' own motions ends 8.6x the bound away (joint 1's axis 14
    # deg off) and fails the test against free links; the top-down starts are then adjusted,
    # to their end, and the lowest cost wins (here a top-down start stands in for by the truth)
    scene = simulate_scene(MISSING40, seed=13)
    starts = MirrorStarts(scene.observations, scene.camera, scene.tree)
    wrong = starts.start(np.array([0, 0, 1]), "wrong")[:1]
    truth = replace(rereference(scene.truth, 0), diagnostics={"method": "closed-form, top-down (the truth)",
                                                               "per_link_noise_px": starts.noise})
    monkeypatch.setattr(bundle_search, "initializations", lambda *args, **kwargs: wrong)
    monkeypatch.setattr(MirrorStarts, "top_down_starts", lambda self: [truth])
    result = bundle.reconstruct_ba(scene.observations, scene.camera, scene.tree)
    assert result.ok, result.message
    assert result.diagnostics["initializations_tried"] == ["closed-form, rigid links (wrong)",
                                                           "closed-form, top-down (the truth)"]
    assert result.diagnostics["initialization"] == "closed-form, top-down (the truth)"
    assert result.diagnostics["free_links_test"]["p_value"] > 1e-3
    bound = cramer_rao(scene.truth, scene.observations, scene.camera, scene.tree, 1.0)
    assert _angle_rmse_deg(result, scene) < 1.5 * bound.angle_rmse_deg


def test_a_fit_that_passes_the_free_links_test_needs_no_top_down_start(monkeypatch):
    scene = simulate_scene(SceneConfig(n_links=3, noise_px=1.0), seed=0)
    monkeypatch.setattr(MirrorStarts, "top_down_starts", lambda self: pytest.fail("top-down starts asked for"))
    result = bundle.reconstruct_ba(scene.observations, scene.camera, scene.tree)
    assert result.ok and result.diagnostics["free_links_test"]["p_value"] > 1e-3


def test_in_the_thorough_search_the_top_down_starts_compete_with_a_fit_the_test_accepts(monkeypatch):
    # seed 48: every start of the links' own motions ends 13 times the bound away in one
    # minimum the test accepts (p 0.12) at a robust cost of 636; a top-down start (the truth
    # stands in for it) ends at 510, 0.92 times the bound
    scene = simulate_scene(MISSING40, seed=48)
    truth = replace(rereference(scene.truth, 0), diagnostics={"method": "closed-form, top-down (the truth)",
                                                               "per_link_noise_px": 1.0})
    monkeypatch.setattr(MirrorStarts, "top_down_starts", lambda self: [truth])
    result = bundle.reconstruct_ba(scene.observations, scene.camera, scene.tree,
                                   options=bundle.BundleOptions(top_down=True))
    assert result.ok, result.message
    assert result.diagnostics["initialization"] == "closed-form, top-down (the truth)"
    bound = cramer_rao(scene.truth, scene.observations, scene.camera, scene.tree, 1.0)
    assert _angle_rmse_deg(result, scene) < 1.5 * bound.angle_rmse_deg
    # without it, and without the refit of the link seen by too few tracks in a frame (which
    # reaches the truth's basin too, basins.refitted_links)
    without = bundle.reconstruct_ba(scene.observations, scene.camera, scene.tree,
                                    options=bundle.BundleOptions(refit_thin_links=False))
    assert without.diagnostics["free_links_test"]["p_value"] > 1e-3  # accepted, and wrong:
    assert _angle_rmse_deg(without, scene) > 5 * bound.angle_rmse_deg


def test_each_top_down_fit_beside_an_accepted_fit_is_checked_for_joints_it_holds(monkeypatch):
    """Beside a fit the test against free links accepts, each top-down fit adjusted is left out
    where it holds a joint that fit turns (``bundle_search._leave_out_if_held``, its own test in
    test_bundle.py): it would otherwise win by the turn charge alone."""
    scene = simulate_scene(SceneConfig(n_links=3, noise_px=1.0, n_frames=8), seed=0)
    checked = []
    leave_out = bundle_search._leave_out_if_held
    monkeypatch.setattr(bundle_search, "_leave_out_if_held",
                        lambda attempts, accepted, tree: checked.append(attempts[-1][0]) or leave_out(attempts, accepted, tree))
    result = bundle.reconstruct_ba(scene.observations, scene.camera, scene.tree,
                                   options=bundle.BundleOptions(top_down=True))
    assert result.ok and all(reason is None for reason in result.joint_reason)
    assert checked and all("top-down" in name for name in checked)


def test_held_where_turning_names_the_joints_one_fit_holds_and_the_other_turns():
    scene = simulate_scene(SceneConfig(n_links=3, noise_px=1.0), seed=0)
    held = replace(scene.truth, joint_reason=(None, "held", None))
    assert bundle_search._held_where_turning(held, scene.truth, scene.tree) == ["link1"]
    assert bundle_search._held_where_turning(scene.truth, held, scene.tree) == []
    assert bundle_search._held_where_turning(held, held, scene.tree) == []


def test_points_at_a_depth_without_a_finite_inverse_fail_the_start_without_overflow(monkeypatch):
    """A median depth of the order of the smallest float (denormal) is no scale: the start
    fails with its reason, no overflow into not-a-number poses."""
    import warnings

    from artsfm.estimate import initialize

    scene = simulate_scene(SceneConfig(n_links=3, noise_px=1.0, n_frames=8), 0)
    triangulate = initialize.triangulate_tracks

    def at_the_camera(*args):
        xyz, rest = triangulate(*args)
        return xyz * 1e-320, rest

    monkeypatch.setattr(initialize, "triangulate_tracks", at_the_camera)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        results = initialize.initializations(scene.observations, scene.camera, scene.tree)
    reasons = [r.message for r in results if not r.ok]
    assert "the linear translations put the points at or behind the camera" in reasons
