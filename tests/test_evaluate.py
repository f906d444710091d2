"""Evaluation against the truth: zero for the truth itself and its gauge copies, known errors."""

from dataclasses import replace

import numpy as np
import pytest

from artsfm.evaluate import evaluate, evaluation_table, rereference
from artsfm.geometry import se3, so3
from artsfm.model import KinematicTree
from artsfm.result import Result
from artsfm.simulate import SceneConfig, simulate_paper, simulate_scene


@pytest.fixture(scope="module")
def truth() -> Result:
    return simulate_paper(0, n_frames=8).truth


def _assert_zero(ev, tol=1e-9):
    assert ev.missing_frames == () and ev.missing_joints == () and ev.undetermined_joints == ()
    for j in ev.joints:
        assert j.status == "ok"
        assert j.axis_error_deg == pytest.approx(0.0, abs=tol)
        assert j.line_distance == pytest.approx(0.0, abs=tol)
        assert j.angle_rmse_deg == pytest.approx(0.0, abs=tol)
    assert ev.base_rotation_error_max_deg == pytest.approx(0.0, abs=tol)
    assert ev.base_translation_direction_error_deg == pytest.approx(0.0, abs=tol)
    assert ev.base_translation_scale_error == pytest.approx(0.0, abs=tol)
    assert ev.angle_rmse_deg == pytest.approx(0.0, abs=tol)


def _scaled(result: Result, s: float) -> Result:
    return replace(result, points=s * result.points, joint_point=s * result.joint_point,
                   base_translation=s * result.base_translation)


def test_perfect_result(truth):
    ev = evaluate(truth, truth)
    _assert_zero(ev)
    assert ev.scale == pytest.approx(1.0) and ev.scale_source == "points"
    assert [j.link for j in ev.joints] == ["link1", "link2"]
    np.testing.assert_array_equal(ev.common_frames, truth.frames)
    assert ev.median_depth == pytest.approx(np.median(truth.points[:, 2]))


def test_sign_flipped_joint(truth):
    axis, angles = truth.joint_axis.copy(), truth.angles.copy()
    axis[2] *= -1.0
    angles[:, 2] *= -1.0
    ev = evaluate(replace(truth, joint_axis=axis, angles=angles), truth)
    _assert_zero(ev)
    assert ev.joint("link2").flipped and not ev.joint("link1").flipped


def test_axis_flipped_without_the_angles_is_an_angle_error(truth):
    axis = truth.joint_axis.copy()
    axis[1] *= -1.0
    ev = evaluate(replace(truth, joint_axis=axis), truth)
    assert ev.joint("link1").axis_error_deg == pytest.approx(0.0, abs=1e-9)
    expected = np.degrees(np.sqrt(np.mean((2 * truth.angles[:, 1]) ** 2)))
    assert ev.joint("link1").angle_rmse_deg == pytest.approx(expected)


@pytest.mark.parametrize("s", [0.2, 3.7])
def test_scaled_result(truth, s):
    ev = evaluate(_scaled(truth, s), truth)
    _assert_zero(ev)
    assert ev.scale == pytest.approx(1.0 / s)


def test_scale_from_joint_points_without_common_points(truth):
    estimate = replace(_scaled(truth, 2.0), point_tracks=tuple(f"x{t}" for t in truth.point_tracks))
    ev = evaluate(estimate, truth)
    assert ev.scale_source == "joint points" and ev.scale == pytest.approx(0.5)
    _assert_zero(ev)


def test_known_axis_tilt_and_point_shift(truth):
    axis, point = truth.joint_axis.copy(), truth.joint_point.copy()
    n = axis[1]
    perpendicular = np.cross(n, [1.0, 0.0, 0.0])
    perpendicular /= np.linalg.norm(perpendicular)
    # tilt about the canonical point: both lines still pass through it
    axis[1] = so3.exp(np.radians(5.0) * perpendicular) @ n
    # shift parallel lines apart by 0.07
    point[2] = point[2] + 0.07 * np.cross(axis[2], perpendicular) / np.linalg.norm(np.cross(axis[2], perpendicular))
    ev = evaluate(replace(_scaled(truth, 1.5), joint_axis=axis, joint_point=1.5 * point), truth)
    assert ev.joint("link1").axis_error_deg == pytest.approx(5.0)
    assert ev.joint("link1").line_distance == pytest.approx(0.0, abs=1e-12)
    assert ev.joint("link2").axis_error_deg == pytest.approx(0.0, abs=1e-9)
    assert ev.joint("link2").line_distance == pytest.approx(0.07 / ev.median_depth)


