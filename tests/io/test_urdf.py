"""URDF export: yourdfpy forward kinematics reproduces every link's pose relative to the base."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

yourdfpy = pytest.importorskip("yourdfpy")

from artsfm.errors import InputError  # noqa: E402
from artsfm.geometry import se3  # noqa: E402
from artsfm.io.urdf import urdf_text, write_urdf  # noqa: E402
from artsfm.simulate import SceneConfig, simulate_paper, simulate_scene  # noqa: E402


def _scene(topology, seed=1, n_links=5, n_frames=12):
    config = SceneConfig(n_links=n_links, topology=topology, n_frames=n_frames, noise_px=0.0)
    return simulate_scene(config, seed=seed).truth


def _load(path):
    urdf = yourdfpy.URDF.load(str(path), load_meshes=False, build_scene_graph=True)
    assert urdf.validate(), urdf.errors
    return urdf


def _check_every_frame(urdf, result):
    """URDF base_from_link of every link in every frame against Result.link_poses()."""
    poses = result.link_poses()  # (F, L, 4, 4) cam_from_ref
    names = result.tree.names
    actuated = set(urdf.actuated_joint_names)
    urdf.update_cfg({j: 0.0 for j in actuated})
    # At angle 0 every link frame is a pure translation to its origin o_i.
    origin = {n: urdf.get_transform(n, names[0]) for n in names}
    for t in origin.values():
        np.testing.assert_allclose(t[:3, :3], np.eye(3), atol=1e-15)
    worst = 0.0
    for f in range(len(result.frames)):
        cfg = {f"{n}_joint": float(result.angles[f, i]) for i, n in enumerate(names) if f"{n}_joint" in actuated}
        urdf.update_cfg(cfg)
        base_inv = se3.inverse(poses[f, 0])
        for i, n in enumerate(names):
            got = urdf.get_transform(n, names[0]) @ se3.inverse(origin[n])
            want = base_inv @ poses[f, i]
            worst = max(worst, float(np.abs(got - want).max()))
    assert worst < 1e-12
    return origin


@pytest.mark.parametrize("topology", ["chain", "tree", (-1, 0, 0, 1, 1, 2)])
def test_every_frame_matches_link_poses(tmp_path, topology):
    result = _scene(topology, n_links=6 if isinstance(topology, tuple) else 5)
    path = tmp_path / "object.urdf"
    write_urdf(path, result)
    urdf = _load(path)
    assert urdf.base_link == "base"
    assert sorted(urdf.actuated_joint_names) == sorted(f"{n}_joint" for n in result.tree.names[1:])
    origin = _check_every_frame(urdf, result)
    # Link frames sit at the joint points, with axes along the estimated joint axes.
    for i in result.tree.joints:
        name = result.tree.names[i]
        np.testing.assert_allclose(origin[name][:3, 3], result.joint_point[i], atol=1e-12)
        joint = urdf.joint_map[f"{name}_joint"]
        assert joint.type == "revolute"
        assert joint.parent == result.tree.names[result.tree.parents[i]]
        np.testing.assert_allclose(joint.axis, result.joint_axis[i], atol=1e-15)
        assert joint.limit.lower == pytest.approx(result.angles[:, i].min(), abs=0)
        assert joint.limit.upper == pytest.approx(result.angles[:, i].max(), abs=0)
        assert joint.limit.effort > 0 and joint.limit.velocity > 0


def test_paper_scene_with_moving_base(tmp_path):
    result = simulate_paper(seed=4, n_frames=8).truth
    write_urdf(tmp_path / "paper.urdf", result, name="paper arm")
    urdf = _load(tmp_path / "paper.urdf")
    assert urdf.robot.name == "paper arm"
    _check_every_frame(urdf, result)


def test_undetermined_joint_is_fixed_with_a_comment(tmp_path):
    result = _scene("chain", seed=2)
    axis = result.joint_axis.copy()
    point = result.joint_point.copy()
    axis[2] = np.nan
    point[2] = np.nan
    reasons = list(result.joint_reason)
    reasons[2] = "the joint never moved -- 0.1 deg"
    angles = result.angles.copy()
    angles[:, 2] = np.nan  # an undetermined joint has no angles
    result = dataclasses.replace(result, joint_axis=axis, joint_point=point, joint_reason=tuple(reasons),
                                 angles=angles)
    text = urdf_text(result)
    assert "<!-- The revolute joint between 'link1' and 'link2' is left out: it is not determined " \
           "(the joint never moved - - 0.1 deg)" in text
    assert "attached rigidly" in text
    path = tmp_path / "o.urdf"
    write_urdf(path, result)
    urdf = _load(path)
    assert "link2_joint" not in urdf.actuated_joint_names
    assert urdf.joint_map["link2_joint"].type == "fixed"
    # link_poses treats the undetermined joint as rigid: so does the URDF, in every frame.
    _check_every_frame(urdf, result)
    # The rigid link's frame is at the centroid of its points.
    urdf.update_cfg({j: 0.0 for j in urdf.actuated_joint_names})
    centroid = result.points[result.point_links == 2].mean(axis=0)
    np.testing.assert_allclose(urdf.get_transform("link2", "base")[:3, 3], centroid, atol=1e-12)


def test_visual_capsules_hold_the_link_points(tmp_path):
    result = _scene("tree", seed=5)
    write_urdf(tmp_path / "o.urdf", result)
    urdf = _load(tmp_path / "o.urdf")
    urdf.update_cfg({j: 0.0 for j in urdf.actuated_joint_names})
    for i, name in enumerate(result.tree.names):
        visuals = urdf.link_map[name].visuals
        cylinders = [v for v in visuals if v.geometry.cylinder is not None]
        spheres = [v for v in visuals if v.geometry.sphere is not None]
        assert len(cylinders) == 1 and len(spheres) == 2
        cyl = cylinders[0]
        link_from_cyl = cyl.origin
        radius, length = cyl.geometry.cylinder.radius, cyl.geometry.cylinder.length
        # Points in the cylinder's frame: within the capsule (the segment on z, grown by radius).
        base_from_link = urdf.get_transform(name, "base")
        local = se3.apply(se3.inverse(base_from_link @ link_from_cyl), result.points[result.point_links == i])
        z = np.clip(local[:, 2], -length / 2, length / 2)
        dist = np.linalg.norm(local - np.stack([0 * z, 0 * z, z], axis=1), axis=1)
        assert np.all(dist <= radius * (1 + 1e-9))
        # The spheres sit at the cylinder's ends.
        ends = sorted(tuple(np.round((np.linalg.inv(link_from_cyl) @ s.origin)[:3, 3], 9)) for s in spheres)
        np.testing.assert_allclose(ends, [(0, 0, -length / 2), (0, 0, length / 2)], atol=1e-9)


def test_no_visuals_and_escaped_names(tmp_path):
    result = _scene("chain", n_links=3)
    tree = dataclasses.replace(result.tree, names=('base & "co"', "arm<1>", "fore'arm"))
    result = dataclasses.replace(result, tree=tree, scale_gauge="metric -- 1 m")
    text = urdf_text(result, visuals=False)
    assert "<visual>" not in text
    assert "scale gauge: metric - - 1 m" in text
    (tmp_path / "o.urdf").write_text(text, encoding="utf-8")
    urdf = _load(tmp_path / "o.urdf")
    assert set(urdf.link_map) == set(tree.names)
    _check_every_frame(urdf, result)


def test_bad_results_are_input_errors(tmp_path):
    result = _scene("chain", n_links=3)
    path = tmp_path / "o.urdf"
    failed = dataclasses.replace(result, status="failed", message="too few tracks")
    with pytest.raises(InputError, match="too few tracks"):
        write_urdf(path, failed)
    with pytest.raises(InputError, match="joint_axis"):
        write_urdf(path, dataclasses.replace(result, joint_axis=result.joint_axis[:2]))
    with pytest.raises(InputError, match="name"):
        write_urdf(path, result, name="  ")
    odd = dataclasses.replace(result.tree, names=("base", "arm\x01", "fore"))
    with pytest.raises(InputError, match="control character"):
        write_urdf(path, dataclasses.replace(result, tree=odd))
    assert not path.exists()
    assert list(tmp_path.iterdir()) == []
