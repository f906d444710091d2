"""Links reconstructed as rigid objects over all frames; mirror images chosen through the joints."""

import numpy as np
import pytest

from artsfm.estimate.initialize import _mirror_choices
from artsfm.estimate.rigid import RigidCandidates, choose_mirrors, rigid_link_candidates
from artsfm.geometry import so3
from artsfm.model import KinematicTree
from artsfm.simulate import SceneConfig, simulate_scene

MIRROR = np.diag([1.0, 1.0, -1.0])


def _chain_rotations(rng, n_frames=10):
    """(F, 3, 3) link rotations of a 3-link chain with fixed joint axes, and the tree."""
    tree = KinematicTree.chain(["base", "upper", "lower"])
    base = so3.exp(0.3 * rng.normal(size=(n_frames, 3)))
    axes = so3.exp(rng.normal(size=(2, 3))) @ [0.0, 0.0, 1.0]
    angles = rng.uniform(-0.8, 0.8, size=(n_frames, 2))
    upper = base @ so3.exp(axes[0] * angles[:, :1])
    lower = upper @ so3.exp(axes[1] * angles[:, 1:])
    return tree, np.stack([base, upper, lower], axis=1)


def test_the_joints_pick_the_consistent_mirror_images():
    rng = np.random.default_rng(1)
    tree, rot = _chain_rotations(rng)
    truth_choice = np.array([1, 0, 1])
    images = np.stack([rot, MIRROR @ rot @ MIRROR])  # (2, F, L, 3, 3): image 0 true, 1 mirrored
    rotation = np.where(truth_choice[None, None, :, None, None] == 0, images[[1, 0]], images)
    candidates = RigidCandidates(rotation, np.ones((2, 3)))
    np.testing.assert_array_equal(choose_mirrors(tree, candidates, 0, 1), truth_choice)
    np.testing.assert_array_equal(choose_mirrors(tree, candidates, 2, 1), truth_choice)  # from a leaf
    # anchored in the wrong image, the joints carry the whole mirrored solution
    np.testing.assert_array_equal(choose_mirrors(tree, candidates, 0, 0), 1 - truth_choice)
    choices = _mirror_choices(tree, candidates)
    assert {tuple(c) for c in choices} == {tuple(truth_choice), tuple(1 - truth_choice)}


def test_a_link_without_reconstruction_is_left_out():
    rng = np.random.default_rng(2)
    tree, rot = _chain_rotations(rng)
    cost = np.ones((2, 3))
    cost[:, 1] = np.inf
    candidates = RigidCandidates(np.stack([rot, MIRROR @ rot @ MIRROR]), cost)
    np.testing.assert_array_equal(choose_mirrors(tree, candidates, 0, 0), [0, -1, -1])
    np.testing.assert_array_equal(choose_mirrors(tree, candidates, 1, 0), [-1, -1, -1])


@pytest.mark.parametrize("seed", [0, 3])
def test_rigid_reconstructions_of_a_simulated_arm_hold_its_rotations(seed):
    """Thin links seen from 5 units away: one mirror choice puts every link within a few
    degrees (two-view motions of the same links err by 5-15 deg)."""
    config = SceneConfig(n_links=3, noise_px=0.5)
    scene = simulate_scene(config, seed)
    frames, uv = scene.observations.dense()
    rays = scene.camera.rays_from_pixels(uv)
    track_link = scene.tree.link_indices(scene.observations.track_links)
    candidates = rigid_link_candidates(rays, track_link, 3, 0, scene.camera.pixel_scale, config.noise_px, 3.0)
    true_rot = scene.truth.link_poses()[:, :, :3, :3]
    best = np.inf
    for choice in _mirror_choices(scene.tree, candidates):
        rot = candidates.rotation[choice, :, np.arange(3)]  # (L, F, 3, 3)
        err = np.linalg.norm(so3.log(np.swapaxes(true_rot, -1, -2) @ np.swapaxes(rot, 0, 1)), axis=-1)
        best = min(best, float(np.degrees(np.median(err))))
    assert best < 3.0


