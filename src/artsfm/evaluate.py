"""Compare an estimated Result with the ground truth: joint axes, joint lines, angles, base motion.

The estimate is known only up to the global scale and the sign of each joint, (n, theta) ~
(-n, -theta). Axes and angles are compared after flipping the estimated joint where
``n_est . n_true < 0``; lengths after scaling the estimate by the one factor that best aligns its
3D points with the true ones. Joints are matched by link name, points by track id, frames by index.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import so3
from .result import Result, rereference


@dataclass(frozen=True)
class JointError:
    """Errors of one joint, named by its child link.

    status: "ok", "undetermined" (the estimate has no axis), "missing" (no such link) or
        "spurious" (the estimate has an axis, the truth none: a joint that never turns)
    axis_error_deg: angle between the estimated and true axes, after the sign flip
    line_distance: distance of the scaled estimated joint line from the true one near the child
        link, relative to the median true depth at the reference frame
    angle_rmse_deg: RMSE of the joint angle over the common frames
    flipped: the estimated axis and angles were negated to match the truth
    reason: why the joint is undetermined, missing or spurious
    truth_turns: the truth has an axis for the joint (an undetermined estimate of one that has
        none is the right answer)
    The three errors are NaN unless status is "ok".
    """

    link: str
    status: str
    axis_error_deg: float = np.nan
    line_distance: float = np.nan
    angle_rmse_deg: float = np.nan
    flipped: bool = False
    reason: str = ""
    truth_turns: bool = True


@dataclass(frozen=True)
class Evaluation:
    """How far a result is from the truth.

    joints: one entry per joint of the truth, in the truth's link order
    scale: factor s with s * estimate ~ truth; scale_source: "points", "joint points" or "none"
    median_depth: median true depth of the points at the reference frame (the unit of
        ``line_distance``)
    common_frames: (F,) frames in both; missing_frames: truth frames the result lacks
    missing_joints, undetermined_joints: link names
    base_rotation_error_mean_deg, base_rotation_error_max_deg: angle of R_est^T R_true
    base_translation_direction_error_deg: mean angle between T_est and T_true over the common
        frames where the true base translation is not zero
    base_translation_scale_error: mean of | |s T_est| / |T_true| - 1 | over the same frames
    angle_rmse_deg: RMSE over all joint angles of the "ok" joints and the common frames
    """

    joints: tuple[JointError, ...]
    scale: float
    scale_source: str
    median_depth: float
    common_frames: np.ndarray
    missing_frames: tuple[int, ...]
    missing_joints: tuple[str, ...]
    undetermined_joints: tuple[str, ...]
    base_rotation_error_mean_deg: float
    base_rotation_error_max_deg: float
    base_translation_direction_error_deg: float
    base_translation_scale_error: float
    angle_rmse_deg: float

    def joint(self, link: str) -> JointError:
        for j in self.joints:
            if j.link == link:
                return j
        raise KeyError(f"no joint for link '{link}' in the evaluation")


def _angle_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle between vectors in radians, accurate near 0 and pi. a, b: (..., 3) -> (...)"""
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.einsum("...i,...i->...", a, b))


def _distance_to_line(x: np.ndarray, point: np.ndarray, direction: np.ndarray) -> float:
    """Distance of x (3,) from the line through ``point`` (3,) along the unit ``direction`` (3,)."""
    d = x - point
    return float(np.linalg.norm(d - direction * np.dot(d, direction)))


def _wrap(a: np.ndarray) -> np.ndarray:
    """Angles mapped to [-pi, pi), same shape."""
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def _rms_deg(a: np.ndarray) -> float:
    return float(np.degrees(np.sqrt(np.mean(a * a)))) if a.size else np.nan


def _mean(a) -> float:
    return float(np.mean(a)) if len(a) else np.nan


def _scale(result: Result, truth: Result, joint_pairs: list[tuple[int, int]]) -> tuple[float, str]:
    """Least-squares s with s * estimate ~ truth over common tracks, else over joint points."""
    truth_row = {t: i for i, t in enumerate(truth.point_tracks)}
    common = [(i, truth_row[t]) for i, t in enumerate(result.point_tracks) if t in truth_row]
    est = np.array([result.points[i] for i, _ in common]).reshape(-1, 3)
    tru = np.array([truth.points[j] for _, j in common]).reshape(-1, 3)
    ok = np.all(np.isfinite(est), axis=1) & np.all(np.isfinite(tru), axis=1)
    source = "points"
    if not np.any(ok):
        est = np.array([result.joint_point[i] for i, _ in joint_pairs]).reshape(-1, 3)
        tru = np.array([truth.joint_point[j] for _, j in joint_pairs]).reshape(-1, 3)
        ok = np.all(np.isfinite(est), axis=1) & np.all(np.isfinite(tru), axis=1)
        source = "joint points"
    denominator = float(np.sum(est[ok] ** 2))
    if not np.any(ok) or denominator == 0.0:
        return np.nan, "none"
    return float(np.sum(est[ok] * tru[ok]) / denominator), source


