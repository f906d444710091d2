"""COLMAP cameras.txt: every supported model projects like COLMAP, 0.5 px off in the principal point."""

from __future__ import annotations

import os

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from artsfm.errors import InputError
from artsfm.io.colmap import MODELS, read_colmap_camera

_EXAMPLES = os.environ.get("FUZZ_EXAMPLES")
FUZZ = settings(max_examples=int(_EXAMPLES or 150), derandomize=_EXAMPLES is None, database=None, deadline=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])

HEADER = """# Camera list with one line of data per camera:
#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]
# Number of cameras: 1
"""

PARAMS = {
    "SIMPLE_PINHOLE": [800.0, 640.0, 480.0],
    "PINHOLE": [800.0, 790.0, 641.0, 479.0],
    "SIMPLE_RADIAL": [800.0, 640.0, 480.0, -0.08],
    "RADIAL": [800.0, 640.0, 480.0, -0.08, 0.01],
    "OPENCV": [800.0, 790.0, 641.0, 479.0, -0.1, 0.02, 0.001, -0.002],
    "FULL_OPENCV": [800.0, 790.0, 641.0, 479.0, -0.1, 0.02, 0.001, -0.002, 0.003, 0.01, 0.002, 0.001],
}


def colmap_project(model, p, xyz):
    """COLMAP's projection of camera-frame points (src/colmap/sensor/models.h), COLMAP pixels."""
    x, y = xyz[:, 0] / xyz[:, 2], xyz[:, 1] / xyz[:, 2]
    if model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):
        fx = fy = p[0]
        cx, cy = p[1], p[2]
        k = p[3:]
    else:
        fx, fy, cx, cy = p[:4]
        k = p[4:]
    r2 = x * x + y * y
    du = dv = 0.0
    if model == "SIMPLE_RADIAL":
        du, dv = x * k[0] * r2, y * k[0] * r2
    elif model == "RADIAL":
        radial = k[0] * r2 + k[1] * r2 * r2
        du, dv = x * radial, y * radial
    elif model == "OPENCV":
        k1, k2, p1, p2 = k
        radial = k1 * r2 + k2 * r2 * r2
        du = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        dv = y * radial + 2 * p2 * x * y + p1 * (r2 + 2 * y * y)
    elif model == "FULL_OPENCV":
        k1, k2, p1, p2, k3, k4, k5, k6 = k
        r4, r6 = r2 * r2, r2 * r2 * r2
        radial = (1 + k1 * r2 + k2 * r4 + k3 * r6) / (1 + k4 * r2 + k5 * r4 + k6 * r6)
        du = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) - x
        dv = y * radial + 2 * p2 * x * y + p1 * (r2 + 2 * y * y) - y
    return np.stack([fx * (x + du) + cx, fy * (y + dv) + cy], axis=1)


@pytest.mark.parametrize("model", list(PARAMS))
def test_each_model_projects_like_colmap(write_file, model):
    params = PARAMS[model]
    path = write_file("cameras.txt", HEADER + f"1 {model} 1280 960 " + " ".join(map(repr, params)) + "\n")
    camera = read_colmap_camera(path)
    assert (camera.width, camera.height) == (1280, 960)
    # COLMAP's (0, 0) is the corner of the top-left pixel; OpenCV's is its centre.
    at = 1 if model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL") else 2
    assert (camera.cx, camera.cy) == (params[at] - 0.5, params[at + 1] - 0.5)
    rng = np.random.default_rng(1)
    xyz = np.column_stack([rng.uniform(-0.5, 0.5, (50, 2)), rng.uniform(1.0, 2.0, 50)])
    np.testing.assert_allclose(camera.project(xyz) + 0.5, colmap_project(model, params, xyz), atol=1e-9)


def test_principal_point_and_distortion_order(write_file):
    path = write_file("cameras.txt", "1 OPENCV 640 480 500 510 320 240 0.1 0.2 0.3 0.4\n"
                                     "2 PINHOLE 640 480 500 510 320.5 240.5\n"
                                     "3 FULL_OPENCV 64 48 5 6 3 2 1 2 3 4 5 6 7 8\n"
                                     "4 SIMPLE_PINHOLE 64 48 5 3 2\n")
    c = read_colmap_camera(path, camera_id=1)
    assert (c.fx, c.fy, c.cx, c.cy, c.distortion) == (500, 510, 319.5, 239.5, (0.1, 0.2, 0.3, 0.4))
    c = read_colmap_camera(path, camera_id=2)
    assert (c.cx, c.cy, c.distortion) == (320.0, 240.0, ())
    c = read_colmap_camera(path, camera_id=3)
    assert c.distortion == (1, 2, 3, 4, 5, 6, 7, 8)
    c = read_colmap_camera(path, camera_id=4)
    assert (c.fx, c.fy, c.cx, c.cy) == (5, 5, 2.5, 1.5)


