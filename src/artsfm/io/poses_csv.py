"""poses.csv: the base pose and joint angles of tracked frames (``artsfm track-pose``, docs/formats.md).

One row per frame, in the order tracked. Columns: ``frame,status``, the base pose as a rotation
vector (radians, OpenCV's rvec of ``R_t``) and translation (result units), the RMS of its errors
(``base_rotation_std_deg``: sqrt of the trace of the rotation covariance, in degrees;
``base_translation_std``: the same for the translation), one ``<joint>_deg`` and ``<joint>_std_deg``
per joint (named by its child link, in link order), then ``observations`` (tracks with a 3D
point), ``inliers``, ``outlier_tracks`` (ids separated by spaces), ``rmse_px``, ``noise_px`` and
``message``. Empty fields are unknown: a failed frame has only frame, status, observations and
message; an angle that the frame does not determine is empty and the message names the joint.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Sequence

import numpy as np

from ..errors import InputError
from ..geometry import so3
from .atomic import atomic_open

if TYPE_CHECKING:  # io does not import the estimators at run time
    from ..estimate.track_pose import PoseResult

BASE_COLUMNS = ("base_rvec_x", "base_rvec_y", "base_rvec_z", "base_tx", "base_ty", "base_tz",
                "base_rotation_std_deg", "base_translation_std")
TAIL_COLUMNS = ("observations", "inliers", "outlier_tracks", "rmse_px", "noise_px", "message")


def poses_csv_header(link_names: Sequence[str]) -> list[str]:
    """The columns of poses.csv for a result with these links (base first)."""
    joints = [c for name in link_names[1:] for c in (f"{name}_deg", f"{name}_std_deg")]
    return ["frame", "status", *BASE_COLUMNS, *joints, *TAIL_COLUMNS]


def write_poses_csv(path, poses: Sequence["PoseResult"]) -> None:
    """Write one row per PoseResult (all of one result's links); the file is replaced atomically.

    Raises InputError if the poses are of different models or a link name makes two columns alike.
    """
    source = str(path)
    if not poses:
        raise InputError(source, None, "no frames to write")
    names = poses[0].link_names
    if any(p.link_names != names for p in poses):
        raise InputError(source, None, "the poses are of models with different links; needs one model")
    header = poses_csv_header(names)
    if len(set(header)) != len(header):
        clash = sorted({c for c in header if header.count(c) > 1})
        raise InputError(source, None, f"the link names make the columns {clash} twice; rename the links")
    with atomic_open(path) as f:
        f.write(",".join(_field(c) for c in header) + "\n")
        for pose in poses:
            f.write(",".join(_field(v) for v in _row(pose)) + "\n")


def _row(pose: "PoseResult") -> list[str]:
    frame = "" if pose.frame is None else str(int(pose.frame))
    n_obs = str(len(pose.track_ids))
    n_joints = len(pose.link_names) - 1
    if not pose.ok:
        return [frame, pose.status, *[""] * (len(BASE_COLUMNS) + 2 * n_joints), n_obs, "", "", "", "", pose.message]
    if pose.base_determined:
        rvec = so3.log(pose.base_rotation)
        cov = pose.base_covariance
        base = [*rvec, *pose.base_translation, math.degrees(math.sqrt(np.trace(cov[:3, :3]))),
                math.sqrt(np.trace(cov[3:, 3:]))]
    else:
        base = [math.nan] * len(BASE_COLUMNS)
    joints = [v for k in range(1, n_joints + 1)
              for v in (math.degrees(pose.angles[k]), math.degrees(pose.angles_std[k]))]
    return [frame, pose.status, *map(_number, base), *map(_number, joints), n_obs, str(int(pose.inlier.sum())),
            " ".join(pose.outlier_tracks), _number(pose.reprojection_rmse_px), _number(pose.noise_px), pose.message]


def _number(x) -> str:
    """Shortest round-trip text of a finite float; empty for NaN."""
    x = float(x)
    return repr(x) if math.isfinite(x) else ""


def _field(text: str) -> str:
    if any(c in text for c in ',"\n\r') or text != text.strip():
        return '"' + text.replace('"', '""') + '"'
    return text
