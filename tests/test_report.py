"""Residuals, figures and the joint table on a small synthetic 3-link chain."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from rich.console import Console

from artsfm.camera import Camera
from artsfm.evaluate import rereference
from artsfm.geometry import so3
from artsfm.model import KinematicTree, forward_kinematics
from artsfm.observations import Observations
from artsfm.report import (
    joint_table,
    render_joint_table,
    reprojection_residuals,
    write_figures,
)
from artsfm.result import Result

FRAMES = np.array([0, 1, 2, 4, 5])
POINTS_PER_LINK = 8


def make_truth(seed: int = 0) -> Result:
    """A 3-link arm about 4 units in front of the camera, moving over five frames."""
    rng = np.random.default_rng(seed)
    tree = KinematicTree.chain(["base", "upper", "fore"])
    axes = np.array([[np.nan] * 3, [0.0, 0.6, -0.8], [0.0, 0.0, -1.0]])
    joint_points = np.array([[np.nan] * 3, [-0.8, -0.8, 4.0], [0.8, 0.8, 3.8]])
    centres = np.array([[-1.6, -1.6, 4.2], [0.0, 0.0, 3.9], [1.6, 1.6, 3.6]])
    points = np.concatenate([c + rng.uniform(-0.5, 0.5, (POINTS_PER_LINK, 3)) for c in centres])
    links = np.repeat(np.arange(3), POINTS_PER_LINK)
    t = np.arange(len(FRAMES), dtype=np.float64)
    angles = np.stack([np.zeros_like(t), 0.15 * t, -0.1 * t * (1 + 0.3 * t)], axis=1)
    base_rotation = so3.exp(np.outer(t, [0.01, -0.02, 0.015]))
    base_translation = np.outer(t, [0.02, -0.01, 0.03])
    return Result(
        tree=tree, reference_frame=0, scale_gauge="simulation units",
        joint_axis=axes, joint_point=joint_points, frames=FRAMES,
        base_rotation=base_rotation, base_translation=base_translation, angles=angles,
        point_tracks=tuple(str(10 + k) for k in range(len(points))), point_links=links,
        points=points,
    )


def make_camera() -> Camera:
    return Camera(width=640, height=480, fx=500.0, fy=500.0, cx=319.5, cy=239.5)


def observe(truth: Result, camera: Camera) -> Observations:
    """Exact projections, one missing observation, plus a track and a frame the result lacks."""
    poses = forward_kinematics(truth.tree, truth.cam_from_ref_base(), np.nan_to_num(truth.joint_axis),
                               np.nan_to_num(truth.joint_point), truth.angles)
    link_pose = poses[:, truth.point_links]  # (F, P, 4, 4)
    cam = np.einsum("fpij,pj->fpi", link_pose[..., :3, :3], truth.points) + link_pose[..., :3, 3]
    uv = camera.project(cam)
    uv[2, 5] = np.nan
    extra_track = np.full((len(FRAMES), 1, 2), 100.0)
    extra_frame = np.full((1, len(truth.points) + 1, 2), 200.0)
    uv = np.concatenate([np.concatenate([uv, extra_track], axis=1), extra_frame])
    names = truth.tree.names
    return Observations.from_dense(
        np.append(FRAMES, 9), uv, truth.point_tracks + ("unreconstructed",),
        tuple(names[i] for i in truth.point_links) + ("base",),
    )


def rescaled_and_flipped(truth: Result, scale: float, flip_joint: int) -> Result:
    """The same motion seen through the scale gauge and the (n, theta) ~ (-n, -theta) ambiguity."""
    axes = truth.joint_axis.copy()
    angles = truth.angles.copy()
    axes[flip_joint] *= -1
    angles[:, flip_joint] *= -1
    return dataclasses.replace(
        truth, joint_axis=axes, angles=angles, joint_point=truth.joint_point * scale,
        points=truth.points * scale, base_translation=truth.base_translation * scale,
        angles_std=np.full_like(angles, np.radians(1.0)), scale_gauge="median depth is 1",
    )


@pytest.fixture(scope="module")
def scene():
    truth = make_truth()
    camera = make_camera()
    return truth, observe(truth, camera), camera


def test_residuals_vanish_for_the_true_motion_and_skip_unexplained_rows(scene):
    truth, obs, camera = scene
    res = reprojection_residuals(truth, obs, camera)
    assert len(res) == len(FRAMES) * len(truth.points) - 1
    assert set(res.frame) == set(FRAMES)
    assert "unreconstructed" not in {obs.track_ids[t] for t in res.track}
    np.testing.assert_allclose(res.residual, 0.0, atol=1e-9)
    np.testing.assert_array_equal(res.link, truth.point_links[res.track])
    assert res.rmse < 1e-9
    assert res.rmse_per_link().shape == (3,)
    assert res.rmse_per_frame().shape == (len(FRAMES),)


def test_residuals_are_scale_and_sign_invariant(scene):
    truth, obs, camera = scene
    res = reprojection_residuals(rescaled_and_flipped(truth, 0.25, 2), obs, camera)
    np.testing.assert_allclose(res.residual, 0.0, atol=1e-9)


def test_a_pixel_offset_shows_in_its_row_link_and_frame(scene):
    truth, obs, camera = scene
    row = 17
    uv = obs.uv.copy()
    uv[row] += (3.0, -4.0)
    res = reprojection_residuals(truth, dataclasses.replace(obs, uv=uv), camera)
    hit = np.nonzero((res.frame == obs.frame[row]) & (res.track == obs.track[row]))[0]
    assert len(hit) == 1
    np.testing.assert_allclose(res.residual[hit[0]], (3.0, -4.0), atol=1e-9)
    np.testing.assert_allclose(np.delete(res.residual, hit[0], axis=0), 0.0, atol=1e-9)
    assert res.rmse == pytest.approx(5.0 / np.sqrt(len(res)))
    link = truth.point_links[obs.track[row]]
    per_link = res.rmse_per_link()
    assert per_link[link] == pytest.approx(5.0 / np.sqrt(np.count_nonzero(res.link == link)))
    assert np.all(np.delete(per_link, link) < 1e-9)
    f = np.searchsorted(FRAMES, obs.frame[row])
    per_frame = res.rmse_per_frame()
    assert per_frame[f] == pytest.approx(5.0 / np.sqrt(np.count_nonzero(res.frame == FRAMES[f])))
    summary = res.summary()
    assert summary["observations"] == len(res)
    assert summary["rmse_px_per_frame"][int(FRAMES[f])] == pytest.approx(per_frame[f])


def test_points_behind_the_camera_are_nan_and_left_out_of_the_rmse(scene):
    truth, obs, camera = scene
    points = truth.points.copy()
    points[0, 2] = -1.0
    res = reprojection_residuals(dataclasses.replace(truth, points=points), obs, camera)
    assert np.count_nonzero(~res.valid) == np.count_nonzero(res.track == 0)
    assert res.summary()["behind_camera"] == np.count_nonzero(res.track == 0)
    assert np.isfinite(res.rmse)


def _assert_png(path, min_bytes=5_000):
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(data) > min_bytes


def test_write_figures_without_truth(scene, tmp_path):
    truth, obs, camera = scene
    paths = write_figures(truth, obs, camera, tmp_path / "new" / "dir")
    assert [p.name for p in paths] == ["structure.png", "angles.png", "residuals.png"]
    for p in paths:
        _assert_png(p)


def test_write_figures_with_truth_and_uncertainty(scene, tmp_path):
    truth, obs, camera = scene
    estimate = rescaled_and_flipped(truth, 0.25, 1)
    paths = write_figures(estimate, obs, camera, tmp_path, truth=truth)
    assert len(paths) == 3
    for p in paths:
        _assert_png(p)


def test_joint_table_reports_the_inputs(scene):
    truth, _, _ = scene
    rows = joint_table(truth, frame=4)
    assert [r["joint"] for r in rows] == ["upper", "fore"]
    assert [r["parent"] for r in rows] == ["base", "upper"]
    for row, i in zip(rows, (1, 2)):
        assert row["frame"] == 4
        np.testing.assert_allclose(row["axis"], truth.joint_axis[i])
        np.testing.assert_allclose(row["point"], truth.joint_point[i])
        assert row["angle_deg"] == pytest.approx(np.degrees(truth.angles[3, i]))
        assert "truth_axis" not in row


def test_joint_table_defaults_to_the_frame_of_largest_motion(scene):
    truth, _, _ = scene
    assert {r["frame"] for r in joint_table(truth)} == {int(FRAMES[-1])}


def test_joint_table_errors_vanish_up_to_scale_and_axis_sign(scene):
    truth, _, _ = scene
    estimate = rescaled_and_flipped(truth, 0.25, 2)
    rows = joint_table(estimate, truth)
    assert [r["flipped"] for r in rows] == [False, True]
    for row, i in zip(rows, (1, 2)):
        np.testing.assert_allclose(row["axis"], estimate.joint_axis[i])
        np.testing.assert_allclose(row["truth_axis"], truth.joint_axis[i])
        np.testing.assert_allclose(row["truth_point"], truth.joint_point[i])
        assert row["scale"] == pytest.approx(4.0)
        assert row["axis_error_deg"] == pytest.approx(0.0, abs=1e-6)
        assert row["point_error"] == pytest.approx(0.0, abs=1e-9)
        assert row["angle_error_deg"] == pytest.approx(0.0, abs=1e-9)


def test_a_truth_with_another_reference_frame_is_re_expressed_in_the_estimates(scene):
    truth, _, _ = scene
    rows = joint_table(rescaled_and_flipped(truth, 0.5, 1), rereference(truth, 2), frame=4)
    for row, i in zip(rows, (1, 2)):
        np.testing.assert_allclose(row["truth_point"], truth.joint_point[i], atol=1e-9)
        assert row["truth_angle_deg"] == pytest.approx(np.degrees(truth.angles[3, i]))
        assert row["axis_error_deg"] == pytest.approx(0.0, abs=1e-6)
        assert row["point_error"] == pytest.approx(0.0, abs=1e-9)
        assert row["angle_error_deg"] == pytest.approx(0.0, abs=1e-9)


def test_joint_table_errors_measure_a_perturbation(scene):
    truth, _, _ = scene
    axes = truth.joint_axis.copy()
    axes[1] = so3.exp(np.array([np.radians(2.0), 0.0, 0.0])) @ axes[1]
    angles = truth.angles.copy()
    angles[:, 2] += np.radians(1.5)
    points = truth.joint_point.copy()
    points[2] += (0.0, 0.03, 0.04)
    rows = joint_table(dataclasses.replace(truth, joint_axis=axes, joint_point=points,
                                           angles=angles), truth, frame=2)
    assert rows[0]["axis_error_deg"] == pytest.approx(2.0, abs=1e-6)
    assert rows[1]["point_error"] == pytest.approx(0.05, abs=1e-9)
    assert rows[1]["angle_error_deg"] == pytest.approx(1.5, abs=1e-9)


def test_render_joint_table(scene):
    truth, _, _ = scene
    estimate = rescaled_and_flipped(truth, 0.25, 2)
    console = Console(width=160, record=True)
    for rows in (joint_table(estimate), joint_table(estimate, truth)):
        console.print(render_joint_table(rows))
    text = console.export_text()
    assert "upper" in text and "fore" in text and "truth" in text and "error" in text
    assert f"{estimate.joint_axis[1][1]:.4f}" in text


def test_undetermined_joint_is_none_with_its_reason(scene):
    truth, obs, camera = scene
    axes = truth.joint_axis.copy()
    points = truth.joint_point.copy()
    axes[2] = points[2] = np.nan
    broken = dataclasses.replace(truth, joint_axis=axes, joint_point=points,
                                 joint_reason=(None, None, "joint 'fore' never moved"))
    rows = joint_table(broken, truth)
    assert rows[1]["axis"] is None and rows[1]["point"] is None
    assert rows[1]["reason"] == "joint 'fore' never moved"
    assert rows[1]["axis_error_deg"] is None and rows[1]["point_error"] is None
    console = Console(width=160, record=True)
    console.print(render_joint_table(rows))
    assert "never moved" in console.export_text()
