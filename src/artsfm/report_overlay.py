"""Overlays of a result on the video frames: observed vs reprojected points and the skeleton.

:func:`find_frame_images` maps frame indices to the image files of a folder,
:func:`check_frame_images` checks them against the camera and the observations before anything
is estimated, and :func:`write_overlays` draws every solved frame that has an image (OpenCV) and
writes one PNG per frame, an MP4 video and a small GIF preview for the HTML page.

**Which file is which frame.** The images are the files of one name pattern in one folder: the
same text around one number, e.g. ``frame_000123.png`` or ``000123.jpg``. That number (the last
run of digits in the name, leading zeros ignored) is the frame index of the observations, so
``frame_000000.png`` is frame 0. Files that are not images (by their suffix: .png, .jpg, .jpeg,
.bmp, .tif, .tiff, .webp) and hidden files are ignored; subfolders are not searched. Refused
(InputError naming the folder): a folder that is missing or holds no image, an image whose name
has no number, images of several name patterns (``frame_#.png`` and ``mask_#.png``), two images
of one frame (``frame_1.png`` and ``frame_001.png``). Solved frames without an image are skipped
and counted. ffmpeg numbers extracted frames from 1; ``ffmpeg -i video.mp4 -start_number 0
frame_%06d.png`` numbers them like the tracks.

What is drawn, in image pixels (OpenCV convention, through the camera's distortion): every
observation as a dot in its link's colour; the result's reprojection of its track's 3D point
(``camera.project(G_link(t) p)``, :func:`artsfm.report.reprojection_residuals`) as a cross; the
residual as a line between them; outliers (tracks the method left out, and residuals beyond the
99.9% quantile of Gaussian noise of the estimated scale) ringed; the skeleton (joint points
connected parent -> child, from the base's centroid to each leaf's centroid) and each joint's
axis as a short segment; a legend with the frame number and its RMSE.

Library code: nothing here prints or exits.
"""

from __future__ import annotations

import os
import re
import secrets
from collections import defaultdict
from collections.abc import Callable, Mapping
from contextlib import suppress
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .camera import Camera
from .errors import InputError
from .estimate.robust import CHI_2DOF_999, MIN_SCALE_PX, noise_scale
from .geometry import se3
from .io.atomic import write_bytes_atomic
from .observations import Observations
from .report import _link_colours, _point_index_of_tracks, reprojection_residuals
from .result import Result

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
# The video codec that the opencv-python-headless wheels can write (its bundled FFmpeg has no
# H.264 encoder); browsers do not play it, so the HTML page shows the GIF preview instead.
VIDEO_FOURCC = "mp4v"
# The GIF preview is for a web page: at most this many pixels on its long side and this many
# frames (evenly spread over the sequence), so that it stays a few megabytes.
GIF_MAX_SIDE = 480
GIF_MAX_FRAMES = 120
# Joint axes are drawn this fraction of the extent of the 3D points on either side of the joint.
_AXIS_HALF_LENGTH = 0.15
# Coordinates farther than this many image sizes outside the image are not drawn (cv2 works in
# int32 fixed point, and a point near the camera plane projects arbitrarily far away).
_FAR = 2.0
# Sub-pixel drawing: cv2 coordinates in 1/16 pixel.
_SHIFT = 4
_ONE = 1 << _SHIFT

_LAST_NUMBER = re.compile(r"(\d+)(?=\D*$)")
_WHITE, _BLACK, _GREY = (255, 255, 255), (0, 0, 0), (160, 160, 160)

Progress = Callable[[str, "float | None"], None]


# --------------------------------------------------------------------------- frame images


