"""Every reader, fed malformed text, either parses it correctly or raises InputError; nothing else.

The inputs are valid files with random edits (values replaced, keys dropped, characters inserted
or deleted), random documents of the right syntax, and random text and bytes.
"""

from __future__ import annotations

import copy
import json
import os

import numpy as np
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from artsfm.camera import Camera
from artsfm.errors import InputError
from artsfm.io import read_camera, read_model, read_observations, read_result
from artsfm.model import KinematicTree
from artsfm.observations import Observations
from artsfm.result import Result

# FUZZ_EXAMPLES=5000 runs a long randomized search; by default the run is short and repeatable.
_EXAMPLES = os.environ.get("FUZZ_EXAMPLES")
FUZZ = settings(max_examples=int(_EXAMPLES or 150), derandomize=_EXAMPLES is None, database=None, deadline=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])

# --- valid documents to start from ---------------------------------------------------------------

OBSERVATIONS_CSV = """# a comment
frame,track,link,u,v,extra
0,0,base,412.31,288.07,x
0,1,upper,530.90,301.44,
# between rows
1,0,base,415.02,287.66,y
3,"1",,1e2,-5,z
"""

CAMERA_JSON = {"width": 1280, "height": 960, "fx": 800.0, "fy": 800.0, "cx": 639.5, "cy": 479.5,
               "distortion": [-0.12, 0.03, 0.0, 0.0, 0.0]}

OPENCV_JSON = {"image_width": 640, "image_height": 480,
               "camera_matrix": {"type_id": "opencv-matrix", "rows": 3, "cols": 3, "dt": "d",
                                 "data": [520.0, 0.0, 320.0, 0.0, 520.0, 240.0, 0.0, 0.0, 1.0]},
               "distortion_coefficients": {"type_id": "opencv-matrix", "rows": 1, "cols": 5, "dt": "d",
                                           "data": [-0.1, 0.01, 0.0, 0.0, 1e-05]}}

OPENCV_YAML = """%YAML:1.0
---
image_width: 640
image_height: 480
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 5.2e+02, 0., 3.2e+02, 0., 5.2e+02, 2.4e+02, 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ -1.5e-01, 1e-2, 0., 0., 0. ]
"""

ROS_YAML = {"image_width": 640, "image_height": 480, "camera_name": "cam",
            "camera_matrix": {"rows": 3, "cols": 3, "data": [430.2, 0, 306.6, 0, 430.5, 227.2, 0, 0, 1]},
            "distortion_model": "plumb_bob",
            "distortion_coefficients": {"rows": 1, "cols": 5, "data": [-0.33, 0.11, 0.001, 0.0005, 0.0]}}

MODEL_JSON = {"links": [{"name": "base"}, {"name": "upper", "parent": "base", "joint": "revolute"},
                        {"name": "fore", "parent": "upper"}]}

RESULT_JSON = {
    "format": "artsfm.result/1", "reference_frame": 0, "scale_gauge": "median depth is 1",
    "links": [{"name": "base", "parent": None},
              {"name": "upper", "parent": "base",
               "joint": {"type": "revolute", "axis": [0.0, 0.6, -0.8], "point": [0.1, 0.2, 1.0],
                         "axis_std_deg": 0.4, "point_std": 0.003}},
              {"name": "fore", "parent": "upper",
               "joint": {"type": "revolute", "axis": None, "point": None, "reason": "never moved"}}],
    "frames": [{"frame": f, "base": {"rotation": [[1, 0, 0], [0, 0, -1], [0, 1, 0]], "translation": [0, 0, f]},
                "angles": {"upper": 0.1 * f, "fore": None}, "angles_std": {"upper": 0.01}} for f in (0, 2)],
    "points": [{"track": "17", "link": "upper", "xyz": [0.12, 0.25, 1.04]}],
    "diagnostics": {"method": "ba", "failed_frames": [{"frame": 1, "reason": "too few tracks"}]},
}

# --- strategies ----------------------------------------------------------------------------------

