"""URDF export: the estimated kinematic tree as a robot description (ROS, yourdfpy, PyBullet, ...).

Frames. The URDF base link's frame is the camera frame of the reference frame K (OpenCV axes:
x right, y down, z forward), holding the base in its configuration at K — the coordinates of all
3D structure in a Result. Every other link's frame has the same orientation at K and its origin
``o_i`` at the link's joint point ``q_i`` (for a rigidly attached link with an undetermined joint:
the centroid of its points, or its parent's origin if it has none). Each joint's ``<origin>`` is
then ``xyz = o_i - o_parent``, ``rpy = 0``, and its ``<axis>`` is ``n_i`` (the joint frame is
parallel to the reference frame).

Why this reproduces the estimate. A revolute joint's motion is ``exp(xi_i theta) = T(q_i) R_i(theta)
T(-q_i)`` with ``R_i(theta)`` the rotation about ``n_i``. URDF composes, along the path a, b, ..., i
from the base, ``T(q_a) R_a T(q_b - q_a) R_b ... T(q_i - q_p) R_i``; inserting ``T(-q) T(q)`` between
the factors gives ``exp(xi_a theta_a) ... exp(xi_i theta_i) T(q_i)``. So with the angles of frame t,

    base_from_link_i(URDF) = G_base(t)^-1 G_i(t) T(o_i),

where ``G_base(t)^-1 G_i(t)`` is the pose of link i relative to the base in the formats spec
(Result.link_poses): a point ``p`` of link i in reference coordinates has link coordinates
``p - o_i``. Undetermined joints become fixed joints (angle 0, as Result.link_poses treats them).

Joint limits are the range of the estimated angles; effort and velocity, which URDF requires for a
revolute joint, are placeholders (artsfm does not estimate them). Lengths are in result units: the
header comment quotes the Result's scale gauge.
"""

from __future__ import annotations

import math
import re
from xml.sax.saxutils import quoteattr

import numpy as np

from ..errors import InputError
from ..result import Result
from .atomic import write_text_atomic
from .exports import check_result, determined_joints, link_colour, link_origins

# Characters that XML 1.0 cannot hold (in names, attributes or comments).
_XML_INVALID = re.compile("[\x00-\x08\x0b\x0c\x0e-\x1f\ufffe\uffff\ud800-\udfff]")

# Placeholders for the attributes that URDF requires of a revolute joint's <limit>.
PLACEHOLDER_EFFORT = 1000.0
PLACEHOLDER_VELOCITY = 100.0


def write_urdf(path, result: Result, *, name: str = "artsfm_object", visuals: bool = True) -> None:
    """Write ``result``'s kinematic tree as a URDF file; see :func:`urdf_text`."""
    write_text_atomic(path, urdf_text(result, name=name, visuals=visuals, source=str(path)))


def urdf_text(result: Result, *, name: str = "artsfm_object", visuals: bool = True,
              source: str = "URDF export") -> str:
    """The URDF document of ``result`` (see the module docstring for the frames).

    A link per rigid part (the Result's link names), a revolute joint per determined joint named
    ``<child link>_joint``, with its origin at the joint point, its axis and its observed angle
    range as limits. An undetermined joint becomes a fixed joint, with an XML comment saying why.
    With ``visuals`` every link with points gets a mesh-free capsule (a cylinder and two spheres)
    around its points, coloured like the PLY export. Raises InputError if the Result is not
    exportable.
    """
    check_result(result, source)
    if not isinstance(name, str) or not name.strip():
        raise InputError(source, "name", f"the robot name must be a non-empty string; got {name!r}")
    tree = result.tree
    for i, link_name in enumerate(tree.names):
        if _XML_INVALID.search(link_name):
            raise InputError(source, f"link {link_name!r}",
                             "the name holds a control character, which XML cannot hold")
    if _XML_INVALID.search(name):
        raise InputError(source, "name", "the robot name holds a control character, which XML cannot hold")
    determined = determined_joints(result)
    origins = link_origins(result)
    points = np.asarray(result.points, dtype=np.float64)
    links = np.asarray(result.point_links, dtype=np.int64)
    size = _object_size(points)
    joint_names = _joint_names(tree)

    out = ['<?xml version="1.0" encoding="utf-8"?>']
    out.append(_comment(
        "Written by artsfm (articulated structure from motion). Base frame: the camera frame of "
        f"reference frame {int(result.reference_frame)} (OpenCV axes: x right, y down, z forward), "
        "in the object's configuration at that frame; joint angles are 0 there. Link frames sit at "
        "their joint points, parallel to the base frame at the reference frame. "
        f"Lengths in result units; scale gauge: {result.scale_gauge}."
    ))
    out.append(f"<robot name={quoteattr(name)}>")
    for i, link_name in enumerate(tree.names):
        out.append(f"  <link name={quoteattr(link_name)}>")
        if visuals:
            out.extend(_capsule(points[links == i] - origins[i], i, link_name, size))
        out.append("  </link>")
    for i in tree.joints:
        parent, child = tree.names[tree.parents[i]], tree.names[i]
        xyz = origins[i] - origins[tree.parents[i]]
        if determined[i]:
            axis = np.asarray(result.joint_axis[i], dtype=np.float64)
            axis = axis / np.linalg.norm(axis)
            lower, upper = _angle_range(result.angles[:, i])
            out.append(f"  <joint name={quoteattr(joint_names[i])} type=\"revolute\">")
            out.append(f"    <parent link={quoteattr(parent)}/>")
            out.append(f"    <child link={quoteattr(child)}/>")
            out.append(f"    <origin xyz=\"{_vec(xyz)}\" rpy=\"0 0 0\"/>")
            out.append(f"    <axis xyz=\"{_vec(axis)}\"/>")
            out.append("    " + _comment(
                "limits: range of the estimated angles (radians); effort and velocity are "
                "placeholders that URDF requires, not estimates"))
            out.append(f"    <limit lower=\"{lower!r}\" upper=\"{upper!r}\" "
                       f"effort=\"{PLACEHOLDER_EFFORT!r}\" velocity=\"{PLACEHOLDER_VELOCITY!r}\"/>")
            out.append("  </joint>")
        else:
            reason = (result.joint_reason or [None] * len(tree))[i] or "no axis was estimated"
            where = ("the centroid of its points" if np.any(links == i)
                     else f"the origin of '{parent}' (it has no points)")
            out.append("  " + _comment(
                f"The revolute joint between '{parent}' and '{child}' is left out: it is not "
                f"determined ({reason}). '{child}' and the links below it are attached rigidly "
                f"(fixed joint, angle 0); its frame is at {where}."
            ))
            out.append(f"  <joint name={quoteattr(joint_names[i])} type=\"fixed\">")
            out.append(f"    <parent link={quoteattr(parent)}/>")
            out.append(f"    <child link={quoteattr(child)}/>")
            out.append(f"    <origin xyz=\"{_vec(xyz)}\" rpy=\"0 0 0\"/>")
            out.append("  </joint>")
    out.append("</robot>")
    return "\n".join(out) + "\n"


