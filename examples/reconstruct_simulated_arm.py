"""Reconstruct a simulated four-link branching arm with the artsfm Python API.

    python examples/reconstruct_simulated_arm.py [OUTPUT_FOLDER] [--seed N]

Simulates a base with three revolute links in a tree (0.5 px pixel noise), writes
observations.csv, camera.json, model.json and truth.json into OUTPUT_FOLDER (default: a
temporary folder), reads them back with the readers, reconstructs with bundle adjustment
("ba") and the paper's method ("paper"), prints the errors of each against the truth and writes
result.json (the bundle adjustment result) beside the inputs. See docs/api.md.

The paper's method needs its structure frame to show every joint well rotated; on such general
scenes it may fail, and then says why (``Result.status == "failed"``, ``Result.message``)
instead of raising.
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
from pathlib import Path

import artsfm
from artsfm.simulate import SceneConfig, simulate_scene, write_scene


def _deg(x: float) -> str:
    return "   -  " if not math.isfinite(x) else f"{x:6.2f}"


def run(folder: Path, seed: int = 6) -> dict[str, artsfm.Result]:
    scene = simulate_scene(SceneConfig(n_links=4, topology="tree", noise_px=0.5), seed)
    paths = write_scene(scene, folder)
    print(f"simulated {len(scene.tree)} links, parents {scene.tree.parents}, "
          f"{len(scene.observations.frames)} frames -> {folder}")

    observations = artsfm.read_observations(paths["observations.csv"])
    camera = artsfm.read_camera(paths["camera.json"])
    tree = artsfm.read_model(paths["model.json"])
    truth = artsfm.read_result(paths["truth.json"])

    results: dict[str, artsfm.Result] = {}
    rows = []
    for method in ("ba", "paper"):
        start = time.perf_counter()
        result = artsfm.reconstruct(observations, camera, tree, method=method)
        seconds = time.perf_counter() - start
        results[method] = result
        if not result.ok:
            message = result.message if len(result.message) <= 100 else result.message[:97] + "..."
            rows.append((method, f"failed: {message}", seconds))
            continue
        ev = artsfm.evaluate(result, truth)
        axes = " ".join(f"{j.link}={_deg(j.axis_error_deg).strip()}" for j in ev.joints)
        rmse = result.diagnostics.get("reprojection_rmse_px", math.nan)
        rows.append((method, f"angle RMSE {_deg(ev.angle_rmse_deg)} deg | axis errors (deg) {axes} | "
                             f"reprojection {rmse:.2f} px", seconds))

    print(f"{'method':<7} {'time':>6}  errors against the truth")
    for method, text, seconds in rows:
        print(f"{method:<7} {seconds:5.1f}s  {text}")

    out = folder / "result.json"
    artsfm.write_result(out, results["ba"])
    print(f"wrote {out} (method ba, status {results['ba'].status})")
    return results


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folder", nargs="?", help="output folder (default: a temporary folder)")
    parser.add_argument("--seed", type=int, default=6)
    args = parser.parse_args(argv)
    if args.folder:
        run(Path(args.folder), args.seed)
    else:
        with tempfile.TemporaryDirectory(prefix="artsfm_example_") as tmp:
            run(Path(tmp), args.seed)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
