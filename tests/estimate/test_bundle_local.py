"""The local adjustment of a few frames inside held structure."""

from dataclasses import replace

import numpy as np

from artsfm.estimate import bundle_local
from artsfm.estimate.bundle_local import locally_adjusted
from artsfm.simulate import SceneConfig, simulate_scene


def _scene_and_truth(seed=3):
    sc = simulate_scene(SceneConfig(n_links=3, points_per_link=24, track_lifetime=0.5, noise_px=1.0, n_frames=14), seed)
    truth = replace(sc.truth, diagnostics={"noise_px": 1.0, "outlier_tracks": []})
    return sc, truth


def test_the_free_frames_are_pulled_back_and_nothing_else_moves():
    """The truth with its last four frames' angles and base translations disturbed: adjusted on
    its last six frames, it reaches the minimum the truth itself is adjusted to there, while the
    other frames, the joint lines and the points no free frame sees are as they were."""
    sc, truth = _scene_and_truth()
    rng = np.random.default_rng(0)
    frames = sc.observations.frames
    angles, trans = truth.angles.copy(), truth.base_translation.copy()
    angles[10:, 1:] += 0.05 * rng.standard_normal((4, 2))
    trans[10:] += 0.01 * rng.standard_normal((4, 3))
    disturbed = replace(truth, angles=angles, base_translation=trans)
    free = np.arange(len(frames)) >= 8
    adjusted, iterations = locally_adjusted(disturbed, sc.observations, sc.camera, sc.tree, free, 20)
    assert 0 < iterations <= 20 * bundle_local.ANNEALING_RUNS  # each run at most 20
    np.testing.assert_array_equal(adjusted.angles[:8], disturbed.angles[:8])
    np.testing.assert_array_equal(adjusted.base_rotation[:8], disturbed.base_rotation[:8])
    np.testing.assert_array_equal(adjusted.base_translation[:8], disturbed.base_translation[:8])
    np.testing.assert_array_equal(adjusted.joint_axis, truth.joint_axis)
    np.testing.assert_array_equal(adjusted.joint_point, truth.joint_point)
    seen_free = set(sc.observations.track_ids[t] for t in sc.observations.track[np.isin(sc.observations.frame,
                                                                                         frames[free])])
    held = np.array([t not in seen_free for t in truth.point_tracks])
    assert held.any() and (~held).any()
    np.testing.assert_array_equal(adjusted.points[held], truth.points[held])
    # the disturbance was 2.9 deg (RMS): gone, the minimum reached from the truth reached again, up
    # to where the annealing stops (the minimum itself is up to 11 deg off the truth in the last
    # frame, where link2 has few tracks)
    from_truth, _ = locally_adjusted(truth, sc.observations, sc.camera, sc.tree, free, 20)
    np.testing.assert_allclose(np.degrees(adjusted.angles), np.degrees(from_truth.angles), rtol=0, atol=0.2)
    assert np.abs(from_truth.angles[8:] - truth.angles[8:]).max() > 1e-3


def test_no_free_frame_leaves_the_result_as_it_is():
    """Only the reference frame asked free (it is always held): nothing to adjust."""
    sc, truth = _scene_and_truth()
    free = sc.observations.frames == truth.reference_frame
    adjusted, iterations = locally_adjusted(truth, sc.observations, sc.camera, sc.tree, free, 20)
    assert adjusted is truth and iterations == 0
