"""CPU time of ``--method ba`` as a sequence of short tracks grows: what a tracker gives over a
longer video (tracks that start and end mid-sequence, each followed over about ``--span`` frames).

Usage (single-thread BLAS, as the other benchmarks measure CPU):

    OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 python benchmarks/short_tracks_speed.py --frames 20,40,60 --seeds 0

Each scene is a 3-link chain at 1 px (``simulate_scene`` defaults otherwise) whose tracks are
seen over runs of ``--span`` frames (``track_lifetime = span / frames``), with as many tracks per
link as keep about ``--visible`` of them in any frame. Such sequences go through the windows of
``artsfm.estimate.windows`` (the long-track keyframes do not apply to them). Printed per trial:
the CPU seconds of the whole reconstruction and of its search made again without the tracks
seen in fewer than 3 frames (``bundle._or_without_short_tracks``, timed by wrapping it), the
Levenberg-Marquardt iterations, and the angle RMSE against the Cramer-Rao bound.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from artsfm.estimate import bundle
from artsfm.estimate.crb import cramer_rao
from artsfm.evaluate import evaluate
from artsfm.pipeline import reconstruct
from artsfm.simulate import SceneConfig, simulate_scene


def trial(n_frames: int, seed: int, span: int, visible: float) -> dict:
    """One reconstruction of a short-track scene of ``n_frames`` frames: a flat dict."""
    config = SceneConfig(n_links=3, noise_px=1.0, n_frames=n_frames, track_lifetime=span / n_frames,
                         points_per_link=int(round(visible * n_frames / span)))
    scene = simulate_scene(config, seed)
    spent = {"again": 0.0}
    again = bundle._or_without_short_tracks

    def timed(*args, **kwargs):
        clock = time.process_time()
        try:
            return again(*args, **kwargs)
        finally:
            spent["again"] += time.process_time() - clock

    bundle._or_without_short_tracks = timed
    try:
        clock = time.process_time()
        result = reconstruct(scene.observations, scene.camera, scene.tree, method="ba")
        cpu = time.process_time() - clock
    finally:
        bundle._or_without_short_tracks = again
    row = {"frames": n_frames, "seed": seed, "observations": len(scene.observations.frame),
           "tracks": len(scene.observations.track_ids), "cpu_s": cpu, "again_cpu_s": spent["again"],
           "status": result.status, "iterations": result.diagnostics.get("iterations"), "ratio": np.nan}
    if result.ok:
        bound = cramer_rao(scene.truth, scene.observations, scene.camera, scene.tree, config.noise_px)
        row["ratio"] = evaluate(result, scene.truth).angle_rmse_deg / bound.angle_rmse_deg
    return row


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", default="20,40,60", help="comma-separated sequence lengths")
    parser.add_argument("--seeds", default="0", help="comma-separated seeds")
    parser.add_argument("--span", type=int, default=10, help="frames each track is followed over")
    parser.add_argument("--visible", type=float, default=10.0, help="tracks of a link seen in a frame, about")
    args = parser.parse_args(argv)
    print("| frames | seed | observations | tracks | status | CPU (s) | of which the search again without "
          "short tracks (s) | iterations | angle RMSE / CRB |")
    print("|---|---|---|---|---|---|---|---|---|")
    for n_frames in (int(f) for f in args.frames.split(",")):
        for seed in (int(s) for s in args.seeds.split(",")):
            r = trial(n_frames, seed, args.span, args.visible)
            print(f"| {r['frames']} | {r['seed']} | {r['observations']} | {r['tracks']} | {r['status']} "
                  f"| {r['cpu_s']:.1f} | {r['again_cpu_s']:.1f} | {r['iterations']} | {r['ratio']:.3f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
