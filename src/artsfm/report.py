"""What a result says about itself: reprojection residuals, figures and the joint table.

Library code: nothing here prints or exits. Figures are drawn on ``matplotlib.figure.Figure``
objects (Agg canvas, no pyplot, no global state) so that reports can be made from threads and
headless workers.

Comparisons with a truth file follow the formats spec: both results are in the camera coordinates
of the reference frame, so the only freedom left is the global scale (one camera cannot see it)
and the sign of each joint axis ((n, theta) ~ (-n, -theta)). Nothing else is aligned.
"""

from __future__ import annotations

import io
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import matplotlib
import numpy as np
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.ticker import MaxNLocator
from rich.table import Table

from .camera import Camera
from .io.atomic import write_bytes_atomic
from .evaluate import Evaluation, evaluate
from .geometry import se3
from .observations import Observations
from .result import Result, rereference

_DPI = 150
# Viewed from above and behind the camera, looking forward along +z, slightly from the left.
_VIEW_ELEVATION_DEG = 22.0
_VIEW_AZIMUTH_DEG = -62.0
# Joint axes are drawn this fraction of the scene's extent long on either side of the joint point.
_AXIS_HALF_LENGTH = 0.3


# --------------------------------------------------------------------------- residuals


@dataclass(frozen=True)
class Residuals:
    """Reprojection residuals of the observations a result explains, one row per observation.

    frame: (n,) int64 frame index
    track: (n,) int64 index into ``observations.track_ids``
    link: (n,) int64 index into ``link_names`` of the link the track's point lies on
    predicted: (n, 2) projected pixel position; NaN where the point is at or behind the camera
    residual: (n, 2) observed minus predicted pixel position (px); NaN where predicted is
    link_names: (L,) link names of the result's tree
    frames: (F,) the result's solved frames; ``rmse_per_frame`` is indexed like it

    RMSE here is the root mean squared pixel *distance*, sqrt(mean(du^2 + dv^2)), over the rows
    with a finite residual; NaN where there are none.
    """

    frame: np.ndarray
    track: np.ndarray
    link: np.ndarray
    predicted: np.ndarray
    residual: np.ndarray
    link_names: tuple[str, ...]
    frames: np.ndarray

    def __len__(self) -> int:
        return len(self.frame)

    @property
    def norm(self) -> np.ndarray:
        """Pixel distance of each residual, (n,)."""
        return np.linalg.norm(self.residual, axis=1)

    @property
    def valid(self) -> np.ndarray:
        """(n,) bool: rows whose point projects (is in front of the camera)."""
        return np.all(np.isfinite(self.residual), axis=1)

    @property
    def rmse(self) -> float:
        return float(_grouped_rmse(self._squared(), np.zeros(len(self), np.int64), 1)[0])

    def rmse_per_link(self) -> np.ndarray:
        """(L,) RMSE of each link's observations, NaN for a link without any."""
        return _grouped_rmse(self._squared(), self.link, len(self.link_names))

    def rmse_per_frame(self) -> np.ndarray:
        """(F,) RMSE of each solved frame's observations, NaN for a frame without any."""
        return _grouped_rmse(self._squared(), self._frame_row(), len(self.frames))

    def rmse_per_frame_and_link(self) -> np.ndarray:
        """(F, L) RMSE of each link in each solved frame, NaN where there is no observation."""
        n_links = len(self.link_names)
        cells = self._frame_row() * n_links + self.link
        return _grouped_rmse(self._squared(), cells, len(self.frames) * n_links).reshape(-1, n_links)

    def summary(self) -> dict:
        """Plain-Python summary (JSON-ready): counts, overall, per-link and per-frame RMSE in px."""
        return {
            "observations": len(self),
            "behind_camera": int(np.count_nonzero(~self.valid)),
            "rmse_px": _float_or_none(self.rmse),
            "rmse_px_per_link": {
                name: _float_or_none(v) for name, v in zip(self.link_names, self.rmse_per_link())
            },
            "rmse_px_per_frame": {
                int(f): _float_or_none(v) for f, v in zip(self.frames, self.rmse_per_frame())
            },
        }

    def _squared(self) -> np.ndarray:
        return np.sum(self.residual**2, axis=1)

    def _frame_row(self) -> np.ndarray:
        return np.searchsorted(self.frames, self.frame)


