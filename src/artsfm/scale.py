"""Metric scale: one stated metric fact fixes the global scale that one camera cannot observe.

:func:`apply_metric_scale` multiplies every length of a Result (3D points, joint points, base
translations, point standard deviations) by the factor that makes one fact true, and says which
fact in ``scale_gauge``. Directions, rotations and angles do not change. The facts:

- ``track_distance=(track_a, track_b, metres)``: the distance between the 3D points of two tracks,
  in the reference frame's configuration (for tracks on different links it changes with the
  motion; the fact is about the reference frame).
- ``link_length=(link, metres)``: for a link with a determined joint and exactly one child link
  with a determined joint, the distance between its joint point and its child's joint point (the
  canonical joint points of the formats spec: the points on the axes closest to the centroid of
  each child's points); for a link without children, the extent of its points: the largest
  distance between two of them.
- ``reference_depth=metres``: the median depth (z) of the 3D points at the reference frame (the
  object's distance from the camera; the paper's z0 gauge).
"""

from __future__ import annotations

import copy
import dataclasses
import math

import numpy as np

from .errors import InputError
from .result import Result

SOURCE = "metric scale"


def apply_metric_scale(result: Result, *, track_distance=None, link_length=None, reference_depth=None,
                       source: str = SOURCE) -> Result:
    """A copy of ``result`` in metres, scaled so that the one given fact holds.

    Exactly one of ``track_distance`` (track_a, track_b, metres), ``link_length`` (link name,
    metres) or ``reference_depth`` (metres) must be given; see the module docstring for what each
    measures. The returned Result has ``scale_gauge`` saying which fact fixed the scale (e.g.
    "metric: distance between tracks 3 and 17 is 0.25 m") and ``diagnostics["metric_scale_factor"]``
    the factor applied to the lengths of ``result``. ``result`` itself is not changed.

    Raises InputError(source, <the fact's name>, what) if none or several facts are given, or the
    fact names a track or link that the result does not have, or cannot be measured in it.
    """
    given = {key: value for key, value in (("track_distance", track_distance), ("link_length", link_length),
                                           ("reference_depth", reference_depth)) if value is not None}
    if len(given) != 1:
        what = "none" if not given else " and ".join(given)
        raise InputError(source, None, f"needs exactly one metric fact (track_distance, link_length or "
                                       f"reference_depth); got {what}")
    if not isinstance(result, Result):
        raise InputError(source, None, f"needs an artsfm Result; got {type(result).__name__}")
    if not result.ok:
        raise InputError(source, None, f"the estimation failed ({result.message}); there is nothing to scale")
    (key, value), = given.items()
    if key == "track_distance":
        measured, metres, gauge = _track_distance(result, value, source)
    elif key == "link_length":
        measured, metres, gauge = _link_length(result, value, source)
    else:
        metres = _metres(value, source, key)
        measured = _median_depth(result, source)
        gauge = f"metric: the median depth of the points at the reference frame is {metres!r} m"
    if not (math.isfinite(measured) and measured > 0.0):
        raise InputError(source, key, f"measures {measured!r} in the result; cannot scale from it")
    return scaled(result, metres / measured, gauge)


def scaled(result: Result, factor: float, gauge: str) -> Result:
    """A copy of ``result`` with every length multiplied by ``factor`` and ``scale_gauge = gauge``."""
    diagnostics = copy.deepcopy(result.diagnostics)
    diagnostics["metric_scale_factor"] = float(factor) * float(diagnostics.get("metric_scale_factor", 1.0))
    return dataclasses.replace(
        result,
        scale_gauge=gauge,
        joint_axis=np.array(result.joint_axis, dtype=np.float64),
        joint_point=np.asarray(result.joint_point, dtype=np.float64) * factor,
        base_rotation=np.array(result.base_rotation, dtype=np.float64),
        base_translation=np.asarray(result.base_translation, dtype=np.float64) * factor,
        angles=np.array(result.angles, dtype=np.float64),
        frames=np.array(result.frames),
        points=np.asarray(result.points, dtype=np.float64) * factor,
        point_links=np.array(result.point_links),
        point_std=None if result.point_std is None else np.asarray(result.point_std, dtype=np.float64) * factor,
        axis_std_deg=None if result.axis_std_deg is None else np.array(result.axis_std_deg, dtype=np.float64),
        angles_std=None if result.angles_std is None else np.array(result.angles_std, dtype=np.float64),
        diagnostics=diagnostics,
    )


