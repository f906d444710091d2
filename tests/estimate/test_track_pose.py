"""Pose of new frames against a known structure (estimate/track_pose.py).

The "solved model" is the simulator's truth (result schema, reference frame 0), so every error
measured here comes from the frame's own pixels: noise-free frames are recovered to rounding, and
noisy ones agree with the predicted standard deviations.
"""

from __future__ import annotations

import re
from dataclasses import replace

import numpy as np
import pytest

from artsfm.errors import InputError
from artsfm.estimate import track_pose as tp
from artsfm.estimate.track_pose import (PoseTracker, TrackPoseOptions, frame_observations, track_pose,
                                        track_pose_sequence)
from artsfm.geometry import so3
from artsfm.simulate import SceneConfig, simulate_scene

# A four-link tree (base with two children, one grandchild) with 10 tracks per link.
TREE = (-1, 0, 1, 0)


def scene_of(seed: int, noise_px: float = 0.0, n_frames: int = 8, **kwargs):
    config = SceneConfig(n_links=4, topology=TREE, n_frames=n_frames, noise_px=noise_px, points_per_link=10,
                         **kwargs)
    return simulate_scene(config, seed)


@pytest.fixture(scope="module")
def clean():
    return scene_of(11)


@pytest.fixture(scope="module")
def noisy():
    return scene_of(12, noise_px=1.0, n_frames=30)


def rotation_error(r_est, r_true) -> float:
    return float(np.linalg.norm(so3.log(r_est @ r_true.T)))


def errors(pose, truth):
    k = truth.frame_index(pose.frame)
    return (pose.angles - truth.angles[k], rotation_error(pose.base_rotation, truth.base_rotation[k]),
            pose.base_translation - truth.base_translation[k])


# ---------------------------------------------------------------------------------------------
# Accuracy


@pytest.mark.parametrize("warm_start", [False, True])
def test_noise_free_frames_are_recovered_to_rounding(clean, warm_start):
    poses = track_pose_sequence(clean.truth, clean.observations, clean.camera, warm_start=warm_start)
    assert [p.frame for p in poses] == list(range(8))
    for pose in poses:
        assert pose.ok, pose.message
        d_angles, d_rot, d_trans = errors(pose, clean.truth)
        assert np.max(np.abs(d_angles)) < 1e-8
        assert d_rot < 1e-9 and np.max(np.abs(d_trans)) < 1e-8
        assert pose.reprojection_rmse_px < 1e-6
        assert not pose.outlier.any() and pose.inlier.all()
        assert pose.message == "" and all(r is None for r in pose.angle_reasons)
    starts = [p.start for p in poses]
    assert starts == (["pnp"] + ["initial"] * 7 if warm_start else ["pnp"] * 8)


def test_noisy_frames_agree_with_the_predicted_std(noisy):
    """Angle errors within 4 predicted stds, and the stds calibrated: mean z^2 near 1 (90 values)."""
    poses = track_pose_sequence(noisy.truth, noisy.observations, noisy.camera)
    z, base_z = [], []
    for pose in poses:
        assert pose.ok, pose.message
        d_angles, _, d_trans = errors(pose, noisy.truth)
        z.extend(d_angles[1:] / pose.angles_std[1:])
        base_z.extend(d_trans / pose.base_std[3:])
        # the noise per coordinate from the residuals, near the simulated 1 px
        assert 0.7 < pose.noise_px < 1.3
    z, base_z = np.array(z), np.array(base_z)
    assert np.max(np.abs(z)) < 4.0
    assert 0.6 < np.mean(z ** 2) < 1.5
    assert 0.6 < np.mean(base_z ** 2) < 1.5
    # a 1 px noise on 10 tracks a link gives stds of a fraction of a degree to a few degrees
    stds = np.degrees(np.array([p.angles_std[1:] for p in poses]))
    assert 0.05 < np.median(stds) < 3.0