def reprojection_residuals(result: Result, observations: Observations, camera: Camera) -> Residuals:
    """Residuals of every observation whose track has a 3D point and whose frame was solved.

    The prediction is ``camera.project(G_link(t) p)`` with ``G_link(t)`` from
    ``result.link_poses()`` and ``p`` the track's point in reference coordinates; the link is the
    one the result assigns to the point.
    """
    point_of_track = _point_index_of_tracks(result.point_tracks, observations.track_ids)
    point = point_of_track[observations.track]
    keep = (point >= 0) & np.isin(observations.frame, result.frames)
    frame = observations.frame[keep].astype(np.int64)
    point = point[keep]
    link = np.asarray(result.point_links, dtype=np.int64)[point]
    poses = result.link_poses()[np.searchsorted(result.frames, frame), link]
    predicted = camera.project(se3.apply(poses, np.asarray(result.points, np.float64)[point]))
    return Residuals(
        frame=frame,
        track=observations.track[keep].astype(np.int64),
        link=link,
        predicted=predicted,
        residual=np.asarray(observations.uv, np.float64)[keep] - predicted,
        link_names=tuple(result.tree.names),
        frames=np.asarray(result.frames, dtype=np.int64),
    )


def _point_index_of_tracks(point_tracks, track_ids) -> np.ndarray:
    """(T,) row of each observed track in the result's points, -1 if it has none."""
    row = {t: i for i, t in enumerate(point_tracks)}
    return np.array([row.get(t, -1) for t in track_ids], dtype=np.int64)


def _grouped_rmse(squared: np.ndarray, group: np.ndarray, n_groups: int) -> np.ndarray:
    """(n_groups,) sqrt of the mean of the finite ``squared`` values in each group, NaN if none."""
    ok = np.isfinite(squared)
    total = np.bincount(group[ok], weights=squared[ok], minlength=n_groups)
    count = np.bincount(group[ok], minlength=n_groups)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.sqrt(total / count)


def _float_or_none(x) -> float | None:
    return float(x) if np.isfinite(x) else None


# --------------------------------------------------------------------------- truth alignment


@dataclass(frozen=True)
class Comparison:
    """A truth made comparable with an estimate (the alignment of :func:`artsfm.evaluate.evaluate`).

    truth: the truth re-expressed in the estimate's reference frame
    scale: s with s * estimate ~ truth (least squares over common points); 1.0 if nothing to compare
    signs: (L,) per estimated link, -1 where its joint was flipped, (n, theta) -> (-n, -theta), to
        agree with the truth's axis, else +1
    truth_link: (L,) index of the same-named link in ``truth.tree``, -1 where there is none
    evaluation: the full :class:`artsfm.evaluate.Evaluation`
    """

    truth: Result
    scale: float
    signs: np.ndarray
    truth_link: np.ndarray
    evaluation: Evaluation


def compare(result: Result, truth: Result) -> Comparison:
    """Align ``truth`` with ``result``; raises ValueError if the truth lacks the result's reference."""
    if truth.reference_frame != result.reference_frame:
        if result.reference_frame not in truth.frames:
            raise ValueError(f"the truth has no frame {result.reference_frame}, the result's reference")
        truth = rereference(truth, result.reference_frame)
    evaluation = evaluate(result, truth)
    names = truth.tree.names
    flipped = {j.link for j in evaluation.joints if j.flipped}
    return Comparison(
        truth=truth,
        scale=evaluation.scale if np.isfinite(evaluation.scale) else 1.0,
        signs=np.array([-1.0 if n in flipped else 1.0 for n in result.tree.names]),
        truth_link=np.array([names.index(n) if n in names else -1 for n in result.tree.names],
                            dtype=np.int64),
        evaluation=evaluation,
    )


