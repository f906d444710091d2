"""One self-contained HTML page for a result: summary, joint table, residual tables, figures.

``write_html_report`` writes the figures of :func:`artsfm.report.write_figures` into the report
folder and an ``index.html`` beside them that embeds them as base64 data URIs, so the page alone
can be mailed or archived. With the overlays of :func:`artsfm.report_overlay.write_overlays` it
also embeds a few overlay frames and the GIF preview, and links the MP4 and the PNGs (relative
links: they work while the folder stays together). No external CSS or JavaScript; every piece of
text from the result (link names, track ids, reasons, messages) is HTML-escaped.

Library code: nothing here prints or exits.
"""

from __future__ import annotations

import base64
import html
import math
import os
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING
from urllib.parse import quote

import numpy as np

from .camera import Camera
from .caveats import caveats
from .inspect import frame_ranges
from .io.atomic import write_text_atomic
from .observations import Observations
from .report import Residuals, joint_table, reprojection_residuals, write_figures
from .result import Result

if TYPE_CHECKING:
    from .report_overlay import Overlays

_CSS = """
body { font-family: system-ui, -apple-system, "Segoe UI", sans-serif; margin: 2em auto;
       max-width: 1200px; padding: 0 1em; color: #222; }
h1 { font-size: 1.6em; margin-bottom: 0.2em; }
h2 { font-size: 1.25em; margin-top: 2em; border-bottom: 1px solid #ccc; padding-bottom: 0.2em; }
table { border-collapse: collapse; margin: 0.5em 0 1em 0; font-size: 0.9em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: left; vertical-align: top; }
th { background: #f2f2f2; }
td.num { text-align: right; font-variant-numeric: tabular-nums; }
.failed { color: #b00020; font-weight: bold; }
.note { color: #555; font-size: 0.9em; }
figure { margin: 1em 0; }
figure img { max-width: 100%; height: auto; border: 1px solid #ddd; }
figcaption { color: #555; font-size: 0.9em; }
.overlay-frames { display: grid; grid-template-columns: repeat(2, 1fr); gap: 0.5em; }
"""

# Overlay frames shown on the page, evenly spread over the sequence, downscaled to this side.
_OVERLAY_FRAMES = 4
_OVERLAY_SIDE = 800
# A larger GIF preview is linked rather than embedded, so that the page stays mailable.
_GIF_EMBED_MAX_BYTES = 8_000_000

_FIGURE_CAPTIONS = {
    "structure.png": "Kinematic structure at the reference frame (truth beside it when given).",
    "angles.png": "Joint angles over frames; shaded bands are ±1σ where the method estimates "
                  "angle uncertainty; truth dashed when given.",
    "residuals.png": "Reprojection residuals per link: (du, dv) scatter, |r| per link, RMSE per frame.",
}


def escape(value) -> str:
    """``value`` as text safe inside HTML elements and quoted attributes."""
    return html.escape(str(value), quote=True)