def _joint_names(tree) -> list[str]:
    """``<child>_joint`` for every link (row 0 unused), made unique."""
    names: list[str] = [""]
    for i in tree.joints:
        base = f"{tree.names[i]}_joint"
        candidate, k = base, 2
        while candidate in names:
            candidate, k = f"{base}_{k}", k + 1
        names.append(candidate)
    return names


def _angle_range(angles) -> tuple[float, float]:
    finite = np.asarray(angles, dtype=np.float64)
    finite = finite[np.isfinite(finite)]
    if len(finite) == 0:
        return 0.0, 0.0
    return float(finite.min()), float(finite.max())


def _object_size(points: np.ndarray) -> float:
    if len(points) < 2:
        return 1.0
    extent = float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))
    return extent if extent > 0 else 1.0


def _capsule(local: np.ndarray, i: int, link_name: str, size: float) -> list[str]:
    """<visual> elements of a capsule around ``local`` (link coordinates): cylinder + end spheres.

    The capsule's axis is the points' principal direction, its ends the extreme projections on it,
    its radius the largest distance of a point from the axis (at least 2 % of the length).
    """
    if len(local) == 0:
        return []
    r, g, b = (c / 255.0 for c in link_colour(i))
    material = (f"      <material name={quoteattr(f'artsfm_link_{i}')}>"
                f"<color rgba=\"{r!r} {g!r} {b!r} 1.0\"/></material>")
    centre = local.mean(axis=0)
    spread = local - centre
    if len(local) >= 2 and np.any(spread):
        direction = np.linalg.svd(spread, full_matrices=False)[2][0]
        s = spread @ direction
        length = float(s.max() - s.min())
        mid = centre + direction * 0.5 * float(s.max() + s.min())
        perp = spread - np.outer(s, direction)
        radius = max(float(np.linalg.norm(perp, axis=1).max()), 0.02 * length, 1e-3 * size)
    else:
        direction, length, mid, radius = np.array([0.0, 0.0, 1.0]), 0.0, centre, 0.02 * size
    out = [_comment_line(f"capsule around the points of '{link_name}'", 4)]
    ends = [mid] if length <= 0 else [mid - 0.5 * length * direction, mid + 0.5 * length * direction]
    if length > 0:
        pitch = math.acos(float(np.clip(direction[2], -1.0, 1.0)))
        yaw = math.atan2(float(direction[1]), float(direction[0]))
        out += ["    <visual>",
                f"      <origin xyz=\"{_vec(mid)}\" rpy=\"0.0 {pitch!r} {yaw!r}\"/>",
                f"      <geometry><cylinder radius=\"{radius!r}\" length=\"{length!r}\"/></geometry>",
                material, "    </visual>"]
    for end in ends:
        out += ["    <visual>",
                f"      <origin xyz=\"{_vec(end)}\" rpy=\"0 0 0\"/>",
                f"      <geometry><sphere radius=\"{radius!r}\"/></geometry>",
                material, "    </visual>"]
    return out


def _vec(v) -> str:
    return " ".join(repr(float(x)) for x in v)


def _comment_text(text: str) -> str:
    """Text that an XML comment may hold: no '--', not ending in '-', one line."""
    text = " ".join(_XML_INVALID.sub("?", str(text)).split())
    while "--" in text:
        text = text.replace("--", "- -")
    return text + " " if text.endswith("-") else text


def _comment(text: str) -> str:
    return f"<!-- {_comment_text(text)} -->"


def _comment_line(text: str, indent: int) -> str:
    return " " * indent + _comment(text)