def test_outliers_are_rejected_and_reported():
    scene = scene_of(13, noise_px=1.0, n_frames=10, outlier_fraction=0.15)
    poses = track_pose_sequence(scene.truth, scene.observations, scene.camera)
    obs = scene.observations
    far = np.linalg.norm(obs.uv - scene.uv_clean, axis=1) > 10.0  # a random pixel can land near the truth
    caught = wrong = 0
    for pose in poses:
        assert pose.ok, pose.message
        rows = np.nonzero(obs.frame == pose.frame)[0]
        assert pose.track_ids == tuple(obs.track_ids[t] for t in obs.track[rows])
        caught += np.sum(pose.outlier & far[rows])
        assert np.all(pose.outlier[far[rows]]), "every far outlier is flagged"
        wrong += np.sum(pose.outlier & ~scene.outlier[rows])
        assert set(pose.outlier_tracks) == {t for t, o in zip(pose.track_ids, pose.outlier) if o}
        assert not np.any(pose.inlier & pose.outlier)
        d_angles, _, _ = errors(pose, scene.truth)
        assert np.all(np.abs(d_angles[1:]) < 5.0 * pose.angles_std[1:])
    assert caught == far.sum() > 20
    assert wrong <= 3  # clean observations rejected: the 99.9% test on a few hundred


# ---------------------------------------------------------------------------------------------
# What a frame does not determine


def drop_links(scene, frame: int, links) -> tuple[tuple[str, ...], np.ndarray]:
    ids, uv = frame_observations(scene.observations, frame)
    keep = np.array([scene.truth.point_links[int(t)] not in links for t in ids])
    return tuple(t for t, k in zip(ids, keep) if k), uv[keep]


def test_a_joint_with_no_link_below_seen_is_nan_with_the_reason(clean):
    ids, uv = drop_links(clean, 5, {2})  # link2 is the leaf below link1
    pose = track_pose(clean.truth, ids, uv, clean.camera, frame=5)
    assert pose.ok, pose.message
    assert np.isnan(pose.angles[2]) and np.isnan(pose.angles_std[2])
    assert "not seen" in pose.angle_reasons[2] and "'link2'" in pose.message
    assert np.all(np.isnan(pose.link_poses[2])) and np.all(np.isfinite(pose.link_poses[[0, 1, 3]]))
    d_angles, d_rot, _ = errors(pose, clean.truth)
    assert np.max(np.abs(d_angles[[1, 3]])) < 1e-8 and d_rot < 1e-9
    held = [0, 1, 2, 3, 4, 5, 6, 8]  # (omega, T, theta_1, theta_3): theta_2 is row 7
    assert np.all(np.isnan(pose.covariance[7])) and np.all(np.isfinite(pose.covariance[np.ix_(held, held)]))


def test_without_the_base_the_base_pose_and_the_joint_above_are_not_determined(clean):
    ids, uv = drop_links(clean, 4, {0, 3})  # only link1 and link2 (below joint 1) are seen
    pose = track_pose(clean.truth, ids, uv, clean.camera, frame=4)
    assert pose.ok, pose.message
    assert not pose.base_determined and np.all(np.isnan(pose.base_std))
    assert np.isnan(pose.angles[1]) and "not separable from the base pose" in pose.angle_reasons[1]
    assert np.isnan(pose.angles[3]) and "not seen" in pose.angle_reasons[3]
    assert abs(pose.angles[2] - clean.truth.angles[4, 2]) < 1e-8
    true_links = clean.truth.link_poses()[4]
    assert np.allclose(pose.link_poses[[1, 2]], true_links[[1, 2]], atol=1e-9)