def write_html_report(result: Result, observations: Observations, camera: Camera, out_dir,
                      truth: Result | None = None, *, overlays: Overlays | None = None,
                      progress: Callable[[str, float | None], None] | None = None) -> Path:
    """Write the figures and a self-contained ``out_dir/index.html``; returns the page's path.

    out_dir: created if needed; structure.png, angles.png and residuals.png are written there too
        (:func:`artsfm.report.write_figures`) and embedded in the page as data URIs.
    truth: a truth result (same schema); adds truth and error columns to the joint table.
    overlays: what :func:`artsfm.report_overlay.write_overlays` wrote (best into
        ``out_dir/overlays``), for a section with overlay frames and the animation.
    progress: called as ``progress(stage, fraction)`` for the stages "figures" and "page".
    The page is written atomically (:func:`artsfm.io.atomic.write_text_atomic`).
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    residuals = figures = None
    if result.ok:
        residuals = reprojection_residuals(result, observations, camera)
        figures = write_figures(result, observations, camera, out_dir, truth=truth, progress=progress,
                                residuals=residuals)
    if progress is not None:
        progress("page", None)
    page = render_html(result, residuals, figures or [], truth=truth, overlays=overlays, page_dir=out_dir)
    path = out_dir / "index.html"
    write_text_atomic(path, page)
    if progress is not None:
        progress("page", 1.0)
    return path


def render_html(result: Result, residuals: Residuals | None, figures: Sequence[Path] = (),
                truth: Result | None = None, overlays: Overlays | None = None, page_dir=None) -> str:
    """The page as a string; ``figures`` are PNG files to embed (read here).

    overlays: adds the overlay section (its frames and GIF are read here); page_dir: the folder of
        the page, from which the links to the overlay files are relative (default: the overlays'
        parent folder).
    """
    method = result.diagnostics.get("method", "unknown")
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en">',
        "<head>",
        '<meta charset="utf-8">',
        f"<title>artsfm report: {escape(method)}</title>",
        f"<style>{_CSS}</style>",
        "</head>",
        "<body>",
        f"<h1>artsfm report: method {escape(method)}</h1>",
        f'<p class="note">Reference frame {escape(result.reference_frame)}; structure in the '
        "camera coordinates of the reference frame (x right, y down, z forward).</p>",
    ]
    if not result.ok:
        parts.append(f'<p class="failed">Estimation failed: {escape(result.message)}</p>')
    parts += ["<h2>Summary</h2>", _summary_table(result, residuals)]
    doubts = caveats(result)
    if doubts:
        parts += ['<h2>Caveats</h2>', _list(doubts, "caveats")]
    if result.ok:
        parts += ["<h2>Joints</h2>", _joint_section(result, truth)]
    if residuals is not None:
        parts += ["<h2>Reprojection RMSE per link</h2>",
                  '<p class="note">Over every observation of a track with a 3D point in a solved '
                  "frame, outliers included (the summary's RMSE is the method's own).</p>",
                  _per_link_table(residuals),
                  "<h2>Reprojection RMSE per frame</h2>", _per_frame_table(residuals)]
    parts += ["<h2>Outliers</h2>", _outlier_section(result)]
    if figures:
        parts.append("<h2>Figures</h2>")
        parts += [_figure(Path(p)) for p in figures]
    if overlays is not None:
        parts += ["<h2>Overlays on the video frames</h2>", _overlay_section(overlays, residuals, page_dir)]
    parts += ["</body>", "</html>", ""]
    return "\n".join(parts)


# --------------------------------------------------------------------------- sections


def _summary_table(result: Result, residuals: Residuals | None) -> str:
    d = result.diagnostics
    failed = d.get("failed_frames", []) or []
    rows = [
        ("method", escape(d.get("method", "unknown"))),
        ("status", escape(result.status) if result.ok
         else f'<span class="failed">{escape(result.status)}</span>'),
        ("reference frame", escape(result.reference_frame)),
        ("frames solved", f"{len(result.frames)}" + (f" ({escape(frame_ranges(result.frames))})"
                                                     if len(result.frames) else "")),
        ("failed frames", _failed_frames(failed)),
        ("reprojection RMSE (px)", escape(_number(d.get("reprojection_rmse_px")))),
    ]
    if residuals is not None:
        rows += [("observations explained", escape(len(residuals))),
                 ("observations behind the camera", escape(int(np.count_nonzero(~residuals.valid))))]
    outlier_tracks = d.get("outlier_tracks", []) or []
    rows += [
        ("outlier observations", escape(d.get("outlier_observations", 0))),
        ("outlier tracks", escape(len(outlier_tracks))),
        ("scale gauge", escape(result.scale_gauge or "unspecified")),
    ]
    if d.get("structure_frame") is not None:
        rows.append(("structure frame", escape(d["structure_frame"])))
    if d.get("topology"):
        rows.append(("topology", escape(d["topology"])))
    rows.append(("runtime (s)", escape(_number(d.get("runtime_s"), 2))))
    body = "\n".join(f"<tr><th>{escape(k)}</th><td>{v}</td></tr>" for k, v in rows)
    return f'<table class="summary">\n{body}\n</table>'


def _failed_frames(failed: list) -> str:
    if not failed:
        return "none"
    items = "".join(f"<li>frame {escape(f.get('frame'))}: {escape(f.get('reason', ''))}</li>"
                    if isinstance(f, dict) else f"<li>{escape(f)}</li>" for f in failed)
    return f"{len(failed)}<ul>{items}</ul>"


def _joint_section(result: Result, truth: Result | None) -> str:
    rows = joint_table(result, truth)
    if not rows:
        return "<p>The tree has no joints.</p>"
    with_truth = truth is not None
    has_axis_std = result.axis_std_deg is not None and np.isfinite(result.axis_std_deg).any()
    has_point_std = result.point_std is not None and np.isfinite(result.point_std).any()
    frame = rows[0]["frame"]
    angle_head = "angle (deg)" if frame is None else f"angle @ frame {frame} (deg)"
    head = ["joint", "parent", "axis"] + (["axis std (deg)"] if has_axis_std else []) + ["point"]
    head += (["point std"] if has_point_std else []) + [angle_head]
    if with_truth:
        head += ["truth axis", "axis error (deg)", "truth point", "point error",
                 "truth angle (deg)", "angle error (deg)"]
    index = {name: i for i, name in enumerate(result.tree.names)}
    lines = []
    for row in rows:
        i = index[row["joint"]]
        cells = [escape(row["joint"]), escape(row["parent"] or "–"),
                 escape(_vector(row["axis"], row["reason"]))]
        if has_axis_std:
            cells.append(_num_cell(result.axis_std_deg[i]))
        cells.append(escape(_vector(row["point"], row["reason"])))
        if has_point_std:
            cells.append(_num_cell(result.point_std[i]))
        cells.append(_num_cell(row["angle_deg"]))
        if with_truth:
            flip = " (−n, −θ)" if row.get("flipped") else ""
            cells += [escape(_vector(row.get("truth_axis"))),
                      f'<td class="num">{escape(_number(row.get("axis_error_deg")) + flip)}</td>',
                      escape(_vector(row.get("truth_point"))), _num_cell(row.get("point_error")),
                      _num_cell(row.get("truth_angle_deg")), _num_cell(row.get("angle_error_deg"))]
        lines.append("<tr>" + "".join(c if c.startswith("<td") else f"<td>{c}</td>" for c in cells)
                     + "</tr>")
    note = ('<p class="note">Like Table 1 of the paper. ')
    if with_truth:
        scale = rows[0].get("scale")
        note += (f"Estimated points are scaled by {escape(_number(scale))} (least squares over "
                 "common points) before comparing with the truth; an axis marked (−n, −θ) was "
                 "negated to agree with the truth's. ")
    note += "</p>"
    return _table(head, lines, "joints") + "\n" + note


def _per_link_table(residuals: Residuals) -> str:
    n_links = len(residuals.link_names)
    counts = np.bincount(residuals.link[residuals.valid], minlength=n_links)
    rmse = residuals.rmse_per_link()
    lines = [f"<tr><td>{escape(name)}</td>{_num_cell(int(counts[i]), 0)}{_num_cell(rmse[i])}</tr>"
             for i, name in enumerate(residuals.link_names)]
    lines.append(f"<tr><th>all</th>{_num_cell(int(np.count_nonzero(residuals.valid)), 0)}"
                 f"{_num_cell(residuals.rmse)}</tr>")
    return _table(["link", "observations", "RMSE (px)"], lines, "rmse-per-link")


def _per_frame_table(residuals: Residuals) -> str:
    rows = residuals._frame_row()
    counts = np.bincount(rows[residuals.valid], minlength=len(residuals.frames))
    rmse = residuals.rmse_per_frame()
    lines = [f"<tr><td>{escape(int(f))}</td>{_num_cell(int(counts[k]), 0)}{_num_cell(rmse[k])}</tr>"
             for k, f in enumerate(residuals.frames)]
    return _table(["frame", "observations", "RMSE (px)"], lines, "rmse-per-frame")


def _outlier_section(result: Result) -> str:
    d = result.diagnostics
    tracks = list(d.get("outlier_tracks", []) or [])
    parts = [f"<p>{escape(d.get('outlier_observations', 0))} outlier observations, "
             f"{len(tracks)} outlier tracks.</p>"]
    if tracks:
        parts.append(_list(tracks, "outlier-tracks"))
    untriangulated = list(d.get("untriangulated_tracks", []) or [])
    if untriangulated:
        parts.append(f"<p>{len(untriangulated)} tracks could not be triangulated:</p>")
        parts.append(_list(untriangulated, "untriangulated-tracks"))
    return "\n".join(parts)


def _figure(path: Path) -> str:
    data = base64.b64encode(path.read_bytes()).decode("ascii")
    caption = _FIGURE_CAPTIONS.get(path.name, path.name)
    return (f'<figure><img src="data:image/png;base64,{data}" alt="{escape(path.name)}">'
            f"<figcaption>{escape(caption)}</figcaption></figure>")


def _overlay_section(overlays: Overlays, residuals: Residuals | None, page_dir) -> str:
    from .report_overlay import preview_jpeg

    folder = Path(overlays.directory)
    base = Path(page_dir) if page_dir is not None else folder.parent
    href = lambda p: escape(quote(Path(os.path.relpath(p, base)).as_posix()))  # noqa: E731
    parts = [f'<p class="note">{_overlay_summary(overlays)} Dots: the observed points in their link\'s '
             "colour; crosses: the result's reprojection of their 3D points, joined to them by the "
             f"residual; ringed: outliers (tracks the method left out, or a residual over "
             f"{escape(_number(overlays.threshold_px, 2))} px, the 99.9% quantile of Gaussian noise of "
             "the estimated scale); white: the skeleton through the joint points (diamonds); coloured "
             "segments: the joint axes.</p>"]
    if overlays.gif is not None:
        parts.append(_gif(Path(overlays.gif), overlays, href))
    files = []
    if overlays.video is not None:
        files.append(f'<a href="{href(overlays.video)}">{escape(Path(overlays.video).name)}</a> (every drawn '
                     f"frame at {overlays.fps:g} frames per second, MPEG-4 Part 2: "
                     "plays in VLC or mpv, not in web browsers)")
    elif overlays.video_error:
        files.append(f"no MP4 video: {escape(overlays.video_error)}")
    if overlays.pngs:
        files.append(f'<a href="{href(folder)}/">{escape(folder.name)}/</a>: one PNG per frame '
                     f"({escape(next(iter(overlays.pngs.values())).name)}, ...)")
    if files:
        # The items are HTML already (links); their text parts were escaped above.
        parts.append('<ul class="overlay-files">' + "".join(f"<li>{item}</li>" for item in files) + "</ul>")
    shown = _spread(list(overlays.pngs), _OVERLAY_FRAMES)
    if shown:
        rmse = {} if residuals is None else dict(zip(residuals.frames.tolist(), residuals.rmse_per_frame()))
        parts.append('<div class="overlay-frames">' + "".join(
            _overlay_frame(f, Path(overlays.pngs[f]), rmse.get(f), preview_jpeg) for f in shown) + "</div>")
    return "\n".join(parts)


def _overlay_summary(overlays: Overlays) -> str:
    text = f"{len(overlays.pngs)} solved frames drawn on their images."
    if overlays.without_image:
        text += (f" {len(overlays.without_image)} solved frames without an image skipped "
                 f"({escape(frame_ranges(overlays.without_image))}).")
    if overlays.unreadable:
        shown = "; ".join(f"frame {f}: {reason}" for f, reason in overlays.unreadable[:3])
        more = "; ..." if len(overlays.unreadable) > 3 else ""
        text += f" {len(overlays.unreadable)} images skipped: {escape(shown + more)}."
    return text


def _gif(path: Path, overlays: Overlays, href) -> str:
    n, total = len(overlays.gif_frames), len(overlays.pngs)
    caption = f"Animation: {'every drawn frame' if n == total else f'{n} of the {total} drawn frames'} ({path.name})."
    size = path.stat().st_size
    if size > _GIF_EMBED_MAX_BYTES:
        return f'<p><a href="{href(path)}">{escape(path.name)}</a>: {escape(caption)} ({size / 1e6:.0f} MB)</p>'
    data = base64.b64encode(path.read_bytes()).decode("ascii")
    return (f'<figure><img src="data:image/gif;base64,{data}" alt="{escape(path.name)}">'
            f"<figcaption>{escape(caption)}</figcaption></figure>")


def _overlay_frame(frame: int, path: Path, rmse, preview_jpeg) -> str:
    data = base64.b64encode(preview_jpeg(path, _OVERLAY_SIDE)).decode("ascii")
    caption = f"frame {frame}" + ("" if rmse is None or not math.isfinite(rmse) else f", RMSE {rmse:.2f} px")
    return (f'<figure><img src="data:image/jpeg;base64,{data}" alt="{escape(path.name)}">'
            f"<figcaption>{escape(caption)}</figcaption></figure>")


def _spread(items: list, n: int) -> list:
    """At most n of ``items``, evenly spread, first and last included."""
    if len(items) <= n:
        return items
    return [items[round(k * (len(items) - 1) / (n - 1))] for k in range(n)]


# --------------------------------------------------------------------------- helpers


def _table(head: Iterable[str], lines: Iterable[str], css_class: str) -> str:
    header = "".join(f"<th>{escape(h)}</th>" for h in head)
    body = "\n".join(lines)
    return (f'<table class="{escape(css_class)}">\n<thead><tr>{header}</tr></thead>\n'
            f"<tbody>\n{body}\n</tbody>\n</table>")


def _list(items: Iterable, css_class: str) -> str:
    return f'<ul class="{escape(css_class)}">' + "".join(f"<li>{escape(t)}</li>" for t in items) + "</ul>"


def _num_cell(x, digits: int = 4) -> str:
    return f'<td class="num">{escape(_number(x, digits))}</td>'


def _number(x, digits: int = 4) -> str:
    if x is None:
        return "–"
    try:
        x = float(x)
    except (TypeError, ValueError):
        return str(x)
    if not math.isfinite(x):
        return "–"
    if digits == 0:
        return f"{x:.0f}"
    if x != 0 and abs(x) < 10 ** -digits:
        return f"{x:.{digits - 1}e}"
    return f"{x:.{digits}f}"


def _vector(v, reason: str | None = None) -> str:
    if v is None:
        return f"undetermined: {reason}" if reason else "–"
    return "(" + ", ".join(f"{x:.4f}" for x in v) + ")"
