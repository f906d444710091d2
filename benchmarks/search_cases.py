"""The search's hard cases: benchmark seeds on which a part of ``--method ba``'s search mends a wrong
basin, each solved with the default options and with that part turned off.

Usage (single-thread BLAS, as the other benchmarks measure CPU):

    python benchmarks/search_cases.py --workers 2 --out benchmarks/RESULTS.md

The tests hold what the default does on these seeds (tests/estimate/test_bundle.py,
test_windows.py); this script shows what each part is for, which would double the tests' time.
Each row is one reconstruction (``artsfm.estimate.bundle.reconstruct_ba``, as the tests call it) of the benchmark's
scenario at that seed: its angle RMSE over the Cramer-Rao bound, the start its answer came from,
the p-value of its test against free links, and whether the row holds what the case says of it.
A case of two rows marked "cost" holds where the first row's answer costs no more over every track
(``bundle.charged_costs``) than the other's. The numbers depend on the machine's rounding (several
of these seeds take other paths under other BLAS kernels); the RESULTS section names the machine.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import multiprocessing
import platform
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_common import commit, fmt, write_section  # noqa: E402
from bundle_benchmark import SCENARIOS  # noqa: E402

SECTION = "## The search's hard cases: what each part of it mends"


@dataclass(frozen=True)
class Case:
    """One benchmark seed. variants: label -> (BundleOptions keywords, patch or None, check), where
    check is ("<", r) or (">", r) on the RMSE / CRB, or "cost" (see the module docstring)."""

    part: str
    scenario: str
    seed: int
    variants: dict = field(default_factory=dict)
    says: str = ""


DEFAULT = "default"
CASES = (
    Case("top-down starts where the test accepts the cheapest fit at a low p-value", "chain3-2px", 134,
         {DEFAULT: ({}, None, ("<", 1.5)), "top_down_where_doubtful off": ({"top_down_where_doubtful": False}, None, (">", 2.0))},
         "the fit of the links' own motions, accepted at p 0.03, is 11 deg off in joint 1"),
    Case("every link refitted through its joint where the fit is doubted", "chain3-2px", 161,
         {DEFAULT: ({}, None, ("<", 1.5)), "top_down_where_doubtful off": ({"top_down_where_doubtful": False}, None, (">", 5.0))},
         "accepted at p 0.086 with angle sigmas of 2.4 deg; link2's refit reaches the truth's basin"),
    Case("more top-down starts and refits adjusted in full where the fit is doubted", "chain3-2px", 168,
         {DEFAULT: ({}, None, ("<", 1.3)), "doubted_starts 2": ({"doubted_starts": 2}, None, (">", 3.0))},
         "the screens rank the top-down start of the truth's basin lower"),
    Case("the doubt at an F p-value below DOUBT_CERTAIN_P, whatever the angle sigmas", "chain3-2px", 114,
         {DEFAULT: ({}, None, ("<", 1.5)), "DOUBT_CERTAIN_P off": ({}, "no_certain_doubt", (">", 3.0))},
         "accepted at p 0.0011 (F p 0.003) with angle sigmas of 0.95 deg (under DOUBT_SIGMA), 18.8 deg off; "
         "doubted, a refit of a top-down fit reaches the truth's basin"),
    Case("the doubt where the test cannot be made", "sparse3", 26,
         {DEFAULT: ({}, None, ("<", 1.3)), "top_down_where_doubtful off": ({"top_down_where_doubtful": False}, None, (">", 3.0))},
         "3 tracks on each non-base link: no link can be fitted alone, so the test is never made"),
    Case("every link refitted where no fit passes the test", "missing40", 127,
         {DEFAULT: ({}, None, ("<", 1.5)), "no joint refits": ({}, "no_refits", (">", 2.0))},
         "no start gives a fit the test accepts; link2 refitted from a fit's own base and link1 poses"),
    Case("solved again without the outliers found", "outliers", 65,
         {"joint refits of sparse links only": ({}, "sparse_refits", ("<", 1.5)),
          "the same, again_without_outliers off": ({"again_without_outliers": False}, "sparse_refits", (">", 3.0))},
         "the first fit finds every outlier and both wrong labels but ends in a basin near the right one; it "
         "fails the test against free links, and refitting its dense links through their joints mends it as "
         "well, so both rows refit the sparse links only (none here), as the test does"),
    Case("the search made again doubted where the fit taken untested fails the test once grown", "outliers", 194,
         {DEFAULT: ({}, None, ("<", 2.0)), "not made again": ({}, "no_untested_doubt", (">", 5.0))},
         "the fit taken holds joint 1 rigid with 2 of link1's 12 tracks given points, so the test cannot be made "
         "on it; grown to every track it fails the test at p 5e-19; the search made again with its first fit "
         "doubted reaches the truth's basin"),
    Case("the top-down start where no start can be adjusted", "outliers", 133,
         {DEFAULT: ({}, None, ("<", 1.5)), "again_without_outliers off": ({"again_without_outliers": False}, None, (">", 1.5))},
         "link2's rigid fits are 150-180 deg off; only the top-down start gives a fit, which the search again mends"),
    Case("the whole sequence decides among a window's fits", "tracks-mid", 24,
         {DEFAULT: ({}, None, ("<", 1.5))},
         "the first fit of the window is in a wrong basin (4.1 times the bound over the sequence)"),
)


def _patched(patch):
    """Turn off the joint refits (no_refits), or leave them to the links of too few tracks to be
    fitted alone (sparse_refits: ``basins.refit_choices`` without the links the search asks for),
    or the doubt of a fit accepted at a low p-value whatever its sigmas (no_certain_doubt), or
    the search made again doubted where the fit taken untested fails the test once grown
    (no_untested_doubt: ``bundle``'s only use of ``_wrong_basin``)."""
    from artsfm.estimate import basins, bundle, bundle_search

    if patch == "no_untested_doubt":
        bundle._wrong_basin = lambda result: False
    elif patch == "no_certain_doubt":
        from artsfm.estimate import bundle_select

        bundle_select.DOUBT_CERTAIN_P = 0.0  # no p-value is below it
    elif patch == "no_refits":
        bundle_search.refit_choices = lambda *args: []
    elif patch == "sparse_refits":
        bundle_search.refit_choices = lambda *args: basins.refit_choices(*args[:5])


def run_variant(job):
    """One reconstruction: (case index, label) -> (case index, label, row dict, Result)."""
    index, label = job
    from artsfm.estimate.bundle_fit import BundleOptions
    from artsfm.estimate.crb import cramer_rao
    from artsfm.estimate.bundle import reconstruct_ba
    from artsfm.evaluate import evaluate
    from artsfm.simulate import SceneConfig, simulate_scene

    case = CASES[index]
    keywords, patch, _ = case.variants[label]
    _patched(patch)
    _, config, _ = SCENARIOS[case.scenario]
    config = SceneConfig(**config)
    scene = simulate_scene(config, case.seed)
    clock = time.process_time()
    result = reconstruct_ba(scene.observations, scene.camera, scene.tree, options=BundleOptions(**keywords))
    cpu = time.process_time() - clock
    bound = cramer_rao(scene.truth, scene.observations, scene.camera, scene.tree, config.noise_px)
    test = result.diagnostics.get("free_links_test") or {}
    row = {"ratio": evaluate(result, scene.truth).angle_rmse_deg / bound.angle_rmse_deg if result.ok else float("nan"),
           "initialization": result.diagnostics.get("initialization", result.message), "p": test.get("p_value"),
           "cpu": cpu}
    return index, label, row, result


def _holds(case, rows, results):
    """label -> whether that row holds its check."""
    out = {}
    for label, (_, _, check) in case.variants.items():
        if check == "cost":
            from artsfm.estimate.bundle import charged_costs
            from artsfm.simulate import SceneConfig, simulate_scene

            scene = simulate_scene(SceneConfig(**SCENARIOS[case.scenario][1]), case.seed)
            first, other = case.variants
            costs = charged_costs([results[first], results[other]], scene.observations, scene.camera, scene.tree)
            out[label] = bool(costs[0] <= costs[1] + 1e-6 * abs(costs[1]))
        else:
            op, bound = check
            ratio = rows[label]["ratio"]
            out[label] = bool(ratio < bound if op == "<" else ratio > bound)
    return out


def render(rows, results, cpu_note) -> str:
    lines = [SECTION, "",
             "Each part of the search below mends a wrong basin on one benchmark seed; the row turned off shows "
             "what the default would give without it. The tests hold the default rows. "
             f"Measured at {commit()} on {cpu_note}, with the command:", "",
             "    python benchmarks/search_cases.py --workers 2 --out benchmarks/RESULTS.md", "",
             "| part of the search | scenario, seed | run | RMSE / CRB | expected | holds | answer's start | test p | CPU (s) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for index, case in enumerate(CASES):
        if (index, next(iter(case.variants))) not in rows:
            continue
        held = _holds(case, {k: rows[index, k] for k in case.variants}, {k: results[index, k] for k in case.variants})
        for label, (_, _, check) in case.variants.items():
            r = rows[index, label]
            expected = "cost <= other's" if check == "cost" else f"{check[0]} {check[1]}"
            p = "n/a" if r["p"] is None else f"{r['p']:.2g}"
            lines.append(f"| {case.part} | {case.scenario} {case.seed} | {label} | {fmt(r['ratio'])} | {expected} "
                         f"| {'yes' if held[label] else '**no**'} | {r['initialization']} | {p} | {r['cpu']:.0f} |")
    lines += ["", "What each case is:", ""]
    lines += [f"- {case.scenario} seed {case.seed}: {case.says}." for index, case in enumerate(CASES)
              if (index, next(iter(case.variants))) in rows]
    return "\n".join(lines) + "\n"


def _machine() -> str:
    """The CPU's model name where Linux tells it, else the architecture; the cores and the versions."""
    import numpy as np

    name = platform.machine()
    try:
        name = next(line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                    if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return f"{name}, {os.cpu_count()} cores, Python {platform.python_version()}, NumPy {np.__version__}"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--workers", type=int, default=1, help="processes (one reconstruction each)")
    parser.add_argument("--out", default="-", help="RESULTS.md to write the section into, or - to print it")
    parser.add_argument("--cases", default=None, help="comma-separated scenario:seed to run (default all; with "
                        "--out -)")
    args = parser.parse_args(argv)
    chosen = None if args.cases is None else set(args.cases.split(","))
    if chosen is not None and args.out != "-":
        parser.error("--cases: the section holds every case; print a part with --out -")
    jobs = [(i, label) for i, case in enumerate(CASES) for label in case.variants
            if chosen is None or f"{case.scenario}:{case.seed}" in chosen]
    # a fresh process per job: a patched variant must not leak into the next job
    with multiprocessing.get_context("spawn").Pool(args.workers, maxtasksperchild=1) as pool:
        done = pool.map(run_variant, jobs, chunksize=1)
    rows = {(i, label): row for i, label, row, _ in done}
    results = {(i, label): result for i, label, _, result in done}
    text = render(rows, results, _machine())
    if args.out == "-":
        print(text)
    else:
        write_section(Path(args.out), SECTION, text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