def find_frame_images(directory) -> dict[int, Path]:
    """Frame index -> image file of the frames in ``directory`` (rules in the module docstring).

    Raises InputError naming the folder for a missing folder, no images, an image name without a
    number, several name patterns or two images of one frame.
    """
    directory = Path(directory)
    if not directory.is_dir():
        what = "is not a folder" if directory.exists() else "does not exist"
        raise InputError(str(directory), None, f"{what}; needs the folder of the video frames")
    patterns: dict[str, list[tuple[int, Path]]] = defaultdict(list)
    unnumbered: list[str] = []
    for path in sorted(directory.iterdir()):
        if path.name.startswith(".") or path.suffix.lower() not in IMAGE_SUFFIXES or not path.is_file():
            continue
        match = _LAST_NUMBER.search(path.stem)
        if match is None:
            unnumbered.append(path.name)
            continue
        pattern = path.stem[:match.start()] + "#" + path.stem[match.end():] + path.suffix.lower()
        patterns[pattern].append((int(match.group(1)), path))
    _check_patterns(directory, patterns, unnumbered)
    (files,) = patterns.values()
    return _one_image_per_frame(directory, files)


def _check_patterns(directory: Path, patterns: dict, unnumbered: list[str]) -> None:
    example = "e.g. frame_000123.png"
    if not patterns and not unnumbered:
        raise InputError(str(directory), None, f"holds no images ({', '.join(IMAGE_SUFFIXES)}); needs the "
                                               f"video frames as image files named by frame number, {example}")
    if unnumbered:
        more = f" (and {len(unnumbered) - 1} more)" if len(unnumbered) > 1 else ""
        raise InputError(str(directory), None, f"image '{unnumbered[0]}'{more} has no frame number in its "
                                               f"name; needs every image named by its frame number, {example}")
    if len(patterns) > 1:
        listed = sorted(patterns.items(), key=lambda kv: -len(kv[1]))
        shown = ", ".join(f"{p}: {len(files)} file{'s' if len(files) != 1 else ''}" for p, files in listed[:3])
        shown += ", ..." if len(listed) > 3 else ""
        raise InputError(str(directory), None, f"holds images of {len(patterns)} name patterns ({shown}); "
                                               "needs the frames of one video alone, named like frame_000123.png "
                                               "(# is the frame number)")


def _one_image_per_frame(directory: Path, files: list[tuple[int, Path]]) -> dict[int, Path]:
    images: dict[int, Path] = {}
    for frame, path in files:
        if frame in images:
            raise InputError(str(directory), None, f"images '{images[frame].name}' and '{path.name}' are both "
                                                   f"frame {frame}; needs one image per frame")
        images[frame] = path
    return dict(sorted(images.items()))


def check_frame_images(images: Mapping[int, Path], camera: Camera, frames, source) -> None:
    """Raise InputError where ``images`` cannot be the video of these observations.

    frames: (F,) the observed frame indices; source: the image folder, for the messages.
    Checks that some frame has an image and that the first such image is readable and has the
    camera's size (reading every image here would double the cost of the overlays; the others
    are checked as they are drawn).
    """
    frames = np.asarray(frames, dtype=np.int64)
    common = [f for f in frames.tolist() if f in images]
    if not common:
        have = np.array(sorted(images), dtype=np.int64)
        raise InputError(str(source), None, f"none of its {len(have)} images (frames {_span(have)}) is a frame "
                                            f"of the observations (frames {_span(frames)}); needs the frames "
                                            "numbered as in the tracks")
    path = images[common[0]]
    problem = _image_problem(cv2.imread(str(path), cv2.IMREAD_COLOR), camera)
    if problem:
        raise InputError(str(path), None, problem)


def _span(frames: np.ndarray) -> str:
    return "none" if len(frames) == 0 else f"{frames.min()} to {frames.max()}"


def _image_problem(image: np.ndarray | None, camera: Camera) -> str | None:
    """Why an image read by cv2.imread cannot be overlaid for this camera, or None."""
    if image is None:
        return "cannot be read as an image"
    height, width = image.shape[:2]
    if (width, height) != (camera.width, camera.height):
        return (f"is {width}x{height} pixels; the camera is {camera.width}x{camera.height}; needs the "
                "frames at the size the camera was calibrated for")
    return None


# --------------------------------------------------------------------------- what to draw


