"""The artsfm command line: parses arguments, calls the library, maps errors to exit codes.

Exit status (formats spec): 0 result written; 2 bad input (one line on stderr naming the file,
line or key); 1 the estimation failed as a whole. No result file is written unless it succeeded.
"""

from __future__ import annotations

import functools
import math
import os
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import click
from rich.console import Console
from rich.markup import escape

from .errors import InputError

EXIT_FAILED = 1
EXIT_BAD_INPUT = 2

_out = Console()
_err = Console(stderr=True)


def _exits(command):
    """Map the library's exceptions to the exit codes of the spec, with one line on stderr."""

    @functools.wraps(command)
    def wrapper(*args, **kwargs):
        try:
            return command(*args, **kwargs)
        except InputError as exc:
            click.echo(f"artsfm: error: {exc}", err=True)
            sys.exit(EXIT_BAD_INPUT)

    return wrapper


class _UsageLine(click.ClickException):
    """A usage error (unknown option, bad or missing value) as the one stderr line of the spec."""

    exit_code = EXIT_BAD_INPUT

    def show(self, file=None):
        click.echo(f"artsfm: error: {self.format_message()}", err=True)


def _usage_line(error: click.UsageError) -> _UsageLine:
    text = " ".join(error.format_message().split())
    if error.ctx is not None:
        text += f" (see '{error.ctx.command_path} --help')"
    return _UsageLine(text)


class _Group(click.Group):
    """click.Group whose usage errors are one line on stderr, exit status 2 (not click's usage block)."""

    def make_context(self, *args, **kwargs):
        try:
            return super().make_context(*args, **kwargs)
        except click.exceptions.NoArgsIsHelpError:
            raise
        except click.UsageError as error:
            raise _usage_line(error) from None

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except click.exceptions.NoArgsIsHelpError:
            raise
        except click.UsageError as error:
            raise _usage_line(error) from None


def _options(*options):
    """One decorator applying several click options (in the order listed in --help)."""

    def apply(command):
        for option in reversed(options):
            command = option(command)
        return command

    return apply


# Input readers beyond observations.csv / camera.json (docs/formats.md).
_input_options = _options(
    click.option("--link-names", default=None, metavar="A,B,C",
                 help="tracks.npz with integer labels: the link name of label 0, 1, 2, ... (comma-separated)."),
    click.option("--colmap-camera-id", type=int, default=None, metavar="INT",
                 help="COLMAP cameras.txt with several cameras: the CAMERA_ID to use."),
)

# One metric fact fixes the global scale (artsfm.scale.apply_metric_scale).
_scale_options = _options(
    click.option("--scale-track-distance", nargs=3, type=(str, str, float), default=None,
                 metavar="A B METRES", help="Metric scale: tracks A and B are METRES apart (at the reference frame)."),
    click.option("--scale-link-length", nargs=2, type=(str, float), default=None, metavar="LINK METRES",
                 help="Metric scale: LINK is METRES long (joint point to its child's joint point; "
                      "for a leaf link the extent of its points)."),
    click.option("--scale-depth", type=float, default=None, metavar="METRES",
                 help="Metric scale: the median depth of the points at the reference frame is METRES."),
)

# Exports of the result (artsfm.io: write_urdf, write_angles_csv, write_ply, write_bvh).
_export_options = _options(
    click.option("--urdf", type=click.Path(path_type=Path), default=None, metavar="FILE",
                 help="Write the kinematic tree as URDF."),
    click.option("--angles-csv", type=click.Path(path_type=Path), default=None, metavar="FILE",
                 help="Write the joint angles as CSV (frame,joint,angle_deg,std_deg)."),
    click.option("--ply", type=click.Path(path_type=Path), default=None, metavar="FILE",
                 help="Write the 3D points as a PLY point cloud, coloured by link."),
    click.option("--bvh", type=click.Path(path_type=Path), default=None, metavar="FILE",
                 help="Write the motion as BVH (y up)."),
    click.option("--bvh-fps", type=float, default=30.0, show_default=True,
                 help="Frame rate of the BVH file (frames per second)."),
)


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="artsfm")
def main():
    """Articulated structure-from-motion from one calibrated camera.

    \b
    Examples:
      artsfm demo
      artsfm simulate scene/ --scenario paper --seed 3
      artsfm reconstruct scene/observations.csv --camera scene/camera.json \\
          --model scene/model.json --output result.json --report report/
      artsfm evaluate result.json scene/truth.json
      artsfm validate tracks.npz --camera cameras.txt --link-names base,upper,fore
      artsfm export result.json --urdf arm.urdf --scale-depth 0.8
      artsfm track-pose result.json new_frames.csv --camera camera.json -o poses.csv
    """
    one_blas_thread()


