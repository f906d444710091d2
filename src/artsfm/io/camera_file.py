"""Camera intrinsics: camera.json, and OpenCV / ROS calibration files (formats spec, version 1).

Accepted layouts, told apart by their keys:

- camera.json: ``width, height, fx, fy, cx, cy`` and optional ``distortion`` (4, 5, 8, 12 or 14
  values in OpenCV order).
- OpenCV ``cv::FileStorage`` output, YAML (``%YAML:1.0`` header, ``!!opencv-matrix`` maps) or JSON
  (``{"type_id": "opencv-matrix", ...}`` maps): ``camera_matrix``, ``distortion_coefficients``,
  ``image_width``, ``image_height``.
- ROS camera_info YAML: the same keys with plain ``{rows, cols, data}`` maps, and optionally
  ``distortion_model`` and ``camera_name``.
"""

from __future__ import annotations

import math
import re

import numpy as np
import yaml

from ..camera import VALID_DISTORTION_LENGTHS, Camera
from ..errors import InputError
from ._common import Value, describe, json_text, parse_json, read_text
from .atomic import write_text_atomic

# ROS names for the models that are OpenCV's (k1, k2, p1, p2[, k3[, k4, k5, k6]]) distortion;
# others (e.g. "equidistant", the fisheye model) mean something else by the same coefficients.
_OPENCV_DISTORTION_MODELS = ("plumb_bob", "rational_polynomial")


def read_camera(path) -> Camera:
    """Read camera intrinsics from camera.json or an OpenCV / ROS calibration file (YAML or JSON).

    Raises InputError naming the file, the key and the problem.
    """
    source = str(path)
    text = read_text(path)
    doc = Value(_parse(text, source), source)
    doc.mapping()
    if "camera_matrix" in doc.data:
        return _camera_from_calibration(doc)
    if any(key in doc.data for key in ("fx", "fy", "width", "height")):
        return _camera_from_camera_json(doc)
    raise doc.error(
        "no camera intrinsics found; needs the keys width, height, fx, fy, cx, cy (camera.json) or "
        "camera_matrix, image_width, image_height (OpenCV or ROS calibration file)"
    )


def write_camera(path, camera: Camera) -> None:
    """Write ``camera`` as camera.json (``distortion`` only when it has coefficients)."""
    doc = {"width": camera.width, "height": camera.height, "fx": camera.fx, "fy": camera.fy,
           "cx": camera.cx, "cy": camera.cy}
    if camera.distortion:
        doc["distortion"] = [float(d) for d in camera.distortion]
    write_text_atomic(path, json_text(doc))


def _parse(text: str, source: str) -> object:
    """JSON if the file starts with '{' (camera.json, FileStorage JSON), else YAML."""
    if text.lstrip().startswith("{"):
        return parse_json(text, source)
    return _parse_yaml(text, source)


class _CalibrationLoader(yaml.SafeLoader):
    """PyYAML's safe loader, extended for the YAML that cv::FileStorage writes.

    PyYAML rather than cv2.FileStorage: FileStorage reports a malformed file as a bare SystemError
    without line or key, and gives empty nodes for missing keys, so precise messages are not
    possible; PyYAML gives line numbers, and one code path then checks YAML and JSON alike.
    """


def _construct_opencv_matrix(loader: yaml.SafeLoader, node: yaml.Node) -> dict:
    if not isinstance(node, yaml.MappingNode):
        raise yaml.constructor.ConstructorError(
            None, None, "!!opencv-matrix must tag a map with rows, cols, dt and data", node.start_mark
        )
    return loader.construct_mapping(node, deep=True)


_CalibrationLoader.add_constructor("tag:yaml.org,2002:opencv-matrix", _construct_opencv_matrix)
# FileStorage writes floats such as 1e-05 that YAML 1.1 (PyYAML) would read as strings.
_CalibrationLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)[eE][-+]?[0-9]+$"),
    list("-+0123456789."),
)
# OpenCV writes the directive "%YAML:1.0", which is not YAML syntax (newer versions "%YAML 1.2").
_YAML_DIRECTIVE = re.compile(r"\A%YAML[^\n]*")


def _parse_yaml(text: str, source: str) -> object:
    # The directive is blanked rather than removed so that line numbers in errors stay right.
    text = _YAML_DIRECTIVE.sub("", text, count=1)
    try:
        return yaml.load(text, Loader=_CalibrationLoader)
    except yaml.MarkedYAMLError as e:
        mark = e.problem_mark or e.context_mark
        where = f"line {mark.line + 1} column {mark.column + 1}" if mark else None
        raise InputError(source, where, f"not valid JSON or YAML: {e.problem or e.context or e}") from None
    except (yaml.YAMLError, RecursionError, ValueError) as e:
        raise InputError(source, None, f"not valid JSON or YAML: {e}") from None