def evaluate(result: Result, truth: Result) -> Evaluation:
    """Errors of ``result`` against ``truth`` (see :class:`Evaluation` and :class:`JointError`).

    When the two have different reference frames the truth is re-expressed in the result's
    (:func:`.result.rereference`), which needs that frame in the truth.
    """
    if result.reference_frame != truth.reference_frame:
        if result.reference_frame not in set(truth.frames.tolist()):
            raise ValueError(f"the truth has no frame {result.reference_frame}, the result's reference")
        truth = rereference(truth, result.reference_frame)

    determined = np.all(np.isfinite(result.joint_axis), axis=1)
    truth_turns = np.all(np.isfinite(truth.joint_axis), axis=1)
    joint_pairs = [(result.tree.index(truth.tree.names[j]), j) for j in truth.tree.joints
                   if truth.tree.names[j] in result.tree.names]
    joint_pairs = [(i, j) for i, j in joint_pairs if determined[i] and truth_turns[j]]
    scale, scale_source = _scale(result, truth, joint_pairs)

    depth_source = truth.points[:, 2] if len(truth.points) else truth.joint_point[1:, 2]
    median_depth = float(np.nanmedian(depth_source)) if np.any(np.isfinite(depth_source)) else np.nan

    common_frames, rows_est, rows_true = np.intersect1d(result.frames, truth.frames, return_indices=True)
    missing_frames = tuple(int(f) for f in np.setdiff1d(truth.frames, result.frames))

    joints = []
    angle_errors = []
    for j in truth.tree.joints:
        name = truth.tree.names[j]
        if name not in result.tree.names:
            joints.append(JointError(name, "missing", reason="the result has no such link"))
            continue
        i = result.tree.index(name)
        turns = bool(truth_turns[j])
        if not determined[i]:
            joints.append(JointError(name, "undetermined", reason=result.joint_reason[i] or "", truth_turns=turns))
            continue
        if not turns:
            joints.append(JointError(name, "spurious", reason=f"the truth's joint has no axis ({truth.joint_reason[j]})",
                                     truth_turns=False))
            continue
        n_true, q_true = truth.joint_axis[j], truth.joint_point[j]
        n_est = result.joint_axis[i] / np.linalg.norm(result.joint_axis[i])
        sign = -1.0 if np.dot(n_est, n_true) < 0.0 else 1.0
        n_est = sign * n_est
        q_est = scale * result.joint_point[i]
        line = 0.5 * (_distance_to_line(q_true, q_est, n_est) + _distance_to_line(q_est, q_true, n_true))
        err = _wrap(sign * result.angles[rows_est, i] - truth.angles[rows_true, j])
        angle_errors.append(err)
        joints.append(JointError(
            name, "ok",
            axis_error_deg=float(np.degrees(_angle_between(n_est, n_true))),
            line_distance=line / median_depth,
            angle_rmse_deg=_rms_deg(err),
            flipped=sign < 0.0,
        ))

    rotation_error = np.degrees(np.linalg.norm(
        so3.log(np.swapaxes(result.base_rotation[rows_est], -1, -2) @ truth.base_rotation[rows_true]),
        axis=-1,
    ))
    # the direction needs no scale, so it is reported even when the scale is unknown
    t_est = result.base_translation[rows_est]
    t_true = truth.base_translation[rows_true]
    t_norm = np.linalg.norm(t_true, axis=-1)
    moved = t_norm > 1e-9 * median_depth
    direction_error = np.degrees(_angle_between(t_est[moved], t_true[moved]))
    scale_error = np.abs(scale * np.linalg.norm(t_est[moved], axis=-1) / t_norm[moved] - 1.0)

    return Evaluation(
        joints=tuple(joints),
        scale=scale,
        scale_source=scale_source,
        median_depth=median_depth,
        common_frames=common_frames,
        missing_frames=missing_frames,
        missing_joints=tuple(e.link for e in joints if e.status == "missing"),
        undetermined_joints=tuple(e.link for e in joints if e.status == "undetermined"),
        base_rotation_error_mean_deg=_mean(rotation_error),
        base_rotation_error_max_deg=float(np.max(rotation_error)) if len(rotation_error) else np.nan,
        base_translation_direction_error_deg=_mean(direction_error),
        base_translation_scale_error=_mean(scale_error),
        angle_rmse_deg=_rms_deg(np.concatenate(angle_errors)) if angle_errors else np.nan,
    )


def evaluation_table(evaluation: Evaluation) -> list[dict]:
    """Rows ``{"item", "metric", "value", "unit"}`` for printing.

    A joint that is not "ok" gives one row whose value is its status and reason, never a number.
    """
    rows = []
    for j in evaluation.joints:
        item = f"joint {j.link}"
        if j.status != "ok":
            rows.append({"item": item, "metric": "status",
                         "value": f"{j.status}: {j.reason}" if j.reason else j.status, "unit": ""})
            continue
        rows += [
            {"item": item, "metric": "axis error", "value": j.axis_error_deg, "unit": "deg"},
            {"item": item, "metric": "joint line distance", "value": j.line_distance,
             "unit": "of median depth"},
            {"item": item, "metric": "angle RMSE", "value": j.angle_rmse_deg, "unit": "deg"},
        ]
    e = evaluation
    summary = [
        ("base", "rotation error (mean)", e.base_rotation_error_mean_deg, "deg"),
        ("base", "rotation error (max)", e.base_rotation_error_max_deg, "deg"),
        ("base", "translation direction error", e.base_translation_direction_error_deg, "deg"),
        ("base", "translation scale error", e.base_translation_scale_error, "relative"),
        ("all joints", "angle RMSE", e.angle_rmse_deg, "deg"),
        ("scale", f"estimate to truth ({e.scale_source})", e.scale, ""),
        ("frames", "common", len(e.common_frames), ""),
        ("frames", "missing", ", ".join(map(str, e.missing_frames)) or "none", ""),
    ]
    rows += [{"item": i, "metric": m, "value": v, "unit": u} for i, m, v, u in summary]
    return rows
