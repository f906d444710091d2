"""The artsfm command line: parses arguments, calls the library, maps errors to exit codes.

Exit status (formats spec): 0 result written; 2 bad input (one line on stderr naming the file,
line or key); 1 the estimation failed as a whole. No result file is written unless it succeeded.
"""

from __future__ import annotations

import functools
import sys
from pathlib import Path

import click
from rich.console import Console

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


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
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
    """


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
              help="camera.json or an OpenCV calibration file (YAML/JSON).")
@click.option("--model", type=click.Path(path_type=Path), default=None,
              help="model.json; without it the topology is found from the motion.")
@click.option("--output", "-o", required=True, type=click.Path(path_type=Path), help="result.json to write.")
@click.option("--method", type=click.Choice(["paper", "ba", "opencv"]), default="paper", show_default=True,
              help="paper: Zhang & Liu; ba: bundle adjustment over all frames (robust, with uncertainty); "
                   "opencv: each link alone (baseline).")
@click.option("--reference-frame", type=int, default=None, help="Default: the smallest frame index.")
@click.option("--structure-frame", type=int, default=None, help="paper: second frame of the structure step (default: automatic).")
@click.option("--report", "report_dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Write figures (PNG) to this folder.")
@click.option("--truth", type=click.Path(path_type=Path), default=None,
              help="A truth.json to show beside the estimate in the report.")
@click.option("--quiet", "-q", is_flag=True, help="Print nothing but errors.")
@_exits
def reconstruct(observations, camera, model, output, method, reference_frame, structure_frame, report_dir, truth, quiet):
    """Recover joints, motion and 3D points from point tracks.

    \b
    Examples:
      artsfm reconstruct obs.csv --camera camera.json --model model.json -o result.json
      artsfm reconstruct obs.csv --camera calib.yaml -o result.json --report figures/
    """
    from . import io
    from .pipeline import reconstruct as run

    if output.is_dir():
        raise InputError(str(output), "--output", "is a directory; needs the name of the result file")
    obs = io.read_observations(observations)
    cam = io.read_camera(camera)
    tree = None
    if model is not None:
        tree = io.read_model(model)
        io.check_observations_against_model(obs, tree, observations, model)
    truth_result = io.read_result(truth) if truth is not None else None
    with _err.status("reconstructing", spinner="dots") if not quiet else _nothing():
        result = run(obs, cam, tree, method=method, reference_frame=reference_frame,
                     structure_frame=structure_frame, source=str(observations))
    if not result.ok:
        click.echo(f"artsfm: estimation failed: {result.message}", err=True)
        sys.exit(EXIT_FAILED)
    output.parent.mkdir(parents=True, exist_ok=True)
    io.write_result(output, result)
    if not quiet:
        _summary(result, output)
    if report_dir is not None:
        from .report import write_figures

        paths = write_figures(result, obs, cam, report_dir, truth=truth_result)
        if not quiet:
            _err.print(f"figures: {', '.join(str(p) for p in paths)}")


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


@main.command()
@click.option("--output", "outdir", type=click.Path(file_okay=False, path_type=Path), default=Path("artsfm-demo"),
              show_default=True, help="Folder for the scene, the result and the figures.")
@click.option("--seed", type=int, default=2005, show_default=True)
@_exits
def demo(outdir, seed):
    """Simulate the paper's experiment, reconstruct it and show Table 1 and the figures.

    \b
    Example:
      artsfm demo --output demo/
    """
    from . import io
    from .evaluate import evaluate as run_evaluation, evaluation_table
    from .pipeline import reconstruct as run
    from .report import joint_table, render_joint_table, write_figures
    from .simulate import simulate_paper, write_scene

    scene = simulate_paper(seed)
    paths = write_scene(scene, outdir)
    _err.print(f"simulated the paper's Sec. 6.1 protocol (seed {seed}): {paths['observations.csv']}")
    with _err.status("reconstructing with the paper's method", spinner="dots"):
        result = run(scene.observations, scene.camera, scene.tree, method="paper")
    if not result.ok:
        click.echo(f"artsfm: estimation failed: {result.message}", err=True)
        sys.exit(EXIT_FAILED)
    output = outdir / "result.json"
    io.write_result(output, result)
    frame = result.diagnostics.get("structure_frame")
    _out.print(render_joint_table(joint_table(result, scene.truth, frame=frame)))
    _print_evaluation(evaluation_table(run_evaluation(result, scene.truth)))
    _summary(result, output)
    figures = write_figures(result, scene.observations, scene.camera, outdir / "figures", truth=scene.truth)
    _err.print(f"figures: {', '.join(str(p) for p in figures)}")


def _summary(result, output):
    d = result.diagnostics
    failed = d.get("failed_frames", [])
    _err.print(
        f"{d.get('method')}: {len(result.frames)} frames solved"
        + (f", {len(failed)} failed" if failed else "")
        + f", reprojection RMSE {d.get('reprojection_rmse_px', float('nan')):.2f} px"
        + f", {d.get('runtime_s', float('nan')):.2f} s -> {output}"
    )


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


class _nothing:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


if __name__ == "__main__":
    main()
