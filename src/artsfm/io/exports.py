"""Exports of a Result for other tools: joint angles as CSV, 3D points as PLY, motion as BVH.

Every writer replaces its file atomically (io/atomic.py) and checks the Result first, raising
:class:`~artsfm.errors.InputError` naming the file and the Result field that is wrong.

BVH axis convention
-------------------
BVH tools (Blender, MotionBuilder, ...) expect a right-handed world with **y up**. artsfm's
camera frame is OpenCV's (x right, y down, z forward), so the BVH world is the camera frame of each
frame turned by 180 degrees about x: ``C = diag(1, -1, -1)``, ``w = C x_cam`` (x right, y up,
z towards the viewer — OpenGL's camera frame). Poses map as ``M = C G C^-1``. Lengths are in
result units (see the scale gauge); angles in degrees.

Every link has a BVH joint. The BVH joint of a link sits at the link's *origin* ``o_i``: the
joint point ``q_i`` for a link with a determined joint, the centroid of the link's points for a
link attached rigidly (undetermined joint; its parent's origin if it has no points), and for the
root (the base) the centroid of the base's points (the reference camera centre if it has none).
All BVH joint frames are parallel to the world at rest. Then, in frame t,

    global(i, t) = C G_i(t) T(o_i) C^-1,

with ``G_i`` the link pose of the formats spec (``Result.link_poses``), which the BVH hierarchy
reproduces as ``global(i) = global(parent) T(OFFSET_i) R_i`` with

- root: position channels ``C (R_t o_0 + T_t)``, rotation ``C R_t C^-1``;
- joint i: ``OFFSET_i = C (o_i - o_parent)`` and rotation ``R(C n_i, theta_i(t))``, the rotation by
  the joint angle about the axis in BVH coordinates (identity for undetermined joints);

each rotation written as channels ``Zrotation Xrotation Yrotation``, i.e. ``R = Rz(a) Rx(b) Ry(c)``
(intrinsic ZXY, the most common BVH order), in degrees, unwrapped over time.
"""

from __future__ import annotations

import math
import re

import numpy as np

from ..errors import InputError
from ..geometry import so3
from ..result import Result
from .atomic import atomic_open