def test_known_angle_and_base_errors(truth):
    angles = truth.angles.copy()
    angles[1:, 2] += np.radians(2.0)
    angles[3, 1] += 2.0 * np.pi  # the same angle, wrapped
    rotation = truth.base_rotation.copy()
    rotation[4] = so3.exp([0.0, np.radians(3.0), 0.0]) @ rotation[4]
    translation = truth.base_translation.copy()
    translation[5] *= 1.1
    ev = evaluate(replace(truth, angles=angles, base_rotation=rotation, base_translation=translation), truth)
    f = len(truth.frames)
    assert ev.joint("link1").angle_rmse_deg == pytest.approx(0.0, abs=1e-9)
    assert ev.joint("link2").angle_rmse_deg == pytest.approx(2.0 * np.sqrt((f - 1) / f))
    assert ev.angle_rmse_deg == pytest.approx(2.0 * np.sqrt((f - 1) / (2 * f)))
    assert ev.base_rotation_error_max_deg == pytest.approx(3.0)
    assert ev.base_rotation_error_mean_deg == pytest.approx(3.0 / f)
    assert ev.base_translation_direction_error_deg == pytest.approx(0.0, abs=1e-9)
    assert ev.base_translation_scale_error == pytest.approx(0.1 / (f - 1))


def test_missing_frames_undetermined_and_missing_joints():
    truth = simulate_scene(SceneConfig(n_links=4, n_frames=6), 0).truth
    keep = np.array([0, 1, 2, 4])
    axis, point = truth.joint_axis.copy(), truth.joint_point.copy()
    axis[2] = point[2] = np.nan
    reasons = (None, None, "never moved", None)
    tree = KinematicTree(truth.tree.names[:3], truth.tree.parents[:3])
    estimate = replace(
        truth, tree=tree, joint_axis=axis[:3], joint_point=point[:3], joint_reason=reasons[:3],
        frames=truth.frames[keep], base_rotation=truth.base_rotation[keep],
        base_translation=truth.base_translation[keep], angles=truth.angles[keep][:, :3],
        point_tracks=truth.point_tracks, point_links=np.minimum(truth.point_links, 2),
    )
    ev = evaluate(estimate, truth)
    assert ev.missing_frames == (3, 5)
    np.testing.assert_array_equal(ev.common_frames, keep)
    assert ev.undetermined_joints == ("link2",) and ev.missing_joints == ("link3",)
    assert ev.joint("link1").status == "ok" and ev.joint("link1").axis_error_deg == pytest.approx(0, abs=1e-9)
    assert ev.joint("link2").status == "undetermined" and ev.joint("link2").reason == "never moved"
    assert np.isnan(ev.joint("link2").axis_error_deg) and np.isnan(ev.joint("link3").angle_rmse_deg)
    rows = evaluation_table(ev)
    status = {r["item"]: r["value"] for r in rows if r["metric"] == "status"}
    assert status == {"joint link2": "undetermined: never moved",
                      "joint link3": "missing: the result has no such link"}
    assert not any(r["item"] in status and isinstance(r["value"], float) for r in rows)
    assert {"item": "frames", "metric": "missing", "value": "3, 5", "unit": ""} in rows
    with pytest.raises(KeyError):
        ev.joint("nope")


def test_joint_that_never_turns_in_the_truth():
    truth = simulate_scene(SceneConfig(n_links=4, n_frames=6, still_joints=(2,)), 0).truth
    held = evaluate(truth, truth)  # the truth's own answer: undetermined, rightly
    assert held.joint("link2").status == "undetermined" and not held.joint("link2").truth_turns
    assert held.joint("link1").status == "ok" and held.joint("link1").truth_turns
    assert held.angle_rmse_deg == pytest.approx(0.0, abs=1e-9)
    axis, point = truth.joint_axis.copy(), truth.joint_point.copy()
    axis[2], point[2] = (0.0, 0.0, 1.0), truth.joint_point[1]
    turned = evaluate(replace(truth, joint_axis=axis, joint_point=point, joint_reason=(None,) * 4), truth)
    assert turned.joint("link2").status == "spurious"
    assert turned.joint("link2").reason == "the truth's joint has no axis (the joint never turns (simulated still))"
    assert np.isnan(turned.joint("link2").axis_error_deg)
    assert turned.angle_rmse_deg == pytest.approx(0.0, abs=1e-9) and turned.joint("link3").status == "ok"


