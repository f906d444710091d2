"""CPU time of the articulated bundle adjustment, split by phase (one scene, single thread).

Usage (single-thread BLAS, as the benchmark measures CPU):

    OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 python benchmarks/profile_ba.py small [--save out.npz]
    OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 python benchmarks/profile_ba.py 200 [--compare out.npz]

The scene is built as in ``bundle_benchmark.py`` (``SPEED_SMALL`` or ``_speed_config``). Phases
are timed with ``time.process_time`` by wrapping entry points, which nest: the closed-form
starts (with the mirror search's screens), the screens, the full adjustment, the growth,
Levenberg-Marquardt runs (and inside them normal equations, solve, cost), the covariance. ``--save`` writes the estimates, ``--compare`` reports
their largest change against a saved run in units of the reported standard deviations.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bundle_benchmark import SPEED_SMALL, _speed_config  # noqa: E402

from artsfm.estimate import (bundle, bundle_fit, bundle_search, bundle_select, bundle_solver,  # noqa: E402
                             bundle_windows, initialize, paper)
from artsfm.pipeline import reconstruct  # noqa: E402
from artsfm.simulate import SceneConfig, simulate_scene  # noqa: E402

BUNDLE_MODULES = (bundle, bundle_fit, bundle_search, bundle_select, bundle_windows)

TIMES: dict[str, float] = defaultdict(float)
CALLS: dict[str, int] = defaultdict(int)
LM_ITERATIONS: list[int] = []


def _timed(name, fn):
    def wrapper(*args, **kwargs):
        t = time.process_time()
        try:
            return fn(*args, **kwargs)
        finally:
            TIMES[name] += time.process_time() - t
            CALLS[name] += 1
    return wrapper


def _instrument():
    """Wrap the solver's entry points, by name, in every bundle module that looks them up."""
    lm = _timed("levenberg_marquardt", bundle_solver.levenberg_marquardt)

    def lm_counted(*args, **kwargs):
        sol = lm(*args, **kwargs)
        LM_ITERATIONS.append(sol.iterations)
        return sol
    for name in ("normal_equations", "solve", "cost", "covariance"):
        setattr(bundle_solver.Problem, name, _timed(name, getattr(bundle_solver.Problem, name)))
    # the closed-form starts' time includes the mirror search's screens (they run inside it)
    wrapped = {"levenberg_marquardt": lm_counted,
               "initializations": _timed("initializations", initialize.initializations),
               "_screen": _timed("_screen", bundle_search._screen),
               "_adjust": _timed("_adjust", bundle_fit._adjust),
               "reconstruct_paper": _timed("paper init", paper.reconstruct_paper),
               "_grow": _timed("_grow", bundle_fit._grow)}
    for module in BUNDLE_MODULES:
        for name, fn in wrapped.items():
            if hasattr(module, name):
                setattr(module, name, fn)


def _estimates(result) -> dict:
    return {k: np.asarray(getattr(result, k), dtype=float) for k in
            ("angles", "angles_std", "joint_axis", "axis_std_deg", "joint_point", "point_std", "points")}


def _compare(result, saved_path):
    saved = np.load(saved_path)
    now = _estimates(result)
    d_ang = np.abs(now["angles"] - saved["angles"])
    std = saved["angles_std"]
    ok = np.isfinite(d_ang) & (std > 0)
    d_axis = np.degrees(np.arccos(np.clip(np.abs(np.sum(now["joint_axis"] * saved["joint_axis"], axis=1)), -1, 1)))
    print(f"compare with {saved_path}:")
    print(f"  angles: max |change| {np.nanmax(d_ang):.3g} rad = {np.max(d_ang[ok] / std[ok]):.3g} std "
          f"(median {np.median(d_ang[ok] / std[ok]):.3g} std)")
    print(f"  axes: max change {np.nanmax(d_axis[1:]):.3g} deg = "
          f"{np.nanmax(d_axis[1:] / saved['axis_std_deg'][1:]):.3g} std")
    print(f"  angles_std: max rel change {np.nanmax(np.abs(now['angles_std'][ok] / std[ok] - 1)):.3g}")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("size", help="'small' or a number of frames (6 links x 30 tracks)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--save")
    parser.add_argument("--compare")
    parser.add_argument("--profile", action="store_true", help="pyinstrument the reconstruction")
    args = parser.parse_args(argv)
    config = SceneConfig(**(SPEED_SMALL[1] if args.size == "small" else _speed_config(int(args.size))))
    scene = simulate_scene(config, args.seed)
    _instrument()
    profiler = None
    if args.profile:
        from pyinstrument import Profiler
        profiler = Profiler(interval=0.002)
        profiler.start()
    t = time.process_time()
    result = reconstruct(scene.observations, scene.camera, scene.tree, method="ba")
    total = time.process_time() - t
    if profiler is not None:
        profiler.stop()
        print(profiler.output_text(unicode=False, color=False, show_all=False))
    print(f"scene {args.size} seed {args.seed}: {len(scene.observations.frame)} observations, "
          f"status {result.status}, init {result.diagnostics.get('initialization')}, "
          f"tried {result.diagnostics.get('initializations_tried')}")
    print(f"total CPU {total:.3f} s (the phases below nest: the screens run inside the closed-form "
          f"starts' mirror search and after it, Levenberg-Marquardt inside both and the adjustments)")
    print(f"LM runs {LM_ITERATIONS} = {sum(LM_ITERATIONS)} iterations")
    for name in ("initializations", "_screen", "paper init", "_adjust", "_grow", "levenberg_marquardt",
                 "normal_equations", "solve", "cost", "covariance"):
        if CALLS[name]:
            print(f"  {name:20s} {TIMES[name]:8.3f} s  {CALLS[name]:4d} calls  "
                  f"{1e3 * TIMES[name] / CALLS[name]:8.2f} ms/call")
    if args.save:
        np.savez(args.save, **_estimates(result))
    if args.compare:
        _compare(result, args.compare)


if __name__ == "__main__":
    main()