def test_a_joint_without_an_axis_in_the_result_is_rigid_and_nan(clean):
    # a result whose joint 3 never moved: its axis is unknown and the simulated link3 stays rigid
    truth = clean.truth
    axis = truth.joint_axis.copy()
    axis[3] = np.nan
    angles = truth.angles.copy()
    angles[:, 3] = 0.0
    model = replace(truth, joint_axis=axis, angles=angles, joint_reason=(None, None, None, "the joint never moved"))
    cam_from_ref_link = model.link_poses()[6]
    ids, uv = frame_observations(clean.observations, 6)
    xyz = model.points[[int(t) for t in ids]]
    links = model.point_links[[int(t) for t in ids]]
    uv = clean.camera.project(np.einsum("nij,nj->ni", cam_from_ref_link[links, :3, :3], xyz)
                              + cam_from_ref_link[links, :3, 3])
    pose = track_pose(model, ids, uv, clean.camera)
    assert pose.ok, pose.message
    assert np.isnan(pose.angles[3]) and "never moved" in pose.angle_reasons[3]
    assert np.max(np.abs(pose.angles[:3] - truth.angles[6, :3])) < 1e-8
    assert np.allclose(pose.link_poses, cam_from_ref_link, atol=1e-9)


# ---------------------------------------------------------------------------------------------
# Failures are values


def test_too_few_observations_fail_with_a_clear_message(clean):
    ids, uv = frame_observations(clean.observations, 3)
    pose = track_pose(clean.truth, ids[:3], uv[:3], clean.camera)
    assert pose.status == "failed" and not pose.ok
    assert "too few observations: 3 tracks with a 3D point" in pose.message
    assert np.all(np.isnan(pose.base_rotation)) and np.all(np.isnan(pose.angles))
    empty = track_pose(clean.truth, [], np.zeros((0, 2)), clean.camera)
    assert empty.status == "failed" and "0 tracks" in empty.message


def test_no_link_with_enough_tracks_for_pnp_fails_without_a_prior(clean):
    ids, uv = frame_observations(clean.observations, 3)
    links = clean.truth.point_links[[int(t) for t in ids]]
    keep = np.concatenate([np.nonzero(links == link)[0][:3] for link in range(4)])  # 3 tracks per link
    pose = track_pose(clean.truth, [ids[k] for k in keep], uv[keep], clean.camera)
    assert pose.status == "failed" and "needs 4" in pose.message and "start without a prior" in pose.message
    # with a prior the same 12 tracks are enough
    prior = track_pose(clean.truth, ids, uv, clean.camera)
    warm = track_pose(clean.truth, [ids[k] for k in keep], uv[keep], clean.camera, initial=prior)
    assert warm.ok and warm.start == "initial" and np.max(np.abs(warm.angles - prior.angles)) < 1e-8


def test_an_opencv_assertion_in_pnp_is_a_failed_start_not_an_exception(clean, monkeypatch):
    """SQPnP asserts on some degenerate samples (tracks-mid seeds 44 and 85 raised it out of
    reconstruct_ba, whose extension of a window poses frames by track_pose)."""
    import cv2

    from artsfm.estimate import track_pose as module

    def asserting(*args, **kwargs):
        raise cv2.error("OpenCV(5.1.0) sqpnp.cpp:274: error: (-215:Assertion failed) ++num_null_vectors_ <= 6")

    monkeypatch.setattr(module.cv2, "solvePnPRansac", asserting)
    ids, uv = frame_observations(clean.observations, 3)
    pose = track_pose(clean.truth, ids, uv, clean.camera)
    assert pose.status == "failed" and "PnP found no consistent pose" in pose.message


def test_points_on_their_joint_axis_leave_its_angle_undetermined(clean):
    """A link whose points all lie on its joint's axis looks the same at every angle: the
    frame fails with the reason (J^T J singular to rounding; its smallest eigenvalue can come out
    negative, and the condition number then reads infinite, not an overflow)."""
    truth = clean.truth
    leaf = 3
    on_leaf = truth.point_links == leaf
    along = np.linspace(-0.5, 0.5, int(on_leaf.sum()))[:, None]
    points = truth.points.copy()
    points[on_leaf] = truth.joint_point[leaf] + along * truth.joint_axis[leaf]
    model = replace(truth, points=points)
    k = 2
    poses = model.link_poses()[k, model.point_links]  # (P, 4, 4) cam_from_ref of each point's link
    cam = np.einsum("pij,pj->pi", poses[:, :3, :3], points) + poses[:, :3, 3]
    pose = track_pose(model, model.point_tracks, clean.camera.project(cam), clean.camera)
    assert pose.status == "failed"
    assert re.search(r"do not determine the pose \(degenerate configuration: condition number of J\^T J "
                     r"(infinite|\d\.\de\+\d+)\)", pose.message)