def _wrap_deg(a):
    """Angles in degrees wrapped to [-180, 180)."""
    return (np.asarray(a) + 180.0) % 360.0 - 180.0


# --------------------------------------------------------------------------- joint table


def joint_table(result: Result, truth: Result | None = None, frame: int | None = None) -> list[dict]:
    """One row per joint with the entries of the paper's Table 1, JSON-ready.

    frame: the frame whose angles are reported; default: the frame with the largest motion (the
        largest norm of the joint-angle vector), among the frames both results solved when a
        truth is given.

    Each row has ``joint`` (child link name), ``parent``, ``frame``, ``axis`` and ``point``
    (estimated, reference coordinates, as lists), ``angle_deg`` and ``reason`` (why the joint is
    undetermined, else None). Undetermined values, and angles of unsolved frames, are None.
    With a truth (aligned by :func:`compare`) it also has ``truth_axis``, ``truth_point``,
    ``truth_angle_deg``, ``scale`` (global scale applied to the estimate before comparing
    points), ``flipped`` (the estimate's (n, theta) was negated to agree with the truth),
    ``axis_error_deg`` (after the flip), ``point_error`` (distance between the scaled estimated
    and the true canonical joint points, truth units) and ``angle_error_deg`` (after the flip).
    """
    comparison = None if truth is None else compare(result, truth)
    if frame is None:
        frame = _largest_motion_frame(result, None if comparison is None else comparison.truth)
    rows = [_estimate_row(result, i, frame) for i in result.tree.joints]
    if comparison is not None:
        for row, i in zip(rows, result.tree.joints):
            row.update(_truth_entries(result, comparison, i, frame))
    return rows


def _largest_motion_frame(result: Result, truth: Result | None) -> int | None:
    candidates = result.frames if truth is None else np.intersect1d(result.frames, truth.frames)
    if len(candidates) == 0:
        return None
    angles = np.nan_to_num(result.angles[np.searchsorted(result.frames, candidates)], nan=0.0)
    return int(candidates[np.argmax(np.linalg.norm(angles, axis=1))])


def _estimate_row(result: Result, i: int, frame: int | None) -> dict:
    return {
        "joint": result.tree.names[i],
        "parent": result.tree.parent_name(i),
        "frame": frame,
        "axis": _vector_or_none(result.joint_axis[i]),
        "point": _vector_or_none(result.joint_point[i]),
        "angle_deg": _angle_deg(result, i, frame),
        "reason": result.joint_reason[i],
    }


def _truth_entries(result: Result, comparison: Comparison, i: int, frame: int | None) -> dict:
    """Truth values of estimated joint i and the errors of the estimate."""
    truth, ti, sign = comparison.truth, comparison.truth_link[i], comparison.signs[i]
    axis = truth.joint_axis[ti] if ti > 0 else np.full(3, np.nan)
    point = truth.joint_point[ti] if ti > 0 else np.full(3, np.nan)
    angle = _angle_deg(truth, ti, frame) if ti > 0 else None
    estimate_angle = _angle_deg(result, i, frame)
    errors = {j.link: j for j in comparison.evaluation.joints}
    name = result.tree.names[i]
    axis_error = errors[name].axis_error_deg if name in errors else np.nan
    angle_error = (None if angle is None or estimate_angle is None
                   else float(_wrap_deg(sign * estimate_angle - angle)))
    return {
        "truth_axis": _vector_or_none(axis),
        "truth_point": _vector_or_none(point),
        "truth_angle_deg": angle,
        "scale": comparison.scale,
        "flipped": bool(sign < 0),
        "axis_error_deg": _float_or_none(axis_error),
        "point_error": _float_or_none(np.linalg.norm(comparison.scale * result.joint_point[i] - point)),
        "angle_error_deg": angle_error,
    }


