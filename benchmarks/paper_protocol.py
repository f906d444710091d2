"""The paper's Sec. 6.1 simulation protocol: the paper's method against the per-link OpenCV baseline.

Scenarios (each a seeded three-link chain from ``artsfm.simulate.simulate_paper``, 10 frames,
reference frame 0):

  A  the paper's split: frames 0-1 see 15 points per link with uniform +-1.5 px noise, frames
     >= 2 see 8 of them with +-2.5 px
  B  every frame 15 points per link at +-1.5 px
  C  every frame 8 points per link at +-2.5 px

A trial counts as a failure when the method raises or returns status "failed", when any frame
of the truth is missing from its result, when any joint is undetermined, or when its joint-angle
RMSE over all joints and frames exceeds 10 degrees. Error statistics are over every trial that
produced angles (failures by missing frames or large error included), so that a method is not
flattered by dropping its bad trials.

    python benchmarks/paper_protocol.py --trials 100 --seed 0 --out benchmarks/RESULTS.md
"""

from __future__ import annotations

import os

# Two workers on two cores: nested BLAS/OpenMP threads would oversubscribe them and distort the
# per-reconstruction times.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import datetime
import multiprocessing
import platform
import shlex
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_common import commit, fmt, stat, write_section  # noqa: E402

SECTION = "## Paper protocol (Sec. 6.1): paper method, bundle adjustment and the per-link OpenCV baseline"
FAILURE_RMSE_DEG = 10.0
SCENARIOS = {
    "A": ("paper split: frames 0-1 15 pts/link +-1.5 px, frames >= 2 8 pts/link +-2.5 px",
          dict(structure_points=15, motion_points=8, structure_noise_px=1.5, motion_noise_px=2.5)),
    "B": ("all frames 15 pts/link +-1.5 px",
          dict(structure_points=15, motion_points=15, structure_noise_px=1.5, motion_noise_px=1.5)),
    "C": ("all frames 8 pts/link +-2.5 px",
          dict(structure_points=8, motion_points=8, structure_noise_px=2.5, motion_noise_px=2.5)),
}
METHODS = ("paper", "ba", "opencv-per-link")


def _reconstruct(method: str, scene):
    if method in ("paper", "ba"):
        from artsfm.pipeline import reconstruct

        return reconstruct(scene.observations, scene.camera, scene.tree, method=method)
    from artsfm.estimate.baseline import reconstruct_per_link_opencv

    return reconstruct_per_link_opencv(scene.observations, scene.camera, scene.tree)


def run_trial(job: tuple[str, str, int]) -> dict:
    """One reconstruction of one scene, evaluated: a flat dict of numbers and a failure cause."""
    scenario, method, seed = job
    from artsfm.evaluate import evaluate
    from artsfm.simulate import simulate_paper

    import cv2

    cv2.setNumThreads(1)
    row = {"scenario": scenario, "method": method, "seed": seed, "cause": None,
           "angle_rmse_deg": np.nan, "axis_error_deg": np.nan, "line_distance": np.nan,
           "base_rotation_deg": np.nan, "time_s": np.nan, "cpu_s": np.nan}
    scene = simulate_paper(seed, **SCENARIOS[scenario][1])
    start, start_cpu = time.perf_counter(), time.process_time()
    try:
        result = _reconstruct(method, scene)
    except ImportError as exc:
        row["cause"] = f"unavailable ({exc})"
        return row
    except Exception as exc:  # a crash is one failed trial, not a failed benchmark
        result = None
        row["cause"] = f"raised {type(exc).__name__}"
    row["time_s"] = time.perf_counter() - start
    row["cpu_s"] = time.process_time() - start_cpu
    if result is None:
        return row
    if not result.ok:
        row["cause"] = "status failed"
        return row
    ev = evaluate(result, scene.truth)
    ok_joints = [j for j in ev.joints if j.status == "ok"]
    row["angle_rmse_deg"] = ev.angle_rmse_deg
    row["axis_error_deg"] = np.mean([j.axis_error_deg for j in ok_joints]) if ok_joints else np.nan
    row["line_distance"] = np.mean([j.line_distance for j in ok_joints]) if ok_joints else np.nan
    row["base_rotation_deg"] = ev.base_rotation_error_mean_deg
    if ev.missing_frames:
        row["cause"] = "frames missing"
    elif len(ok_joints) < len(ev.joints):
        row["cause"] = "joint undetermined"
    elif not ev.angle_rmse_deg <= FAILURE_RMSE_DEG:
        row["cause"] = f"angle RMSE > {FAILURE_RMSE_DEG:g} deg"
    return row


