"""result.json: exact round trips, files from other tools, and every error message."""

from __future__ import annotations

import json

import numpy as np
import pytest

from artsfm.errors import InputError
from artsfm.geometry import so3
from artsfm.io import read_result, write_result
from artsfm.model import KinematicTree
from artsfm.result import Result

TREE = KinematicTree.from_parent_names(
    [("base", None), ("upper", "base"), ("fore", "upper"), ("head", "base"), ("hand", "fore")]
)
UNDETERMINED = TREE.index("head")  # never moves in these results


def random_result(rng, n_frames=5, with_std=True) -> Result:
    """A result on TREE with one undetermined joint, NaN angles for it, numpy types in diagnostics."""
    n = len(TREE)
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    point = rng.normal(size=(n, 3))
    axis[[0, UNDETERMINED]] = np.nan
    point[[0, UNDETERMINED]] = np.nan
    frames = np.sort(rng.choice(100, n_frames, replace=False))
    angles = rng.uniform(-np.pi, np.pi, (n_frames, n))
    angles[:, 0] = 0.0
    angles[:, UNDETERMINED] = np.nan
    std = rng.uniform(0, 1, n)
    std[[0, UNDETERMINED]] = np.nan
    angles_std = rng.uniform(0, 0.1, (n_frames, n))
    angles_std[:, [0, UNDETERMINED]] = np.nan
    return Result(
        tree=TREE, reference_frame=int(frames[1]), scale_gauge="median depth is 1",
        joint_axis=axis, joint_point=point, frames=frames,
        base_rotation=so3.exp(rng.normal(size=(n_frames, 3))), base_translation=rng.normal(size=(n_frames, 3)),
        angles=angles, point_tracks=("007", "7", "x"), point_links=np.array([0, 4, 1]),
        points=rng.normal(size=(3, 3)),
        joint_reason=tuple("the joint never moved" if i == UNDETERMINED else None for i in range(n)),
        axis_std_deg=std * 2 if with_std else None, point_std=std if with_std else None,
        angles_std=angles_std if with_std else None,
        diagnostics={"method": "ba", "reprojection_rmse_px": np.float64(0.97),
                     "failed_frames": [{"frame": np.int64(12), "reason": "link 'fore' has 1 observed track"}],
                     "outlier_tracks": ("5",), "outlier_observations": np.int64(12), "residuals": np.arange(3.0),
                     "converged": np.bool_(True), "condition": float("inf")},
    )


PLAIN_DIAGNOSTICS = {"method": "ba", "reprojection_rmse_px": 0.97,
                     "failed_frames": [{"frame": 12, "reason": "link 'fore' has 1 observed track"}],
                     "outlier_tracks": ["5"], "outlier_observations": 12, "residuals": [0.0, 1.0, 2.0],
                     "converged": True, "condition": None}


def assert_same(read: Result, expected: Result):
    assert read.tree == expected.tree
    assert (read.reference_frame, read.scale_gauge) == (expected.reference_frame, expected.scale_gauge)
    for name in ("joint_axis", "joint_point", "frames", "base_rotation", "base_translation", "angles",
                 "point_links", "points"):
        np.testing.assert_array_equal(getattr(read, name), getattr(expected, name), err_msg=name)
    for name in ("axis_std_deg", "point_std"):
        np.testing.assert_array_equal(getattr(read, name), getattr(expected, name), err_msg=name)
    np.testing.assert_array_equal(read.angles_std[:, 1:], expected.angles_std[:, 1:])
    assert read.point_tracks == expected.point_tracks
    assert read.joint_reason == expected.joint_reason


@pytest.mark.parametrize("seed", range(3))
def test_round_trip_is_exact(tmp_path, seed):
    result = random_result(np.random.default_rng(seed))
    write_result(tmp_path / "result.json", result)
    read = read_result(tmp_path / "result.json")
    assert_same(read, result)
    assert read.diagnostics == PLAIN_DIAGNOSTICS


def test_written_file_follows_the_spec(tmp_path):
    result = random_result(np.random.default_rng(4))
    write_result(tmp_path / "result.json", result)
    doc = json.loads((tmp_path / "result.json").read_text())
    assert list(doc) == ["format", "reference_frame", "scale_gauge", "links", "frames", "points", "diagnostics"]
    assert doc["format"] == "artsfm.result/1"
    assert doc["links"][0] == {"name": "base", "parent": None}
    assert set(doc["links"][1]["joint"]) == {"type", "axis", "point", "axis_std_deg", "point_std"}
    assert doc["links"][UNDETERMINED]["joint"] == {"type": "revolute", "axis": None, "point": None,
                                                  "reason": "the joint never moved"}
    frame = doc["frames"][0]
    assert set(frame) == {"frame", "base", "angles", "angles_std"}
    assert list(frame["angles"]) == [n for n in TREE.names[1:] if n != "head"]  # none for the base, none unknown
    assert "head" not in frame["angles_std"]
    assert doc["points"][0] == {"track": "007", "link": "base", "xyz": result.points[0].tolist()}