def test_unknown_and_duplicate_tracks(clean):
    ids, uv = frame_observations(clean.observations, 2)
    pose = track_pose(clean.truth, list(ids) + ["no such track"], np.vstack([uv, [[1.0, 2.0]]]), clean.camera)
    assert pose.ok and pose.unknown_tracks == ("no such track",) and len(pose.track_ids) == len(ids)
    twice = track_pose(clean.truth, list(ids) + [ids[0]], np.vstack([uv, uv[:1]]), clean.camera)
    assert twice.status == "failed" and f"track '{ids[0]}' is given twice" in twice.message


def test_a_failed_result_is_not_a_model(clean):
    failed = replace(clean.truth, status="failed", message="no frames")
    with pytest.raises(InputError, match="failed estimation"):
        track_pose(failed, ["0"], np.zeros((1, 2)), clean.camera)


# ---------------------------------------------------------------------------------------------
# Streams


def test_warm_start_follows_a_sequence_and_recovers_from_a_bad_prior(noisy):
    cold = track_pose_sequence(noisy.truth, noisy.observations, noisy.camera, frames=range(6), warm_start=False)
    warm = track_pose_sequence(noisy.truth, noisy.observations, noisy.camera, frames=range(6))
    assert [p.start for p in warm] == ["pnp"] + ["initial"] * 5
    for a, b in zip(cold, warm):
        assert a.ok and b.ok
        assert np.max(np.abs(a.angles - b.angles)) < 1e-6  # the same minimum from either start
    # a prior that puts the object behind the camera (turned by 180 degrees) falls back to PnP
    turned = so3.exp(np.array([np.pi, 0.0, 0.0]))
    bad = replace(warm[0], base_rotation=turned @ warm[0].base_rotation, base_translation=turned @ warm[0].base_translation)
    ids, uv = frame_observations(noisy.observations, 5)
    pose = track_pose(noisy.truth, ids, uv, noisy.camera, initial=bad)
    assert pose.ok and pose.start == "pnp" and np.max(np.abs(pose.angles - warm[5].angles)) < 1e-6


def test_the_tracker_keeps_the_last_good_frame(noisy):
    tracker = PoseTracker(noisy.truth, noisy.camera)
    ids, uv = frame_observations(noisy.observations, 0)
    first = tracker.update(ids, uv, frame=0)
    assert first.ok and tracker.last is first
    failed = tracker.update(ids[:2], uv[:2], frame=1)
    assert failed.status == "failed" and tracker.last is first
    ids, uv = frame_observations(noisy.observations, 1)
    assert tracker.update(ids, uv, frame=1).start == "initial"
    tracker.reset()
    assert tracker.update(ids, uv, frame=1).start == "pnp"


# ---------------------------------------------------------------------------------------------
# The Jacobian of the pixel residuals