@dataclass(frozen=True)
class FrameMarks:
    """Everything drawn on one frame, in pixels (OpenCV convention).

    frame: the frame index; rmse: RMSE (px) of its explained observations, NaN if none
    observed: (n, 2) observed pixels; predicted: (n, 2) reprojections, NaN where the track has no
        3D point or it is behind the camera; link: (n,) link index, -1 for an unknown link;
        outlier: (n,) bool
    nodes: (L, 2) skeleton node of each link (its joint point; the base's: its points' centroid);
        ends: (L, 2) centroid of each leaf link's points (NaN for other links); parents: (L,)
    axes: (L, 2, 2) ends of each joint's axis segment, NaN where undetermined
    """

    frame: int
    rmse: float
    observed: np.ndarray
    predicted: np.ndarray
    link: np.ndarray
    outlier: np.ndarray
    nodes: np.ndarray
    ends: np.ndarray
    parents: np.ndarray
    axes: np.ndarray


class _Marks:
    """The marks of every solved frame of a result, computed once (:meth:`frame`)."""

    def __init__(self, result: Result, observations: Observations, camera: Camera):
        self.result, self.camera = result, camera
        self.names = tuple(result.tree.names)
        residuals = reprojection_residuals(result, observations, camera)
        solved = np.isin(observations.frame, result.frames)
        self.obs_frame = observations.frame[solved].astype(np.int64)
        self.observed = np.asarray(observations.uv, np.float64)[solved]
        self.link = result.tree.link_indices(observations.track_links)[observations.track[solved]]
        # reprojection_residuals keeps the explained rows in observation order: place them back.
        point = _point_index_of_tracks(result.point_tracks, observations.track_ids)[observations.track]
        explained = np.flatnonzero((point >= 0) & solved)
        self.predicted = np.full_like(self.observed, np.nan)
        row = np.searchsorted(np.flatnonzero(solved), explained)
        self.predicted[row] = residuals.predicted
        self.link[row] = residuals.link
        self.threshold_px = CHI_2DOF_999 * max(_noise_px(result, residuals), MIN_SCALE_PX)
        outlier_tracks = set(result.diagnostics.get("outlier_tracks", []) or [])
        by_track = np.array([t in outlier_tracks for t in observations.track_ids], dtype=bool)
        self.outlier = by_track[observations.track[solved]]
        with np.errstate(invalid="ignore"):
            self.outlier |= np.linalg.norm(self.observed - self.predicted, axis=1) > self.threshold_px
        self.rmse = dict(zip(residuals.frames.tolist(), residuals.rmse_per_frame().tolist()))
        self.poses = result.link_poses()
        self._skeleton_points()

    def _skeleton_points(self) -> None:
        """Skeleton nodes, leaf ends and axis ends in reference coordinates, (L, 3) each."""
        result, n = self.result, len(self.names)
        points = np.asarray(result.points, np.float64).reshape(-1, 3)
        links = np.asarray(result.point_links, dtype=np.int64)
        centroid = np.array([points[links == i].mean(axis=0) if np.any(links == i) else np.full(3, np.nan)
                             for i in range(n)])
        joint = np.asarray(result.joint_point, np.float64)
        determined = np.all(np.isfinite(joint), axis=1)
        self.nodes3 = np.where(determined[:, None], joint, centroid)
        parents = np.asarray(result.tree.parents, dtype=np.int64)
        leaf = ~np.isin(np.arange(n), parents)
        self.ends3 = np.where((leaf & determined)[:, None], centroid, np.nan)
        extent = np.ptp(points, axis=0).max() if len(points) else 1.0
        half = _AXIS_HALF_LENGTH * extent * np.asarray(result.joint_axis, np.float64)
        self.axes3 = np.stack([joint - half, joint + half], axis=1)
        self.parents = parents

    def frame(self, f: int) -> FrameMarks:
        rows = self.obs_frame == f
        poses = self.poses[self.result.frame_index(f)]  # (L, 4, 4)
        project = lambda p: self.camera.project(se3.apply(poses, p))  # noqa: E731
        return FrameMarks(
            frame=int(f), rmse=float(self.rmse.get(int(f), np.nan)),
            observed=self.observed[rows], predicted=self.predicted[rows], link=self.link[rows],
            outlier=self.outlier[rows], nodes=project(self.nodes3), ends=project(self.ends3),
            parents=self.parents,
            axes=self.camera.project(se3.apply(poses[:, None], self.axes3)),
        )


