"""Exports parsed back: angles CSV, PLY points, and BVH motion recomposed for every frame."""

from __future__ import annotations

import csv
import dataclasses
import io

import numpy as np
import pytest

from artsfm.errors import InputError
from artsfm.geometry import se3, so3
from artsfm.io.exports import (
    BVH_FROM_CAMERA, euler_zxy, link_colour, rotation_zxy, write_angles_csv, write_bvh, write_ply,
)
from artsfm.simulate import SceneConfig, simulate_paper, simulate_scene


def _truth(topology="chain", n_links=4, seed=1, n_frames=10):
    config = SceneConfig(n_links=n_links, topology=topology, n_frames=n_frames, noise_px=0.0)
    return simulate_scene(config, seed=seed).truth


def _undetermine(result, i):
    axis, point, angles = result.joint_axis.copy(), result.joint_point.copy(), result.angles.copy()
    axis[i] = point[i] = angles[:, i] = np.nan
    reasons = list(result.joint_reason)
    reasons[i] = "never moved"
    return dataclasses.replace(result, joint_axis=axis, joint_point=point, angles=angles,
                               joint_reason=tuple(reasons))


# --- angles CSV ------------------------------------------------------------------------------------


def _read_csv(path):
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def test_angles_csv_rows(tmp_path):
    result = _undetermine(_truth(n_links=4), 2)
    result.angles[3, 1] = np.nan  # an unknown angle in one frame
    path = tmp_path / "angles.csv"
    write_angles_csv(path, result)
    assert path.read_text().splitlines()[0] == "frame,joint,angle_deg,std_deg"
    rows = _read_csv(path)
    joints = ["link1", "link3"]  # link2 is undetermined: left out
    assert [(int(r["frame"]), r["joint"]) for r in rows] == [(int(f), j) for f in result.frames for j in joints]
    for r in rows:
        f, i = result.frame_index(int(r["frame"])), result.tree.index(r["joint"])
        assert r["std_deg"] == ""
        if (f, i) == (3, 1):
            assert r["angle_deg"] == ""
        else:
            assert float(r["angle_deg"]) == np.degrees(result.angles[f, i])


def test_angles_csv_with_std_and_odd_names(tmp_path):
    result = _truth(n_links=3)
    tree = dataclasses.replace(result.tree, names=("base", 'fore, "arm"', "hand"))
    std = np.full(result.angles.shape, 0.01)
    std[2, 2] = np.nan
    result = dataclasses.replace(result, tree=tree, angles_std=std)
    write_angles_csv(tmp_path / "a.csv", result)
    rows = _read_csv(tmp_path / "a.csv")
    assert {r["joint"] for r in rows} == {'fore, "arm"', "hand"}
    for r in rows:
        f, i = result.frame_index(int(r["frame"])), tree.index(r["joint"])
        assert r["std_deg"] == ("" if (f, i) == (2, 2) else repr(float(np.degrees(0.01))))


# --- PLY ---------------------------------------------------------------------------------------------


def _read_ply(path):
    lines = path.read_text(encoding="utf-8").splitlines()
    assert lines[:2] == ["ply", "format ascii 1.0"]
    end = lines.index("end_header")
    header = lines[:end]
    count = int(next(l for l in header if l.startswith("element vertex")).split()[2])
    props = [l.split()[1:] for l in header if l.startswith("property")]
    rows = [l.split() for l in lines[end + 1:]]
    assert len(rows) == count
    return header, props, rows


def test_ply_points_colours_and_links(tmp_path):
    result = _truth("tree", n_links=5)
    write_ply(tmp_path / "p.ply", result)
    header, props, rows = _read_ply(tmp_path / "p.ply")
    assert props == [["double", "x"], ["double", "y"], ["double", "z"], ["uchar", "red"],
                     ["uchar", "green"], ["uchar", "blue"], ["int", "link"]]
    xyz = np.array([[float(v) for v in r[:3]] for r in rows])
    np.testing.assert_array_equal(xyz, result.points)
    links = np.array([int(r[6]) for r in rows])
    np.testing.assert_array_equal(links, result.point_links)
    for r, link in zip(rows, links):
        assert tuple(int(v) for v in r[3:6]) == link_colour(link)
    assert "comment link 2 link2 colour " + " ".join(map(str, link_colour(2))) in header
    assert any("simulation units" in l for l in header)


