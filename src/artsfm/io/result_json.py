"""result.json: the estimated (or, for truth.json, simulated) structure and motion.

Schema ``artsfm.result/1`` of the formats spec. The writer produces exactly that schema; the reader
also accepts files from other tools: links in any order (as long as they form a tree), optional
keys left out (``*_std``, ``points``, ``diagnostics``, ``format``), and a missing or null angle,
which means unknown (NaN). The writer leaves out unknown angles.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from ..model import KinematicTree
from ..result import Result
from ._common import Value, describe, json_text, parse_json, read_text
from .atomic import write_text_atomic
from .model_json import link_name, link_parent, tree_from_links

FORMAT = "artsfm.result/1"
# Largest |R^T R - I| entry accepted as a rotation: far above float64 round-off of written
# matrices, far below any real error.
ROTATION_TOLERANCE = 1e-6


def write_result(path, result: Result) -> None:
    """Write ``result`` as result.json (schema artsfm.result/1).

    Angles and ``*_std`` entries are written only where finite (a left-out angle is unknown);
    ``status`` and ``message`` are not part of the file. Raises TypeError if ``diagnostics``
    holds a value that JSON cannot hold.
    """
    write_text_atomic(path, json_text(_document(result)))


def read_result(path) -> Result:
    """Read a result.json or truth.json file into a Result.

    The links keep the file's order if it is parents first, else they are put in that order and
    every per-link array follows.

    Raises InputError naming the file, the key path (e.g. ``frames[3].base.rotation``) and the
    problem.
    """
    source = str(path)
    doc = Value(parse_json(read_text(path), source), source)
    _check_format(doc)
    links = doc["links"].items()
    tree = tree_from_links(doc["links"], [(link_name(v), link_parent(v)) for v in links])
    file_index = {link_name(v): i for i, v in enumerate(links)}
    joints = [_joint(links[file_index[name]], is_base=(i == 0)) for i, name in enumerate(tree.names)]
    frames = _frames(doc["frames"], tree)
    reference = doc["reference_frame"].integer(minimum=0)
    if reference not in frames.numbers:
        raise doc["reference_frame"].error(
            f"frame {reference} is not among the frames; the reference frame must be solved"
        )
    tracks, point_links, xyz = _points(doc.get("points"), tree)
    diagnostics = doc.get("diagnostics")
    return Result(
        tree=tree,
        reference_frame=reference,
        scale_gauge=doc["scale_gauge"].string(),
        joint_axis=np.array([j.axis for j in joints]),
        joint_point=np.array([j.point for j in joints]),
        joint_reason=tuple(j.reason for j in joints),
        axis_std_deg=_unless_all_nan(np.array([j.axis_std_deg for j in joints])),
        point_std=_unless_all_nan(np.array([j.point_std for j in joints])),
        frames=frames.numbers,
        base_rotation=frames.rotation,
        base_translation=frames.translation,
        angles=frames.angles,
        angles_std=frames.angles_std,
        point_tracks=tracks,
        point_links=point_links,
        points=xyz,
        diagnostics={} if diagnostics is None else dict(diagnostics.mapping()),
    )


# --- writing ---------------------------------------------------------------------------------


def _document(result: Result) -> dict:
    tree = result.tree
    return {
        "format": FORMAT,
        "reference_frame": int(result.reference_frame),
        "scale_gauge": str(result.scale_gauge),
        "links": [_link_document(result, i) for i in range(len(tree))],
        "frames": [_frame_document(result, k) for k in range(len(result.frames))],
        "points": [
            {"track": str(track), "link": tree.names[int(link)], "xyz": _floats(p)}
            for track, link, p in zip(result.point_tracks, result.point_links, result.points)
        ],
        "diagnostics": _plain(result.diagnostics, "diagnostics"),
    }


def _link_document(result: Result, i: int) -> dict:
    tree = result.tree
    if i == 0:
        return {"name": tree.names[0], "parent": None}
    axis, point = result.joint_axis[i], result.joint_point[i]
    if np.all(np.isfinite(axis)) and np.all(np.isfinite(point)):
        joint = {"type": "revolute", "axis": _floats(axis), "point": _floats(point)}
        for key, std in (("axis_std_deg", result.axis_std_deg), ("point_std", result.point_std)):
            if std is not None and math.isfinite(std[i]):
                joint[key] = float(std[i])
    else:
        joint = {"type": "revolute", "axis": None, "point": None,
                 "reason": result.joint_reason[i] or "undetermined"}
    return {"name": tree.names[i], "parent": tree.parent_name(i), "joint": joint}


def _frame_document(result: Result, k: int) -> dict:
    doc = {
        "frame": int(result.frames[k]),
        "base": {"rotation": _floats(result.base_rotation[k]),
                 "translation": _floats(result.base_translation[k])},
        "angles": _finite_by_name(result.angles[k], result.tree),
    }
    if result.angles_std is not None and np.any(np.isfinite(result.angles_std[k, 1:])):
        doc["angles_std"] = _finite_by_name(result.angles_std[k], result.tree)
    return doc


def _finite_by_name(values: np.ndarray, tree: KinematicTree) -> dict:
    """The finite values (L,) of the joints by link name; the base (column 0) has none."""
    return {tree.names[i]: float(values[i]) for i in tree.joints if math.isfinite(values[i])}


def _floats(a) -> list:
    return np.asarray(a, dtype=np.float64).tolist()


def _float_or_none(x) -> float | None:
    return float(x) if math.isfinite(x) else None


def _plain(value, path: str):
    """``value`` with numpy types, tuples and non-finite floats turned into plain JSON values."""
    if isinstance(value, dict):
        return {str(k): _plain(v, f"{path}.{k}") for k, v in value.items()}
    if isinstance(value, (list, tuple, np.ndarray)):
        return [_plain(v, f"{path}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float):
        return _float_or_none(value)
    if value is None or isinstance(value, (bool, int, str)):
        return value
    raise TypeError(f"{path}: a {type(value).__name__} cannot be written to JSON")


# --- reading ---------------------------------------------------------------------------------


class _Joint(NamedTuple):
    """One link's joint as read: axis and point (3,), NaN for the base and undetermined joints."""

    axis: np.ndarray
    point: np.ndarray
    reason: str | None = None
    axis_std_deg: float = math.nan
    point_std: float = math.nan