def _noise_px(result: Result, residuals) -> float:
    """Per-coordinate noise (px): the method's estimate if it has one, else the residuals' MAD."""
    noise = result.diagnostics.get("noise_px")
    if isinstance(noise, (int, float)) and np.isfinite(noise):
        return float(noise)
    scale = noise_scale(residuals.residual[residuals.valid])
    return scale if np.isfinite(scale) else 0.0


def overlay_marks(result: Result, observations: Observations, camera: Camera) -> dict[int, FrameMarks]:
    """The marks of every solved frame, frame index -> FrameMarks."""
    marks = _Marks(result, observations, camera)
    return {int(f): marks.frame(int(f)) for f in result.frames}


# --------------------------------------------------------------------------- drawing


@dataclass(frozen=True)
class _Style:
    """Sizes in pixels for an image, so that the marks look alike at any resolution."""

    radius: int
    thickness: int
    font_scale: float

    @classmethod
    def for_image(cls, width: int, height: int) -> "_Style":
        side = min(width, height)
        return cls(radius=max(2, round(side / 240)), thickness=max(1, round(side / 720)),
                   font_scale=max(0.4, side / 1400))


def link_colours_bgr(n: int) -> list[tuple[int, int, int]]:
    """(n,) BGR colour of each link, the colours of the report's figures."""
    return [tuple(int(round(255 * c)) for c in rgba[2::-1]) for rgba in _link_colours(n)]


def draw_overlay(image: np.ndarray, marks: FrameMarks, link_names, threshold_px: float | None = None,
                 legend_avoids: np.ndarray | None = None) -> np.ndarray:
    """A copy of ``image`` (H, W, 3) uint8 BGR with the marks of one frame drawn on it.

    threshold_px: the outlier threshold, for the legend
    legend_avoids: (k, 2) pixels the legend should not cover: it goes into the image corner with
        the fewest of them (default: this frame's marks; for a video, all frames' points, so that
        the legend stays in one corner)
    Drawing order (later on top): skeleton, axes, residual lines, observed dots, outlier rings,
    reprojected crosses, legend.
    """
    out = np.ascontiguousarray(image, dtype=np.uint8).copy()
    height, width = out.shape[:2]
    style = _Style.for_image(width, height)
    colours = link_colours_bgr(len(link_names))
    colour = [colours[i] if i >= 0 else _GREY for i in marks.link.tolist()]
    _draw_skeleton(out, marks, colours, style)
    for k in range(len(marks.observed)):
        _line(out, marks.observed[k], marks.predicted[k], colour[k], style.thickness)
    for k in range(len(marks.observed)):
        _dot(out, marks.observed[k], style.radius, colour[k])
        if marks.outlier[k]:
            _ring(out, marks.observed[k], 2 * style.radius + 1, style.thickness)
    for k in range(len(marks.observed)):
        _cross(out, marks.predicted[k], 2 * style.radius, colour[k], style.thickness)
    if legend_avoids is None:
        legend_avoids = np.concatenate([marks.observed, marks.predicted, marks.nodes])
    _legend(out, marks, link_names, colours, style, threshold_px, legend_avoids)
    return out


def _within(p, shape) -> bool:
    height, width = shape[:2]
    u, v = float(p[0]), float(p[1])
    return (np.isfinite(u) and np.isfinite(v) and -_FAR * width <= u <= (1 + _FAR) * width
            and -_FAR * height <= v <= (1 + _FAR) * height)


def _pt(p) -> tuple[int, int]:
    """A pixel position in cv2's fixed point (1/16 px)."""
    return int(round(float(p[0]) * _ONE)), int(round(float(p[1]) * _ONE))