# Matplotlib's tab10, one colour per link (cycled): the same in PLY and URDF visuals.
LINK_COLOURS = (
    (31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
    (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207),
)

# OpenCV camera axes (x right, y down, z forward) -> BVH / OpenGL axes (x right, y up, z back).
BVH_FROM_CAMERA = np.diag([1.0, -1.0, -1.0])


def link_colour(i: int) -> tuple[int, int, int]:
    """RGB (0-255) of link ``i``."""
    return LINK_COLOURS[i % len(LINK_COLOURS)]


# ---------------------------------------------------------------------------------------------
# Checks shared by the exporters (and by io/urdf.py)


def check_result(result, source: str) -> Result:
    """Check that ``result`` is a solved Result with consistent array shapes; return it.

    Raises InputError(source, "result.<field>", what) otherwise.
    """
    if not isinstance(result, Result):
        raise InputError(source, None, f"needs an artsfm Result to export; got {type(result).__name__}")
    if not result.ok:
        raise InputError(source, "result.status",
                         f"the estimation failed ({result.message or 'no reason given'}); nothing to export")
    n = len(result.tree)
    frames = np.asarray(result.frames)
    if frames.ndim != 1:
        raise InputError(source, "result.frames", f"has shape {frames.shape}; needs (F,)")
    n_frames = frames.shape[0]
    shapes = {
        "joint_axis": (n, 3), "joint_point": (n, 3),
        "base_rotation": (n_frames, 3, 3), "base_translation": (n_frames, 3), "angles": (n_frames, n),
    }
    for key, shape in shapes.items():
        got = np.shape(getattr(result, key))
        if got != shape:
            raise InputError(source, f"result.{key}", f"has shape {got}; needs {shape}")
    if n_frames == 0:
        raise InputError(source, "result.frames", "has no solved frame; nothing to export")
    if not np.issubdtype(frames.dtype, np.integer):
        raise InputError(source, "result.frames", f"must hold integers; got dtype {frames.dtype}")
    if np.any(np.diff(frames) <= 0):
        raise InputError(source, "result.frames", "must be strictly increasing")
    for key in ("base_rotation", "base_translation"):
        if not np.all(np.isfinite(getattr(result, key))):
            raise InputError(source, f"result.{key}", "holds a value that is not finite")
    n_points = len(result.point_tracks)
    if np.shape(result.points) != (n_points, 3):
        raise InputError(source, "result.points", f"has shape {np.shape(result.points)}; needs ({n_points}, 3)")
    if np.shape(result.point_links) != (n_points,):
        raise InputError(source, "result.point_links",
                         f"has shape {np.shape(result.point_links)}; needs ({n_points},)")
    if n_points:
        links = np.asarray(result.point_links)
        if not np.issubdtype(links.dtype, np.integer) or links.min() < 0 or links.max() >= n:
            raise InputError(source, "result.point_links", f"must hold link indices 0..{n - 1}")
        if not np.all(np.isfinite(result.points)):
            raise InputError(source, "result.points", "holds a value that is not finite")
    if result.angles_std is not None and np.shape(result.angles_std) != (n_frames, n):
        raise InputError(source, "result.angles_std",
                         f"has shape {np.shape(result.angles_std)}; needs ({n_frames}, {n})")
    return result


def determined_joints(result: Result) -> np.ndarray:
    """(L,) bool: link i (> 0) has a joint with a finite axis and point."""
    ok = np.isfinite(result.joint_axis).all(axis=1) & np.isfinite(result.joint_point).all(axis=1)
    ok[0] = False
    return ok


def link_origins(result: Result, *, base_origin=None) -> np.ndarray:
    """Origin of each link's frame in reference coordinates, (L, 3).

    The joint point for a link with a determined joint; for a rigidly attached link (undetermined
    joint) the centroid of its points, or its parent's origin if it has none. The base is at
    ``base_origin`` (default the reference camera centre, 0).
    """
    n = len(result.tree)
    determined = determined_joints(result)
    out = np.zeros((n, 3))
    if base_origin is not None:
        out[0] = base_origin
    links = np.asarray(result.point_links)
    for i in result.tree.joints:
        if determined[i]:
            out[i] = result.joint_point[i]
        elif np.any(links == i):
            out[i] = np.asarray(result.points)[links == i].mean(axis=0)
        else:
            out[i] = out[result.tree.parents[i]]
    return out


def _number(x: float) -> str:
    """Shortest round-trip text of a finite float; empty for NaN."""
    return "" if not math.isfinite(x) else repr(float(x))


# ---------------------------------------------------------------------------------------------
# Joint angles as CSV


def write_angles_csv(path, result: Result) -> None:
    """Write the joint angles as CSV with columns ``frame,joint,angle_deg,std_deg``.

    One row per solved frame and determined joint (named by its child link), frame by frame and
    joints in link order. ``angle_deg`` is empty where the angle of that frame is unknown,
    ``std_deg`` where no standard deviation was estimated. Degrees, right-hand rule about the
    joint's axis as in result.json, 0 at the reference frame.
    """
    source = str(path)
    check_result(result, source)
    joints = np.nonzero(determined_joints(result))[0]
    angles = np.degrees(np.asarray(result.angles, dtype=np.float64))
    std = (np.full(angles.shape, np.nan) if result.angles_std is None
           else np.degrees(np.asarray(result.angles_std, dtype=np.float64)))
    names = [_csv_field(result.tree.names[i]) for i in joints]
    with atomic_open(path) as f:
        f.write("frame,joint,angle_deg,std_deg\n")
        for row, frame in enumerate(np.asarray(result.frames).tolist()):
            for name, i in zip(names, joints):
                f.write(f"{frame},{name},{_number(angles[row, i])},{_number(std[row, i])}\n")


def _csv_field(text: str) -> str:
    if any(c in text for c in ',"\n\r') or text != text.strip():
        return '"' + text.replace('"', '""') + '"'
    return text


# ---------------------------------------------------------------------------------------------
# 3D points as PLY


def write_ply(path, result: Result) -> None:
    """Write the 3D points as an ASCII PLY point cloud.

    Vertex properties: ``x y z`` (double, reference coordinates, result units), ``red green blue``
    (uchar, one colour per link, :data:`LINK_COLOURS`) and ``link`` (int, the link index; the
    header's comments name each link and its colour). Vertices are in the order of
    ``result.point_tracks``.
    """
    source = str(path)
    check_result(result, source)
    points = np.asarray(result.points, dtype=np.float64)
    links = np.asarray(result.point_links, dtype=np.int64)
    header = [
        "ply",
        "format ascii 1.0",
        "comment artsfm 3D points in the camera frame of reference frame "
        f"{int(result.reference_frame)} (OpenCV: x right, y down, z forward)",
        f"comment scale: {_one_line(result.scale_gauge)}",
    ]
    header += [
        f"comment link {i} {_one_line(name)} colour {' '.join(map(str, link_colour(i)))}"
        for i, name in enumerate(result.tree.names)
    ]
    header += [
        f"element vertex {len(points)}",
        "property double x", "property double y", "property double z",
        "property uchar red", "property uchar green", "property uchar blue",
        "property int link",
        "end_header",
    ]
    with atomic_open(path) as f:
        f.write("\n".join(header) + "\n")
        for (x, y, z), link in zip(points.tolist(), links.tolist()):
            r, g, b = link_colour(link)
            f.write(f"{x!r} {y!r} {z!r} {r} {g} {b} {link}\n")


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


# ---------------------------------------------------------------------------------------------
# Motion as BVH


def euler_zxy(rotation) -> np.ndarray:
    """Angles (a, b, c) in radians with ``rotation = Rz(a) Rx(b) Ry(c)``; (..., 3, 3) -> (..., 3).

    b is in [-pi/2, pi/2]; at gimbal lock (|b| = pi/2) c is set to 0.
    """
    r = np.asarray(rotation, dtype=np.float64)
    b = np.arcsin(np.clip(r[..., 2, 1], -1.0, 1.0))
    a = np.arctan2(-r[..., 0, 1], r[..., 1, 1])
    c = np.arctan2(-r[..., 2, 0], r[..., 2, 2])
    lock = np.hypot(r[..., 0, 1], r[..., 1, 1]) < 1e-9
    if np.any(lock):
        a = np.where(lock, np.arctan2(r[..., 1, 0], r[..., 0, 0]), a)
        c = np.where(lock, 0.0, c)
    return np.stack([a, b, c], axis=-1)


def rotation_zxy(angles) -> np.ndarray:
    """Inverse of :func:`euler_zxy`: ``Rz(a) Rx(b) Ry(c)`` of angles (..., 3) in radians."""
    angles = np.asarray(angles, dtype=np.float64)
    a, b, c = angles[..., 0], angles[..., 1], angles[..., 2]
    return (so3.exp(_axis_times(2, a)) @ so3.exp(_axis_times(0, b))) @ so3.exp(_axis_times(1, c))


def _axis_times(k: int, angle: np.ndarray) -> np.ndarray:
    out = np.zeros(np.shape(angle) + (3,))
    out[..., k] = angle
    return out


def bvh_names(names) -> list[str]:
    """BVH-safe, unique joint names: characters other than letters, digits and _ become _."""
    out: list[str] = []
    for name in names:
        safe = re.sub(r"[^0-9A-Za-z_]", "_", name) or "link"
        candidate, k = safe, 2
        while candidate in out:
            candidate, k = f"{safe}_{k}", k + 1
        out.append(candidate)
    return out


def bvh_motion(result: Result, *, fill_gaps: bool = True):
    """The BVH hierarchy and channel values of ``result`` (see the module docstring).

    returns: offsets (L, 3) BVH coordinates (row 0 zero), end_sites (L, 3) offset of the end site of
    each leaf link (NaN for links with children), bvh_frames (N,) the result frame of each BVH
    frame, channels (N, 6 + 3 (L - 1)) root position, then ZXY Euler angles in degrees of the root
    and of every joint in link order.

    With ``fill_gaps`` BVH frame k is result frame ``frames[0] + k`` and an unsolved frame repeats
    the last solved one (so that a BVH played at the video's frame rate stays in step with the
    video); otherwise there is one BVH frame per solved frame.
    """
    tree = result.tree
    n = len(tree)
    c = BVH_FROM_CAMERA
    links = np.asarray(result.point_links, dtype=np.int64)
    points = np.asarray(result.points, dtype=np.float64)
    base_points = points[links == 0]
    origins = link_origins(result, base_origin=base_points.mean(axis=0) if len(base_points) else None)
    determined = determined_joints(result)

    offsets = np.zeros((n, 3))
    for i in tree.joints:
        offsets[i] = c @ (origins[i] - origins[tree.parents[i]])
    end_sites = np.full((n, 3), np.nan)
    for i in range(n):
        if not tree.children(i):
            mine = points[links == i]
            if len(mine):
                far = mine[np.argmax(np.linalg.norm(mine - origins[i], axis=1))]
                end_sites[i] = c @ (far - origins[i])
            else:
                end_sites[i] = 0.0

    frames = np.asarray(result.frames, dtype=np.int64)
    rows = np.arange(len(frames))
    if fill_gaps:
        bvh_frames = np.arange(frames[0], frames[-1] + 1)
        rows = np.searchsorted(frames, bvh_frames, side="right") - 1
    else:
        bvh_frames = frames.copy()
    rot = np.asarray(result.base_rotation, dtype=np.float64)[rows]
    trans = np.asarray(result.base_translation, dtype=np.float64)[rows]
    angles = np.nan_to_num(np.asarray(result.angles, dtype=np.float64)[rows], nan=0.0)

    euler = np.zeros((len(rows), n, 3))
    euler[:, 0] = euler_zxy(c @ rot @ c.T)
    for i in tree.joints:
        if determined[i]:
            axis = c @ result.joint_axis[i] / np.linalg.norm(result.joint_axis[i])
            euler[:, i] = euler_zxy(so3.exp(axis * angles[:, i, None]))
    euler = np.degrees(np.unwrap(euler, axis=0))
    position = (np.einsum("ij,fjk,k->fi", c, rot, origins[0]) + trans @ c.T)
    channels = np.concatenate([position, euler.reshape(len(rows), -1)], axis=1)
    return offsets, end_sites, bvh_frames, channels


def write_bvh(path, result: Result, *, frame_time: float = 1.0 / 30.0, fill_gaps: bool = True) -> None:
    """Write the motion as BVH (Biovision hierarchy) for animation tools.

    Hierarchy from the kinematic tree: the root is the base with 6 channels (``Xposition
    Yposition Zposition Zrotation Xrotation Yrotation``), every other link a JOINT with 3 rotation
    channels (``Zrotation Xrotation Yrotation``) holding its rotation about its joint axis; leaves
    end in an End Site at their farthest point. Axes, offsets and the composition rule are in this
    module's docstring (y up: the OpenCV camera frame turned by 180 degrees about x). See
    :func:`bvh_motion` for ``fill_gaps``. ``frame_time`` in seconds, > 0.
    """
    source = str(path)
    check_result(result, source)
    if not (isinstance(frame_time, (int, float)) and math.isfinite(frame_time) and frame_time > 0):
        raise InputError(source, "frame_time", f"must be a positive number of seconds; got {frame_time!r}")
    offsets, end_sites, _, channels = bvh_motion(result, fill_gaps=fill_gaps)
    tree = result.tree
    names = bvh_names(tree.names)
    lines = ["HIERARCHY"]

    def emit(i: int, depth: int) -> None:
        pad = "  " * depth
        if i == 0:
            lines.append(f"ROOT {names[0]}")
        else:
            lines.append(f"{pad}JOINT {names[i]}")
        lines.append(pad + "{")
        lines.append(f"{pad}  OFFSET {_vec(offsets[i])}")
        if i == 0:
            lines.append(f"{pad}  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation")
        else:
            lines.append(f"{pad}  CHANNELS 3 Zrotation Xrotation Yrotation")
        kids = tree.children(i)
        for k in kids:
            emit(k, depth + 1)
        if not kids:
            lines.append(f"{pad}  End Site")
            lines.append(f"{pad}  {{")
            lines.append(f"{pad}    OFFSET {_vec(end_sites[i])}")
            lines.append(f"{pad}  }}")
        lines.append(pad + "}")

    emit(0, 0)
    lines.append("MOTION")
    lines.append(f"Frames: {len(channels)}")
    lines.append(f"Frame Time: {float(frame_time):.9f}")
    order = _channel_order(tree)
    with atomic_open(path) as f:
        f.write("\n".join(lines) + "\n")
        for row in channels:
            values = [f"{x:.9f}" for x in row[:3]] + [f"{x:.6f}" for x in row[3:][order]]
            f.write(" ".join(values) + "\n")


def _channel_order(tree) -> np.ndarray:
    """Column order of the rotation channels as the hierarchy lists them (depth first)."""
    visit: list[int] = []

    def walk(i: int) -> None:
        visit.append(i)
        for k in tree.children(i):
            walk(k)

    walk(0)
    return np.concatenate([np.arange(3 * i, 3 * i + 3) for i in visit])


def _vec(v) -> str:
    return " ".join(f"{x:.9f}" for x in v)