def test_rigid_fits_judge_outliers_and_wrong_labels_under_full_perspective():
    """Over seeds 0-11 of the outliers scenario (uniform random pixels and wrongly labelled
    tracks, ~18% of a link's observations bad): the fits' inlier masks keep few of the bad
    observations and drop few good ones, and the better mirror image of most links is within
    a few degrees (oracle inliers give 2-4 deg median). Measured: 130 of 1296 bad kept (most
    of them of wrongly labelled tracks that the link's fit explains within the noise), 338 of
    7344 good dropped, 27 of 36 links within 6 deg (before the fits were compared on all the
    link's observations and wrong tracks left out whole: 182, 371, 28; with every point started
    from whichever of shape and triangulation reprojected better: 116, 223, 28)."""
    config = SceneConfig(n_links=3, noise_px=1.0, outlier_fraction=0.1, mislabel_fraction=0.05)
    kept, n_bad, dropped, n_good, close = 0, 0, 0, 0, 0
    for seed in range(12):
        scene = simulate_scene(config, seed)
        obs, camera = scene.observations, scene.camera
        _, uv = obs.dense()
        rays = camera.rays_from_pixels(uv)
        seen = np.isfinite(rays[..., 0])
        track_link = scene.tree.link_indices(obs.track_links)
        bad = np.zeros(seen.shape, bool)
        bad[obs.frame[scene.outlier], obs.track[scene.outlier]] = True
        bad |= seen & (scene.truth.point_links != track_link)[None, :]
        cand = rigid_link_candidates(rays, track_link, 3, 0, camera.pixel_scale, 1.0, 4.0)
        kept, n_bad = kept + np.sum(cand.inlier & bad), n_bad + np.sum(bad)
        dropped, n_good = dropped + np.sum(~cand.inlier & seen & ~bad), n_good + np.sum(seen & ~bad)
        truth = scene.truth.link_poses()[:, :, :3, :3]
        for link in range(3):
            errors = [np.nanmedian(np.degrees(np.linalg.norm(so3.log(np.swapaxes(truth[:, link], -1, -2)
                                                                     @ cand.rotation[k, :, link]), axis=1)))
                      for k in (0, 1)]
            close += min(errors) < 6.0
    assert kept <= 0.11 * n_bad
    assert dropped <= 0.05 * n_good
    assert close >= 26


@pytest.mark.parametrize("noise_px", [1.0, 4.0])
def test_rigid_fits_see_the_noise(noise_px):
    """The rigid fits' noise, with their degrees of freedom, is the image noise (over 3 links of
    12 tracks and 20 frames, +-15%), given inlier tests wide enough for it."""
    scene = simulate_scene(SceneConfig(n_links=3, noise_px=noise_px), 1)
    frames, uv = scene.observations.dense()
    rays = scene.camera.rays_from_pixels(uv)
    track_link = scene.tree.link_indices(scene.observations.track_links)
    candidates = rigid_link_candidates(rays, track_link, 3, 0, scene.camera.pixel_scale, noise_px,
                                       4.0 * noise_px)
    np.testing.assert_allclose(candidates.noise_px, noise_px, rtol=0.15)


def test_the_links_are_fitted_again_when_their_fits_see_more_noise():
    """At 4 px the two-view fits see about 1.4 px; the starts carry what the rigid fits see."""
    from artsfm.estimate.initialize import initializations

    scene = simulate_scene(SceneConfig(n_links=3, noise_px=4.0), 1)
    starts = initializations(scene.observations, scene.camera, scene.tree)
    noise = {r.diagnostics["per_link_noise_px"] for r in starts if r.ok}
    assert len(noise) == 1
    assert noise.pop() == pytest.approx(4.0, rel=0.15)


def test_a_track_off_in_most_frames_is_left_out_as_a_whole():
    """Residual lengths of 1 px noise with 10% gross outliers in every track: no track is
    marked; a track 6 px off in 70% of its frames (one moving with another link) is."""
    from artsfm.estimate.rigid import _wrong_tracks

    rng = np.random.default_rng(5)
    n_frames, n_tracks = 20, 12
    error = np.linalg.norm(rng.normal(size=(n_frames, n_tracks, 2)), axis=-1)
    gross = rng.random((n_frames, n_tracks)) < 0.1
    error[gross] = rng.uniform(50.0, 500.0, size=gross.sum())
    error[rng.random(n_frames) < 0.7, 3] += 6.0
    error[0, 5] = np.nan  # unjudged observations do not count
    marked = _wrong_tracks(error, 1.0)
    np.testing.assert_array_equal(np.nonzero(marked)[0], [3])


def test_start_points_behind_the_camera_are_triangulated_on_the_poses():
    """An affine shape with stretched depths puts points behind the camera; on exact poses
    the start of those points is their triangulation, and every start is within the noise of
    the rays of its point."""
    from artsfm.estimate.rigid import _start_points
    from artsfm.geometry import se3

    rng = np.random.default_rng(6)
    n_frames, n_tracks, pixel_scale = 10, 8, 800.0
    poses = se3.make(so3.exp(0.1 * rng.normal(size=(n_frames, 3))), 0.2 * rng.normal(size=(n_frames, 3)))
    poses[0] = np.eye(4)
    xyz = rng.normal(scale=0.3, size=(n_tracks, 3)) + [0.0, 0.0, 5.0]
    y = np.einsum("fij,pj->fpi", poses[:, :3, :3], xyz) + poses[:, None, :3, 3]
    rays = y / y[..., 2:]
    rays[..., :2] += rng.normal(scale=1.0 / pixel_scale, size=rays[..., :2].shape)
    shape = xyz.copy()
    shape[:2, 2] = [-40.0, -3.0]  # behind the camera
    start = _start_points(poses, shape, rays, pixel_scale, 1.0)
    assert np.all(start[:, 2] > 0)
    # a point 5 units away seen over ~0.2 unit baselines at 1 px / 800 px: depth sigma ~0.03
    np.testing.assert_allclose(start, xyz, atol=0.15)