def _line(img, a, b, colour, thickness) -> None:
    if _within(a, img.shape) and _within(b, img.shape):
        cv2.line(img, _pt(a), _pt(b), colour, thickness, cv2.LINE_AA, _SHIFT)


def _dot(img, p, radius, colour) -> None:
    if _within(p, img.shape):
        cv2.circle(img, _pt(p), radius * _ONE, colour, -1, cv2.LINE_AA, _SHIFT)


def _ring(img, p, radius, thickness) -> None:
    """White ring in a black one: visible on any background."""
    if _within(p, img.shape):
        cv2.circle(img, _pt(p), radius * _ONE, _BLACK, thickness + 2, cv2.LINE_AA, _SHIFT)
        cv2.circle(img, _pt(p), radius * _ONE, _WHITE, thickness, cv2.LINE_AA, _SHIFT)


def _cross(img, p, half, colour, thickness) -> None:
    # Not anti-aliased: the centre pixel of the cross has exactly the link's colour.
    if _within(p, img.shape):
        u, v = float(p[0]), float(p[1])
        cv2.line(img, _pt((u - half, v)), _pt((u + half, v)), colour, thickness, cv2.LINE_8, _SHIFT)
        cv2.line(img, _pt((u, v - half)), _pt((u, v + half)), colour, thickness, cv2.LINE_8, _SHIFT)


def _outlined_line(img, a, b, colour, thickness) -> None:
    if _within(a, img.shape) and _within(b, img.shape):
        cv2.line(img, _pt(a), _pt(b), _BLACK, thickness + 2, cv2.LINE_AA, _SHIFT)
        cv2.line(img, _pt(a), _pt(b), colour, thickness, cv2.LINE_AA, _SHIFT)


def _diamond(img, p, half, colour) -> None:
    if _within(p, img.shape):
        u, v = float(p[0]), float(p[1])
        corners = np.array([_pt((u, v - half)), _pt((u + half, v)), _pt((u, v + half)), _pt((u - half, v))],
                           dtype=np.int32)
        cv2.fillConvexPoly(img, corners, colour, cv2.LINE_AA, _SHIFT)
        cv2.polylines(img, [corners], True, _BLACK, 1, cv2.LINE_AA, _SHIFT)


def _draw_skeleton(img, marks: FrameMarks, colours, style: _Style) -> None:
    bone = 2 * style.thickness
    for i, parent in enumerate(marks.parents.tolist()):
        if parent >= 0:
            _outlined_line(img, marks.nodes[parent], marks.nodes[i], _WHITE, bone)
        _outlined_line(img, marks.nodes[i], marks.ends[i], _WHITE, bone)
    for i, parent in enumerate(marks.parents.tolist()):
        if parent >= 0:
            _outlined_line(img, marks.axes[i, 0], marks.axes[i, 1], colours[i], bone)
            _diamond(img, marks.nodes[i], 2 * style.radius + 1, colours[i])


