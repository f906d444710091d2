"""camera.json and OpenCV / ROS calibration files: round trips, real FileStorage output, errors."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from artsfm.camera import Camera
from artsfm.errors import InputError
from artsfm.io import read_camera, write_camera

CAMERA_JSON = {"width": 1280, "height": 960, "fx": 800.0, "fy": 801.5, "cx": 639.5, "cy": 479.5}


def camera_json(**changes) -> str:
    doc = {**CAMERA_JSON, **changes}
    return json.dumps({k: v for k, v in doc.items() if v is not ...})


def message(excinfo) -> str:
    return str(excinfo.value)


@pytest.mark.parametrize("n_distortion", [0, 4, 5, 8, 12, 14])
def test_round_trip_is_exact(tmp_path, n_distortion):
    rng = np.random.default_rng(n_distortion)
    camera = Camera(640, 480, *rng.uniform(100, 1000, 2), *rng.uniform(200, 400, 2),
                    tuple(rng.normal(0, 0.1, n_distortion)))
    write_camera(tmp_path / "camera.json", camera)
    assert read_camera(tmp_path / "camera.json") == camera


def test_spec_example(write_file):
    text = ('{"width": 1280, "height": 960, "fx": 800.0, "fy": 800.0, "cx": 639.5, "cy": 479.5,\n'
            ' "distortion": [-0.12, 0.03, 0.0, 0.0, 0.0]}')
    assert read_camera(write_file("camera.json", text)) == Camera(1280, 960, 800, 800, 639.5, 479.5,
                                                                 (-0.12, 0.03, 0.0, 0.0, 0.0))


def write_with_filestorage(path, k, d, width=1280, height=960):
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("calibration_time", "Mon Jan 1 00:00:00 2024")
    fs.write("image_width", width)
    fs.write("image_height", height)
    fs.write("camera_matrix", k)
    fs.write("distortion_coefficients", d)
    fs.write("avg_reprojection_error", 0.31)
    fs.release()


@pytest.mark.parametrize("suffix", [".yml", ".json"])
@pytest.mark.parametrize("n_distortion", [5, 8, 14])
def test_opencv_filestorage_file(tmp_path, suffix, n_distortion):
    rng = np.random.default_rng(n_distortion)
    k = np.array([[812.25, 0.0, 640.125], [0.0, 811.75, 481.0], [0.0, 0.0, 1.0]])
    d = rng.normal(0, 1e-5, (1, n_distortion))  # tiny values: written as 1e-05-style floats
    path = tmp_path / f"calib{suffix}"
    write_with_filestorage(path, k, d)
    camera = read_camera(path)
    assert (camera.width, camera.height) == (1280, 960)
    assert (camera.fx, camera.fy, camera.cx, camera.cy) == (812.25, 811.75, 640.125, 481.0)
    np.testing.assert_allclose(camera.distortion, d.ravel(), rtol=1e-15)


def test_opencv_yaml_1_0_header_and_column_distortion(write_file):
    text = """%YAML:1.0
---
image_width: 640
image_height: 480
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 5.2e+02, 0., 3.2e+02, 0., 5.2e+02, 2.4e+02, 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 5
   cols: 1
   dt: d
   data: [ -1.5e-01, 1e-2, 0., 0., 0. ]
"""
    camera = read_camera(write_file("calib.yml", text))
    assert camera == Camera(640, 480, 520.0, 520.0, 320.0, 240.0, (-0.15, 0.01, 0.0, 0.0, 0.0))


ROS_CAMERA_INFO = """image_width: 640
image_height: 480
camera_name: narrow_stereo
camera_matrix:
  rows: 3
  cols: 3
  data: [430.215550, 0.000000, 306.691343, 0.000000, 430.531693, 227.224800, 0.000000, 0.000000, 1.000000]
distortion_model: {model}
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.337197, 0.111670, 0.001172, 0.000506, 0.000000]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]
projection_matrix:
  rows: 3
  cols: 4
  data: [300.0, 0, 310.0, 0, 0, 380.0, 230.0, 0, 0, 0, 1, 0]