def test_without_std_fields(tmp_path):
    result = random_result(np.random.default_rng(5), with_std=False)
    write_result(tmp_path / "result.json", result)
    assert "angles_std" not in json.loads((tmp_path / "result.json").read_text())["frames"][0]
    read = read_result(tmp_path / "result.json")
    assert read.axis_std_deg is None and read.point_std is None and read.angles_std is None


def test_third_party_file_in_any_order_with_optional_keys_left_out(tmp_path, write_file):
    rng = np.random.default_rng(6)
    result = random_result(rng, with_std=False)
    write_result(tmp_path / "result.json", result)
    doc = json.loads((tmp_path / "result.json").read_text())
    for key in ("format", "points", "diagnostics"):
        del doc[key]
    doc["links"] = [doc["links"][i] for i in rng.permutation(len(doc["links"]))]
    del doc["links"][next(i for i, l in enumerate(doc["links"]) if l["name"] == "base")]["parent"]
    doc["frames"] = doc["frames"][::-1]
    read = read_result(write_file("third.json", json.dumps(doc)))
    assert sorted(zip(read.tree.names, map(read.tree.parent_name, range(5)))) == sorted(
        zip(TREE.names, map(TREE.parent_name, range(5))))
    to_read = [read.tree.index(name) for name in TREE.names]
    np.testing.assert_array_equal(read.frames, result.frames)
    np.testing.assert_array_equal(read.base_rotation, result.base_rotation)
    np.testing.assert_array_equal(read.angles[:, to_read], result.angles)
    np.testing.assert_array_equal(read.joint_axis[to_read], result.joint_axis)
    np.testing.assert_array_equal(read.joint_point[to_read], result.joint_point)
    assert [read.joint_reason[i] for i in to_read] == list(result.joint_reason)
    assert read.points.shape == (0, 3) and read.point_tracks == () and read.diagnostics == {}


def test_links_are_reordered_parents_first(write_file):
    doc = {"reference_frame": 0, "scale_gauge": "metric",
           "links": [{"name": "tip", "parent": "mid", "joint": {"axis": [0, 0, 1], "point": [1, 2, 3]}},
                     {"name": "mid", "parent": "base", "joint": {"type": "revolute", "axis": [0, 1, 0], "point": [0, 0, 0]}},
                     {"name": "base", "parent": None}],
           "frames": [{"frame": 0, "base": {"rotation": np.eye(3).tolist(), "translation": [0, 0, 0]},
                       "angles": {"tip": 0.5, "mid": -0.25}}]}
    read = read_result(write_file("r.json", json.dumps(doc)))
    assert read.tree.names == ("base", "mid", "tip")
    np.testing.assert_array_equal(read.joint_axis[1:], [[0, 1, 0], [0, 0, 1]])
    np.testing.assert_array_equal(read.joint_point[2], [1, 2, 3])
    np.testing.assert_array_equal(read.angles, [[0.0, -0.25, 0.5]])


# --- errors ----------------------------------------------------------------------------------


def valid_document() -> dict:
    rotation = so3.exp(np.array([0.1, 0.2, 0.3])).tolist()
    frames = [{"frame": f, "base": {"rotation": rotation, "translation": [0, 0, f]}, "angles": {"upper": 0.1 * f}}
              for f in range(5)]
    return {"format": "artsfm.result/1", "reference_frame": 0, "scale_gauge": "metric",
            "links": [{"name": "base", "parent": None},
                      {"name": "upper", "parent": "base",
                       "joint": {"type": "revolute", "axis": [0.0, 0.6, -0.8], "point": [0.1, 0.2, 1.0]}}],
            "frames": frames,
            "points": [{"track": "17", "link": "upper", "xyz": [0.1, 0.2, 1.0]}]}


def test_valid_document_reads(write_file):
    assert len(read_result(write_file("r.json", json.dumps(valid_document()))).frames) == 5


def set_key(doc, path, value):
    """Set doc[path] where path is a list of keys; value ... deletes the key."""
    for key in path[:-1]:
        doc = doc[key]
    if value is ...:
        del doc[path[-1]]
    else:
        doc[path[-1]] = value


ROTATION_PATH = ["frames", 3, "base", "rotation"]