@pytest.mark.parametrize("text, camera_id, match", [
    ("1 OPENCV_FISHEYE 640 480 500 500 320 240 0 0 0 0\n", None, "camera model 'OPENCV_FISHEYE' is not supported"),
    ("1 FOV 640 480 500 500 320 240 0.1\n", None, "camera model 'FOV' is not supported"),
    ("1 5 640 480 500 500 320 240 0 0 0 0\n", None, "camera model '5' is not supported"),
    ("1 PINHOLE 640 480 500 500 320\n", None, "model PINHOLE has 4 parameters .*the line has 3"),
    ("1 PINHOLE 640 480 500 500 320 240 1\n", None, "has 4 parameters"),
    ("1 PINHOLE 640 480 500 abc 320 240\n", None, "parameter fy 'abc' is not a number"),
    ("1 PINHOLE 640 480 500 nan 320 240\n", None, "parameter fy is 'nan'; needs a finite number"),
    ("1 PINHOLE 640 480 0 500 320 240\n", None, "focal length fx is 0.0"),
    ("1 SIMPLE_PINHOLE 640 480 -5 320 240\n", None, "focal length f is -5.0"),
    ("1 PINHOLE 640.5 480 500 500 320 240\n", None, "WIDTH '640.5' is not an integer"),
    ("1 PINHOLE 640 0 500 500 320 240\n", None, "HEIGHT is 0"),
    ("x PINHOLE 640 480 500 500 320 240\n", None, "CAMERA_ID 'x' is not an integer"),
    ("1 PINHOLE 640\n", None, "has 3 fields"),
    ("# only comments\n\n", None, "holds no camera"),
    ("1 PINHOLE 64 48 5 5 3 2\n2 PINHOLE 64 48 5 5 3 2\n", None, r"holds 2 cameras \(ids 1, 2\); choose one"),
    ("1 PINHOLE 64 48 5 5 3 2\n", 7, "has no camera 7; its cameras are 1"),
    ("1 PINHOLE 64 48 5 5 3 2\n1 PINHOLE 64 48 5 5 3 2\n", None, "camera 1 is listed again"),
])
def test_errors(write_file, text, camera_id, match):
    path = write_file("cameras.txt", text)
    with pytest.raises(InputError, match=match) as info:
        read_colmap_camera(path, camera_id=camera_id)
    assert info.value.source == str(path)


def test_error_names_the_line_and_comments_are_skipped(write_file):
    path = write_file("cameras.txt", HEADER + "\r\n  \n1 PINHOLE 64 48 5 5 3 2\r\n2 RADIAL 64 48 5 3 2 0.1\n")
    with pytest.raises(InputError) as info:
        read_colmap_camera(path, camera_id=2)
    assert info.value.where == "line 7"
    assert read_colmap_camera(path, camera_id=1).fx == 5


def test_files(tmp_path, write_file):
    with pytest.raises(InputError, match="file not found"):
        read_colmap_camera(tmp_path / "cameras.txt")
    path = write_file("cameras.bin", b"\x01\x00\x00\x00\x00\x00\x00\x00")
    with pytest.raises(InputError, match="binary COLMAP model.*model_converter"):
        read_colmap_camera(path)
    path = write_file("cameras.txt", b"1 PINHOLE 64 48 5 5 3 2\n\xff\n")
    with pytest.raises(InputError, match="not valid UTF-8"):
        read_colmap_camera(path)
    with pytest.raises(InputError, match="camera_id must be an integer"):
        read_colmap_camera(write_file("c.txt", "1 PINHOLE 64 48 5 5 3 2\n"), camera_id="1")


# --- fuzzing -----------------------------------------------------------------------------------------

VALID = HEADER + "".join(
    f"{k + 1} {model} 1280 960 " + " ".join(map(repr, PARAMS[model])) + "\n" for k, model in enumerate(PARAMS))

_token = st.sampled_from(list(MODELS) + ["OPENCV_FISHEYE", "1", "-1", "0", "1e400", "nan", "-0.0", "#", "",
                                         "1.5", "9" * 30, "\t", "\x00", "é"]) | st.text(max_size=6)


@st.composite
def _edited(draw):
    lines = VALID.split("\n")
    for _ in range(draw(st.integers(0, 4))):
        k = draw(st.integers(0, len(lines) - 1))
        fields = lines[k].split(" ")
        action = draw(st.sampled_from(["replace", "drop", "insert", "delete_line", "duplicate"]))
        j = draw(st.integers(0, max(len(fields) - 1, 0)))
        if action == "replace":
            fields[j] = draw(_token)
        elif action == "drop" and fields:
            del fields[j]
        elif action == "insert":
            fields.insert(j, draw(_token))
        elif action == "duplicate":
            lines.insert(k, lines[k])
        if action == "delete_line":
            del lines[k]
        else:
            lines[k] = " ".join(fields)
        if not lines:
            lines = [""]
    return "\n".join(lines)


@FUZZ
@given(text=_edited() | st.text(max_size=200), camera_id=st.none() | st.integers(-2, 8))
def test_fuzz(write_file, text, camera_id):
    path = write_file("cameras.txt", text)
    try:
        camera = read_colmap_camera(path, camera_id=camera_id)
    except InputError:
        return
    assert camera.fx > 0 and camera.fy > 0 and camera.width > 0 and camera.height > 0
    assert np.all(np.isfinite([camera.cx, camera.cy, *camera.distortion]))


@FUZZ
@given(data=st.binary(max_size=200))
def test_fuzz_bytes(write_file, data):
    try:
        read_colmap_camera(write_file("cameras.txt", data))
    except InputError:
        pass