def _angle_deg(result: Result, i: int, frame: int | None) -> float | None:
    if frame is None or frame not in result.frames:
        return None
    return _float_or_none(np.degrees(result.angles[result.frame_index(frame), i]))


def _vector_or_none(v) -> list[float] | None:
    v = np.asarray(v, dtype=np.float64)
    return [float(x) for x in v] if np.all(np.isfinite(v)) else None


def render_joint_table(rows: list[dict]) -> Table:
    """The rows of :func:`joint_table` laid out like the paper's Table 1, for a terminal.

    One section per joint with its axis, point and angle; truth and error columns when the rows
    carry truth entries.
    """
    with_truth = any("truth_axis" in row for row in rows)
    table = Table(title="Joint structure (reference-frame camera coordinates)")
    table.add_column("joint", style="bold")
    table.add_column("quantity")
    table.add_column("estimated", justify="right")
    if with_truth:
        table.add_column("truth", justify="right")
        table.add_column("error", justify="right")
    for row in rows:
        for k, line in enumerate(_joint_lines(row, with_truth)):
            table.add_row(row["joint"] if k == 0 else "", *line)
        table.add_section()
    return table


def _joint_lines(row: dict, with_truth: bool) -> list[list[str]]:
    angle_label = "angle (deg)" if row["frame"] is None else f"angle @ frame {row['frame']} (deg)"
    lines = [
        ["axis", _format_vector(row["axis"], row["reason"]),
         _format_vector(row.get("truth_axis")),
         _format_number(row.get("axis_error_deg"), "°") + (" (−n, −θ)" if row.get("flipped") else "")],
        ["point", _format_vector(row["point"], row["reason"]),
         _format_vector(row.get("truth_point")), _format_number(row.get("point_error"))],
        [angle_label, _format_number(row["angle_deg"]),
         _format_number(row.get("truth_angle_deg")), _format_number(row.get("angle_error_deg"), "°")],
    ]
    return [line if with_truth else line[:2] for line in lines]


def _format_vector(v, reason: str | None = None) -> str:
    if v is None:
        return f"undetermined: {reason}" if reason else "–"
    return "(" + ", ".join(f"{x:.4f}" for x in v) + ")"


def _format_number(x, unit: str = "") -> str:
    return "–" if x is None else f"{x:.4f}{unit}"


# --------------------------------------------------------------------------- figures


def write_figures(result: Result, observations: Observations, camera: Camera, out_dir,
                  truth: Result | None = None, *,
                  progress: Callable[[str, float | None], None] | None = None,
                  residuals: Residuals | None = None) -> list[Path]:
    """Write structure.png, angles.png and residuals.png into ``out_dir`` (created if needed).

    truth: a truth result (same schema) to draw beside / over the estimate.
    residuals: the result's reprojection residuals, if the caller has them already.
    progress: called as ``progress("figures", fraction done)`` after each figure.
    Returns the paths written, in that order.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if residuals is None:
        residuals = reprojection_residuals(result, observations, camera)
    # Drawn one at a time (not all built first), so that progress follows the work.
    figures = {
        "structure.png": lambda: structure_figure(result, truth),
        "angles.png": lambda: angles_figure(result, truth),
        "residuals.png": lambda: residuals_figure(residuals),
    }
    paths = []
    if progress is not None:
        progress("figures", 0.0)
    for k, (name, draw) in enumerate(figures.items()):
        path = out_dir / name
        png = io.BytesIO()
        draw().savefig(png, dpi=_DPI, format="png")
        write_bytes_atomic(path, png.getvalue())
        paths.append(path)
        if progress is not None:
            progress("figures", (k + 1) / len(figures))
    return paths


def _link_colours(n: int) -> list:
    """One colour per link index, the same in every figure (tab10, then tab20 for big trees)."""
    cmap = matplotlib.colormaps["tab10" if n <= 10 else "tab20"]
    return [cmap(i % cmap.N) for i in range(n)]


def _plot_coords(p) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Camera (x right, y down, z forward) to plot axes (x, z, -y), so that up is up on the page."""
    p = np.asarray(p, dtype=np.float64).reshape(-1, 3)
    return p[:, 0], p[:, 2], -p[:, 1]