def test_ply_reads_in_trimesh(tmp_path):
    trimesh = pytest.importorskip("trimesh")
    result = _truth()
    write_ply(tmp_path / "p.ply", result)
    cloud = trimesh.load(tmp_path / "p.ply")
    np.testing.assert_allclose(np.asarray(cloud.vertices), result.points, rtol=1e-12)


# --- BVH ---------------------------------------------------------------------------------------------


def parse_bvh(text):
    """A small BVH reader: joints (name, parent, offset, channels) in file order, frame time, motion."""
    tokens = iter(text.split())
    joints, stack, end_sites = [], [], {}
    for tok in tokens:
        if tok in ("ROOT", "JOINT"):
            name = next(tokens)
            joints.append({"name": name, "parent": stack[-1] if stack else None})
        elif tok == "End":
            assert next(tokens) == "Site"
            joints.append({"name": None, "parent": stack[-1]})
        elif tok == "{":
            stack.append(len(joints) - 1)
        elif tok == "}":
            stack.pop()
        elif tok == "OFFSET":
            joints[-1 if stack[-1] == len(joints) - 1 else stack[-1]]["offset"] = np.array(
                [float(next(tokens)) for _ in range(3)])
        elif tok == "CHANNELS":
            joints[stack[-1]]["channels"] = [next(tokens) for _ in range(int(next(tokens)))]
        elif tok == "MOTION":
            break
    assert next(tokens) == "Frames:"
    n = int(next(tokens))
    assert (next(tokens), next(tokens)) == ("Frame", "Time:")
    frame_time = float(next(tokens))
    values = np.array([float(t) for t in tokens])
    real = [j for j in joints if j["name"] is not None]
    for j in joints:
        if j["name"] is None:
            end_sites[joints[j["parent"]]["name"]] = j["offset"]
    width = sum(len(j["channels"]) for j in real)
    return joints, end_sites, frame_time, values.reshape(n, width)


def _elementary(channel, degrees):
    k = "XYZ".index(channel[0])
    w = np.zeros(3)
    w[k] = np.radians(degrees)
    return so3.exp(w)


def recompose(joints, motion):
    """Global 4x4 of every (non end-site) joint in every frame: global(parent) T(offset) T(pos) R."""
    out = []
    for row in motion:
        col = 0
        globals_ = {}
        for idx, j in enumerate(joints):
            if j["name"] is None:
                continue
            local = np.eye(4)
            local[:3, 3] = j["offset"]
            rot = np.eye(3)
            for ch in j["channels"]:
                if ch.endswith("position"):
                    local[:3, 3] += row[col] * np.eye(3)["XYZ".index(ch[0])]
                else:
                    rot = rot @ _elementary(ch, row[col])
                col += 1
            local[:3, :3] = rot
            parent = np.eye(4) if j["parent"] is None else globals_[j["parent"]]
            globals_[idx] = parent @ local
        out.append({joints[i]["name"]: g for i, g in globals_.items()})
    return out


def _check_bvh(result, text, *, fill_gaps=True):
    joints, end_sites, _, motion = parse_bvh(text)
    names = [j["name"] for j in joints if j["name"] is not None]
    assert sorted(names) == sorted(result.tree.names)
    # Hierarchy from the tree.
    for j in joints:
        if j["name"] is not None and j["parent"] is not None:
            assert joints[j["parent"]]["name"] == result.tree.parent_name(result.tree.index(j["name"]))
    assert joints[0]["channels"] == ["Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation"]
    assert all(j["channels"] == ["Zrotation", "Xrotation", "Yrotation"] for j in joints[1:] if j["name"])
    assert set(end_sites) == {n for i, n in enumerate(result.tree.names) if not result.tree.children(i)}

    poses = result.link_poses()
    frames = np.arange(result.frames[0], result.frames[-1] + 1) if fill_gaps else result.frames
    assert len(motion) == len(frames)
    c = np.eye(4)
    c[:3, :3] = BVH_FROM_CAMERA
    base_centroid = result.points[result.point_links == 0].mean(axis=0)
    determined = np.isfinite(result.joint_axis).all(axis=1)
    for k, (frame, globals_) in enumerate(zip(frames, recompose(joints, motion))):
        row = np.searchsorted(result.frames, frame, side="right") - 1  # gaps hold the last solved frame
        for i, name in enumerate(result.tree.names):
            g = globals_[name]
            want = c @ poses[row, i] @ c.T  # the link pose in BVH axes
            np.testing.assert_allclose(g[:3, :3], want[:3, :3], atol=1e-7, err_msg=f"{name} frame {frame}")
            if i == 0:
                origin = base_centroid
            elif determined[i]:
                origin = result.joint_point[i]
            else:
                origin = result.points[result.point_links == i].mean(axis=0)
            np.testing.assert_allclose(g[:3, 3], BVH_FROM_CAMERA @ se3.apply(poses[row, i], origin),
                                       atol=1e-7, err_msg=f"{name} frame {frame}")


