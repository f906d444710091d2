"""The per-link OpenCV baseline: what one would do without artsfm.

Every link's motion from the reference frame to every other frame is estimated on its own with
the 5-point essential matrix polished on its inliers by least squares on the Sampson distance
(:func:`two_view.relative_motion`); the articulation is read off
afterwards: a joint's axis and angles from the relative rotations of the two links it connects,
and its position from the per-frame constraint that the joint point moves with both links, which
also ties the links' unknown translation scales together so that the points can be triangulated.
Nothing is refined jointly; that is the point of comparison with the paper's method.
"""

from __future__ import annotations

import time

import numpy as np

from ..camera import Camera
from ..geometry import se3
from ..model import KinematicTree
from ..observations import Observations
from ..result import Result
from .triangulate import triangulate_tracks
from .init import mean_rotation_axis, signed_angle
from .two_view import relative_motion

METHOD = "opencv-per-link"
GAUGE_UNIT = "baseline: unit base translation per frame; no common scale"
GAUGE_JOINTS = (
    "baseline: per-frame translation scales from the joint constraints; "
    "median depth of the reconstructed points at the reference frame is 1"
)
NO_JOINT_POINTS = "the per-link baseline does not determine joint positions"

# Exact data give per-link rotations to ~1e-12 rad; a smaller relative angle is no motion.

# Relative to the largest singular value: below this the joint system has a second null direction.
_RANK_TOL = 1e-9


def reconstruct_per_link_opencv(
    observations: Observations,
    camera: Camera,
    tree: KinematicTree,
    reference_frame: int | None = None,
    *,
    threshold_px: float = 2.0,
    seed: int = 0,
) -> Result:
    """Articulated structure and motion from independent per-link two-view motions.

    observations: tracks labelled with the link names of ``tree`` (unlabelled tracks are unused)
    reference_frame: default the smallest frame observed
    threshold_px: inlier distance of the essential-matrix fit, in pixels
    seed: OpenCV RNG seed of every fit, so that a run is repeatable

    Returns a :class:`Result` whose joint axes are the angle-weighted mean rotation axes of the
    child-relative-to-parent rotations, angles (F, L) the angles of the closest rotations about
    those axes, and base rotations those of the base link's fit. Where the joint constraints fix
    one common scale, the joint points (L, 3), base translations (F, 3) and the triangulated
    points (P, 3) share it (see ``scale_gauge``); otherwise base translations are unit directions,
    joint points NaN and there are no points.
    A frame in which any link cannot be fitted is left out and listed in
    ``diagnostics["failed_frames"]``.
    """
    start = time.perf_counter()
    frames, uv = observations.dense()
    n_links = len(tree)
    ref = int(frames.min()) if reference_frame is None and len(frames) else reference_frame
    if ref not in set(frames.tolist()):
        return _failed(tree, ref, f"reference frame {ref} has no observations", start)
    ref_row = int(np.searchsorted(frames, ref))

    link_of = {name: i for i, name in enumerate(tree.names)}
    track_link = np.array([link_of.get(name, -1) for name in observations.track_links], dtype=np.int64)
    xy = camera.normalized_from_pixels(uv)  # (F, P, 2)
    seen = np.all(np.isfinite(xy), axis=-1)

    rotation = np.full((len(frames), n_links, 3, 3), np.nan)
    translation = np.full((len(frames), n_links, 3), np.nan)
    rotation[ref_row] = np.eye(3)
    translation[ref_row] = 0.0
    failed_frames = []
    threshold = threshold_px / camera.pixel_scale
    for row, frame in enumerate(frames):
        if row == ref_row:
            continue
        reasons = []
        for link in range(n_links):
            both = seen[ref_row] & seen[row] & (track_link == link)
            motion = relative_motion(xy[ref_row, both], xy[row, both], threshold, seed)
            if motion.ok:
                rotation[row, link], translation[row, link] = motion.rotation, motion.translation
            else:
                reasons.append(f"link '{tree.names[link]}': {motion.reason}")
        if reasons:
            failed_frames.append({"frame": int(frame), "reason": "; ".join(reasons)})

    solved = np.all(np.isfinite(rotation), axis=(1, 2, 3))
    if solved.sum() < 2:
        detail = failed_frames[0]["reason"] if failed_frames else "only the reference frame is observed"
        return _failed(tree, ref, f"no frame besides the reference could be solved ({detail})", start,
                       failed_frames)
    rotation, translation = rotation[solved], translation[solved]
    ref_row = int(np.searchsorted(frames[solved], ref))
    moving = np.arange(len(rotation)) != ref_row

    axes = np.full((n_links, 3), np.nan)
    angles = np.zeros((len(rotation), n_links))
    joint_reason: list[str | None] = [None] * n_links
    for child in tree.joints:
        parent = tree.parents[child]
        relative = np.swapaxes(rotation[:, parent], -1, -2) @ rotation[:, child]
        axis = mean_rotation_axis(relative[moving])
        if axis is None:
            joint_reason[child] = "the joint did not move in any solved frame"
            continue
        axes[child] = axis
        angles[:, child] = signed_angle(relative, axis)

    on_axis, scales = joint_points(tree, rotation[moving], translation[moving], axes)
    diagnostics = {"method": METHOD, "failed_frames": failed_frames}
    structure = None
    if scales is not None:
        scaled = np.zeros_like(translation)
        scaled[moving] = scales[..., None] * translation[moving]
        rays = np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], axis=-1)[solved]
        structure = _scaled_structure(tree, rays, track_link, se3.make(rotation, scaled), axes, on_axis)
    if structure is None:
        base_translation = translation[:, 0]
        gauge = GAUGE_UNIT
        structure = {"joint_point": np.full((n_links, 3), np.nan)}
        for child in tree.joints:
            if joint_reason[child] is None:
                joint_reason[child] = NO_JOINT_POINTS
    else:
        base_translation = scaled[:, 0] / structure.pop("unit")
        gauge = GAUGE_JOINTS
        left_out = np.setdiff1d(np.nonzero(track_link >= 0)[0], structure["point_tracks"])
        diagnostics["untriangulated_tracks"] = [observations.track_ids[p] for p in left_out]
        structure["point_tracks"] = tuple(observations.track_ids[p] for p in structure["point_tracks"])
    diagnostics["runtime_s"] = time.perf_counter() - start
    return Result(
        tree=tree,
        reference_frame=ref,
        scale_gauge=gauge,
        joint_axis=axes,
        joint_reason=tuple(joint_reason),
        frames=frames[solved],
        base_rotation=rotation[:, 0],
        base_translation=base_translation,
        angles=angles,
        diagnostics=diagnostics,
        **structure,
    )


