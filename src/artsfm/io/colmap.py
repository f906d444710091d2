"""COLMAP cameras (cameras.txt of a text model) as artsfm Cameras.

One line per camera, ``CAMERA_ID MODEL WIDTH HEIGHT PARAMS...``; lines starting with ``#`` and
blank lines are skipped. Supported models and their mapping to OpenCV (distortion in OpenCV order
k1, k2, p1, p2[, k3, k4, k5, k6]); COLMAP's distortion functions of these models are OpenCV's:

=============== ================================ ==================================
model           COLMAP params                    artsfm Camera
=============== ================================ ==================================
SIMPLE_PINHOLE  f, cx, cy                        fx = fy = f, no distortion
PINHOLE         fx, fy, cx, cy                   no distortion
SIMPLE_RADIAL   f, cx, cy, k                     (k, 0, 0, 0)
RADIAL          f, cx, cy, k1, k2                (k1, k2, 0, 0)
OPENCV          fx, fy, cx, cy, k1, k2, p1, p2   (k1, k2, p1, p2)
FULL_OPENCV     fx, fy, cx, cy, k1..k2, p1, p2,  (k1, k2, p1, p2, k3, k4, k5, k6)
                k3, k4, k5, k6
=============== ================================ ==================================

Pixel convention: COLMAP puts (0, 0) at the corner of the top-left pixel, OpenCV (and artsfm) at
its centre, so ``cx = cx_colmap - 0.5`` and ``cy = cy_colmap - 0.5``. Fisheye and other models
(SIMPLE_RADIAL_FISHEYE, RADIAL_FISHEYE, OPENCV_FISHEYE, FOV, THIN_PRISM_FISHEYE, ...) are not
supported: undistort the images with COLMAP (``colmap image_undistorter``) and use the resulting
PINHOLE camera.
"""

from __future__ import annotations

import math
from pathlib import Path

from ..camera import Camera
from ..errors import InputError
from ._common import read_text

# model -> (parameter names, function of the parameters giving (fx, fy, cx, cy, distortion))
MODELS = {
    "SIMPLE_PINHOLE": (("f", "cx", "cy"), lambda p: (p[0], p[0], p[1], p[2], ())),
    "PINHOLE": (("fx", "fy", "cx", "cy"), lambda p: (p[0], p[1], p[2], p[3], ())),
    "SIMPLE_RADIAL": (("f", "cx", "cy", "k"), lambda p: (p[0], p[0], p[1], p[2], (p[3], 0.0, 0.0, 0.0))),
    "RADIAL": (("f", "cx", "cy", "k1", "k2"), lambda p: (p[0], p[0], p[1], p[2], (p[3], p[4], 0.0, 0.0))),
    "OPENCV": (("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"),
               lambda p: (p[0], p[1], p[2], p[3], tuple(p[4:8]))),
    "FULL_OPENCV": (("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"),
                    lambda p: (p[0], p[1], p[2], p[3], tuple(p[4:12]))),
}

# COLMAP's model ids, for the messages about binary models and numeric model fields.
_MODEL_IDS = {0: "SIMPLE_PINHOLE", 1: "PINHOLE", 2: "SIMPLE_RADIAL", 3: "RADIAL", 4: "OPENCV",
              5: "OPENCV_FISHEYE", 6: "FULL_OPENCV", 7: "FOV", 8: "SIMPLE_RADIAL_FISHEYE",
              9: "RADIAL_FISHEYE", 10: "THIN_PRISM_FISHEYE", 11: "RAD_TAN_THIN_PRISM_FISHEYE"}