def _legend(img, marks: FrameMarks, link_names, colours, style: _Style, threshold_px, avoid) -> None:
    """Frame number, RMSE, link colours and the meaning of the marks, on a dark box in a corner."""
    rmse = "-" if not np.isfinite(marks.rmse) else f"{marks.rmse:.2f} px"
    rows: list[tuple[str, Callable | None]] = [(f"frame {marks.frame}  RMSE {rmse}", None)]
    r, t = style.radius, style.thickness
    rows += [(f"link {name}", (lambda c: lambda im, p: _dot(im, p, r, c))(colours[i]))
             for i, name in enumerate(link_names)]
    outlier = "outlier" + ("" if threshold_px is None else f" (> {threshold_px:.2f} px)")
    rows += [
        ("observed", lambda im, p: _dot(im, p, r, _GREY)),
        ("reprojected", lambda im, p: _cross(im, p, 2 * r, _GREY, t)),
        ("residual", lambda im, p: _line(im, (p[0] - 2 * r, p[1]), (p[0] + 2 * r, p[1]), _GREY, t)),
        (outlier, lambda im, p: (_dot(im, p, r, _GREY), _ring(im, p, 2 * r + 1, t))),
        ("joint, axis", lambda im, p: (_outlined_line(im, (p[0] - 3 * r, p[1] + r), (p[0] + 3 * r, p[1] - r),
                                                      _GREY, 2 * t), _diamond(im, p, 2 * r + 1, _GREY))),
    ]
    font, scale = cv2.FONT_HERSHEY_SIMPLEX, style.font_scale
    (_, text_h), base = cv2.getTextSize("Ag", font, scale, 1)
    line_h = int(max(text_h + base, 4 * r + 4) * 1.25)
    glyph_w = 8 * r
    width = max(cv2.getTextSize(text, font, scale, 1)[0][0] for text, _ in rows) + glyph_w + 3 * line_h // 2
    height = line_h * len(rows) + line_h // 2
    x0, y0 = _legend_corner(img.shape, width, height, max(4, line_h // 3), np.asarray(avoid, np.float64))
    box = img[y0:y0 + height, x0:x0 + width]
    # Darken the box instead of filling it, so that the frame still shows through.
    box[...] = (box.astype(np.float64) * 0.35).astype(np.uint8)
    for k, (text, glyph) in enumerate(rows):
        y = y0 + line_h * (k + 1)
        x_text = x0 + line_h // 2 + (glyph_w if glyph is not None else 0)
        if glyph is not None:
            glyph(img, (x0 + line_h // 2 + glyph_w / 2 - r, y - text_h / 2))
        cv2.putText(img, text, (x_text, y), font, scale, _WHITE, 1, cv2.LINE_AA)


def _legend_corner(shape, width: int, height: int, margin: int, points: np.ndarray) -> tuple[int, int]:
    """Top-left pixel of the legend box: the image corner covering the fewest marks (top left first)."""
    rows, cols = shape[:2]
    corners = [(margin, margin), (cols - width - margin, margin), (margin, rows - height - margin),
               (cols - width - margin, rows - height - margin)]
    corners = [(max(0, x), max(0, y)) for x, y in corners]
    finite = points[np.all(np.isfinite(points), axis=1)]
    covered = [np.count_nonzero((finite[:, 0] >= x - margin) & (finite[:, 0] <= x + width + margin)
                                & (finite[:, 1] >= y - margin) & (finite[:, 1] <= y + height + margin))
               for x, y in corners]
    return corners[int(np.argmin(covered))]


# --------------------------------------------------------------------------- writing


@dataclass(frozen=True)
class Overlays:
    """What :func:`write_overlays` wrote.

    directory: the folder of the overlays; pngs: frame index -> PNG written, in frame order
    video: the MP4 (all drawn frames), or None with the reason in ``video_error``
    gif: the GIF preview (at most GIF_MAX_SIDE px, GIF_MAX_FRAMES frames), or None if no frame
        was drawn; gif_frames: the frames it shows
    without_image: solved frames skipped because the folder has no image of them
    unreadable: (frame, reason) of images skipped because they could not be read or have another
        size than the camera's
    threshold_px: residual length beyond which an observation is ringed as an outlier
    fps: frames per second of the video and the GIF
    """

    directory: Path
    pngs: dict[int, Path]
    video: Path | None
    video_error: str | None
    gif: Path | None
    gif_frames: tuple[int, ...]
    without_image: tuple[int, ...]
    unreadable: tuple[tuple[int, str], ...]
    threshold_px: float
    fps: float

    @property
    def animations(self) -> list[Path]:
        return [p for p in (self.video, self.gif) if p is not None]


def write_overlays(result: Result, observations: Observations, camera: Camera, images: Mapping[int, Path],
                   out_dir, *, fps: float = 10.0, progress: Progress | None = None) -> Overlays:
    """Draw every solved frame that has an image; write PNGs, ``overlays.mp4`` and ``overlays.gif``.

    images: frame index -> image file (:func:`find_frame_images`); out_dir: created if needed;
        the PNGs are named ``frame_000123.png`` by frame index.
    progress: called with ("overlays", fraction of the frames drawn) and ("animation", ...) as
        the work goes on.
    Every file is written to a temporary name in ``out_dir`` and renamed into place. If the MP4
    codec cannot be opened on this machine the video is left out (``Overlays.video_error``) and
    the GIF is the animation.
    """
    if not (np.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be a positive number; got {fps!r}")
    report = progress or _silent
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    marks = _Marks(result, observations, camera)
    frames = [int(f) for f in result.frames]
    todo = [f for f in frames if f in images]
    gif_pick = set(_evenly_spread(todo, GIF_MAX_FRAMES))
    video = _Video(out_dir / "overlays.mp4", fps, (camera.width, camera.height))
    gif = _Gif(out_dir / "overlays.gif", fps * len(gif_pick) / max(len(todo), 1))
    pngs, unreadable = {}, []
    report("overlays", 0.0)
    try:
        for k, f in enumerate(todo):
            image = cv2.imread(str(images[f]), cv2.IMREAD_COLOR)
            problem = _image_problem(image, camera)
            if problem:
                unreadable.append((f, f"{images[f].name} {problem}"))
            else:
                drawn = draw_overlay(image, marks.frame(f), marks.names, marks.threshold_px, marks.observed)
                pngs[f] = _write_png(out_dir / f"frame_{f:06d}.png", drawn)
                video.add(drawn)
                if f in gif_pick:
                    gif.add(f, drawn)
            report("overlays", (k + 1) / len(todo))
        report("animation", None)
        video_path = video.close()
        gif_path = gif.close()
        report("animation", 1.0)
    finally:
        video.abandon()
    return Overlays(directory=out_dir, pngs=pngs, video=video_path, video_error=video.error, gif=gif_path,
                    gif_frames=tuple(gif.frames), without_image=tuple(f for f in frames if f not in images),
                    unreadable=tuple(unreadable), threshold_px=marks.threshold_px, fps=float(fps))


def _silent(stage: str, fraction: float | None) -> None:
    pass


def _evenly_spread(items: list, n: int) -> list:
    if len(items) <= n:
        return list(items)
    return [items[int(k)] for k in np.round(np.linspace(0, len(items) - 1, n)).astype(int)]


def _temporary(path: Path) -> Path:
    # Keep the suffix: cv2 chooses the encoder and the container by it.
    return path.with_name(f".{path.stem}.{secrets.token_hex(6)}.tmp{path.suffix}")


def _write_png(path: Path, image: np.ndarray) -> Path:
    ok, data = cv2.imencode(".png", image)
    if not ok:
        raise OSError(f"{path}: cv2 could not encode the image as PNG")
    write_bytes_atomic(path, data.tobytes())
    return path


class _Video:
    """An MP4 written through cv2.VideoWriter to a temporary file, opened at the first frame."""

    def __init__(self, path: Path, fps: float, size: tuple[int, int]):
        # MPEG-4 needs even sizes (FFmpeg crops odd ones): frames are padded by a black pixel.
        self.path, self.fps, self.size = path, fps, (size[0] + size[0] % 2, size[1] + size[1] % 2)
        self.tmp: Path | None = None
        self.writer = None
        self.error: str | None = None
        self.count = 0

    def add(self, image: np.ndarray) -> None:
        if self.error is not None:
            return
        if self.writer is None:
            self.tmp = _temporary(self.path)
            self.writer = cv2.VideoWriter(str(self.tmp), cv2.VideoWriter_fourcc(*VIDEO_FOURCC), self.fps, self.size)
            if not self.writer.isOpened():
                self.error = f"OpenCV cannot write {VIDEO_FOURCC!r} MP4 video on this machine"
                self.abandon()
                return
        pad_v, pad_h = self.size[1] - image.shape[0], self.size[0] - image.shape[1]
        if pad_v or pad_h:
            image = cv2.copyMakeBorder(image, 0, pad_v, 0, pad_h, cv2.BORDER_CONSTANT, value=_BLACK)
        self.writer.write(image)
        self.count += 1

    def close(self) -> Path | None:
        if self.writer is None or self.error is not None:
            if self.error is None:
                self.error = "no frame was drawn"
            return None
        self.writer.release()
        self.writer = None
        os.replace(self.tmp, self.path)
        self.tmp = None
        return self.path

    def abandon(self) -> None:
        """Release the writer and remove the temporary file (after an error; no-op after close)."""
        if self.writer is not None:
            self.writer.release()
            self.writer = None
        if self.tmp is not None:
            with suppress(FileNotFoundError):
                self.tmp.unlink()
            self.tmp = None


class _Gif:
    """A looping GIF preview of some frames, downscaled; Pillow (a dependency of matplotlib)."""

    def __init__(self, path: Path, fps: float):
        self.path, self.fps = path, fps
        self.images: list = []
        self.frames: list[int] = []

    def add(self, frame: int, image: np.ndarray) -> None:
        from PIL import Image

        height, width = image.shape[:2]
        scale = min(1.0, GIF_MAX_SIDE / max(width, height))
        if scale < 1.0:
            image = cv2.resize(image, (max(1, round(width * scale)), max(1, round(height * scale))),
                               interpolation=cv2.INTER_AREA)
        rgb = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
        # Quantize now: a palette image holds a third of the memory of the RGB frame. Fast octree:
        # 40 times faster than median cut on video frames and a third of its GIF size.
        self.images.append(Image.fromarray(rgb).quantize(colors=256, method=Image.Quantize.FASTOCTREE))
        self.frames.append(frame)

    def close(self) -> Path | None:
        if not self.images:
            return None
        tmp = _temporary(self.path)
        try:
            # GIF frame durations are in 1/100 s; at least 2 (browsers slow down faster ones).
            duration = max(20, int(round(1000.0 / self.fps / 10.0)) * 10)
            self.images[0].save(tmp, format="GIF", save_all=True, append_images=self.images[1:],
                                duration=duration, loop=0)
            os.replace(tmp, self.path)
        except BaseException:
            with suppress(FileNotFoundError):
                tmp.unlink()
            raise
        finally:
            self.images = []
        return self.path


def preview_jpeg(path, max_side: int, quality: int = 90) -> bytes:
    """The image at ``path`` downscaled to at most ``max_side`` pixels, as JPEG bytes (for pages)."""
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise OSError(f"{path}: cannot be read as an image")
    height, width = image.shape[:2]
    scale = min(1.0, max_side / max(width, height))
    if scale < 1.0:
        image = cv2.resize(image, (max(1, round(width * scale)), max(1, round(height * scale))),
                           interpolation=cv2.INTER_AREA)
    ok, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise OSError(f"{path}: cv2 could not encode the image as JPEG")
    return data.tobytes()


def render_marker_frames(frame, uv, camera: Camera, out_dir, *, radius: float = 4.0) -> dict[int, Path]:
    """Synthetic video frames: a dark dot at each pixel position on grey, one PNG per frame.

    For scenes without a video (the simulator, the demo), so that overlays can be shown.
    frame: (n,) frame index of each position; uv: (n, 2) pixel positions (OpenCV convention)
    Writes ``out_dir/frame_000123.png`` (camera size) for every frame in ``frame``; returns frame
    index -> path, as :func:`find_frame_images` would.
    """
    frame = np.asarray(frame, dtype=np.int64)
    uv = np.asarray(uv, dtype=np.float64)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {}
    for f in np.unique(frame).tolist():
        image = np.full((camera.height, camera.width, 3), 150, np.uint8)
        for p in uv[frame == f]:
            if _within(p, image.shape):
                cv2.circle(image, _pt(p), int(round(radius * _ONE)), (70, 70, 70), -1, cv2.LINE_AA, _SHIFT)
        paths[f] = _write_png(out_dir / f"frame_{f:06d}.png", image)
    return paths