_NO_JOINT = (np.full(3, np.nan), np.full(3, np.nan))


def _check_format(doc: Value) -> None:
    fmt = doc.get("format")
    if fmt is not None and fmt.data != FORMAT:
        raise fmt.error(f"is {describe(fmt.data)}; this version of artsfm reads '{FORMAT}'")


def _joint(link: Value, is_base: bool) -> _Joint:
    if is_base:
        if link.has("joint"):
            raise link["joint"].error("the base link has no joint; needs the key left out (or null)")
        return _Joint(*_NO_JOINT)
    joint = link["joint"]
    joint.mapping()
    kind = joint.get("type")
    if kind is not None and kind.string() != "revolute":
        raise kind.error(f"joint type '{kind.data}' is not supported; needs 'revolute'")
    axis, point = joint.get("axis"), joint.get("point")
    if axis is None and point is None:
        reason = joint.get("reason")
        return _Joint(*_NO_JOINT, reason="no reason given" if reason is None else reason.string())
    if axis is None or point is None:
        raise joint.error(
            "has one of axis and point but not the other; needs both, or both null (undetermined)"
        )
    return _Joint(_unit_axis(axis), point.vector(3), None,
                  _std(joint.get("axis_std_deg")), _std(joint.get("point_std")))


def _unit_axis(value: Value) -> np.ndarray:
    axis = value.vector(3)
    norm = float(np.linalg.norm(axis))
    if abs(norm - 1.0) > ROTATION_TOLERANCE:
        raise value.error(f"must be a unit vector; its length is {norm:.9g}")
    # An axis that is unit to round-off is kept bit for bit, so that a write/read round trip is exact.
    return axis if abs(norm - 1.0) < 1e-12 else axis / norm


