"""Paired comparison of two sets of benchmark runs (``bundle_benchmark.py --json``), trial by trial.

Usage:

    python benchmarks/compare_runs.py BASE.json.gz [BASE2.json.gz ...] -- NEW.json.gz [...] [--scenario tracks-mid]

For each scenario both sets ran (ba rows, matched by seed): the RMS ratio to the bound of each,
the change with its 68% interval by resampling the seeds (paired bootstrap: the same trials in
both), search failures (:func:`bundle_benchmark.search_failure`), CPU medians and
the trials that moved by more than 0.05 of their bound. Runs of one set are joined (a later file's
trial of a seed replaces an earlier one's). Compare runs made on one machine: on short tracks
another machine's rounding moves trials by as much as a change does (RESULTS.md, 2026-12-17).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bundle_benchmark import _load_run, search_failure  # noqa: E402


def _rows(paths: list[Path]) -> dict:
    """{(scenario, seed): row} of the ba Monte Carlo rows of ``paths``, the later file winning."""
    out = {}
    for path in paths:
        for row in _load_run(path)["rows"]:
            if row["kind"] == "mc" and row["method"] == "ba":
                out[row["scenario"], row["seed"]] = row
    return out


def _ratio(rmse, crb, axis=-1):
    return np.sqrt(np.mean(rmse**2, axis=axis) / np.mean(crb**2, axis=axis))


def compare(base: dict, new: dict, scenario: str, resamples: int = 4000) -> list[str]:
    """Lines of the comparison of one scenario's trials both sets have with a finite RMSE."""
    seeds = sorted(s for (name, s) in base if name == scenario and (name, s) in new
                   and np.isfinite(base[name, s]["angle_rmse_deg"]) and np.isfinite(new[name, s]["angle_rmse_deg"]))
    if not seeds:
        return [f"{scenario}: no trial in both"]
    a = [base[scenario, s] for s in seeds]
    b = [new[scenario, s] for s in seeds]
    rmse_a, rmse_b = (np.array([r["angle_rmse_deg"] for r in rows]) for rows in (a, b))
    crb = np.array([r["crb_deg"] for r in a])
    pick = np.random.default_rng(0).integers(0, len(seeds), (resamples, len(seeds)))
    change = _ratio(rmse_b[pick], crb[pick]) - _ratio(rmse_a[pick], crb[pick])
    lo, hi = np.percentile(change, [16.0, 84.0])
    moved = [(s, x / c, y / c) for s, x, y, c in zip(seeds, rmse_a, rmse_b, crb) if abs(x - y) > 0.05 * c]
    lines = [f"{scenario}: {len(seeds)} trials (seeds {seeds[0]}-{seeds[-1]})",
             f"  RMS ratio {_ratio(rmse_a, crb):.3f} -> {_ratio(rmse_b, crb):.3f}, change "
             f"{_ratio(rmse_b, crb) - _ratio(rmse_a, crb):+.3f} (68%: {lo:+.3f} to {hi:+.3f}); "
             f"P(change < 0) = {np.mean(change < 0):.2f}",
             f"  search failures {sum(map(search_failure, a))} -> {sum(map(search_failure, b))}: "
             f"{[r['seed'] for r in a if search_failure(r)]} -> {[r['seed'] for r in b if search_failure(r)]}",
             f"  CPU median {np.median([r['cpu_s'] for r in a]):.1f} -> {np.median([r['cpu_s'] for r in b]):.1f} s, "
             f"total {np.sum([r['cpu_s'] for r in a]):.0f} -> {np.sum([r['cpu_s'] for r in b]):.0f} s",
             f"  answers converged {_converged(a)} -> {_converged(b)}",
             f"  moved by more than 0.05 of the bound: {len(moved)}"]
    lines += [f"    seed {s}: {x:.2f} -> {y:.2f}" for s, x, y in moved]
    return lines + competing_lines(b)


def _converged(rows: list[dict]) -> str:
    """"n of m": the rows whose answer converged, of those recording it ("not recorded": none)."""
    have = [r["converged"] for r in rows if r.get("converged") is not None]
    return f"{sum(have)} of {len(have)}" if have else "not recorded"


def competing_lines(rows: list[dict]) -> list[str]:
    """Lines on the trials ``rows`` whose answer lists competing fits (diagnostics.competing_fits):
    how many among the search failures and among the others, with the RMS ratio to the bound of
    those listing and those not; [] where no row holds it (runs made before it was recorded)."""
    have = [r for r in rows if r.get("competing_fits") is not None]
    if not have:
        return []

    def ratio(group):
        if not group:
            return np.nan
        return _ratio(np.array([r["angle_rmse_deg"] for r in group]), np.array([r["crb_deg"] for r in group]))

    lines = ["  answers listing competing fits (diagnostics.competing_fits):"]
    for label, group in (("search failures", [r for r in have if search_failure(r)]),
                         ("the other trials", [r for r in have if not search_failure(r)])):
        listing = [r for r in group if r["competing_fits"]]
        lines.append(f"    {label}: {len(listing)} of {len(group)} (RMS ratio {ratio(listing):.2f} listing, "
                     f"{ratio([r for r in group if not r['competing_fits']]):.2f} not); seeds {[r['seed'] for r in listing]}")
    return lines


def main(argv=None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if "--" not in argv:
        raise SystemExit("usage: compare_runs.py BASE... -- NEW... [--scenario NAME]")
    cut = argv.index("--")
    parser = argparse.ArgumentParser()
    parser.add_argument("new", nargs="+", type=Path)
    parser.add_argument("--scenario", action="append", help="only these scenarios (default: every one in both)")
    args = parser.parse_args(argv[cut + 1:])
    base, new = _rows([Path(p) for p in argv[:cut]]), _rows(args.new)
    scenarios = args.scenario or sorted({name for name, _ in base} & {name for name, _ in new})
    for scenario in scenarios:
        print("\n".join(compare(base, new, scenario)))


if __name__ == "__main__":
    main()