json_leaves = st.one_of(
    st.none(), st.booleans(), st.integers(-(10**20), 10**20), st.floats(), st.text(max_size=6),
    st.sampled_from(["base", "upper", "revolute", "opencv-matrix", "artsfm.result/1", "plumb_bob", ""]),
    st.sampled_from([0, 1, 3, -1, 0.5, 1e-300, 1e308, 5]),
)
json_values = st.recursive(
    json_leaves,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4),
    max_leaves=12,
)
# Characters that mean something to CSV, JSON or YAML.
SIGNIFICANT = st.sampled_from(list(',"\'#:;[]{}!%&*|>-? \t\r\n\\.0123456789eE+naifNIF\ufeff\x00') + ["\u2028", "é"])


def _paths(doc, prefix=()):
    yield prefix
    if isinstance(doc, dict):
        for key, value in doc.items():
            yield from _paths(value, prefix + (key,))
    elif isinstance(doc, list):
        for i, value in enumerate(doc):
            yield from _paths(value, prefix + (i,))


@st.composite
def mutated_documents(draw, doc):
    """``doc`` with one to three subtrees replaced by random JSON values or deleted."""
    doc = copy.deepcopy(doc)
    for _ in range(draw(st.integers(1, 3))):
        paths = list(_paths(doc))
        path = draw(st.sampled_from(paths[1:] if len(paths) > 1 and draw(st.integers(0, 9)) else paths))
        if not path:
            doc = draw(json_values)
            continue
        parent = doc
        for key in path[:-1]:
            parent = parent[key]
        if draw(st.booleans()):
            parent[path[-1]] = draw(json_values)
        else:
            del parent[path[-1]]
    return doc


@st.composite
def mutated_texts(draw, text):
    """``text`` with a few characters inserted, deleted or replaced, or lines repeated."""
    for _ in range(draw(st.integers(1, 4))):
        i = draw(st.integers(0, len(text)))
        edit = draw(st.sampled_from(["insert", "delete", "replace", "repeat line"]))
        if edit == "insert":
            text = text[:i] + draw(st.text(SIGNIFICANT, min_size=1, max_size=3)) + text[i:]
        elif edit == "delete":
            text = text[:i] + text[i + draw(st.integers(1, 8)):]
        elif edit == "replace":
            text = text[:i] + draw(SIGNIFICANT) + text[i + 1:]
        else:
            start = text.rfind("\n", 0, i) + 1
            text = text[:start] + text[start:i] + "\n" + text[start:]
    return text


def any_text(valid_text):
    return st.one_of(mutated_texts(valid_text), st.text(max_size=80), st.text(SIGNIFICANT, max_size=80))


def as_bytes(texts):
    return st.one_of(texts.map(lambda t: t.encode("utf-8", "surrogatepass")), st.binary(max_size=80))


def parses_or_input_error(reader, path, content: bytes):
    path.write_bytes(content)
    try:
        return reader(path)
    except InputError as e:
        assert str(e).startswith(str(path))
        return None


# --- observations.csv ----------------------------------------------------------------------------


def check_observations(obs: Observations):
    n = len(obs.frame)
    assert n > 0 and obs.track.shape == (n,) and obs.uv.shape == (n, 2)
    assert np.all(obs.frame >= 0) and np.all(np.isfinite(obs.uv))
    assert len(set(zip(obs.frame.tolist(), obs.track.tolist()))) == n
    assert len(obs.track_ids) == len(obs.track_links) == len(set(obs.track_ids))
    assert all(t.strip() == t and t for t in obs.track_ids)


@FUZZ
@given(content=as_bytes(any_text(OBSERVATIONS_CSV)))
def test_observations_reader(tmp_path, content):
    obs = parses_or_input_error(read_observations, tmp_path / "obs.csv", content)
    if obs is not None:
        check_observations(obs)