def structure_figure(result: Result, truth: Result | None = None) -> Figure:
    """3D kinematic structure at the reference frame; the truth in a second panel when given.

    The estimate is scaled to the truth (:func:`compare`) and both panels share limits.
    """
    comparison = None if truth is None else compare(result, truth)
    scale = 1.0 if comparison is None else comparison.scale
    panels = [(result, scale, "Estimate" if truth is None else f"Estimate (scale × {scale:.3g})")]
    if comparison is not None:
        panels.append((comparison.truth, 1.0, "Truth"))
    centre, half = _cube([_structure_extent(r, s) for r, s, _ in panels])
    fig = Figure(figsize=(6.2 * len(panels), 6.4), layout="constrained")
    colours = _link_colours(max(len(r.tree) for r, _, _ in panels))
    for k, (res, s, title) in enumerate(panels):
        ax = fig.add_subplot(1, len(panels), k + 1, projection="3d")
        _draw_structure(ax, res, s, colours, _AXIS_HALF_LENGTH * half)
        _set_cube(ax, centre, half)
        ax.set_title(title)
    fig.legend(handles=_structure_legend(panels[0][0], colours), loc="outside lower center",
               ncols=min(len(panels[0][0].tree) + 3, 6), frameon=False)
    units = (f"scale: {result.scale_gauge or 'unspecified'}" if truth is None
             else "truth units; estimate scaled to the truth by least squares over common points")
    fig.suptitle(f"Kinematic structure at reference frame {result.reference_frame}\n"
                 f"camera coordinates (x right, y down, z forward); {units}", fontsize="medium")
    return fig


def _structure_extent(result: Result, scale: float) -> np.ndarray:
    """(k, 3) everything drawn for one result: its points and determined joint points."""
    pts = np.concatenate([np.asarray(result.points, np.float64).reshape(-1, 3),
                          result.joint_point.reshape(-1, 3)]) * scale
    return pts[np.all(np.isfinite(pts), axis=1)]


def _cube(extents: list[np.ndarray]) -> tuple[np.ndarray, float]:
    """Centre (3,) and half side of a cube holding every drawn point, camera coordinates."""
    pts = np.concatenate(extents)
    if len(pts) == 0:
        return np.array([0.0, 0.0, 1.0]), 1.0
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    half = 0.55 * float(np.max(hi - lo))
    return (lo + hi) / 2, half if half > 0 else 1.0


def _set_cube(ax, centre, half) -> None:
    x, z, y_up = _plot_coords(centre)
    ax.set_xlim(x[0] - half, x[0] + half)
    ax.set_ylim(z[0] - half, z[0] + half)
    ax.set_zlim(y_up[0] - half, y_up[0] + half)
    ax.set_box_aspect((1, 1, 1))
    for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
        # The default ticks collide in the foreshortened 3D axes.
        axis.set_major_locator(MaxNLocator(5))
    ax.set_xlabel("x (right)")
    ax.set_ylabel("z (forward, depth)")
    ax.set_zlabel("−y (up)")
    ax.view_init(elev=_VIEW_ELEVATION_DEG, azim=_VIEW_AZIMUTH_DEG)