# A thread count the user asks for in the environment is kept.
BLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def one_blas_thread() -> None:
    """One BLAS thread for the command, unless the environment sets a count: OpenBLAS's threads
    spin more than they help on the estimators' small matrices (``artsfm demo`` on 2 cores:
    31.6 s of CPU and 22.0 s of wall time with its default threads, 19.5 and 20.1 with one;
    benchmarks/RESULTS.md). threadpoolctl reaches the BLAS libraries already loaded, so SciPy's
    own is loaded first."""
    if any(os.environ.get(name) for name in BLAS_THREAD_VARIABLES):
        return
    import importlib

    from threadpoolctl import threadpool_limits

    importlib.import_module("scipy.linalg")
    threadpool_limits(1, user_api="blas")


@main.command()
@click.argument("outdir", type=click.Path(file_okay=False, path_type=Path))
@click.option("--scenario", type=click.Choice(["paper", "chain", "tree"]), default="paper", show_default=True,
              help="paper: the protocol of Zhang & Liu Sec. 6.1; chain/tree: general scenes.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--frames", "n_frames", type=click.IntRange(min=2), default=None, help="Number of frames.")
@click.option("--links", "n_links", type=click.IntRange(min=2), default=3, show_default=True, help="chain/tree only.")
@click.option("--points", "points_per_link", type=click.IntRange(min=1), default=None, help="Tracks per link.")
@click.option("--noise-px", type=click.FloatRange(min=0), default=None,
              help="paper: uniform half-width for all frames; chain/tree: Gaussian sigma.")
@click.option("--outliers", type=click.FloatRange(0, 1), default=0.0, help="Fraction of outlier observations.")
@click.option("--mislabel", type=click.FloatRange(0, 1), default=0.0, help="Fraction of wrongly labelled tracks.")
@click.option("--missing", type=click.FloatRange(0, 1), default=0.0, help="Fraction of missing observations.")
@click.option("--static-base", is_flag=True, help="The base does not move.")
@_exits
def simulate(outdir, scenario, seed, n_frames, n_links, points_per_link, noise_px, outliers, mislabel, missing,
             static_base):
    """Write a simulated scene: observations.csv, camera.json, model.json, truth.json.

    \b
    Examples:
      artsfm simulate scene/                       # the paper's protocol, seed 0
      artsfm simulate scene/ --scenario tree --links 6 --noise-px 1 --outliers 0.1
    """
    from .simulate import SceneConfig, simulate_paper, simulate_scene, write_scene

    if scenario == "paper":
        kwargs = {}
        if n_frames is not None:
            kwargs["n_frames"] = n_frames
        if points_per_link is not None:
            kwargs["structure_points"] = kwargs["motion_points"] = points_per_link
        if noise_px is not None:
            kwargs["structure_noise_px"] = kwargs["motion_noise_px"] = noise_px
        scene = simulate_paper(seed, **kwargs)
    else:
        config = SceneConfig(
            n_links=n_links, topology=scenario, static_base=static_base, outlier_fraction=outliers,
            mislabel_fraction=mislabel, missing_fraction=missing,
            **{k: v for k, v in (("n_frames", n_frames), ("points_per_link", points_per_link),
                                 ("noise_px", noise_px)) if v is not None},
        )
        scene = simulate_scene(config, seed)
    paths = write_scene(scene, outdir)
    _err.print(f"wrote {', '.join(str(p) for p in paths.values())}")


# Input files are plain paths: the readers report a missing file or a directory in one line (exit 2);
# click's own check (dir_okay=False) would print a usage block instead.
@main.command()
@click.argument("observations", type=click.Path(path_type=Path))
@click.option("--camera", required=True, type=click.Path(path_type=Path),
              help="camera.json, an OpenCV calibration file (YAML/JSON) or a COLMAP cameras.txt.")
@click.option("--model", type=click.Path(path_type=Path), default=None,
              help="model.json; without it the topology is found from the motion.")
@click.option("--output", "-o", required=True, type=click.Path(path_type=Path), help="result.json to write.")
@click.option("--method", type=click.Choice(["ba", "paper", "opencv"]), default="ba", show_default=True,
              help="ba: bundle adjustment over all frames (robust, with uncertainty); paper: Zhang & Liu; "
                   "opencv: each link alone (baseline).")
@click.option("--reference-frame", type=int, default=None, help="Default: the smallest frame index.")
@click.option("--structure-frame", type=int, default=None, help="paper: second frame of the structure step (default: automatic).")
@click.option("--thorough", is_flag=True,
              help="ba: also fit every link through its joint from the base in every search (fewer wrong "
                   "solutions on hard sequences, several times slower).")
@click.option("--report", "report_dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Write figures (PNG) and a self-contained index.html to this folder.")
@click.option("--truth", type=click.Path(path_type=Path), default=None,
              help="A truth.json to show beside the estimate in the report.")