@pytest.mark.parametrize(
    "path, value, where, what",
    [
        (["format"], "artsfm.result/2", "format",
         "is the string 'artsfm.result/2'; this version of artsfm reads 'artsfm.result/1'"),
        (["reference_frame"], ..., None, "missing key 'reference_frame'"),
        (["reference_frame"], 9, "reference_frame", "frame 9 is not among the frames"),
        (["reference_frame"], -1, "reference_frame", "must be an integer >= 0; got -1"),
        (["scale_gauge"], 1, "scale_gauge", "must be a string; got 1"),
        (["links"], "base", "links", "must be a list; got the string 'base'"),
        (["links", 1, "parent"], "nope", "links[1].parent", "link 'upper' has parent 'nope', which is not a link"),
        (["links", 1, "joint"], ..., "links[1]", "missing key 'joint'"),
        (["links", 1, "joint", "type"], "prismatic", "links[1].joint.type", "joint type 'prismatic' is not supported"),
        (["links", 1, "joint", "axis"], [0, 0, 2], "links[1].joint.axis", "must be a unit vector; its length is 2"),
        (["links", 1, "joint", "axis"], [0, 1], "links[1].joint.axis", "must be a list of 3 numbers; got a list of 2 items"),
        (["links", 1, "joint", "point"], None, "links[1].joint", "has one of axis and point but not the other"),
        (["links", 1, "joint", "axis_std_deg"], -1, "links[1].joint.axis_std_deg",
         "a standard deviation must be >= 0; got -1.0"),
        (["links", 0, "joint"], {"axis": [0, 0, 1]}, "links[0].joint", "the base link has no joint"),
        (["frames"], ..., None, "missing key 'frames'"),
        (["frames", 2, "frame"], 1, "frames[2].frame", "frame 1 is listed twice (also frames[1])"),
        (["frames", 2, "frame"], "2", "frames[2].frame", "must be an integer; got the string '2'"),
        (ROTATION_PATH, [[1, 0, 0], [0, 1, 0]], "frames[3].base.rotation", "must be a 3x3 matrix"),
        (ROTATION_PATH, [[1, 0, 0], [0, 1, 0], [0, 0, "1"]], "frames[3].base.rotation[2][2]",
         "must be a number; got the string '1'"),
        (ROTATION_PATH, [[2, 0, 0], [0, 1, 0], [0, 0, 1]], "frames[3].base.rotation",
         "is not a rotation matrix: |R^T R - I| = 3; needs <= 1e-06"),
        (ROTATION_PATH, [[1, 0, 0], [0, 1, 0], [0, 0, 1 + 1e-5]], "frames[3].base.rotation", "is not a rotation matrix"),
        (ROTATION_PATH, [[-1, 0, 0], [0, 1, 0], [0, 0, 1]], "frames[3].base.rotation", "is a reflection"),
        (["frames", 3, "base", "translation"], ..., "frames[3].base", "missing key 'translation'"),
        (["frames", 3, "base", "translation"], [0, 0, float("nan")], "frames[3].base.translation[2]",
         "must be a finite number; got nan"),
        (["frames", 3, "angles", "elbow"], 0.1, "frames[3].angles.elbow", "'elbow' is not a link; the links are base, upper"),
        (["frames", 3, "angles", "base"], 0.0, "frames[3].angles.base", "'base' is the base link, which has no joint angle"),
        (["frames", 3, "angles", "upper"], "0.1", "frames[3].angles.upper", "must be a number"),
        (["frames", 3, "angles_std"], [0.1], "frames[3].angles_std", "must be an object"),
        (["points", 0, "link"], "hand", "points[0].link", "'hand' is not a link; the links are base, upper"),
        (["points", 0, "track"], 17, "points[0].track", "must be a string; got 17"),
        (["points", 0, "xyz"], [1, 2, 3, 4], "points[0].xyz", "must be a list of 3 numbers"),
        (["diagnostics"], [1], "diagnostics", "must be an object"),
    ],
)
def test_result_errors(write_file, path, value, where, what):
    doc = valid_document()
    set_key(doc, path, value)
    file = write_file("result.json", json.dumps(doc))
    with pytest.raises(InputError) as e:
        read_result(file)
    assert str(e.value).startswith(f"{file}: {where}: {what}" if where else f"{file}: {what}")


def test_repeated_point_track(write_file):
    doc = valid_document()
    doc["points"].append(dict(doc["points"][0]))
    file = write_file("result.json", json.dumps(doc))
    with pytest.raises(InputError, match=r"points\[1\].track: track '17' is listed twice \(also points\[0\]\)"):
        read_result(file)


def test_diagnostics_that_json_cannot_hold_are_refused(tmp_path):
    result = random_result(np.random.default_rng(7))
    result.diagnostics = {"fit": {"solver": object()}}
    with pytest.raises(TypeError, match=r"diagnostics.fit.solver: a object cannot be written to JSON"):
        write_result(tmp_path / "result.json", result)
    assert list(tmp_path.iterdir()) == []