def _draw_structure(ax, result: Result, scale: float, colours, axis_half_length: float) -> None:
    points = np.asarray(result.points, np.float64).reshape(-1, 3) * scale
    links = np.asarray(result.point_links, dtype=np.int64)
    joints = result.joint_point * scale
    for i in range(len(result.tree)):
        ax.scatter(*_plot_coords(points[links == i]), s=14, color=colours[i], depthshade=False)
    centroids = np.array([points[links == i].mean(axis=0) if np.any(links == i) else np.full(3, np.nan)
                          for i in range(len(result.tree))])
    for i in result.tree.joints:
        _draw_joint(ax, centroids[result.tree.parents[i]], centroids[i], joints[i],
                    result.joint_axis[i], colours[i], axis_half_length)


def _draw_joint(ax, parent_centroid, child_centroid, point, axis, colour, half_length) -> None:
    """Skeleton parent centroid -> joint point -> child centroid, and the axis through the point."""
    if not np.all(np.isfinite(point)):
        # An undetermined joint still connects its links; dotted says its place is unknown.
        _line(ax, [parent_centroid, child_centroid], color="0.5", linestyle=":", linewidth=1.5)
        return
    _line(ax, [parent_centroid, point, child_centroid], color="0.25", linewidth=1.5)
    _line(ax, [point - half_length * axis, point + half_length * axis], color=colour, linewidth=3)
    ax.scatter(*_plot_coords(point), s=60, marker="D", color="k", depthshade=False)


def _line(ax, pts, **style) -> None:
    pts = np.asarray(pts)
    if np.all(np.isfinite(pts)):
        ax.plot(*_plot_coords(pts), **style)


def _structure_legend(result: Result, colours) -> list:
    handles = [Line2D([], [], linestyle="", marker="o", color=colours[i], label=f"points: {name}")
               for i, name in enumerate(result.tree.names)]
    return handles + [
        Line2D([], [], color="0.4", linewidth=3, label="joint axis (link colour)"),
        Line2D([], [], linestyle="", marker="D", color="k", label="joint point"),
        Line2D([], [], color="0.25", linewidth=1.5, label="skeleton (centroids, joints)"),
    ]


def angles_figure(result: Result, truth: Result | None = None) -> Figure:
    """Joint angles over frames in degrees (the paper's Fig. 6); truth dashed, 1-sigma bands.

    With a truth, an estimate whose axis points against the truth's is drawn as -theta so that
    the curves compare like for like; its legend entry says so.
    """
    fig = Figure(figsize=(8.5, 4.8), layout="constrained")
    ax = fig.add_subplot()
    colours = _link_colours(len(result.tree))
    comparison = None if truth is None else compare(result, truth)
    for i in result.tree.joints:
        sign = 1.0 if comparison is None else comparison.signs[i]
        _plot_estimated_angles(ax, result, i, sign, colours[i])
        if comparison is not None and comparison.truth_link[i] > 0:
            t = comparison.truth
            ax.plot(t.frames, np.degrees(t.angles[:, comparison.truth_link[i]]), color=colours[i],
                    linestyle="--", linewidth=1.5, label=f"{result.tree.names[i]} truth")
    ax.axvline(result.reference_frame, color="0.6", linewidth=0.8, linestyle=":")
    ax.set_xlabel("frame")
    ax.set_ylabel("joint angle (deg)")
    ax.set_title(f"Joint angles relative to reference frame {result.reference_frame}")
    ax.grid(True, alpha=0.3)
    fig.legend(loc="outside right upper", fontsize="small")
    return fig


def _plot_estimated_angles(ax, result: Result, i: int, sign: float, colour) -> None:
    name = result.tree.names[i]
    degrees = np.degrees(sign * result.angles[:, i])
    label = f"{name} estimate" + (" (−θ: axis sign flipped)" if sign < 0 else "")
    ax.plot(result.frames, degrees, color=colour, marker="o", markersize=4, label=label)
    if result.angles_std is not None:
        band = np.degrees(result.angles_std[:, i])
        ax.fill_between(result.frames, degrees - band, degrees + band, color=colour, alpha=0.2,
                        linewidth=0, label=f"{name} ±1σ")