@st.composite
def csv_texts(draw):
    """Files of the right shape whose header and fields are drawn from awkward pools."""
    extra = draw(st.lists(st.sampled_from(["link", "frme", "U", "x", "u"]), max_size=2))
    columns = draw(st.permutations(["frame", "track", "u", "v"] + extra))
    if draw(st.integers(0, 4)) == 0:
        del columns[draw(st.integers(0, len(columns) - 1))]
    good = st.sampled_from(["0", "1", "2", "007", "7", "1.5", " 2 ", '"3"', "base", "upper", ""])
    awkward = st.sampled_from(["-1", "nan", "inf", "#", "1e400", "99999999999999999999", '"a,b"', '"', "x"])
    field = st.integers(0, 9).flatmap(lambda k: awkward if k == 0 else good)
    n = len(columns)
    row = st.integers(0, 5).flatmap(
        lambda k: st.lists(field, min_size=n, max_size=n) if k else st.lists(field, min_size=max(n - 1, 0), max_size=n + 1)
    )
    rows = draw(st.lists(row, max_size=6))
    newline = draw(st.sampled_from(["\n", "\r\n", "\r"]))
    return newline.join([",".join(columns)] + [",".join(r) for r in rows]) + newline


@FUZZ
@given(text=csv_texts())
def test_observations_reader_on_csv_shaped_text(tmp_path, text):
    obs = parses_or_input_error(read_observations, tmp_path / "obs.csv", text.encode())
    if obs is not None:
        check_observations(obs)


# --- camera files --------------------------------------------------------------------------------


def check_camera(camera: Camera):
    assert camera.width >= 1 and camera.height >= 1 and camera.fx > 0 and camera.fy > 0
    assert all(np.isfinite([camera.fx, camera.fy, camera.cx, camera.cy] + list(camera.distortion)))


@FUZZ
@given(doc=st.one_of(mutated_documents(CAMERA_JSON), mutated_documents(OPENCV_JSON), json_values))
def test_camera_reader_on_json(tmp_path, doc):
    camera = parses_or_input_error(read_camera, tmp_path / "camera.json", json.dumps(doc).encode())
    if camera is not None:
        check_camera(camera)


@FUZZ
@given(doc=mutated_documents(ROS_YAML))
def test_camera_reader_on_ros_yaml(tmp_path, doc):
    camera = parses_or_input_error(read_camera, tmp_path / "camera_info.yaml", yaml.safe_dump(doc).encode())
    if camera is not None:
        check_camera(camera)


@FUZZ
@given(content=as_bytes(st.one_of(any_text(OPENCV_YAML), any_text(json.dumps(CAMERA_JSON, indent=1)))))
def test_camera_reader_on_text(tmp_path, content):
    camera = parses_or_input_error(read_camera, tmp_path / "calib.yml", content)
    if camera is not None:
        check_camera(camera)


# --- model.json and result.json ------------------------------------------------------------------


@FUZZ
@given(content=st.one_of(mutated_documents(MODEL_JSON).map(json.dumps), any_text(json.dumps(MODEL_JSON))))
def test_model_reader(tmp_path, content):
    tree = parses_or_input_error(read_model, tmp_path / "model.json", content.encode("utf-8", "surrogatepass"))
    if tree is not None:
        assert isinstance(tree, KinematicTree)
        assert tree.parents[0] == -1 and all(0 <= p < i for i, p in enumerate(tree.parents) if i > 0)


def check_result(result: Result):
    n, f = len(result.tree), len(result.frames)
    assert result.joint_axis.shape == result.joint_point.shape == (n, 3)
    assert result.base_rotation.shape == (f, 3, 3) and result.angles.shape == (f, n)
    assert np.all(np.diff(result.frames) > 0) and result.reference_frame in result.frames
    assert result.points.shape == (len(result.point_tracks), 3)
    json.dumps(result.diagnostics)


@FUZZ
@given(content=st.one_of(mutated_documents(RESULT_JSON).map(json.dumps), any_text(json.dumps(RESULT_JSON))))
def test_result_reader(tmp_path, content):
    result = parses_or_input_error(read_result, tmp_path / "result.json", content.encode("utf-8", "surrogatepass"))
    if result is not None:
        check_result(result)