def summarize(rows: list[dict]) -> dict:
    """Per (scenario, method): counts, failure causes and error statistics."""
    out = {}
    for scenario in SCENARIOS:
        for method in METHODS:
            mine = [r for r in rows if r["scenario"] == scenario and r["method"] == method]
            causes: dict[str, int] = {}
            for r in mine:
                if r["cause"]:
                    causes[r["cause"]] = causes.get(r["cause"], 0) + 1
            col = {k: [r[k] for r in mine] for k in
                   ("angle_rmse_deg", "axis_error_deg", "line_distance", "base_rotation_deg", "time_s", "cpu_s")}
            out[scenario, method] = {
                "trials": len(mine),
                "failures": sum(causes.values()),
                "causes": causes,
                "with_angles": int(np.sum(np.isfinite(col["angle_rmse_deg"]))),
                "rmse_median": stat(col["angle_rmse_deg"], np.median),
                "rmse_mean": stat(col["angle_rmse_deg"], np.mean),
                "axis_median": stat(col["axis_error_deg"], np.median),
                "line_median": stat(col["line_distance"], np.median),
                "line_count": int(np.sum(np.isfinite(col["line_distance"]))),
                "base_rot_median": stat(col["base_rotation_deg"], np.median),
                "time_median": stat(col["time_s"], np.median),
                "cpu_median": stat(col["cpu_s"], np.median),
            }
    return out


def markdown_table(summary: dict) -> str:
    head = ("| scen. | method | failure rate | angle RMSE median / mean (deg) | axis error median (deg) "
            "| joint line distance median (of depth) | base rotation error median (deg) "
            "| time / reconstruction median, wall / CPU (s) | failure causes |")
    lines = [head, "|" + "---|" * 9]
    for (scenario, method), s in summary.items():
        causes = ", ".join(f"{k}: {v}" for k, v in sorted(s["causes"].items())) or "none"
        line = fmt(s["line_median"], 3)
        if s["line_count"] and s["line_count"] < s["with_angles"]:
            line += f" ({s['line_count']} of {s['with_angles']} trials)"
        lines.append(
            f"| {scenario} | {method} | {s['failures']}/{s['trials']} ({100.0 * s['failures'] / max(s['trials'], 1):.0f}%) "
            f"| {fmt(s['rmse_median'])} / {fmt(s['rmse_mean'])} | {fmt(s['axis_median'])} | {line} "
            f"| {fmt(s['base_rot_median'])} | {fmt(s['time_median'], 3)} / {fmt(s['cpu_median'], 3)} | {causes} |"
        )
    lines += ["", "| scen. | paper / baseline angle RMSE, median (mean) | ba / baseline, median (mean) "
              "| ba / paper, median (mean) |", "|---|---|---|---|"]
    for scenario in SCENARIOS:
        p, a, b = (summary[scenario, m] for m in ("paper", "ba", "opencv-per-link"))

        def ratio(x, y):
            return f"{fmt(x['rmse_median'] / y['rmse_median'], 3)} ({fmt(x['rmse_mean'] / y['rmse_mean'], 3)})"

        lines.append(f"| {scenario} | {ratio(p, b)} | {ratio(a, b)} | {ratio(a, p)} |")
    return "\n".join(lines)


def section(table: str, args, elapsed_s: float, load: tuple[float, float, float]) -> str:
    import cv2

    command = "python benchmarks/paper_protocol.py " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    scenarios = "\n".join(f"- **{k}**: {v[0]}" for k, v in SCENARIOS.items())
    return f"""{SECTION}

Command: `{command}`
Date: {datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")}; commit {commit()}
Machine: {platform.machine()}, {os.cpu_count()} cores, {args.workers} worker processes, Python
{platform.python_version()}, NumPy {np.__version__}, OpenCV {cv2.__version__}; wall time {elapsed_s:.0f} s;
load average {load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f} (1 / 5 / 15 min) at the end. Wall times grow when
other jobs share the cores; CPU times (of the worker process) do not.

{args.trials} seeded trials per scenario (seeds {args.seed}..{args.seed + args.trials - 1}) of
`simulate_paper` (three-link chain, 10 frames, reference frame 0), each reconstructed by the three
methods and compared with the truth by `artsfm.evaluate.evaluate`:

{scenarios}

**Failure** = the method raised or returned status "failed", or a frame of the truth is missing
from its result, or a joint is undetermined, or the joint-angle RMSE exceeds {FAILURE_RMSE_DEG:g} deg.
Error columns are over every trial that produced joint angles (failed ones by missing frames or
large error included); angle RMSE is over all joints and common frames, axis error and joint line
distance are averaged over the two joints of a trial (line distance relative to the median true
depth, after the one least-squares scale), times are those of one reconstruction.

{table}
"""


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--trials", type=int, default=100, help="seeded trials per scenario")
    parser.add_argument("--seed", type=int, default=0, help="seed of the first trial")
    parser.add_argument("--out", type=Path, default=Path(__file__).with_name("RESULTS.md"),
                        help="Markdown file whose section for this benchmark is replaced")
    parser.add_argument("--workers", type=int, default=2, help="worker processes")
    args = parser.parse_args(argv)

    jobs = [(s, m, args.seed + i) for s in SCENARIOS for i in range(args.trials) for m in METHODS]
    start = time.perf_counter()
    with multiprocessing.Pool(args.workers) as pool:
        rows = pool.map(run_trial, jobs, chunksize=4)
    elapsed = time.perf_counter() - start
    table = markdown_table(summarize(rows))
    print(table)
    write_section(args.out, SECTION, section(table, args, elapsed, os.getloadavg()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