def _metres(value, source: str, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise InputError(source, key, f"the length must be a number of metres; got {value!r}")
    x = float(value)
    if not (math.isfinite(x) and x > 0.0):
        raise InputError(source, key, f"the length must be a positive number of metres; got {value!r}")
    return x


def _pair(value, n: int, source: str, key: str, form: str) -> tuple:
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__") or len(value) != n:
        raise InputError(source, key, f"needs {form}; got {value!r}")
    return tuple(value)


def _track_distance(result: Result, value, source: str):
    key = "track_distance"
    a, b, metres = _pair(value, 3, source, key, "(track_a, track_b, metres)")
    metres = _metres(metres, source, key)
    a, b = str(a).strip(), str(b).strip()
    if a == b:
        raise InputError(source, key, f"names track '{a}' twice; needs two different tracks")
    index = {t: i for i, t in enumerate(result.point_tracks)}
    for t in (a, b):
        if t not in index:
            raise InputError(source, key, f"track '{t}' has no reconstructed 3D point in the result "
                                          "(unknown, an outlier, or its depth was not observable)")
    points = np.asarray(result.points, dtype=np.float64)
    measured = float(np.linalg.norm(points[index[a]] - points[index[b]]))
    if measured == 0.0:
        raise InputError(source, key, f"tracks '{a}' and '{b}' have the same 3D point; cannot scale from them")
    return measured, metres, f"metric: distance between tracks {a} and {b} is {metres!r} m"


def _link_length(result: Result, value, source: str):
    key = "link_length"
    name, metres = _pair(value, 2, source, key, "(link name, metres)")
    metres = _metres(metres, source, key)
    tree = result.tree
    if name not in tree.names:
        raise InputError(source, key, f"link {name!r} is not a link of the result; its links are "
                                      f"{', '.join(tree.names)}")
    i = tree.index(name)
    axis_ok = np.isfinite(result.joint_axis).all(axis=1) & np.isfinite(result.joint_point).all(axis=1)
    children = tree.children(i)
    if not children:
        own = np.asarray(result.points, dtype=np.float64)[np.asarray(result.point_links) == i]
        if len(own) < 2:
            raise InputError(source, key, f"link '{name}' has no children and {len(own)} reconstructed "
                                          "point(s); its extent needs at least 2")
        measured = _diameter(own)
        return measured, metres, (f"metric: the points of link '{name}' span {metres!r} m "
                                  "(largest distance between two of its points)")
    if i == 0 or not axis_ok[i]:
        why = "is the base" if i == 0 else "has an undetermined joint"
        raise InputError(source, key, f"link '{name}' {why}, so it has no joint point to measure from; "
                                      "give the length of another link or a track distance")
    if len(children) != 1 or not axis_ok[children[0]]:
        detail = (f"has {len(children)} child links" if len(children) != 1
                  else f"its child '{tree.names[children[0]]}' has an undetermined joint")
        raise InputError(source, key, f"link '{name}' {detail}; its length needs exactly one child "
                                      "joint point. Give the length of another link or a track distance")
    child = children[0]
    measured = float(np.linalg.norm(np.asarray(result.joint_point[child]) - np.asarray(result.joint_point[i])))
    return measured, metres, (f"metric: link '{name}' is {metres!r} m long, from its joint point to the "
                              f"joint point of '{tree.names[child]}'")


def _diameter(points: np.ndarray) -> float:
    """Largest distance between two of the points (exact: the extremes lie on the convex hull)."""
    if len(points) > 500:
        from scipy.spatial import ConvexHull, QhullError

        try:  # QJ joggles degenerate (flat) sets; the vertices are still input points
            points = points[ConvexHull(points, qhull_options="QJ").vertices]
        except (QhullError, ValueError):
            pass
    best = 0.0
    for start in range(0, len(points), 512):
        block = points[start:start + 512]
        d2 = np.sum((block[:, None, :] - points[None, :, :]) ** 2, axis=-1)
        best = max(best, float(d2.max()))
    return math.sqrt(best)


def _median_depth(result: Result, source: str) -> float:
    points = np.asarray(result.points, dtype=np.float64)
    if len(points) == 0:
        raise InputError(source, "reference_depth", "the result has no 3D points to measure the depth of")
    return float(np.median(points[:, 2]))