def residuals_figure(residuals: Residuals) -> Figure:
    """Reprojection residuals per link: (du, dv) scatter, |r| box plot, RMSE per frame."""
    fig = Figure(figsize=(15, 4.8), layout="constrained")
    scatter_ax, box_ax, frame_ax = fig.subplots(1, 3, width_ratios=(1, 1, 1.3))
    colours = _link_colours(len(residuals.link_names))
    _residual_scatter(scatter_ax, residuals, colours)
    _residual_boxes(box_ax, residuals, colours)
    _residual_frames(frame_ax, residuals, colours)
    # One legend for the three panels: they share the link colours.
    handles, labels = scatter_ax.get_legend_handles_labels()
    handles.append(Line2D([], [], color="k", linewidth=2))
    labels.append("all links (RMSE per frame)")
    fig.legend(handles, labels, loc="outside lower center", ncols=min(len(labels), 5),
               frameon=False, markerscale=2)
    overall = "–" if not np.isfinite(residuals.rmse) else f"{residuals.rmse:.3g} px"
    fig.suptitle(f"Reprojection residuals (observed − predicted): {len(residuals)} observations, "
                 f"RMSE {overall}", fontsize="medium")
    return fig


def _present_links(residuals: Residuals) -> list[int]:
    return [i for i in range(len(residuals.link_names)) if np.any(residuals.link == i)]


def _residual_scatter(ax, residuals: Residuals, colours) -> None:
    rmse = residuals.rmse_per_link()
    for i in _present_links(residuals):
        r = residuals.residual[residuals.link == i]
        ax.scatter(r[:, 0], r[:, 1], s=8, alpha=0.6, color=colours[i],
                   label=f"{residuals.link_names[i]} (RMSE {rmse[i]:.3g} px)")
    finite = residuals.residual[residuals.valid]
    lim = 1.08 * float(np.max(np.abs(finite))) if finite.size and np.max(np.abs(finite)) > 0 else 1.0
    ax.set_xlim(-lim, lim)
    ax.set_ylim(lim, -lim)  # v grows downwards in images
    ax.set_aspect("equal")
    ax.axhline(0, color="0.6", linewidth=0.8)
    ax.axvline(0, color="0.6", linewidth=0.8)
    ax.set_xlabel("du (px)")
    ax.set_ylabel("dv (px, down)")
    ax.set_title("Residual vectors (du, dv) per link")
    ax.grid(True, alpha=0.3)


def _residual_boxes(ax, residuals: Residuals, colours) -> None:
    links = _present_links(residuals)
    rmse = residuals.rmse_per_link()
    norm = residuals.norm
    data = [norm[(residuals.link == i) & residuals.valid] for i in links]
    if links:
        boxes = ax.boxplot(data, patch_artist=True, widths=0.6, medianprops={"color": "k"},
                           flierprops={"markersize": 3})
        ax.set_xticks(range(1, len(links) + 1),
                      [f"{residuals.link_names[i]}\nRMSE {rmse[i]:.3g}" for i in links])
        for patch, i in zip(boxes["boxes"], links):
            patch.set_facecolor(colours[i])
            patch.set_alpha(0.6)
    ax.set_ylabel("|residual| (px)")
    ax.set_title("|residual| per link (RMSE in px)")
    ax.grid(True, axis="y", alpha=0.3)


def _residual_frames(ax, residuals: Residuals, colours) -> None:
    grid = residuals.rmse_per_frame_and_link()
    for i in _present_links(residuals):
        ax.plot(residuals.frames, grid[:, i], color=colours[i], marker="o", markersize=3)
    ax.plot(residuals.frames, residuals.rmse_per_frame(), color="k", linewidth=2)
    ax.set_xlabel("frame")
    ax.set_ylabel("RMSE (px)")
    ax.set_ylim(bottom=0)
    ax.set_title("RMSE per frame")
    ax.grid(True, alpha=0.3)
