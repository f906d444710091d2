"""The per-link OpenCV baseline on a synthetic three-link chain seen by one camera."""

from __future__ import annotations

import numpy as np
import pytest

from artsfm.camera import Camera
from artsfm.estimate.baseline import GAUGE_JOINTS, METHOD, reconstruct_per_link_opencv
from artsfm.estimate.init import mean_rotation_axis
from artsfm.estimate.init import signed_angle as angle_about_axis
from artsfm.geometry import se3, so3
from artsfm.model import KinematicTree, forward_kinematics
from artsfm.observations import Observations

# The paper's Sec. 6.1 camera: 500 x 500 pixels of size 0.003 at unit focal length.
CAMERA = Camera(500, 500, 1 / 0.003, 1 / 0.003, 249.5, 249.5)
TREE = KinematicTree.chain(["base", "upper", "fore"])
JOINT_POINTS = np.array([[0.0, 0.0, 0.0], [-0.8, -0.8, 3.5], [0.8, 0.8, 3.5]])
DEPTH = 3.5


def chain_scene(seed, n_frames=10, points_per_link=15, noise_px=0.0, still=()):
    """Observations of a chain like the paper's, and its truth; the joints in ``still`` never move.

    returns: observations, truth dict with axes (L, 3), angles (F, L), base (F, 4, 4),
        points (P, 3) in reference coordinates and their links (P,)
    """
    rng = np.random.default_rng(seed)
    lows = (-2.5, -0.8, 0.8)
    structure = [
        np.column_stack([
            rng.uniform(low, low + 1.7, (points_per_link, 2)),
            rng.uniform(3.0, 4.0, points_per_link),
        ])
        for low in lows
    ]
    xyz = np.vstack(structure)
    link = np.repeat(np.arange(3), points_per_link)
    axes = rng.normal(size=(3, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.zeros((n_frames, 3))
    angles[1:, 1:] = rng.uniform(-0.6, 0.6, (n_frames - 1, 2))
    angles[:, list(still)] = 0.0
    centre = np.array([0.0, 0.0, DEPTH])
    rot = so3.exp(0.15 * rng.normal(size=(n_frames, 3)))
    rot[0] = np.eye(3)
    shift = 0.3 * rng.normal(size=(n_frames, 3))
    shift[0] = 0.0
    base = se3.make(rot, centre - rot @ centre + shift)
    poses = forward_kinematics(TREE, base, axes, JOINT_POINTS, angles)[:, link]  # (F, P, 4, 4)
    cam = np.einsum("fpij,pj->fpi", poses[..., :3, :3], xyz) + poses[..., :3, 3]
    uv = CAMERA.project(cam) + rng.uniform(-noise_px, noise_px, cam.shape[:2] + (2,))
    obs = Observations.from_dense(
        np.arange(n_frames), uv, [str(i) for i in range(len(xyz))], [TREE.names[i] for i in link]
    )
    return obs, {"axes": axes, "angles": angles, "base": base, "points": xyz, "links": link}


def errors(result, truth):
    """Axis error (deg) and angle RMSE (deg) per joint over the solved frames, (2,) each; NaN for
    an undetermined joint."""
    axis_deg, angle_deg = [], []
    for j in TREE.joints:
        cos = truth["axes"][j] @ result.joint_axis[j]
        axis_deg.append(np.degrees(np.arccos(np.minimum(1.0, np.abs(cos)))))
        diff = np.sign(cos) * result.angles[:, j] - truth["angles"][result.frames, j]
        angle_deg.append(np.degrees(np.sqrt(np.mean(diff**2))))
    return np.array(axis_deg), np.array(angle_deg)


@pytest.fixture(scope="module")
def exact():
    obs, truth = chain_scene(3)
    return reconstruct_per_link_opencv(obs, CAMERA, TREE), truth


def test_noise_free_recovers_axes_and_angles(exact):
    result, truth = exact
    assert result.ok and result.diagnostics["method"] == METHOD
    assert result.diagnostics["failed_frames"] == [] and list(result.frames) == list(range(10))
    assert result.diagnostics["runtime_s"] > 0.0
    axis_deg, angle_deg = errors(result, truth)
    assert np.all(np.radians(axis_deg) < 1e-6)
    assert np.all(np.radians(angle_deg) < 1e-6)
    assert np.all(result.angles[0] == 0.0)


def test_noise_free_structure_and_base_pose_up_to_one_scale(exact):
    result, truth = exact
    np.testing.assert_allclose(result.base_rotation, truth["base"][:, :3, :3], atol=1e-7)
    assert result.scale_gauge == GAUGE_JOINTS
    assert result.point_tracks == tuple(str(i) for i in range(len(truth["points"])))
    np.testing.assert_array_equal(result.point_links, truth["links"])
    assert np.median(result.points[:, 2]) == pytest.approx(1.0, abs=1e-12)
    assert result.diagnostics["untriangulated_tracks"] == []
    scale = np.median(truth["points"][:, 2])
    np.testing.assert_allclose(scale * result.points, truth["points"], atol=1e-6 * DEPTH)
    np.testing.assert_allclose(scale * result.base_translation, truth["base"][:, :3, 3], atol=1e-6 * DEPTH)
    for j in TREE.joints:
        n, centroid = truth["axes"][j], truth["points"][truth["links"] == j].mean(axis=0)
        canonical = JOINT_POINTS[j] + n * (n @ (centroid - JOINT_POINTS[j]))
        np.testing.assert_allclose(scale * result.joint_point[j], canonical, atol=1e-6 * DEPTH)
        assert result.joint_reason[j] is None


def test_noise_grows_errors_within_a_band():
    # Medians over the 20 joints of 10 scenes. Measured on 20 seeds: at +-1 px uniform noise the
    # axis error has a median of about 5 deg and the angle RMSE about 3 deg, at +-0.2 px about 0.8
    # and 0.5 deg (roughly linear in the noise, as first-order error propagation predicts); the
    # bands allow three times that.
    def medians(noise_px):
        runs = np.array([errors(reconstruct_per_link_opencv(o, CAMERA, TREE), t)
                         for o, t in (chain_scene(seed, noise_px=noise_px) for seed in range(10))])
        return np.median(runs[:, 0]), np.median(runs[:, 1])

    low_axis, low_angle = medians(0.2)
    high_axis, high_angle = medians(1.0)
    assert 1e-3 < low_axis < high_axis < 15.0
    assert 1e-3 < low_angle < high_angle < 10.0


def test_joint_that_never_moves_is_undetermined_and_the_rest_still_solves():
    obs, truth = chain_scene(8, still=[2])
    result = reconstruct_per_link_opencv(obs, CAMERA, TREE)
    assert result.ok and result.scale_gauge == GAUGE_JOINTS
    assert np.all(np.isnan(result.joint_axis[2])) and np.all(np.isnan(result.joint_point[2]))
    assert "did not move" in result.joint_reason[2]
    assert np.all(result.angles[:, 2] == 0.0)
    axis_deg, angle_deg = errors(result, truth)
    assert np.radians(axis_deg[0]) < 1e-6 and np.radians(angle_deg[0]) < 1e-6
    scale = np.median(truth["points"][:, 2])
    np.testing.assert_allclose(scale * result.points, truth["points"], atol=1e-6 * DEPTH)


def test_link_with_too_few_tracks_fails_its_frames():
    obs, truth = chain_scene(4)
    frames, uv = obs.dense()
    fore = obs.tracks_on("fore")
    uv[np.ix_([3, 6], fore[4:])] = np.nan  # four 'fore' tracks left in frames 3 and 6
    sparse = Observations.from_dense(frames, uv, obs.track_ids, obs.track_links)
    result = reconstruct_per_link_opencv(sparse, CAMERA, TREE)
    assert result.ok
    assert list(result.frames) == [0, 1, 2, 4, 5, 7, 8, 9]
    failed = result.diagnostics["failed_frames"]
    assert [f["frame"] for f in failed] == [3, 6]
    for f in failed:
        assert "'fore'" in f["reason"] and "needs 5" in f["reason"]
    assert np.all(np.radians(errors(result, truth)[1]) < 1e-6)


def test_no_solvable_frame_is_a_failed_result():
    obs, _ = chain_scene(5)
    frames, uv = obs.dense()
    uv[1:, obs.tracks_on("base")[3:]] = np.nan
    result = reconstruct_per_link_opencv(
        Observations.from_dense(frames, uv, obs.track_ids, obs.track_links), CAMERA, TREE
    )
    assert result.status == "failed"
    assert "'base'" in result.message
    assert len(result.frames) == 0 and len(result.diagnostics["failed_frames"]) == 9


def test_unobserved_reference_frame_is_a_failed_result():
    obs, _ = chain_scene(5)
    result = reconstruct_per_link_opencv(obs, CAMERA, TREE, reference_frame=42)
    assert result.status == "failed" and "42" in result.message


def test_other_reference_frame():
    obs, truth = chain_scene(6)
    result = reconstruct_per_link_opencv(obs, CAMERA, TREE, reference_frame=2)
    assert result.ok and result.reference_frame == 2
    row = result.frame_index(2)
    np.testing.assert_allclose(result.base_rotation[row], np.eye(3), atol=1e-12)
    assert np.all(result.angles[row] == 0.0)
    relative = truth["angles"] - truth["angles"][2]
    for j in TREE.joints:
        sign = np.sign(result.joint_axis[j] @ truth["axes"][j])
        np.testing.assert_allclose(sign * result.angles[:, j], relative[:, j], atol=1e-6)


def test_repeatable():
    obs, _ = chain_scene(7, noise_px=1.0)
    a = reconstruct_per_link_opencv(obs, CAMERA, TREE)
    b = reconstruct_per_link_opencv(obs, CAMERA, TREE)
    np.testing.assert_array_equal(a.angles, b.angles)
    np.testing.assert_array_equal(a.joint_axis, b.joint_axis)


def test_angle_about_axis_is_signed_and_nearest():
    axis = np.array([2.0, -1.0, 2.0]) / 3.0
    theta = np.array([-3.0, -0.4, 0.0, 1e-9, 2.5, np.pi - 1e-6])
    np.testing.assert_allclose(angle_about_axis(so3.exp(theta[:, None] * axis), axis), theta, atol=1e-12)
    # A rotation slightly off the axis: the nearest rotation about the axis keeps the angle.
    tilted = so3.exp(1e-3 * np.array([1.0, 2.0, 0.0])) @ so3.exp(0.7 * axis)
    assert angle_about_axis(tilted, axis) == pytest.approx(0.7, abs=2e-3)


def test_mean_rotation_axis_sign_and_weight():
    axis = np.array([0.0, 0.6, 0.8])
    rotations = so3.exp(np.array([-0.2, 0.5, 0.9])[:, None] * axis)
    np.testing.assert_allclose(mean_rotation_axis(rotations), axis, atol=1e-12)
    np.testing.assert_allclose(mean_rotation_axis(rotations[:1]), -axis, atol=1e-12)  # angle > 0
    assert mean_rotation_axis(np.tile(np.eye(3), (3, 1, 1))) is None