@click.option("--images", "images_dir", type=click.Path(path_type=Path), default=None, metavar="DIR",
              help="The video frames, named by frame number (frame_000123.png, 000123.jpg): draw observed vs "
                   "reprojected points and the skeleton on them into the --report folder (PNG, MP4, GIF).")
@click.option("--quiet", "-q", is_flag=True, help="Print nothing but errors (no progress bar).")
@_input_options
@_scale_options
@_export_options
@_exits
def reconstruct(observations, camera, model, output, method, reference_frame, structure_frame, thorough, report_dir,
                truth, images_dir, quiet, link_names, colmap_camera_id, scale_track_distance, scale_link_length,
                scale_depth, urdf, angles_csv, ply, bvh, bvh_fps):
    """Recover joints, motion and 3D points from point tracks.

    OBSERVATIONS is an observations.csv or a tracks.npz of a dense point tracker; --camera a
    camera.json, an OpenCV/ROS calibration file or a COLMAP cameras.txt. A --scale-... fact makes
    the result metric; the export flags also write URDF, angles CSV, PLY and BVH files. Nothing is
    written unless the reconstruction succeeded and every fact and export checked out.

    \b
    Examples:
      artsfm reconstruct obs.csv --camera camera.json --model model.json -o result.json
      artsfm reconstruct obs.csv --camera calib.yaml -o result.json --report figures/ --images frames/
      artsfm reconstruct tracks.npz --link-names base,upper,fore --camera sparse/cameras.txt \\
          --model model.json -o result.json --scale-link-length upper 0.30 --urdf arm.urdf --bvh arm.bvh
    """
    from . import io
    from .pipeline import reconstruct as run

    if output.is_dir():
        raise InputError(str(output), "--output", "is a directory; needs the name of the result file")
    if images_dir is not None and report_dir is None:
        raise InputError("--images", None, "draws the overlays into the --report folder; give --report DIR too")
    targets = _export_targets(output, urdf=urdf, angles_csv=angles_csv, ply=ply, bvh=bvh,
                              inputs=[(observations, "the observations"), (camera, "the camera file"),
                                      (model, "the model file"), (truth, "the truth file")])
    frame_time = _frame_time(bvh_fps)
    fact = _scale_fact(scale_track_distance, scale_link_length, scale_depth)
    with _progress(quiet) as progress:
        progress("reading inputs", None)
        obs, cam, tree = _read_inputs(observations, link_names, camera, colmap_camera_id, model)
        _check_fact_names(fact, obs.track_ids, tree.names if tree is not None else obs.link_names, observations)
        truth_result = io.read_result(truth) if truth is not None else None
        images = _frame_images(images_dir, cam, obs)
        progress("reading inputs", 1.0)
        result = run(obs, cam, tree, method=method, reference_frame=reference_frame,
                     structure_frame=structure_frame, source=str(observations), thorough=thorough, progress=progress)
    if not result.ok:
        click.echo(f"artsfm: estimation failed: {result.message}", err=True)
        sys.exit(EXIT_FAILED)
    result = _apply_scale(result, fact)
    _check_exports(result, targets)
    output.parent.mkdir(parents=True, exist_ok=True)
    io.write_result(output, result)
    _write_exports(result, targets, frame_time)
    if not quiet:
        _summary(result, output)
        _export_summary(result, fact, targets)
    if report_dir is not None:
        with _progress(quiet) as progress:
            page, overlays = _write_report(result, obs, cam, report_dir, truth_result, images, progress)
        if not quiet:
            if overlays is not None:
                _err.print(_overlay_line(overlays))
            _err.print(f"report: {escape(str(page))}")


@main.command()
@click.argument("result", type=click.Path(path_type=Path))
@click.argument("truth", type=click.Path(path_type=Path))
@_exits
def evaluate(result, truth):
    """Compare a result with the ground truth: joint axes, joint lines, angles, base motion.

    \b
    Example:
      artsfm evaluate result.json scene/truth.json
    """
    from . import io
    from .evaluate import evaluate as run, evaluation_table

    _print_evaluation(evaluation_table(run(io.read_result(result), io.read_result(truth))))


@main.command("export")
@click.argument("result_path", metavar="RESULT", type=click.Path(path_type=Path))
@_export_options
@_scale_options
@click.option("--output", "-o", type=click.Path(path_type=Path), default=None, metavar="FILE",
              help="Also write the (scaled) result as result.json.")
