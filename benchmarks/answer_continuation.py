"""The answer of each trial before and after its continuation to convergence (``bundle._converged``),
from one search per trial: two run files that ``compare_runs.py`` pairs by seed.

Usage:

    python benchmarks/answer_continuation.py --scenario chain3-4px --seed 0 --trials 40 --out runs/x

writes ``runs/x-search.json.gz`` (the answer as the search leaves it, which is the answer of the
code before the continuation, bit for bit) and ``runs/x-continued.json.gz`` (the answer returned),
and prints one line per trial. The CPU of the "search" rows is the trial's without the continuation.
"""

from __future__ import annotations

import argparse
import gzip
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bundle_benchmark as bb  # noqa: E402
from artsfm.estimate import bundle  # noqa: E402


def paired_rows(scenario: str, seed: int) -> tuple[dict, dict, float]:
    """The benchmark rows of the search's answer and of the answer returned, and the CPU
    seconds of the continuation (about 0 where the search's answer had converged)."""
    seen = {}
    continued = bundle._converged

    def spy(result, *args, **kwargs):
        seen["search"], clock = result, time.process_time()
        out = continued(result, *args, **kwargs)
        seen["cpu"] = time.process_time() - clock
        return out

    reconstruct = bb._reconstruct
    bundle._converged = spy
    try:
        new = bb.run_trial(("mc", scenario, "ba", seed, False))
        if "search" not in seen:  # the pipeline returned before the search's answer (a failure)
            return new, dict(new), 0.0
        bb._reconstruct = lambda method, scene, thorough=False: (seen["search"], None)
        old = bb.run_trial(("mc", scenario, "ba", seed, False))
    finally:
        bundle._converged, bb._reconstruct = continued, reconstruct
    old["cpu_s"], old["time_s"] = new["cpu_s"] - seen["cpu"], np.nan
    return old, new, seen["cpu"]


def _plain(row: dict) -> dict:
    """``row`` with numpy scalars as Python numbers and NaN as None (for JSON)."""
    out = {}
    for key, value in row.items():
        value = value.item() if isinstance(value, np.generic) else value
        out[key] = None if isinstance(value, float) and not np.isfinite(value) else value
    return out


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", required=True, choices=sorted(bb.SCENARIOS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--trials", type=int, default=20)
    parser.add_argument("--out", type=Path, required=True, help="prefix of the two run files")
    args = parser.parse_args(argv)
    import cv2

    cv2.setNumThreads(1)
    rows = {"search": [], "continued": []}
    for seed in range(args.seed, args.seed + args.trials):
        old, new, cpu = paired_rows(args.scenario, seed)
        rows["search"].append(_plain(old))
        rows["continued"].append(_plain(new))
        ratio = [r["angle_rmse_deg"] / r["crb_deg"] if r["crb_deg"] else np.nan for r in (old, new)]
        print(f"{args.scenario} {seed}: converged {old.get('converged')} -> {new.get('converged')}, "
              f"ba/CRB {ratio[0]:.3f} -> {ratio[1]:.3f}, iterations {old['iterations']} -> {new['iterations']}, "
              f"continuation CPU {cpu:.2f} s of {new['cpu_s']:.1f} s", flush=True)
    for tag, kept in rows.items():
        path = args.out.with_name(f"{args.out.name}-{tag}.json.gz")
        path.write_bytes(gzip.compress(json.dumps({"rows": kept}).encode()))


if __name__ == "__main__":
    main()