"""


def test_ros_camera_info(write_file):
    camera = read_camera(write_file("camera_info.yaml", ROS_CAMERA_INFO.format(model="plumb_bob")))
    assert camera == Camera(640, 480, 430.215550, 430.531693, 306.691343, 227.224800,
                            (-0.337197, 0.111670, 0.001172, 0.000506, 0.0))


def test_ros_fisheye_model_is_refused(write_file):
    path = write_file("camera_info.yaml", ROS_CAMERA_INFO.format(model="equidistant"))
    with pytest.raises(InputError) as e:
        read_camera(path)
    assert message(e).startswith(f"{path}: distortion_model: distortion model 'equidistant' is not supported")


# --- errors ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "changes, where, what",
    [
        ({"fx": ...}, None, "missing key 'fx'"),
        ({"fx": -800.0}, "fx", "the focal length must be > 0 (pixels); got -800.0"),
        ({"fy": 0}, "fy", "the focal length must be > 0 (pixels); got 0.0"),
        ({"fx": "800"}, "fx", "must be a number; got the string '800'"),
        ({"cx": None}, "cx", "must be a number; got null"),
        ({"cy": True}, "cy", "must be a number; got true"),
        ({"width": 0}, "width", "must be a positive integer; got 0"),
        ({"height": 960.5}, "height", "must be an integer; got 960.5"),
        ({"distortion": [0.1, 0.2, 0.3]}, "distortion", "has 3 values; needs 4, 5, 8, 12 or 14"),
        ({"distortion": [0.1, "a", 0, 0]}, "distortion[1]", "must be a number; got the string 'a'"),
        ({"distortion": 0.1}, "distortion", "must be a list; got 0.1"),
    ],
)
def test_camera_json_errors(write_file, changes, where, what):
    path = write_file("camera.json", camera_json(**changes))
    with pytest.raises(InputError) as e:
        read_camera(path)
    assert message(e).startswith(f"{path}: {where}: {what}" if where else f"{path}: {what}")


def test_non_finite_number_is_refused(write_file):
    path = write_file("camera.json", camera_json().replace("639.5", "NaN"))
    with pytest.raises(InputError, match=r"cx: must be a finite number; got nan"):
        read_camera(path)


def test_not_json_names_line_and_column(write_file):
    path = write_file("camera.json", '{"width": 1280,\n "height": }')
    with pytest.raises(InputError) as e:
        read_camera(path)
    assert message(e).startswith(f"{path}: line 2 column 12: not valid JSON: Expecting value")


def test_not_yaml_names_the_line(write_file):
    path = write_file("calib.yml", "%YAML:1.0\n---\nimage_width: 640\ncamera_matrix: [1, 2\n")
    with pytest.raises(InputError) as e:
        read_camera(path)
    assert message(e).startswith(f"{path}: line 5 column 1: not valid JSON or YAML")


def test_top_level_not_an_object(write_file):
    path = write_file("camera.json", "[1, 2, 3]")
    with pytest.raises(InputError) as e:
        read_camera(path)
    assert message(e) == f"{path}: the top level must be an object (key: value pairs); got a list of 3 items"


def test_no_intrinsics(write_file):
    path = write_file("camera.yaml", "name: cam0\n")
    with pytest.raises(InputError, match="no camera intrinsics found; needs the keys width, height, fx"):
        read_camera(path)


@pytest.mark.parametrize(
    "matrix, where, what",
    [
        ({"rows": 2, "cols": 2, "data": [1, 0, 0, 1]}, "camera_matrix", "must be a 3x3 matrix; got 2x2"),
        ({"rows": 3, "cols": 3, "data": [1, 0, 0]}, "camera_matrix.data", "has 3 values; needs rows x cols = 3 x 3 = 9"),
        ({"rows": 3, "cols": 3, "data": [-5, 0, 1, 0, 5, 1, 0, 0, 1]}, "camera_matrix",
         "fx (the focal length) must be > 0; got -5.0"),
        ({"rows": 3, "cols": 3, "data": [5, 0.5, 1, 0, 5, 1, 0, 0, 1]}, "camera_matrix", "the skew K[0][1] is 0.5; needs 0"),
        ({"rows": 3, "cols": 3, "data": [5, 0, 1, 0, 5, 1, 0, 0, 2]}, "camera_matrix", "K[2][2] is 2.0; needs 1"),
        ({"rows": 3, "cols": 3, "data": [5, 0, 1, 0, 5, 1, 0, 0, "x"]}, "camera_matrix.data[8]", "must be a number"),
        ({"rows": 3, "data": [5, 0, 1, 0, 5, 1, 0, 0, 1]}, "camera_matrix", "missing key 'cols'"),
        ({"type_id": "opencv-nd-matrix", "rows": 3, "cols": 3, "data": []}, "camera_matrix.type_id",
         "must be 'opencv-matrix'"),
    ],
)
def test_calibration_matrix_errors(write_file, matrix, where, what):
    path = write_file("calib.json", json.dumps({"image_width": 640, "image_height": 480, "camera_matrix": matrix}))
    with pytest.raises(InputError) as e:
        read_camera(path)
    assert message(e).startswith(f"{path}: {where}: {what}")


def test_calibration_distortion_errors(write_file):
    k = {"rows": 3, "cols": 3, "data": [5, 0, 1, 0, 5, 1, 0, 0, 1]}
    doc = {"image_width": 640, "image_height": 480, "camera_matrix": k,
           "distortion_coefficients": {"rows": 2, "cols": 3, "data": [0] * 6}}
    path = write_file("calib.json", json.dumps(doc))
    with pytest.raises(InputError, match=r"distortion_coefficients: must be a single row or column; got 2x3"):
        read_camera(path)
    doc["distortion_coefficients"] = {"rows": 1, "cols": 6, "data": [0] * 6}
    path = write_file("calib.json", json.dumps(doc))
    with pytest.raises(InputError, match=r"distortion_coefficients: has 6 values; needs 4, 5, 8, 12 or 14"):
        read_camera(path)
    del doc["image_width"]
    path = write_file("calib.json", json.dumps(doc))
    with pytest.raises(InputError, match=r"calib.json: missing key 'image_width'"):
        read_camera(path)


def test_empty_distortion_means_none(write_file):
    text = ROS_CAMERA_INFO.format(model="plumb_bob").replace(
        "  rows: 1\n  cols: 5\n  data: [-0.337197, 0.111670, 0.001172, 0.000506, 0.000000]",
        "  rows: 1\n  cols: 0\n  data: []",
    )
    assert read_camera(write_file("camera_info.yaml", text)).distortion == ()


def test_missing_and_unreadable_files(tmp_path, write_file):
    with pytest.raises(InputError) as e:
        read_camera(tmp_path / "none.json")
    assert message(e) == f"{tmp_path / 'none.json'}: file not found"
    with pytest.raises(InputError) as e:
        read_camera(tmp_path)
    assert message(e) == f"{tmp_path}: is a directory; needs a file"
    path = write_file("camera.json", b'{"width": 1280, "name": "\xff"}')
    with pytest.raises(InputError, match=r"camera.json: line 1: not valid UTF-8"):
        read_camera(path)