@pytest.mark.parametrize("topology", ["chain", "tree", (-1, 0, 0, 1, 2, 1)])
def test_bvh_recomposes_every_link_rotation(tmp_path, topology):
    result = _truth(topology, n_links=6, seed=7, n_frames=15)
    write_bvh(tmp_path / "m.bvh", result, frame_time=0.04)
    text = (tmp_path / "m.bvh").read_text()
    assert "Frame Time: 0.040000000" in text
    _check_bvh(result, text)


def test_bvh_paper_scene_and_undetermined_joint(tmp_path):
    result = _undetermine(simulate_paper(seed=3, n_frames=8).truth, 1)
    write_bvh(tmp_path / "m.bvh", result)
    _check_bvh(result, (tmp_path / "m.bvh").read_text())


def test_bvh_gaps(tmp_path):
    result = _truth(n_links=3, n_frames=10)
    keep = np.array([0, 1, 2, 5, 6, 9])
    gappy = dataclasses.replace(result, frames=result.frames[keep], base_rotation=result.base_rotation[keep],
                                base_translation=result.base_translation[keep], angles=result.angles[keep])
    write_bvh(tmp_path / "hold.bvh", gappy)
    _check_bvh(gappy, (tmp_path / "hold.bvh").read_text())
    write_bvh(tmp_path / "solved.bvh", gappy, fill_gaps=False)
    _check_bvh(gappy, (tmp_path / "solved.bvh").read_text(), fill_gaps=False)


def test_bvh_names_are_made_safe_and_unique(tmp_path):
    result = _truth(n_links=3)
    tree = dataclasses.replace(result.tree, names=("the base", "arm 1", "arm_1"))
    write_bvh(tmp_path / "m.bvh", dataclasses.replace(result, tree=tree))
    joints, *_ = parse_bvh((tmp_path / "m.bvh").read_text())
    assert [j["name"] for j in joints if j["name"]] == ["the_base", "arm_1", "arm_1_2"]


def test_euler_zxy_round_trip_and_gimbal_lock():
    rng = np.random.default_rng(0)
    r = so3.exp(rng.normal(size=(200, 3)) * 2.0)
    np.testing.assert_allclose(rotation_zxy(euler_zxy(r)), r, atol=1e-12)
    locked = rotation_zxy(np.array([[0.3, np.pi / 2, -0.4], [1.0, -np.pi / 2, 0.2]]))
    np.testing.assert_allclose(rotation_zxy(euler_zxy(locked)), locked, atol=1e-9)


# --- errors ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("writer", [write_angles_csv, write_ply, write_bvh])
def test_bad_results_write_nothing(tmp_path, writer):
    result = _truth(n_links=3)
    path = tmp_path / "out"
    with pytest.raises(InputError, match="base_rotation"):
        writer(path, dataclasses.replace(result, base_rotation=result.base_rotation[:2]))
    with pytest.raises(InputError, match="failed"):
        writer(path, dataclasses.replace(result, status="failed", message="no motion"))
    with pytest.raises(InputError, match="needs an artsfm Result"):
        writer(path, {"not": "a result"})
    assert list(tmp_path.iterdir()) == []


def test_bvh_frame_time_is_checked(tmp_path):
    with pytest.raises(InputError, match="frame_time"):
        write_bvh(tmp_path / "m.bvh", _truth(n_links=2), frame_time=0.0)
    assert not (tmp_path / "m.bvh").exists()


def test_parse_bvh_helper_reads_a_hand_written_file():
    text = io.StringIO("""HIERARCHY
ROOT a
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT b
  {
    OFFSET 1 0 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 0 1 0
    }
  }
}
MOTION
Frames: 1
Frame Time: 0.5
1 2 3 90 0 0 0 0 0
""").read()
    joints, end_sites, frame_time, motion = parse_bvh(text)
    g = recompose(joints, motion)[0]
    np.testing.assert_allclose(g["b"][:3, 3], [1, 3, 3], atol=1e-12)  # offset (1,0,0) turned 90 deg about z
    np.testing.assert_allclose(end_sites["b"], [0, 1, 0])
    assert frame_time == 0.5