def _camera_from_camera_json(doc: Value) -> Camera:
    return Camera(
        width=doc["width"].integer(minimum=1),
        height=doc["height"].integer(minimum=1),
        fx=_focal(doc["fx"]),
        fy=_focal(doc["fy"]),
        cx=doc["cx"].number(),
        cy=doc["cy"].number(),
        distortion=_camera_json_distortion(doc.get("distortion")),
    )


def _camera_from_calibration(doc: Value) -> Camera:
    k = _opencv_matrix(doc["camera_matrix"])
    if k.shape != (3, 3):
        raise doc["camera_matrix"].error(f"must be a 3x3 matrix; got {k.shape[0]}x{k.shape[1]}")
    _check_intrinsic_matrix(k, doc["camera_matrix"])
    fx, fy = k[0, 0], k[1, 1]
    for name, value in (("fx", fx), ("fy", fy)):
        if not value > 0:
            raise doc["camera_matrix"].error(f"{name} (the focal length) must be > 0; got {value}")
    return Camera(
        width=doc["image_width"].integer(minimum=1),
        height=doc["image_height"].integer(minimum=1),
        fx=float(fx), fy=float(fy), cx=float(k[0, 2]), cy=float(k[1, 2]),
        distortion=_calibration_distortion(doc),
    )


def _camera_json_distortion(value: Value | None) -> tuple[float, ...]:
    return () if value is None else _distortion([v.number() for v in value.items()], value)


def _focal(value: Value) -> float:
    f = value.number()
    if not f > 0:
        raise value.error(f"the focal length must be > 0 (pixels); got {f}")
    return f


def _distortion(coefficients: list[float], value: Value) -> tuple[float, ...]:
    if len(coefficients) not in VALID_DISTORTION_LENGTHS[1:]:
        raise value.error(
            f"has {len(coefficients)} values; needs 4, 5, 8, 12 or 14 (OpenCV order k1, k2, p1, p2[, k3, ...])"
        )
    return tuple(float(c) for c in coefficients)


def _calibration_distortion(doc: Value) -> tuple[float, ...]:
    model = doc.get("distortion_model")
    if model is not None and model.string() not in _OPENCV_DISTORTION_MODELS:
        raise model.error(
            f"distortion model '{model.data}' is not supported; needs one of "
            f"{', '.join(_OPENCV_DISTORTION_MODELS)} (OpenCV's standard model)"
        )
    value = doc.get("distortion_coefficients")
    if value is None:
        return ()
    d = _opencv_matrix(value)
    if d.size == 0:
        return ()
    if min(d.shape) != 1:
        raise value.error(f"must be a single row or column; got {d.shape[0]}x{d.shape[1]}")
    return _distortion(d.ravel().tolist(), value)


def _opencv_matrix(value: Value) -> np.ndarray:
    """A ``{rows, cols, data}`` map (OpenCV ``type_id``/``dt`` keys allowed), (rows, cols) float64."""
    value.mapping()
    if value.has("type_id") and value["type_id"].data != "opencv-matrix":
        raise value["type_id"].error(f"must be 'opencv-matrix'; got {describe(value['type_id'].data)}")
    rows = value["rows"].integer(minimum=0)
    cols = value["cols"].integer(minimum=0)
    data = value["data"].items()
    if len(data) != rows * cols:
        raise value["data"].error(
            f"has {len(data)} values; needs rows x cols = {rows} x {cols} = {rows * cols}"
        )
    return np.array([v.number() for v in data], dtype=np.float64).reshape(rows, cols)


def _check_intrinsic_matrix(k: np.ndarray, value: Value) -> None:
    """Camera has no skew, so a matrix that is not [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] is refused."""
    expected_zero = {(0, 1): "the skew K[0][1]", (1, 0): "K[1][0]", (2, 0): "K[2][0]", (2, 1): "K[2][1]"}
    for (i, j), name in expected_zero.items():
        if k[i, j] != 0.0:
            raise value.error(f"{name} is {k[i, j]}; needs 0 (the form [[fx, 0, cx], [0, fy, cy], [0, 0, 1]])")
    if not math.isclose(k[2, 2], 1.0, rel_tol=0, abs_tol=1e-12):
        raise value.error(f"K[2][2] is {k[2, 2]}; needs 1 (the form [[fx, 0, cx], [0, fy, cy], [0, 0, 1]])")