def read_colmap_camera(path, camera_id: int | None = None) -> Camera:
    """Read one camera of a COLMAP cameras.txt as an artsfm Camera (OpenCV pixel convention).

    camera_id: which camera; may be left out when the file holds exactly one.
    Raises InputError naming the file, the line and the problem (an unsupported model is named).
    """
    source = str(path)
    if camera_id is not None and (isinstance(camera_id, bool) or not isinstance(camera_id, int)):
        raise InputError(source, None, f"camera_id must be an integer; got {camera_id!r}")
    if Path(path).suffix.lower() == ".bin" and Path(path).is_file():
        raise InputError(source, None, "is a binary COLMAP model; needs cameras.txt (convert it with "
                                       "'colmap model_converter --output_type TXT')")
    text = read_text(path)
    cameras: dict[int, tuple[int, list[str]]] = {}
    for number, line in enumerate(text.replace("\r\n", "\n").replace("\r", "\n").split("\n"), start=1):
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            continue
        fields = stripped.split()
        cid = _integer(fields[0], "CAMERA_ID", number, source, minimum=0)
        if cid in cameras:
            raise InputError(source, f"line {number}", f"camera {cid} is listed again (first on line "
                                                      f"{cameras[cid][0]}); camera ids must be distinct")
        cameras[cid] = (number, fields)
    if not cameras:
        raise InputError(source, None, "holds no camera; needs lines 'CAMERA_ID MODEL WIDTH HEIGHT PARAMS...'")
    if camera_id is None:
        if len(cameras) > 1:
            ids = ", ".join(str(c) for c in sorted(cameras))
            raise InputError(source, None, f"holds {len(cameras)} cameras (ids {ids}); choose one by its id")
        camera_id = next(iter(cameras))
    if camera_id not in cameras:
        ids = ", ".join(str(c) for c in sorted(cameras))
        raise InputError(source, None, f"has no camera {camera_id}; its cameras are {ids}")
    number, fields = cameras[camera_id]
    return _camera(fields, number, source)


def _camera(fields: list[str], number: int, source: str) -> Camera:
    where = f"line {number}"
    if len(fields) < 4:
        raise InputError(source, where, f"has {len(fields)} fields; needs CAMERA_ID MODEL WIDTH HEIGHT PARAMS...")
    model = fields[1]
    if model.isdigit() and int(model) in _MODEL_IDS:
        model = _MODEL_IDS[int(model)]
    if model not in MODELS:
        supported = ", ".join(MODELS)
        raise InputError(source, where, f"camera model {fields[1]!r} is not supported; supported: {supported} "
                                        "(undistort the images with COLMAP to get a PINHOLE camera)")
    width = _integer(fields[2], "WIDTH", number, source, minimum=1)
    height = _integer(fields[3], "HEIGHT", number, source, minimum=1)
    names, convert = MODELS[model]
    values = fields[4:]
    if len(values) != len(names):
        raise InputError(source, where, f"model {model} has {len(names)} parameters ({', '.join(names)}); "
                                        f"the line has {len(values)}")
    params = [_number(v, n, number, source) for v, n in zip(values, names)]
    fx, fy, cx, cy, distortion = convert(params)
    for name, f in (("fx" if "fx" in names else "f", fx), ("fy" if "fy" in names else "f", fy)):
        if not f > 0:
            raise InputError(source, where, f"focal length {name} is {f!r}; needs a positive number")
    try:
        return Camera(width, height, fx, fy, cx - 0.5, cy - 0.5, tuple(float(d) for d in distortion))
    except ValueError as e:  # the checks above cover Camera's own; kept as a safety net
        raise InputError(source, where, str(e)) from None


def _integer(text: str, name: str, number: int, source: str, minimum: int) -> int:
    try:
        value = int(text)
    except ValueError:
        raise InputError(source, f"line {number}", f"{name} {text!r} is not an integer") from None
    if value < minimum:
        raise InputError(source, f"line {number}", f"{name} is {value}; needs an integer >= {minimum}")
    if value > 2**63 - 1:
        raise InputError(source, f"line {number}", f"{name} {value} is too large")
    return value


def _number(text: str, name: str, number: int, source: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise InputError(source, f"line {number}", f"parameter {name} {text!r} is not a number") from None
    if not math.isfinite(value):
        raise InputError(source, f"line {number}", f"parameter {name} is {text!r}; needs a finite number")
    return value