def test_table_rows(truth):
    rows = evaluation_table(evaluate(truth, truth))
    assert all(set(r) == {"item", "metric", "value", "unit"} for r in rows)
    assert [r["metric"] for r in rows if r["item"] == "joint link1"] == \
        ["axis error", "joint line distance", "angle RMSE"]


def test_rereference_keeps_the_camera_points(truth):
    moved = rereference(truth, 3)
    assert moved.reference_frame == 3
    np.testing.assert_allclose(moved.base_rotation[3], np.eye(3), atol=1e-12)
    np.testing.assert_allclose(moved.base_translation[3], 0.0, atol=1e-12)
    np.testing.assert_allclose(moved.angles[3], 0.0, atol=1e-15)

    def camera_points(r):
        return se3.apply(r.link_poses()[:, r.point_links], r.points[None])

    np.testing.assert_allclose(camera_points(moved), camera_points(truth), atol=1e-12)
    for j in truth.tree.joints:
        child = moved.points[moved.point_links == j].mean(axis=0)
        assert np.dot(child - moved.joint_point[j], moved.joint_axis[j]) == pytest.approx(0.0, abs=1e-12)
    back = rereference(moved, 0)
    for name in ("joint_axis", "joint_point", "angles", "base_rotation", "base_translation", "points"):
        np.testing.assert_allclose(getattr(back, name), getattr(truth, name), atol=1e-12)


def test_rereference_to_a_frame_where_an_angle_is_unknown_keeps_that_joint(truth):
    """A link not seen in the new reference frame: its joint's angle there is taken as 0, so
    its other angles stay known and every frame where they are keeps its camera points."""
    j = truth.tree.joints[-1]
    unseen = replace(truth, angles=truth.angles.copy())
    unseen.angles[3, j] = np.nan
    moved = rereference(unseen, 3)
    assert np.isnan(moved.angles[3, j]) and np.isfinite(np.delete(moved.angles[:, j], 3)).all()

    def camera_points(r):
        return se3.apply(r.link_poses()[:, r.point_links], r.points[None])

    others = np.arange(len(truth.frames)) != 3
    np.testing.assert_allclose(camera_points(moved)[others], camera_points(truth)[others], atol=1e-12)


def test_result_with_another_reference_frame(truth):
    estimate = _scaled(rereference(truth, 2), 0.8)
    _assert_zero(evaluate(estimate, truth))
    with pytest.raises(ValueError, match="no frame 99"):
        evaluate(replace(truth, reference_frame=99), truth)


def test_evaluates_a_noisy_estimate_of_a_general_scene():
    truth = simulate_scene(SceneConfig(n_links=3, n_frames=5), 1).truth
    rng = np.random.default_rng(0)
    estimate = replace(truth, points=truth.points + 0.01 * rng.normal(size=truth.points.shape))
    ev = evaluate(estimate, truth)
    assert ev.scale == pytest.approx(1.0, abs=0.01)
    _assert_zero(ev, tol=0.05)


def test_without_a_scale_the_scale_free_errors_remain(truth):
    estimate = replace(truth, point_tracks=(), point_links=np.zeros(0, np.int64), points=np.zeros((0, 3)),
                       joint_point=np.full_like(truth.joint_point, np.nan))
    ev = evaluate(estimate, truth)
    assert ev.scale_source == "none" and np.isnan(ev.scale)
    assert ev.joint("link1").axis_error_deg == pytest.approx(0.0, abs=1e-9)
    assert np.isnan(ev.joint("link1").line_distance)
    assert ev.base_translation_direction_error_deg == pytest.approx(0.0, abs=1e-9)
    assert np.isnan(ev.base_translation_scale_error)