def _std(value: Value | None) -> float:
    if value is None:
        return math.nan
    std = value.number()
    if std < 0:
        raise value.error(f"a standard deviation must be >= 0; got {std}")
    return std


class _Frames(NamedTuple):
    """The frames of a result, sorted by frame number.

    numbers (F,), rotation (F, 3, 3), translation (F, 3), angles (F, L) with column 0 zero,
    angles_std (F, L) or None when the file has none.
    """

    numbers: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    angles: np.ndarray
    angles_std: np.ndarray | None


def _frames(value: Value, tree: KinematicTree) -> _Frames:
    items = value.items()
    n, links = len(items), len(tree)
    numbers = np.array([f["frame"].integer(minimum=0) for f in items], dtype=np.int64)
    rotation = np.array([_rotation(f["base"]["rotation"]) for f in items]).reshape(n, 3, 3)
    translation = np.array([f["base"]["translation"].vector(3) for f in items]).reshape(n, 3)
    angles = np.array([_angles(f.get("angles"), tree) for f in items]).reshape(n, links)
    has_std = any(f.has("angles_std") for f in items)
    angles_std = (
        np.array([_angles(f.get("angles_std"), tree) for f in items]).reshape(n, links) if has_std else None
    )
    order = np.argsort(numbers, kind="stable")
    repeated = np.nonzero(numbers[order][1:] == numbers[order][:-1])[0]
    if len(repeated):
        first, second = order[repeated[0]], order[repeated[0] + 1]
        raise items[second]["frame"].error(f"frame {numbers[second]} is listed twice (also frames[{first}])")
    return _Frames(numbers[order], rotation[order], translation[order], angles[order],
                   None if angles_std is None else angles_std[order])


def _rotation(value: Value) -> np.ndarray:
    r = value.matrix(3, 3)
    error = float(np.abs(r.T @ r - np.eye(3)).max())
    if error > ROTATION_TOLERANCE:
        raise value.error(
            f"is not a rotation matrix: |R^T R - I| = {error:.3g}; needs <= {ROTATION_TOLERANCE:g}"
        )
    if np.linalg.det(r) < 0:
        raise value.error("is a reflection (determinant -1); needs a rotation (determinant +1)")
    return r


def _angles(value: Value | None, tree: KinematicTree) -> np.ndarray:
    """Joint angles by link name -> (L,), column 0 (the base) zero, NaN where missing or null."""
    out = np.full(len(tree), np.nan)
    out[0] = 0.0
    if value is None:
        return out
    for name in value.mapping():
        if name == tree.names[0]:
            raise value.child(name).error(f"'{name}' is the base link, which has no joint angle")
        if name not in tree.names:
            raise value.child(name).error(f"'{name}' is not a link; the links are {', '.join(tree.names)}")
        out[tree.index(name)] = value.child(name).number_or_nan()
    return out


def _points(value: Value | None, tree: KinematicTree) -> tuple[tuple[str, ...], np.ndarray, np.ndarray]:
    """Track ids (P,), link index (P,) int64 and reference coordinates (P, 3) of the points."""
    items = [] if value is None else value.items()
    tracks, links, xyz = [], [], []
    seen: dict[str, int] = {}
    for i, p in enumerate(items):
        track = p["track"].string()
        if track in seen:
            raise p["track"].error(f"track '{track}' is listed twice (also points[{seen[track]}])")
        seen[track] = i
        link = p["link"].string()
        if link not in tree.names:
            raise p["link"].error(f"'{link}' is not a link; the links are {', '.join(tree.names)}")
        tracks.append(track)
        links.append(tree.index(link))
        xyz.append(p["xyz"].vector(3))
    return tuple(tracks), np.array(links, dtype=np.int64), np.array(xyz, dtype=np.float64).reshape(-1, 3)


def _unless_all_nan(a: np.ndarray) -> np.ndarray | None:
    return None if np.all(np.isnan(a)) else a
