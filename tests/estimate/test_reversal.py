"""The depth reversal of a fit (:func:`artsfm.estimate.basins.reflected`, :func:`reversal_choices`)."""

from dataclasses import replace

import numpy as np
import pytest

from artsfm.estimate import bundle, bundle_fit, bundle_search
from artsfm.estimate.basins import align_signs, reflected, reversal_choices
from artsfm.estimate.initialize import MirrorStarts
from artsfm.simulate import SceneConfig, simulate_scene


def _camera_points(result):
    """(F, P, 3) every point in the camera frame of every frame."""
    poses = result.link_poses()[:, np.asarray(result.point_links)]
    return np.einsum("fpij,pj->fpi", poses[..., :3, :3], result.points) + poses[..., :3, 3]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_reflection_mirrors_every_frame_through_the_object_centre(seed):
    """Each frame's points are reflected through the plane across the line of sight at their
    centroid; the reference pose stays the identity, and reflecting twice gives the fit back."""
    truth = simulate_scene(SceneConfig(n_links=4, topology="tree", n_frames=6), seed).truth
    mirror = reflected(truth)
    x, y = _camera_points(truth), _camera_points(mirror)
    centre = x.mean(axis=1, keepdims=True)
    view = centre / np.linalg.norm(centre, axis=2, keepdims=True)
    expected = x - 2.0 * np.sum((x - centre) * view, axis=2, keepdims=True) * view
    np.testing.assert_allclose(y, expected, atol=1e-12)
    ref = mirror.frame_index(mirror.reference_frame)
    np.testing.assert_allclose(mirror.base_rotation[ref], np.eye(3), atol=1e-12)
    np.testing.assert_allclose(mirror.base_translation[ref], 0.0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(mirror.base_rotation), 1.0)
    np.testing.assert_allclose(np.linalg.norm(mirror.joint_axis[1:], axis=1), 1.0)
    twice = reflected(mirror)
    for key in ("base_rotation", "base_translation", "joint_axis", "angles", "points"):
        np.testing.assert_allclose(getattr(twice, key), getattr(truth, key), atol=1e-12, err_msg=key)


def test_the_reversal_of_a_reversed_fit_reaches_the_true_basin():
    """A 3-link chain at 2 px (the benchmark's chain3-2px seed 142, which ended in the reversed
    basin at 7.4 times the bound): adjusted from the reflected truth the fit stays in the
    reversed basin, and its reversal's adjustment comes back to the truth's cost."""
    scene = simulate_scene(SceneConfig(n_links=3, noise_px=2.0), 142)
    obs, camera, tree = scene.observations, scene.camera, scene.tree
    starts = MirrorStarts(obs, camera, tree)

    def usable(start):
        start.diagnostics["per_link_noise_px"] = starts.noise
        return bundle_search._usable_start(start.diagnostics.get("method", "truth"), start, obs, camera, tree, [],
                                    common_px=starts.noise)

    def adjusted(start):
        result, cost, _ = bundle_fit._adjust(usable(start)[1], obs, bundle.BundleOptions(), check=False)
        return result, cost

    def screened(inits):  # as the bundle adjustment ranks starts: by a short adjustment
        named = [usable(r) for r in inits]
        return sorted(zip(bundle_search._screen([p for _, p in named], bundle.BundleOptions()), named), key=lambda c: c[0])

    right, right_cost = adjusted(scene.truth)
    wrong, wrong_cost = adjusted(reflected(scene.truth))
    assert wrong_cost > right_cost * 1.02  # the reversed basin, not the truth's
    chosen = reversal_choices(starts, "test", wrong, screened)
    assert len(chosen) == 2  # of the three reversals, the two of lowest screened cost
    assert chosen[0][0] <= chosen[1][0]
    for _, (name, prepared) in chosen:
        assert "depth reversal of test" in name
        result, cost, _ = bundle_fit._adjust(prepared, obs, bundle.BundleOptions(), check=False)
        assert cost == pytest.approx(right_cost, rel=1e-4)
        np.testing.assert_allclose(np.abs(result.angles), np.abs(right.angles), atol=np.radians(0.05))


def test_align_signs_flips_only_the_joints_that_point_against():
    truth = simulate_scene(SceneConfig(n_links=4, n_frames=5), 0).truth
    other = replace(truth, joint_axis=truth.joint_axis.copy(), angles=truth.angles.copy())
    other.joint_axis[2] *= -1.0
    other.angles[:, 2] *= -1.0
    align_signs(other, truth)
    np.testing.assert_allclose(other.joint_axis, truth.joint_axis, atol=1e-12)
    np.testing.assert_allclose(other.angles, truth.angles, atol=1e-12)