@click.option("--quiet", "-q", is_flag=True, help="Print nothing but errors.")
@_exits
def export(result_path, urdf, angles_csv, ply, bvh, bvh_fps, scale_track_distance, scale_link_length, scale_depth,
           output, quiet):
    """Export a result.json as URDF, angles CSV, PLY or BVH, optionally in metres.

    Every export and the --scale-... fact are checked before any file is written.

    \b
    Examples:
      artsfm export result.json --urdf arm.urdf --angles-csv angles.csv --ply points.ply --bvh arm.bvh
      artsfm export result.json --scale-track-distance 3 17 0.25 --urdf arm.urdf -o result_m.json
    """
    from . import io

    if output is not None and output.is_dir():
        raise InputError(str(output), "--output", "is a directory; needs the name of the result file")
    targets = _export_targets(output, urdf=urdf, angles_csv=angles_csv, ply=ply, bvh=bvh,
                              inputs=[(result_path, "the result read")])
    if not targets and output is None:
        raise InputError(str(result_path), None, "nothing to do; give --urdf, --angles-csv, --ply or --bvh "
                                                 "(or --output with a --scale-... fact)")
    frame_time = _frame_time(bvh_fps)
    fact = _scale_fact(scale_track_distance, scale_link_length, scale_depth)
    result = _apply_scale(io.read_result(result_path), fact)
    _check_exports(result, targets)
    if output is not None:
        output.parent.mkdir(parents=True, exist_ok=True)
        io.write_result(output, result)
    _write_exports(result, targets, frame_time)
    if not quiet:
        _export_summary(result, fact, targets + ([("--output", output)] if output is not None else []))


@main.command()
@click.argument("observations", type=click.Path(path_type=Path))
@click.option("--camera", required=True, type=click.Path(path_type=Path),
              help="camera.json, an OpenCV calibration file (YAML/JSON) or a COLMAP cameras.txt.")
@click.option("--model", type=click.Path(path_type=Path), default=None, help="model.json (optional).")
@click.option("--reference-frame", type=int, default=None, help="Default: the smallest frame index.")
@_input_options
@_exits
def validate(observations, camera, model, reference_frame, link_names, colmap_camera_id):
    """Check the inputs of a reconstruction and summarize the tracks, without reconstructing.

    Reads OBSERVATIONS (observations.csv or tracks.npz), the camera and the model as 'artsfm
    reconstruct' would, prints the frames, tracks per link, observations and visibility per frame
    and what would be too few for which method. Exit status 0 if a reconstruction can run, 2 with
    one line on stderr if not.

    \b
    Examples:
      artsfm validate scene/observations.csv --camera scene/camera.json --model scene/model.json
      artsfm validate tracks.npz --link-names base,upper,fore --camera sparse/cameras.txt
    """
    from .inspect import summarize
    from .pipeline import check_inputs

    obs, cam, tree = _read_inputs(observations, link_names, camera, colmap_camera_id, model)
    summary = summarize(obs, tree, camera=cam, reference_frame=reference_frame)
    _print_inputs(summary, observations)
    check_inputs(obs, tree, reference_frame, source=str(observations))
    for item in summary["too_few"]:
        if item["fatal"]:
            raise InputError(str(observations), None, f"{item['check']}: needs {item['need']}; {item['effect']}")


@main.command()
@click.option("--output", "outdir", type=click.Path(file_okay=False, path_type=Path), default=Path("artsfm-demo"),
              show_default=True, help="Folder for the scene, the result and the figures.")
@click.option("--seed", type=int, default=2005, show_default=True)
@click.option("--method", type=click.Choice(["ba", "paper", "opencv"]), default="ba", show_default=True,
              help="The method whose result, Table 1 and report are shown.")
@click.option("--compare/--no-compare", default=True, show_default=True,
              help="Also run the other two methods on the same data and print their errors.")
@_exits
def demo(outdir, seed, method, compare):
    """Simulate the paper's experiment, reconstruct it and show Table 1 and the figures.

    With --compare (the default) the other methods run on the same tracks too, and a table sets
    their errors against the truth beside each other.

    The report (figures/index.html) also shows overlays on synthetic frames (frames/: a dot at
    each true point position on grey), as 'artsfm reconstruct --images' draws them on a video.

    \b
    Example:
      artsfm demo --output demo/
    """
    from . import io
    from .evaluate import evaluate as run_evaluation, evaluation_table
    from .pipeline import reconstruct as run
    from .report import joint_table, render_joint_table
    from .report_overlay import render_marker_frames
    from .simulate import simulate_paper, write_scene

    scene = simulate_paper(seed)
    paths = write_scene(scene, outdir)
    _err.print(f"simulated the paper's Sec. 6.1 protocol (seed {seed}): {paths['observations.csv']}")
    start = time.perf_counter()
    with _progress(False) as progress:
        result = run(scene.observations, scene.camera, scene.tree, method=method, progress=progress)
    elapsed_s = time.perf_counter() - start
    if not result.ok:
        click.echo(f"artsfm: estimation failed: {result.message}", err=True)
        sys.exit(EXIT_FAILED)
    output = outdir / "result.json"
    io.write_result(output, result)
    frame = result.diagnostics.get("structure_frame")
    _out.print(render_joint_table(joint_table(result, scene.truth, frame=frame)))
    _print_evaluation(evaluation_table(run_evaluation(result, scene.truth)))
    _summary(result, output)
    if compare:
        _print_method_comparison(scene, method, result, elapsed_s)
    images = render_marker_frames(scene.observations.frame, scene.uv_clean, scene.camera, outdir / "frames")
    with _progress(False) as progress:
        page, overlays = _write_report(result, scene.observations, scene.camera, outdir / "figures", scene.truth,
                                       images, progress)
    _err.print(_overlay_line(overlays))
    _err.print(f"report: {escape(str(page))}")