def _scaled_structure(tree, rays, track_link, cam_from_ref_link, axes, on_axis) -> dict | None:
    """Points and canonical joint points with the median point depth at the reference as unit.

    rays: (F, P, 3); track_link: (P,); cam_from_ref_link: (F, L, 4, 4) scaled per-link poses;
    axes, on_axis: (L, 3) in the poses' unit. Returns Result fields (point_tracks as indices)
    and "unit", the median depth in the poses' unit; None when the points are not in front.
    """
    xyz, _ = triangulate_tracks(rays, track_link, cam_from_ref_link)
    kept = np.nonzero(np.all(np.isfinite(xyz), axis=1))[0]
    unit = np.median(xyz[kept, 2]) if len(kept) else np.nan
    if not unit > 0.0:
        return None
    points = xyz[kept] / unit
    return {
        "unit": unit,
        "point_tracks": kept,
        "point_links": track_link[kept],
        "points": points,
        "joint_point": canonical_joint_points(tree, axes, on_axis / unit, points, track_link[kept]),
    }


def canonical_joint_points(tree: KinematicTree, axes, on_axis, points, point_links) -> np.ndarray:
    """The point of each joint axis closest to the centroid of its child link's points (the spec).

    axes, on_axis: (L, 3) unit axis and any point on it; points: (P, 3); point_links: (P,)
    returns: (L, 3); a joint whose child has no point keeps ``on_axis``
    """
    out = on_axis.copy()
    for child in tree.joints:
        mine = points[point_links == child]
        if len(mine):
            offset = mine.mean(axis=0) - on_axis[child]
            out[child] = on_axis[child] + axes[child] * (axes[child] @ offset)
    return out


def joint_points(tree: KinematicTree, rotation, translation, axes):
    """Joint points and per-frame translation scales that make every joint move with both links.

    rotation: (F, L, 3, 3), translation: (F, L, 3) unit per-link motions of the non-reference
    frames; axes: (L, 3) joint axes, NaN rows for joints that did not move (taken as rigid)
    returns: points (L, 3) (the point of each axis nearest the reference camera centre; NaN for
        the base and rigid joints) and scales (F, L) with ``T_i(t) = scales[t, i] *
        translation[t, i]``, both in one arbitrary common unit; or (NaN points, None) when the
        constraints do not fix them.

    A joint point q moves with its parent p and its child c: ``R_p q + a_p t_p = R_c q + a_c t_c``
    in every frame (a rigid joint: ``a_p t_p = a_c t_c``). All joints share the links' scales, so
    the unknowns (q across each axis, all scales) solve one homogeneous system whose
    one-dimensional null space is the global scale.
    """
    n_frames, n_links = translation.shape[:2]
    points = np.full((n_links, 3), np.nan)
    moving = [c for c in tree.joints if np.all(np.isfinite(axes[c]))]
    if not moving or n_frames == 0:
        return points, None
    # q = basis @ y with y across the axis: the one point of the axis the constraints fix.
    basis = {c: np.linalg.svd(axes[c][None, :])[2][1:].T for c in moving}  # (3, 2) each
    q_column = {c: 2 * k for k, c in enumerate(moving)}
    n_q = 2 * len(moving)
    system = np.zeros((3 * n_frames * len(tree.joints), n_q + n_frames * n_links))
    frame_rows = np.arange(n_frames)
    scale_column = n_q + frame_rows[:, None] * n_links  # (F, 1), plus the link index
    for k, child in enumerate(tree.joints):
        parent = tree.parents[child]
        rows = 3 * (k * n_frames + frame_rows)[:, None] + np.arange(3)  # (F, 3)
        if child in basis:
            block = (rotation[:, parent] - rotation[:, child]) @ basis[child]  # (F, 3, 2)
            system[rows[..., None], q_column[child] + np.arange(2)] = block
        system[rows, scale_column + parent] = translation[:, parent]
        system[rows, scale_column + child] = -translation[:, child]
    _, singular, vt = np.linalg.svd(system, full_matrices=False)
    if singular[-2] <= _RANK_TOL * singular[0]:
        return points, None
    null = -vt[-1] if np.sum(vt[-1, n_q:]) < 0.0 else vt[-1]
    scales = null[n_q:].reshape(n_frames, n_links)
    # recoverPose put each link in front of the camera, so every true scale is positive.
    if not np.all(scales > 0.0):
        return points, None
    for child in moving:
        points[child] = basis[child] @ null[q_column[child]:q_column[child] + 2]
    return points, scales


def _failed(tree: KinematicTree, ref, message: str, start: float, failed_frames=()) -> Result:
    return Result.failure(tree, -1 if ref is None else ref, message, {
        "method": METHOD, "runtime_s": time.perf_counter() - start, "failed_frames": list(failed_frames)},
        scale_gauge=GAUGE_UNIT)