@pytest.mark.parametrize("about_the_object", [False, True])
def test_jacobian_matches_central_differences_through_distortion(about_the_object):
    scene = scene_of(14, noise_px=0.5, n_frames=4, distortion=(-0.2, 0.05, 0.001, -0.002, 0.01))
    structure = tp.KnownStructure.from_result(scene.truth)
    ids, uv = frame_observations(scene.observations, 3)
    data, _, _ = tp._frame_data(structure, scene.camera, ids, uv)
    k = scene.truth.frame_index(3)
    rng = np.random.default_rng(5)
    pose = tp._Pose(so3.exp(rng.normal(scale=0.02, size=3)) @ scene.truth.base_rotation[k],
                    scene.truth.base_translation[k] + rng.normal(scale=0.01, size=3),
                    scene.truth.angles[k] + rng.normal(scale=0.02, size=4) * [0, 1, 1, 1])
    free = np.array([False, True, True, True])
    pivot = tp._pivot(structure, pose, data) if about_the_object else None
    r, jac = tp.pose_jacobian(structure, scene.camera, pose, data, free, pivot)
    h = 1e-6
    numeric = np.zeros_like(jac)
    for a in range(jac.shape[-1]):
        step = np.zeros(jac.shape[-1])
        step[a] = h
        plus, _ = tp.pixel_residuals(structure, scene.camera, tp._retract(pose, step, free, pivot), data)
        minus, _ = tp.pixel_residuals(structure, scene.camera, tp._retract(pose, -step, free, pivot), data)
        numeric[..., a] = (plus - minus) / (2 * h)
    r0, _ = tp.pixel_residuals(structure, scene.camera, pose, data)
    assert np.allclose(r, r0)
    scale = np.max(np.abs(numeric), axis=(0, 1))
    assert np.max(np.abs(jac - numeric) / scale) < 1e-5


def test_distorted_camera_frames_are_recovered(clean):
    scene = scene_of(15, n_frames=4, distortion=(-0.2, 0.05, 0.001, -0.002, 0.01))
    for pose in track_pose_sequence(scene.truth, scene.observations, scene.camera):
        assert pose.ok
        d_angles, d_rot, _ = errors(pose, scene.truth)
        assert np.max(np.abs(d_angles)) < 1e-7 and d_rot < 1e-8


def test_options_noise_prior_is_used_when_few_residuals_are_spare(clean):
    ids, uv = drop_links(clean, 2, {1, 2, 3})  # the base alone: 10 tracks, 20 residuals, 6 unknowns
    ids, uv = ids[:6], uv[:6]  # 12 residuals, 6 spare: fewer than FEW_SPARE_RESIDUALS
    pose = track_pose(clean.truth, ids, uv, clean.camera, options=TrackPoseOptions(noise_px=0.7))
    assert pose.ok and pose.noise_px == 0.7
    assert all("not seen" in pose.angle_reasons[k] for k in (1, 2, 3))


def test_a_start_by_pnp_takes_the_turn_of_the_model_or_of_the_previous_frame(clean):
    """The angle search of a start by PnP is over [-pi, pi); the model's and a stream's angles
    are continuous over their frames, beyond it where a joint turns through pi. With the
    model's joint 1 a whole turn up (the same poses), each frame started by PnP comes back in
    the model's turn; started by PnP after a previous frame (whose base pose is unknown here, so
    it cannot be a start), in that frame's turn."""
    truth = clean.truth
    up = truth.angles.copy()
    up[:, 1] += 2.0 * np.pi
    model = replace(truth, angles=up)
    poses = track_pose_sequence(model, clean.observations, clean.camera, warm_start=False)
    assert all(p.ok and p.start == "pnp" for p in poses)
    for p in poses:
        np.testing.assert_allclose(p.angles[1:], up[truth.frame_index(p.frame), 1:], atol=1e-6)
    ids, uv = frame_observations(clean.observations, 4)
    previous = track_pose(truth, *frame_observations(clean.observations, 3), clean.camera, frame=3)
    previous = replace(previous, base_rotation=np.full((3, 3), np.nan),
                       angles=previous.angles + np.array([0.0, 0.0, -2.0 * np.pi, 0.0]))
    pose = track_pose(truth, ids, uv, clean.camera, initial=previous)
    assert pose.ok and pose.start == "pnp"
    np.testing.assert_allclose(pose.angles[1:], truth.angles[truth.frame_index(4), 1:] + [0.0, -2.0 * np.pi, 0.0],
                               atol=1e-6)