@main.command("track-pose")
@click.argument("result_path", metavar="RESULT", type=click.Path(path_type=Path))
@click.argument("observations", type=click.Path(path_type=Path))
@click.option("--camera", required=True, type=click.Path(path_type=Path),
              help="camera.json, an OpenCV calibration file (YAML/JSON) or a COLMAP cameras.txt.")
@click.option("--output", "-o", required=True, type=click.Path(path_type=Path),
              help="poses.csv to write (one row per frame).")
@click.option("--frames", default=None, metavar="LIST",
              help="Frames to track, e.g. '0-99,120'; default every frame of OBSERVATIONS.")
@click.option("--cold", is_flag=True, help="Start every frame by PnP instead of from the previous frame.")
@click.option("--noise-px", type=float, default=None,
              help="Pixel noise per coordinate for frames with few tracks; default the result's noise_px.")
@click.option("--quiet", "-q", is_flag=True, help="Print nothing but errors.")
@_input_options
@_exits
def track_pose(result_path, observations, camera, output, frames, cold, noise_px, quiet, link_names,
               colmap_camera_id):
    """Base pose and joint angles of new frames against a solved model (articulated PnP).

    RESULT is a result.json (the joints and the 3D points of its tracks); OBSERVATIONS the tracks
    of the new frames (observations.csv or tracks.npz, the same track ids). Each frame starts from
    the previous one (--cold: by PnP). Writes poses.csv; a frame that cannot be solved is a row with
    status 'failed' and the reason. Exit status 1 if every frame failed.

    \b
    Examples:
      artsfm track-pose result.json new_frames.csv --camera camera.json -o poses.csv
      artsfm track-pose result.json tracks.npz --link-names base,upper,fore --camera cameras.txt \\
          -o poses.csv --frames 100-199
    """
    from . import io
    from .estimate.track_pose import TrackPoseOptions, track_pose_sequence
    from .io.poses_csv import write_poses_csv

    if output.is_dir():
        raise InputError(str(output), "--output", "is a directory; needs the name of the poses file")
    for path, what in ((result_path, "RESULT"), (observations, "OBSERVATIONS"), (camera, "--camera")):
        if output.resolve() == path.resolve():
            raise InputError(str(output), "--output", f"is also {what}; needs a file of its own")
    if noise_px is not None and not (math.isfinite(noise_px) and noise_px > 0):
        raise InputError("--noise-px", None, f"must be a positive number of pixels; got {noise_px!r}")
    result = io.read_result(result_path)
    obs = _read_observations(observations, link_names)
    cam = _read_camera(camera, colmap_camera_id)
    chosen = _frame_list(frames, obs.frames, observations)
    if result.point_tracks and not set(obs.track_ids) & set(result.point_tracks):
        raise InputError(str(observations), None, f"none of its tracks has a 3D point in {result_path}; "
                                                  "needs the track ids of the reconstruction")
    poses = track_pose_sequence(result, obs, cam, chosen, warm_start=not cold,
                                options=TrackPoseOptions(noise_px=noise_px), source=str(result_path))
    failed = [p for p in poses if not p.ok]
    if len(failed) == len(poses):
        click.echo(f"artsfm: estimation failed: every frame failed (frame {failed[0].frame}: {failed[0].message})",
                   err=True)
        sys.exit(EXIT_FAILED)
    output.parent.mkdir(parents=True, exist_ok=True)
    write_poses_csv(output, poses)
    if not quiet:
        ms = 1e3 * sorted(p.runtime_s for p in poses)[len(poses) // 2]
        _err.print(f"track-pose: {len(poses)} frames, {len(failed)} failed, {ms:.1f} ms per frame (median) "
                   f"-> {escape(str(output))}")


def _frame_list(text: str | None, available, observations: Path) -> list[int]:
    """The frames of --frames ('0-99,120'): a range takes its observed frames, a single frame must be
    observed; default every frame of OBSERVATIONS."""
    available = [int(f) for f in available]
    if text is None:
        return available
    observed = set(available)
    frames: list[int] = []
    for part in (p.strip() for p in text.split(",")):
        lo, dash, hi = part.partition("-")
        try:
            first, last = int(lo), int(hi) if dash else int(lo)
        except ValueError:
            raise InputError("--frames", None, f"{part!r} is not a frame or a range; needs e.g. '0-99,120'") from None
        if last < first:
            raise InputError("--frames", None, f"range {part!r} ends before it starts")
        inside = [f for f in range(first, last + 1) if f in observed] if dash else [first]
        if not dash and first not in observed:
            raise InputError("--frames", None, f"frame {first} has no observations in {observations}")
        if not inside:
            raise InputError("--frames", None, f"range {part!r} has no observed frame in {observations}")
        frames.extend(inside)
    return list(dict.fromkeys(frames))


# ---------------------------------------------------------------------------------------------
# Readers, metric scale and exports shared by reconstruct, export and validate


def _read_inputs(observations: Path, link_names, camera: Path, colmap_camera_id, model: Path | None):
    """Observations, camera and (optional) model, checked against each other."""
    from . import io

    obs = _read_observations(observations, link_names)
    cam = _read_camera(camera, colmap_camera_id)
    tree = None
    if model is not None:
        tree = io.read_model(model)
        io.check_observations_against_model(obs, tree, observations, model)
    return obs, cam, tree


def _read_observations(path: Path, link_names: str | None):
    """observations.csv, or tracks.npz for a path ending in .npz (with --link-names)."""
    from . import io

    if path.suffix.lower() == ".npz":
        names = None
        if link_names is not None:
            names = [name.strip() for name in link_names.split(",")]
            if not all(names):
                raise InputError("--link-names", None, f"{link_names!r} has an empty name; needs names "
                                                       "separated by commas, e.g. base,upper,fore")
        return io.read_tracks_npz(path, link_names=names)
    if link_names is not None:
        raise InputError("--link-names", None, f"names the integer labels of a tracks.npz; {path} is read as "
                                               "observations.csv, whose links are named in its 'link' column")
    return io.read_observations(path)


def _read_camera(path: Path, camera_id: int | None):
    """camera.json / OpenCV / ROS calibration, or a COLMAP cameras.txt (.txt; .bin is refused)."""
    from . import io

    if path.suffix.lower() in (".txt", ".bin"):
        return io.read_colmap_camera(path, camera_id)
    if camera_id is not None:
        raise InputError("--colmap-camera-id", None, f"chooses a camera of a COLMAP cameras.txt; {path} is "
                                                     "not one (a .txt file)")
    return io.read_camera(path)


def _scale_fact(track_distance, link_length, depth) -> tuple[str, dict] | None:
    """The one metric fact of the --scale-... flags: (flag, keyword arguments of apply_metric_scale)."""
    given = [(flag, value) for flag, value in (("--scale-track-distance", track_distance),
                                               ("--scale-link-length", link_length),
                                               ("--scale-depth", depth)) if value is not None]
    if not given:
        return None
    if len(given) > 1:
        raise InputError(given[0][0], None, f"give one metric fact; got {' and '.join(f for f, _ in given)}")
    (flag, value), = given
    metres = value if flag == "--scale-depth" else value[-1]
    if not (math.isfinite(metres) and metres > 0):
        raise InputError(flag, None, f"the length must be a positive number of metres; got {metres!r}")
    if flag == "--scale-track-distance":
        return flag, {"track_distance": (value[0], value[1], metres)}
    if flag == "--scale-link-length":
        return flag, {"link_length": (value[0], metres)}
    return flag, {"reference_depth": metres}


def _check_fact_names(fact, track_ids, link_names, observations) -> None:
    """Before a reconstruction: the tracks or link that a metric fact names exist in the input."""
    if fact is None:
        return
    flag, kwargs = fact
    if "track_distance" in kwargs:
        for track in kwargs["track_distance"][:2]:
            if track not in track_ids:
                raise InputError(flag, None, f"track '{track}' is not a track of {observations}")
    if "link_length" in kwargs and kwargs["link_length"][0] not in link_names:
        raise InputError(flag, None, f"link '{kwargs['link_length'][0]}' is not a link; the links are "
                                     f"{', '.join(link_names)}")


def _apply_scale(result, fact):
    if fact is None:
        return result
    from .scale import apply_metric_scale

    flag, kwargs = fact
    return apply_metric_scale(result, source=flag, **kwargs)


_WRITERS = {"--urdf": "write_urdf", "--angles-csv": "write_angles_csv", "--ply": "write_ply", "--bvh": "write_bvh"}


def _export_targets(output, *, urdf, angles_csv, ply, bvh, inputs=()) -> list[tuple[str, Path]]:
    """(flag, path) of every export asked for; none a folder, none the same file as another.

    inputs: (path, what) of the files read, which an export must not overwrite
    """
    targets = [(flag, path) for flag, path in (("--urdf", urdf), ("--angles-csv", angles_csv), ("--ply", ply),
                                               ("--bvh", bvh)) if path is not None]
    taken = {Path(path).resolve(): what for path, what in inputs if path is not None}
    if output is not None:
        taken[Path(output).resolve()] = "the --output file"
    for flag, path in targets:
        if path.is_dir():
            raise InputError(str(path), flag, "is a directory; needs the name of the file to write")
        key = path.resolve()
        if key in taken:
            raise InputError(str(path), flag, f"is also {taken[key]}; needs a file of its own")
        taken[key] = flag
    return targets


def _frame_time(fps: float) -> float:
    if not (math.isfinite(fps) and fps > 0):
        raise InputError("--bvh-fps", None, f"must be a positive number of frames per second; got {fps!r}")
    return 1.0 / fps


def _check_exports(result, targets) -> None:
    """Raise InputError if any export would fail, before anything is written."""
    from . import io
    from .io.exports import check_result

    for flag, path in targets:
        if flag == "--urdf":
            io.urdf_text(result, source=str(path))
        else:
            check_result(result, str(path))


def _write_exports(result, targets, frame_time: float) -> None:
    from . import io

    for flag, path in targets:
        path.parent.mkdir(parents=True, exist_ok=True)
        writer = getattr(io, _WRITERS[flag])
        if flag == "--bvh":
            writer(path, result, frame_time=frame_time)
        else:
            writer(path, result)


def _export_summary(result, fact, targets) -> None:
    if fact is not None:
        factor = result.diagnostics.get("metric_scale_factor", float("nan"))
        _err.print(f"scale: {escape(result.scale_gauge)} (lengths x {factor:.6g})")
    if targets:
        _err.print("wrote " + ", ".join(f"{flag[2:]} {escape(str(path))}" for flag, path in targets))


def _print_inputs(summary: dict, observations: Path) -> None:
    """The summary of artsfm.inspect.summarize as rich tables on stdout."""
    from rich.table import Table

    from .inspect import frame_ranges

    frames, tracks = summary["frames"], summary["tracks"]
    per_frame, visible = summary["observations_per_frame"], summary["visibility"]
    overview = Table(title=f"Inputs: {escape(str(observations))}", show_header=False)
    overview.add_column("item")
    overview.add_column("value")
    overview.add_row("frames", f"{frames['count']} (first {frames['first']}, last {frames['last']}, "
                               f"reference {frames['reference']}"
                               + (f", {frames['gaps']} missing in between" if frames["gaps"] else "") + ")")
    overview.add_row("tracks", f"{tracks['count']} ({tracks['unlabelled']} without a link), "
                               f"{tracks['observations']} observations")
    overview.add_row("observations per frame", _min_median_max(per_frame))
    overview.add_row("visibility (tracks seen per frame)", _min_median_max(visible, percent=True))
    if "outside_image" in summary:
        overview.add_row("observations outside the image", str(summary["outside_image"]))
    _out.print(overview)

    links = Table(title="Tracks per link")
    for col in ("link", "tracks", "per frame (min / median / max)", "frames without a track"):
        links.add_column(col, justify="right" if col == "tracks" else "left")
    for link in summary["links"]:
        links.add_row(escape(link["name"]), str(link["tracks"]), _min_median_max(link["per_frame"]),
                      frame_ranges(link["frames_without"]) or "none")
    _out.print(links)

    if not summary["too_few"]:
        _out.print("Too few: nothing; enough for every method (paper, ba, opencv).")
        return
    short = Table(title="Too few")
    for col in ("check and where", "methods", "needs", "then"):
        short.add_column(col)
    for item in summary["too_few"]:
        links, frames = item.get("links"), item.get("frames")
        where = (("link " if len(links or ()) == 1 else "links ") + ", ".join(links) if links else "") \
            + (" in " if links and frames else "") + ("frames " + frame_ranges(frames) if frames else "")
        style = "bold red" if item["fatal"] else "yellow"
        short.add_row(f"[{style}]{escape(item['check'])}[/]\n" + escape(where), escape(item["methods"]),
                      escape(item["need"]), f"[{style}]{escape(item['effect'])}[/]")
    _out.print(short)


def _min_median_max(stats: dict, percent: bool = False) -> str:
    def text(x):
        if x is None:
            return "-"
        return f"{100 * x:.0f}%" if percent else (f"{x:g}")

    return " / ".join(text(stats[k]) for k in ("min", "median", "max"))


def _frame_images(images_dir: Path | None, cam, obs):
    """Frame index -> image of the --images folder, checked before anything is estimated; or None."""
    if images_dir is None:
        return None
    from .report_overlay import check_frame_images, find_frame_images

    images = find_frame_images(images_dir)
    check_frame_images(images, cam, obs.frames, images_dir)
    return images


def _write_report(result, obs, cam, report_dir: Path, truth, images, progress):
    """The overlays (with --images) and the HTML report: (index.html, Overlays or None)."""
    from .report_html import write_html_report

    overlays = None
    if images is not None:
        from .report_overlay import write_overlays

        overlays = write_overlays(result, obs, cam, images, report_dir / "overlays", progress=progress)
    page = write_html_report(result, obs, cam, report_dir, truth=truth, overlays=overlays, progress=progress)
    return page, overlays


def _overlay_line(overlays) -> str:
    skipped = [f"{len(overlays.without_image)} without an image"] if overlays.without_image else []
    skipped += [f"{len(overlays.unreadable)} unreadable"] if overlays.unreadable else []
    files = ", ".join(p.name for p in overlays.animations) or "no animation"
    video = f"; no MP4: {overlays.video_error}" if overlays.video is None and overlays.pngs else ""
    return escape(f"overlays: {len(overlays.pngs)} frames drawn" + (f" ({', '.join(skipped)} skipped)" if skipped else "")
                  + f" -> {overlays.directory} ({files}){video}")


@contextmanager
def _progress(quiet: bool):
    """A progress callback ``(stage, fraction)`` shown as a rich progress bar on stderr.

    Silent with --quiet, and when stderr is not a terminal: logs and pipes get no control codes.
    """
    if quiet or not _err.is_terminal:
        yield lambda stage, fraction: None
        return
    from rich.progress import BarColumn, Progress, SpinnerColumn, TaskProgressColumn, TextColumn, TimeElapsedColumn

    with Progress(SpinnerColumn(), TextColumn("{task.description}"), BarColumn(), TaskProgressColumn(),
                  TimeElapsedColumn(), console=_err, transient=True) as bar:
        yield _StageBar(bar)


class _StageBar:
    """The library's progress callback on a rich Progress: one bar per stage, earlier ones done.

    fraction None: a stage of unknown length (a pulsing bar); else the part of the stage done.
    """

    def __init__(self, bar):
        self.bar = bar
        self.tasks: dict[str, int] = {}

    def __call__(self, stage: str, fraction: float | None) -> None:
        task = self.tasks.get(stage)
        if task is None:
            for earlier in self.tasks.values():
                self.bar.update(earlier, total=1.0, completed=1.0)
            task = self.tasks[stage] = self.bar.add_task(escape(stage), total=None)
        if fraction is None:
            self.bar.update(task, total=None)
        else:
            self.bar.update(task, total=1.0, completed=min(max(float(fraction), 0.0), 1.0))


def _print_method_comparison(scene, method, result, elapsed_s):
    """Errors of every method on the demo's tracks, one row each (the shown one already solved
    in ``elapsed_s``)."""
    import numpy as np
    from rich.table import Table

    from .evaluate import evaluate as run_evaluation
    from .pipeline import METHODS, reconstruct as run

    table = Table(title="All methods on the same tracks (errors against the truth)")
    for col in ("method", "status", "angle RMSE (deg)", "axis error (deg)", "line distance", "time (s)"):
        table.add_column(col, justify="left" if col in ("method", "status") else "right")
    for name in METHODS:
        start = time.perf_counter()
        res = result if name == method else run(scene.observations, scene.camera, scene.tree, method=name)
        elapsed = elapsed_s if name == method else time.perf_counter() - start
        if not res.ok:
            table.add_row(name, "failed", "", "", "", f"{elapsed:.1f}")
            continue
        ev = run_evaluation(res, scene.truth)
        ok = [j for j in ev.joints if j.status == "ok"]
        axis = np.mean([j.axis_error_deg for j in ok]) if ok else np.nan
        line = np.mean([j.line_distance for j in ok]) if ok else np.nan
        table.add_row(name, res.status, f"{ev.angle_rmse_deg:.2f}", f"{axis:.2f}", f"{line:.3f}", f"{elapsed:.1f}")
    _out.print(table)


def _summary(result, output):
    d = result.diagnostics
    failed = d.get("failed_frames", [])
    _err.print(
        f"{d.get('method')}: {len(result.frames)} frames solved"
        + (f", {len(failed)} failed" if failed else "")
        + f", reprojection RMSE {d.get('reprojection_rmse_px', float('nan')):.2f} px"
        + f", {d.get('runtime_s', float('nan')):.2f} s -> {output}"
    )
    from .caveats import caveats

    for line in caveats(result):
        _err.print(f"[yellow]warning:[/yellow] {escape(line)}", soft_wrap=True)  # one line each, for logs and grep


def _print_evaluation(rows):
    from rich.table import Table

    table = Table(title="Errors against the ground truth")
    for col in ("item", "metric", "value", "unit"):
        table.add_column(col, justify="right" if col == "value" else "left")
    for row in rows:
        value = row["value"]
        table.add_row(str(row["item"]), str(row["metric"]),
                      f"{value:.4g}" if isinstance(value, float) else str(value), str(row["unit"]))
    _out.print(table)


if __name__ == "__main__":
    main()
