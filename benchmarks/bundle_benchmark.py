"""Bundle adjustment benchmark: Monte Carlo against the Cramer-Rao bound, the paper method and
the per-link OpenCV baseline, and the cost of the adjustment as the sequence grows.

Scenarios (``artsfm.simulate.simulate_scene``, 20 frames, reference frame 0, 12 tracks per link,
Gaussian noise 1 px unless said otherwise; see SCENARIOS):

  chain3-0.5px, chain3-1px, chain3-2px, chain3-4px   3-link chain at 0.5, 1, 2, 4 px
  chain8        8-link chain
  tree6         random branching tree of 6 links
  sparse3       3-link chain with 3 tracks on every non-base link (12 on the base)
  outliers      3-link chain, 10% of the observations uniform random pixels, 5% of the tracks
                labelled with a wrong link
  missing40     3-link chain, 40% of the observations outside the reference frame dropped
  static-base   3-link chain whose base does not move (no parallax on the base)
  tracks-mid    3-link chain, 24 tracks per link, each followed over a run of half the frames
  held-joint    3-link chain, each joint at rest over a run of half the frames
  still-joint   3-link chain whose end link's joint never turns (to be reported undetermined)

Each trial simulates one seeded scene and runs every method through ``artsfm.pipeline.reconstruct``
(where the pipeline refuses the input, the estimator itself, and the table says so). Errors:
joint-angle RMSE over all joints and all non-reference frames of the result whose angle is
observable (some point of a link the joint moves is seen in that frame), after the sign flip of
``artsfm.evaluate``; axis error from ``artsfm.evaluate``, averaged over the joints of a trial.
The bound is ``artsfm.estimate.crb.cramer_rao`` of the clean scene (true links, no outliers) at
the scenario's noise, over the same angles. Every ba trial is also adjusted from the true values
(an oracle, :func:`_oracle`): the maximum-likelihood fit in the truth's basin tells the
estimator's own error from the search's failures.

    python benchmarks/bundle_benchmark.py --trials 200 --seed 0 --workers 2 --out benchmarks/RESULTS.md

or in parts, rendered together (a trial in several parts is taken from the last one given; the
section says which commit measured which rows):

    python benchmarks/bundle_benchmark.py --trials 100 --seed 0 --json a.json --out -
    python benchmarks/bundle_benchmark.py --trials 100 --seed 100 --speed-trials 0 --json b.json --out -
    python benchmarks/bundle_benchmark.py --scenarios tracks-mid --trials 100 --speed-trials 0 --json c.json --out -
    python benchmarks/bundle_benchmark.py --from-json a.json b.json c.json
"""

from __future__ import annotations

import os

# Worker processes on the 2 cores: nested BLAS/OpenMP threads would oversubscribe them.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import datetime
import gzip
import multiprocessing
import platform
import shlex
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_common import commit, fmt, stat, write_section  # noqa: E402

SECTION = "## Bundle adjustment: Monte Carlo against the Cramer-Rao bound, the paper method and the per-link OpenCV baseline"
SECTION_PREFIX = "## Bundle adjustment"
METHODS = ("ba", "paper", "opencv")
# A trial whose angle RMSE exceeds this many times its own bound did not find the solution.
GROSS_FACTOR = 5.0

# name: (description, SceneConfig keyword arguments, target ratio of the ba RMSE to the bound)
SCENARIOS = {
    "chain3-0.5px": ("3-link chain, 0.5 px", dict(n_links=3, noise_px=0.5), 1.15),
    "chain3-1px": ("3-link chain, 1 px", dict(n_links=3, noise_px=1.0), 1.15),
    "chain3-2px": ("3-link chain, 2 px", dict(n_links=3, noise_px=2.0), 1.15),
    "chain3-4px": ("3-link chain, 4 px", dict(n_links=3, noise_px=4.0), 1.15),
    "chain8": ("8-link chain, 1 px", dict(n_links=8, noise_px=1.0), 1.15),
    "tree6": ("random branching tree of 6 links, 1 px", dict(n_links=6, topology="tree", noise_px=1.0), 1.15),
    "sparse3": ("3-link chain, 3 tracks on each non-base link (12 on the base), 1 px",
                dict(n_links=3, points_per_link=(12, 3, 3), noise_px=1.0), 1.15),
    "outliers": ("3-link chain, 1 px, 10% outlier observations, 5% wrongly labelled tracks",
                 dict(n_links=3, noise_px=1.0, outlier_fraction=0.10, mislabel_fraction=0.05), 1.3),
    "missing40": ("3-link chain, 1 px, 40% of the observations missing",
                  dict(n_links=3, noise_px=1.0, missing_fraction=0.4), 1.15),
    "static-base": ("3-link chain, 1 px, static base", dict(n_links=3, noise_px=1.0, static_base=True), 1.15),
    # beyond the list: what a tracker gives and an arm does
    "tracks-mid": ("3-link chain, 1 px, 24 tracks per link, each followed over a run of half the frames "
                   "(about a third of them seen in any frame)",
                   dict(n_links=3, points_per_link=24, track_lifetime=0.5, noise_px=1.0), 1.15),
    "held-joint": ("3-link chain, 1 px, each joint at rest over a run of half the frames",
                   dict(n_links=3, hold_fraction=0.5, noise_px=1.0), 1.15),
    "still-joint": ("3-link chain, 1 px, the end link's joint never turns: success reports it undetermined",
                    dict(n_links=3, still_joints=(2,), noise_px=1.0), 1.15),
}
SPEED_FRAMES = (50, 100, 200, 400)
SPEED_SMALL = ("3 links x 15 tracks/link x 20 frames", dict(n_links=3, points_per_link=15, n_frames=20, noise_px=1.0))


def _speed_config(n_frames: int) -> dict:
    return dict(n_links=6, points_per_link=30, n_frames=n_frames, noise_px=1.0)


# ---------------------------------------------------------------------------------------------
# One trial


def _reconstruct(method: str, scene, thorough: bool = False):
    """The method's Result and a note when the pipeline refused the input and the estimator ran
    (thorough: ba's thorough search, ``BundleOptions.top_down``)."""
    from artsfm.errors import InputError
    from artsfm.estimate.bundle import BundleOptions, reconstruct_ba
    from artsfm.pipeline import reconstruct

    thorough = thorough and method == "ba"
    try:
        return reconstruct(scene.observations, scene.camera, scene.tree, method=method, thorough=thorough), None
    except InputError as exc:
        note = f"pipeline refused: {exc}"
    if method == "ba":
        options = BundleOptions(top_down=thorough)
        return reconstruct_ba(scene.observations, scene.camera, scene.tree, options=options), note
    if method == "paper":
        from artsfm.estimate.paper import reconstruct_paper as run
    else:
        from artsfm.estimate.baseline import reconstruct_per_link_opencv as run
    return run(scene.observations, scene.camera, scene.tree), note


def _angle_errors(result, truth, ev, observable, bound_frames):
    """Signed angle errors (rad) of the result's observable non-reference angles, and the
    matching ``angles_std`` (NaN where absent): two (k,) arrays."""
    errs, stds = [], []
    common, rows_est, rows_true = np.intersect1d(result.frames, truth.frames, return_indices=True)
    rows_bound = np.searchsorted(bound_frames, common)
    keep = (common != truth.reference_frame) & (rows_bound < len(bound_frames))
    for j in truth.tree.joints:
        joint = ev.joint(truth.tree.names[j])
        if joint.status != "ok":
            continue
        i = result.tree.index(truth.tree.names[j])
        sign = -1.0 if joint.flipped else 1.0
        sel = keep & observable[np.minimum(rows_bound, len(bound_frames) - 1), j]
        e = sign * result.angles[rows_est[sel], i] - truth.angles[rows_true[sel], j]
        errs.append((e + np.pi) % (2 * np.pi) - np.pi)
        std = result.angles_std[rows_est[sel], i] if result.angles_std is not None else np.full(sel.sum(), np.nan)
        stds.append(std)
    if not errs:
        return np.zeros(0), np.zeros(0)
    return np.concatenate(errs), np.concatenate(stds)


def run_trial(job: tuple) -> dict:
    """One reconstruction of one scene, evaluated, with the scene's bound: a flat dict."""
    kind, name, method, seed, thorough = job
    import cv2

    from artsfm.estimate.crb import cramer_rao
    from artsfm.evaluate import evaluate
    from artsfm.simulate import SceneConfig, simulate_scene

    cv2.setNumThreads(1)
    config = SceneConfig(**(SCENARIOS[name][1] if kind == "mc" else
                            SPEED_SMALL[1] if name == "small" else _speed_config(int(name))))
    row = {"kind": kind, "scenario": name, "method": method, "seed": seed, "thorough": thorough, "cause": None,
           "message": "", "note": None, "angle_rmse_deg": np.nan, "axis_error_deg": np.nan, "crb_deg": np.nan,
           "crb_axis_deg": np.nan, "time_s": np.nan, "cpu_s": np.nan, "iterations": np.nan,
           "init_time_s": np.nan, "init_cpu_s": np.nan, "inside_1sigma": 0, "n_sigma": 0, "n_obs": 0}
    try:
        scene = simulate_scene(config, seed)
    except Exception as exc:  # the simulator could not draw the scene: not the method's failure
        row["cause"], row["message"] = "scene not simulated", f"{type(exc).__name__}: {exc}"
        return row
    row["n_obs"] = len(scene.observations.frame)
    if kind == "mc":
        bound = cramer_rao(scene.truth, scene.observations, scene.camera, scene.tree, config.noise_px)
        row["crb_deg"] = bound.angle_rmse_deg
        row["crb_axis_deg"] = float(np.nanmean(bound.axis_error_deg[1:]))

    start, start_cpu = time.perf_counter(), time.process_time()
    try:
        result, row["note"] = _reconstruct(method, scene, thorough)
    except Exception as exc:  # a crash is one failed trial, not a failed benchmark
        row["time_s"], row["cpu_s"] = time.perf_counter() - start, time.process_time() - start_cpu
        row["cause"], row["message"] = f"raised {type(exc).__name__}", str(exc)[:200]
        return row
    row["time_s"], row["cpu_s"] = time.perf_counter() - start, time.process_time() - start_cpu
    row["iterations"] = result.diagnostics.get("iterations", np.nan)
    row["converged"] = result.diagnostics.get("converged")
    # what the estimator saw of its own fit, to trace failures from the rows alone
    row["noise_px"] = result.diagnostics.get("noise_px")
    row["per_link_noise_px"] = result.diagnostics.get("per_link_noise_px")
    row["free_links_p"] = (result.diagnostics.get("free_links_test") or {}).get("p_value")
    row["initialization"] = result.diagnostics.get("initialization")
    competing = result.diagnostics.get("competing_fits")
    row["competing_fits"] = None if competing is None else len(competing)
    row["competing_chi2"] = competing[0]["chi2_above"] if competing else None
    if kind == "speed" and result.ok:
        _time_start(row, scene, result)
    if not result.ok:
        row["cause"], row["message"] = "status failed", result.message[:200]
        return row
    if kind == "speed":
        return row
    if config.outlier_fraction > 0 or config.mislabel_fraction > 0:
        row.update(_track_decisions(scene, result))
    ev = evaluate(result, scene.truth)
    err, std = _angle_errors(result, scene.truth, ev, bound.observable, bound.frames)
    ok_joints = [j for j in ev.joints if j.status == "ok"]
    held_turning = [j for j in ev.joints if j.status != "ok" and j.truth_turns]
    turned_still = [j for j in ev.joints if j.status == "spurious"]
    finite_err = err[np.isfinite(err)]
    row["angle_rmse_deg"] = float(np.degrees(np.sqrt(np.mean(finite_err**2)))) if finite_err.size else np.nan
    row["axis_error_deg"] = float(np.mean([j.axis_error_deg for j in ok_joints])) if ok_joints else np.nan
    finite = np.isfinite(std) & (std > 0) & np.isfinite(err)
    row["inside_1sigma"] = int(np.sum(np.abs(err[finite]) < std[finite]))
    row["n_sigma"] = int(finite.sum())
    if ev.missing_frames:
        row["cause"] = "frames missing"
        row["message"] = f"{len(ev.missing_frames)} frame(s) missing"
        failed = result.diagnostics.get("failed_frames") or []
        if failed:
            row["message"] += f": {failed[0]['reason']}"
    elif held_turning:
        row["cause"] = "joint undetermined"
        row["message"] = held_turning[0].reason[:200]
    elif turned_still:
        row["cause"] = "still joint turned"
        name = turned_still[0].link
        turn = np.degrees(np.ptp(result.angles[:, result.tree.index(name)]))
        row["message"] = f"joint {name} fitted turning by {turn:.1f} deg: {turned_still[0].reason}"[:200]
    elif finite_err.size < err.size:
        # status "ok" with NaN angles: the RMSE above is over the finite ones only
        row["cause"] = "NaN angles in an ok result"
        row["message"] = f"{err.size - finite_err.size} of {err.size} observable angles are NaN"
    if method == "ba":
        row.update(_oracle(scene, result, bound, held=row["cause"] == "joint undetermined"))
    return row


def _oracle(scene, result, bound, held: bool = False) -> dict:
    """The maximum-likelihood fit in the truth's basin (adjusted from the true values: an oracle
    no method has) and its charged cost against ba's over the tracks either keeps
    (``bundle.charged_costs``, as the search compares its fits). oracle_cost_below > 0: the
    truth's basin is cheaper (a search failure where that is by more than the noise and the fits
    differ, :func:`_oracle_summary`); <= 0: ba's answer is the better fit of the data (or the
    truth's own basin), and its error is the estimator's, not the search's.

    held: ba reports joints undetermined that the truth turns; the truth's fit is then adjusted
    again with those joints held rigid, and oracle_held_below (its charged cost below the
    turning one's) > 0 says the data do not show those turns from the truth either: the test of
    a turn, not the search, left them undetermined."""
    from artsfm.estimate.bundle import adjust, charged_costs
    from artsfm.evaluate import evaluate

    try:
        fit, _ = adjust(scene.truth, scene.observations, scene.camera, scene.tree)
        err, _ = _angle_errors(fit, scene.truth, evaluate(fit, scene.truth), bound.observable, bound.frames)
        fits = [result, fit] + ([_held_as(fit, result, scene)] if held else [])
        costs = charged_costs(fits, scene.observations, scene.camera, scene.tree)
    except Exception as exc:  # the oracle is a reference, not a trial: its failure is noted, not raised
        return {"oracle_rmse_deg": np.nan, "oracle_cost_below": np.nan, "oracle_note": f"{type(exc).__name__}: {exc}"[:200]}
    err = err[np.isfinite(err)]
    out = {"oracle_rmse_deg": float(np.degrees(np.sqrt(np.mean(err**2)))) if err.size else np.nan,
           "oracle_cost_below": float(costs[0] - costs[1])}
    if held:
        out["oracle_held_below"] = float(costs[1] - costs[2])
    return out


def _held_as(fit, result, scene):
    """``fit`` adjusted again with the joints ``result`` reports undetermined held rigid."""
    from dataclasses import replace

    from artsfm.estimate.bundle import adjust

    reasons = tuple(mine if mine is not None else theirs for mine, theirs in zip(result.joint_reason, fit.joint_reason))
    return adjust(replace(fit, joint_reason=reasons), scene.observations, scene.camera, scene.tree)[0]


def _track_decisions(scene, result) -> dict:
    """What became of the wrongly labelled tracks (their true link is the truth's) and of the
    observations the simulator replaced by random pixels. An observation counts as rejected where
    it is reported an outlier or its track has no point in the result."""
    obs = scene.observations
    true = dict(zip(scene.truth.point_tracks, np.asarray(scene.truth.point_links).tolist()))
    given = scene.tree.link_indices(obs.track_links)
    wrong = {t for t, g in zip(obs.track_ids, given) if t in true and true[t] != g}
    kept = dict(zip(result.point_tracks, np.asarray(result.point_links).tolist()))
    # left out and listed: as an outlier track, or as a point whose depth the data do not hold
    reported = set(result.diagnostics.get("outlier_tracks", [])) | set(result.diagnostics.get("depth_not_observable", []))
    ids = np.array(obs.track_ids, dtype=object)[obs.track]
    flagged = {(int(f), t) for f, t in result.diagnostics.get("outlier_observation_ids", [])}
    rejected = np.array([t not in kept or (int(f), t) in flagged for f, t in zip(obs.frame, ids)], bool)
    clean = ~scene.outlier & ~np.isin(ids, list(wrong))
    return {"labels_wrong": len(wrong), "labels_mended": sum(kept.get(t) == true[t] for t in wrong),
            "labels_reported": sum(t not in kept and t in reported for t in wrong),
            "labels_kept_wrong": sum(t in kept and kept[t] != true[t] for t in wrong),
            "outliers_injected": int(scene.outlier.sum()), "outliers_rejected": int(np.sum(scene.outlier & rejected)),
            "clean_observations": int(clean.sum()), "clean_rejected": int(np.sum(clean & rejected))}


def robustness_table(rows: list[dict]) -> str:
    """Per scenario with wrong labels or outliers: ba's decisions on them, summed over the trials."""
    lines = ["| scenario | trials | wrongly labelled tracks | on their true link | left out, reported "
             "| kept on a wrong link | left out, not reported | random-pixel observations rejected "
             "| clean observations rejected |", "|" + "---|" * 9]
    for name in dict.fromkeys(r["scenario"] for r in rows if "labels_wrong" in r and r["method"] == "ba"):
        mine = [r for r in rows if r["scenario"] == name and r["method"] == "ba" and "labels_wrong" in r]
        total = {k: sum(r[k] for r in mine) for k in mine[0] if k.startswith(("labels_", "outliers_", "clean_"))}
        lost = total["labels_wrong"] - total["labels_mended"] - total["labels_reported"] - total["labels_kept_wrong"]
        pct = lambda a, b: f"{total[a]} of {total[b]} ({100.0 * total[a] / max(total[b], 1):.1f}%)"  # noqa: E731
        lines.append(f"| {name} | {len(mine)} | {total['labels_wrong']} | {pct('labels_mended', 'labels_wrong')} "
                     f"| {total['labels_reported']} | {total['labels_kept_wrong']} | {lost} "
                     f"| {pct('outliers_rejected', 'outliers_injected')} | {pct('clean_rejected', 'clean_observations')} |")
    return "\n".join(lines) if len(lines) > 2 else "no trial with wrong labels or outliers"


def _time_start(row: dict, scene, result) -> None:
    """The start alone, timed again to split the time of the adjustment over all frames from it:
    on a sequence solved on keyframes, that solve (its starts and adjustment); else the
    closed-form initialization."""
    from artsfm.estimate.bundle import reconstruct_ba
    from artsfm.estimate.initialize import initialize
    from artsfm.estimate.keyframes import in_frames

    keys = result.diagnostics.get("keyframes")
    t, t_cpu = time.perf_counter(), time.process_time()
    if keys:
        keyed = reconstruct_ba(in_frames(scene.observations, np.asarray(keys)), scene.camera, scene.tree)
        row["init_iterations"] = keyed.diagnostics.get("iterations", 0)
    else:
        initialize(scene.observations, scene.camera, scene.tree, None)
        row["init_iterations"] = 0
    row["init_time_s"] = time.perf_counter() - t
    row["init_cpu_s"] = time.process_time() - t_cpu
    row["keyframes"] = len(keys) if keys else 0
    row["initialization"] = result.diagnostics.get("initialization")


# ---------------------------------------------------------------------------------------------
# Summaries


def _rms(values) -> float:
    return stat(values, lambda v: np.sqrt(np.mean(v**2)))


def _ratio_interval(rmse, crb, resamples: int = 2000) -> tuple[float, float]:
    """68% interval of the RMS ratio over the trials, by resampling the trials (bootstrap,
    seeded): the Monte Carlo uncertainty of a ratio over 200 trials, to which a few gross
    trials contribute most of the spread."""
    if len(rmse) < 2:
        return np.nan, np.nan
    pick = np.random.default_rng(0).integers(0, len(rmse), (resamples, len(rmse)))
    ratios = np.sqrt(np.mean(rmse[pick] ** 2, axis=1) / np.mean(crb[pick] ** 2, axis=1))
    lo, hi = np.percentile(ratios, [16.0, 84.0])
    return float(lo), float(hi)


def summarize(rows: list[dict], scenarios) -> dict:
    out = {}
    for name in scenarios:
        for method in METHODS:
            mine = [r for r in rows if r["kind"] == "mc" and r["scenario"] == name and r["method"] == method]
            if not mine:
                continue
            col = {k: np.array([r[k] for r in mine], dtype=np.float64) for k in
                   ("angle_rmse_deg", "axis_error_deg", "crb_deg", "crb_axis_deg", "time_s", "cpu_s", "iterations")}
            causes: dict[str, int] = {}
            messages: list[str] = []
            for r in mine:
                if r["cause"]:
                    causes[r["cause"]] = causes.get(r["cause"], 0) + 1
                    text = f"{r['cause']}: {r['message']}" if r["message"] else r["cause"]
                    if text not in messages:
                        messages.append(text)
            notes = sorted({r["note"].split(";")[0] for r in mine if r["note"]})
            rmse, crb = col["angle_rmse_deg"], col["crb_deg"]
            has = np.isfinite(rmse) & np.isfinite(crb)
            gross = int(np.sum(has & (rmse > GROSS_FACTOR * crb)))
            success = sum(1 for r in mine if r["cause"] is None)
            flagged = [r["converged"] for r in mine if r.get("converged") is not None]  # rows before it: none
            inside = sum(r["inside_1sigma"] for r in mine)
            n_sigma = sum(r["n_sigma"] for r in mine)
            good = [r for r in mine if np.isfinite(r["angle_rmse_deg"]) and np.isfinite(r["crb_deg"])
                    and r["angle_rmse_deg"] <= GROSS_FACTOR * r["crb_deg"]]
            inside_good = sum(r["inside_1sigma"] for r in good)
            n_sigma_good = sum(r["n_sigma"] for r in good)
            out[name, method] = {
                "trials": len(mine), "success": success,
                "converged": (sum(flagged), len(flagged)),
                "held_by_data": (sum(r.get("oracle_held_below", 0.0) > 0.0 for r in mine),
                                 sum("oracle_held_below" in r for r in mine)),
                "simulated": sum(1 for r in mine if r["cause"] != "scene not simulated"),
                "with_angles": int(np.sum(np.isfinite(rmse))), "gross": gross,
                "causes": causes, "messages": messages, "notes": notes,
                "rmse_median": stat(rmse, np.median), "rmse_mean": stat(rmse, np.mean),
                "axis_median": stat(col["axis_error_deg"], np.median),
                "crb_median": stat(crb, np.median), "crb_axis_median": stat(col["crb_axis_deg"], np.median),
                "ratio_rms": _rms(rmse[has]) / _rms(crb[has]) if has.any() else np.nan,
                "ratio_interval": _ratio_interval(rmse[has], crb[has]),
                "ratio_rms_good": (_rms(rmse[has & (rmse <= GROSS_FACTOR * crb)])
                                   / _rms(crb[has & (rmse <= GROSS_FACTOR * crb)])) if (has & (rmse <= GROSS_FACTOR * crb)).any() else np.nan,
                "ratio_median": stat(rmse[has] / crb[has], np.median),
                "time_median": stat(col["time_s"], np.median), "cpu_median": stat(col["cpu_s"], np.median),
                "iter_median": stat(col["iterations"], np.median),
                "inside": inside / n_sigma if n_sigma else np.nan, "n_sigma": n_sigma,
                "inside_good": inside_good / n_sigma_good if n_sigma_good else np.nan,
                "n_sigma_good": n_sigma_good,
                "rmse": rmse, "seeds": np.array([r["seed"] for r in mine]),
            }
            if method == "ba":
                out[name, method].update(_oracle_summary(mine))
    return out


def search_failure(row: dict) -> bool:
    """Whether the trial ``row`` (with its oracle, :func:`_oracle`) is a search failure: the
    truth's basin cheaper than ba's fit by more than the noise variance, and another basin (the
    two RMSEs differ by more than half the bound); False where it has no oracle."""
    below, oracle = row.get("oracle_cost_below", np.nan), row.get("oracle_rmse_deg", np.nan)
    return bool(below > (row.get("noise_px") or 1.0) ** 2 and abs(row["angle_rmse_deg"] - oracle) > 0.5 * row["crb_deg"])


def _oracle_summary(rows: list[dict]) -> dict:
    """The oracle's numbers over the trials that have them (:func:`_oracle`): its RMSE / CRB
    (RMS over trials), the search failures (the truth's basin cheaper than ba's fit by more
    than the noise variance, one unit of chi-square, and another basin: the two RMSEs differ
    by more than half the bound; fits of one basin differ in cost by the tracks they keep) and
    ba's RMSE / CRB had the search found the truth's basin in those."""
    have = [r for r in rows if np.isfinite(r.get("oracle_rmse_deg", np.nan)) and np.isfinite(r["angle_rmse_deg"])
            and np.isfinite(r["crb_deg"]) and np.isfinite(r.get("oracle_cost_below", np.nan))]
    if not have:
        return {"oracle_trials": 0, "oracle_ratio_rms": np.nan, "search_failures": 0, "mended_ratio_rms": np.nan}
    crb = np.array([r["crb_deg"] for r in have])
    oracle = np.array([r["oracle_rmse_deg"] for r in have])
    missed = np.array([search_failure(r) for r in have])
    mended = np.where(missed, oracle, [r["angle_rmse_deg"] for r in have])
    return {"oracle_trials": len(have), "oracle_ratio_rms": _rms(oracle) / _rms(crb),
            "search_failures": int(missed.sum()), "mended_ratio_rms": _rms(mended) / _rms(crb)}


def main_table(summary: dict) -> str:
    head = ("| scenario | method | success | gross (RMSE > 5 x CRB) | angle RMSE median / mean (deg) "
            "| axis error median (deg) | CRB angle RMSE median (deg) | CRB axis median (deg) "
            "| RMSE / CRB, RMS over trials (all / without gross) | RMSE / CRB per trial, median "
            "| time median wall / CPU (s) | BA iterations median |")
    lines = [head, "|" + "---|" * 12]
    for (name, method), s in summary.items():
        lines.append(
            f"| {name} | {method} | {s['success']}/{s['trials']} ({100.0 * s['success'] / max(s['trials'], 1):.1f}%) "
            f"| {s['gross']}/{s['with_angles']} | {fmt(s['rmse_median'], 3)} / {fmt(s['rmse_mean'], 3)} "
            f"| {fmt(s['axis_median'], 3)} | {fmt(s['crb_median'], 3)} | {fmt(s['crb_axis_median'], 3)} "
            f"| {fmt(s['ratio_rms'], 3)} / {fmt(s['ratio_rms_good'], 3)} | {fmt(s['ratio_median'], 3)} "
            f"| {fmt(s['time_median'], 3)} / {fmt(s['cpu_median'], 3)} | {fmt(s['iter_median'], 0)} |")
    return "\n".join(lines)


def _paired(a: dict, b: dict):
    """Per-seed angle RMSE of two methods over the seeds where both have one."""
    common, ia, ib = np.intersect1d(a["seeds"], b["seeds"], return_indices=True)
    x, y = a["rmse"][ia], b["rmse"][ib]
    ok = np.isfinite(x) & np.isfinite(y)
    return x[ok], y[ok]


def _converged_note(ba: dict) -> str:
    """Of the trials whose rows record it, how many ended with the last adjustment converged,
    and of those with a joint undetermined that the truth turns, how many the truth's fit holds
    rigid too (:func:`_oracle`)."""
    converged, recorded = ba.get("converged", (0, 0))
    by_data, held = ba.get("held_by_data", (0, 0))
    notes = ([f"converged: {converged}/{recorded}"] if recorded else []) + (
        [f"undetermined from the truth too: {by_data} of {held} trials with a turning joint undetermined"] if held else [])
    return f" ({'; '.join(notes)})" if notes else ""


def target_table(summary: dict, scenarios) -> str:
    head = ("| scenario | ba / CRB (RMS) | its 68% interval (bootstrap over the trials) | target | met "
            "| ba success | ba <= paper (paired trials) "
            "| paper / ba RMSE, median of paired ratios | opencv / ba RMSE, median of paired ratios "
            "| ba errors inside 1 sigma (all trials / without gross) "
            "| ML from the truth / CRB (oracle, RMS) | search failures (truth's basin cheaper) "
            "| ba / CRB had the search found it |")
    lines = [head, "|" + "---|" * 13]
    for name in scenarios:
        if (name, "ba") not in summary:
            continue
        ba = summary[name, "ba"]
        target = SCENARIOS[name][2]
        lo, hi = ba["ratio_interval"]
        cells = [name, fmt(ba["ratio_rms"], 3), f"{fmt(lo, 3)} - {fmt(hi, 3)}", f"<= {target:g}",
                 "yes" if ba["ratio_rms"] <= target else "no",
                 f"{100.0 * ba['success'] / max(ba['trials'], 1):.1f}%" + _converged_note(ba)]
        for other in ("paper", "opencv"):
            if (name, other) not in summary:
                cells += ["n/a"] if other == "paper" else []
                cells += ["n/a"]
                continue
            x, y = _paired(ba, summary[name, other])
            if other == "paper":
                cells.append(f"{int(np.sum(x <= y))}/{len(x)}" if len(x) else "n/a (paper has no angles)")
            cells.append(f"{fmt(float(np.median(y / x)), 2)} ({len(x)} trials)" if len(x) else "n/a")
        cells.append(f"{fmt(100.0 * ba['inside'], 1)}% of {ba['n_sigma']} / "
                     f"{fmt(100.0 * ba['inside_good'], 1)}% of {ba['n_sigma_good']}")
        if ba["oracle_trials"]:
            cells += [f"{fmt(ba['oracle_ratio_rms'], 3)} ({ba['oracle_trials']} trials)",
                      f"{ba['search_failures']}/{ba['oracle_trials']}", fmt(ba["mended_ratio_rms"], 3)]
        else:
            cells += ["n/a", "n/a", "n/a"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def failure_lines(summary: dict) -> str:
    lines = []
    for (name, method), s in summary.items():
        bits = []
        if s["causes"]:
            counts = ", ".join(f"{k}: {v}" for k, v in sorted(s["causes"].items()))
            first = "; ".join(f"\"{m}\"" for m in s["messages"][:3])
            bits.append(f"{counts}. First messages: {first}")
        if s["notes"]:
            bits.append("note: " + "; ".join(s["notes"]) + " (the estimator was run directly)")
        if bits:
            lines.append(f"- **{name} / {method}**: " + " ".join(bits))
    return "\n".join(lines) or "- none"


def speed_table(rows: list[dict]):
    """Markdown table, and per size: frames, observations, median wall, median CPU."""
    sizes = [("small", SPEED_SMALL[0], 20)] + [(str(f), f"6 links x 30 tracks/link x {f} frames", f) for f in SPEED_FRAMES]
    head = ("| problem | observations | trials | ok | wall time median (s) | CPU time median / max (s) "
            "| keyframes | of which the start, median CPU (s) | BA iterations median, all (on all frames) "
            "| (CPU - start) / iteration on all frames, median (s) | initialization used |")
    lines = [head, "|" + "---|" * 11]
    points = []
    for key, label, frames in sizes:
        mine = [r for r in rows if r["kind"] == "speed" and r["scenario"] == key]
        if not mine:
            continue
        ok = [r for r in mine if r["cause"] is None]
        wall = stat([r["time_s"] for r in mine], np.median)
        cpu = stat([r["cpu_s"] for r in mine], np.median)
        cpu_max = stat([r["cpu_s"] for r in mine], np.max)
        init = stat([r["init_cpu_s"] for r in mine], np.median)
        inits = sorted({str(r.get("initialization")) for r in mine if r.get("initialization")})
        after = [r["iterations"] - r.get("init_iterations", 0) for r in mine]
        per_iter = stat([(r["cpu_s"] - r["init_cpu_s"]) / n for r, n in zip(mine, after)
                         if n and np.isfinite(n)], np.median)
        keys = sorted({r.get("keyframes", 0) for r in mine})
        lines.append(f"| {label} | {int(np.median([r['n_obs'] for r in mine]))} | {len(mine)} | {len(ok)} "
                     f"| {fmt(wall, 3)} | {fmt(cpu, 3)} / {fmt(cpu_max, 3)} "
                     f"| {', '.join(str(k) if k else '-' for k in keys)} "
                     f"| {fmt(init, 3)} | {fmt(stat([r['iterations'] for r in mine], np.median), 0)} "
                     f"({fmt(stat(after, np.median), 0)}) | {fmt(per_iter, 4)} | {', '.join(inits) or 'n/a'} |")
        if key != "small":
            points.append((frames, wall, cpu, init))
    return "\n".join(lines), points


def plot_scaling(points, path: Path) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if len(points) < 2:
        return "too few sizes for a plot"
    f, wall, cpu, init = (np.array(v, dtype=np.float64) for v in zip(*points))
    slope = np.polyfit(np.log(f), np.log(cpu), 1)[0]
    fig, ax = plt.subplots(figsize=(6, 4.2))
    ax.loglog(f, wall, "o-", label="wall time (median)")
    ax.loglog(f, cpu, "s-", label="CPU time (median)")
    if np.isfinite(init).all():
        ax.loglog(f, init, "^--", label="of which the start (CPU)")
    ax.loglog(f, cpu[0] * f / f[0], ":", color="grey", label="linear in frames")
    ax.axhline(5.0, color="red", lw=0.8, ls="--", label="target at 200 frames: 5 s")
    ax.set_xlabel("frames (6-link chain, 30 tracks per link)")
    ax.set_ylabel("seconds per reconstruction")
    ax.set_title(f"artsfm --method ba: cost vs frames (CPU slope {slope:.2f} in log-log)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return f"log-log slope of the CPU time against the number of frames: {slope:.2f} (1 = linear)"


def _save_run(args, rows: list[dict], elapsed_s: float, code: str) -> None:
    """The rows to ``args.json`` (gzipped where it ends .gz), as :func:`_load_run` reads them."""
    saved = {"command": args.commands[0], "commit": code, "elapsed_s": elapsed_s, "rows": rows}
    text = json.dumps(saved, default=lambda o: o.item() if hasattr(o, "item") else str(o), indent=0)
    args.json.write_bytes(gzip.compress(text.encode()) if args.json.suffix == ".gz" else text.encode())


def _load_run(path: Path) -> dict:
    """A run saved by --json (gzipped where it ends .gz)."""
    return json.loads(gzip.decompress(path.read_bytes()) if path.suffix == ".gz" else path.read_text())


def _saved_runs(args):
    """Rows, summed wall time and code note of the runs saved in ``args.from_json``; the trial
    counts and first seed of ``args`` set to what they hold, and their commands to ``args.commands``.

    A trial (kind, scenario, method, seed) saved by several runs is taken from the last one
    given, so a scenario can be measured again after a change that touched only it. Runs of
    different commits are rendered together with the note saying which commit measured which
    rows: the reader, not this script, judges whether the code between them differs where
    those rows go (``git diff``)."""
    runs = [_load_run(path) for path in args.from_json]
    taken = {}  # (kind, scenario, method, seed): (run index, row)
    for k, run in enumerate(runs):
        for row in run["rows"]:
            taken[row["kind"], row["scenario"], row["method"], row["seed"]] = (k, row)
    rows = [row for _, row in taken.values()]
    seeds = [row["seed"] for row in rows if row["kind"] == "mc"]
    per_method = {m: max((sum(1 for r in rows if r["kind"] == "mc" and r["method"] == m and r["scenario"] == name)
                          for name in SCENARIOS), default=0) for m in METHODS}
    args.trials, args.paper_trials = per_method["ba"], per_method["paper"]
    args.seed = min(seeds) if seeds else args.seed
    args.speed_trials = max((sum(1 for r in rows if r["kind"] == "speed" and r["scenario"] == str(f))
                             for f in SPEED_FRAMES), default=0)
    args.commands = [run["command"] for run in runs]
    commits = [run["commit"] for run in runs]
    if len(set(commits)) == 1:
        code = commits[0]
    else:
        used = {}  # commit: the rows it measured
        for k, row in taken.values():
            used.setdefault(commits[k], []).append(row)
        code = ", ".join(f"{c} ({_measured(u)})" for c, u in used.items())
    return rows, sum(run["elapsed_s"] for run in runs), code


def _measured(rows: list[dict]) -> str:
    """What ``rows`` hold, for the code note: e.g. "seeds 0-99 of chain3-1px, chain8; seeds 0-49,
    100-149 of tracks-mid; the speed section"."""
    seeds = {}  # scenario: its seeds
    for row in rows:
        if row["kind"] == "mc":
            seeds.setdefault(row["scenario"], set()).add(row["seed"])
    by_span = {}  # "0-49, 100-149": scenarios
    for name in SCENARIOS:
        if name in seeds:
            s = np.array(sorted(seeds[name]))
            breaks = np.nonzero(np.diff(s) > 1)[0]
            firsts, lasts = s[np.r_[0, breaks + 1]], s[np.r_[breaks, len(s) - 1]]
            by_span.setdefault(", ".join(f"{a}-{b}" if b > a else f"{a}" for a, b in zip(firsts, lasts)), []).append(name)
    parts = [f"seeds {span} of {', '.join(names)}" for span, names in by_span.items()]
    if any(row["kind"] == "speed" for row in rows):
        parts.append("the speed section")
    return "; ".join(parts)


# ---------------------------------------------------------------------------------------------
# RESULTS.md


def _code_note(start: str, end: str) -> str:
    """The commit the run measured; the workers import the package once, at their first trial, so
    the code is that of the start even when commits land during the run."""
    if start == end:
        return start
    try:
        changed = subprocess.run(["git", "diff", "--name-only", start.split()[0], end.split()[0], "--", "src"],
                                 capture_output=True, text=True, cwd=Path(__file__).resolve().parent,
                                 check=True).stdout.split()
    except (OSError, subprocess.CalledProcessError):
        changed = ["(unknown)"]
    if not changed:
        return f"{start} (commits during the run changed nothing under src/)"
    return (f"{start} (the workers' code; commits during the run, up to {end}, changed "
            f"{', '.join(changed)}, which the workers had already imported)")


def section(args, scenarios, summary: dict, tables: dict, elapsed_s: float, load, code: str) -> str:
    import cv2

    command = "`; `".join(args.commands)
    described = "\n".join(f"- **{k}**: {SCENARIOS[k][0]}" for k in scenarios)
    paper_trials = args.paper_trials if args.paper_trials is not None else args.trials
    trials_note = ""
    fewer = [f"{name}: {ba['trials']}" for (name, method), ba in summary.items() if method == "ba" and ba["trials"] < 200]
    fewer_paper = [f"{name}: {s['trials']}" for (name, method), s in summary.items()
                   if method == "paper" and s["trials"] < paper_trials]
    if fewer or paper_trials < args.trials:
        per_scenario = (f"{args.trials} seeded trials of ba and opencv per scenario"
                        + (f" ({'; '.join(fewer)})" if fewer and args.trials >= 200 else ""))
        trials_note = (f"\n**Fewer trials than the issue's 200 per scenario**: {per_scenario} and {paper_trials} "
                       + (f"({'; '.join(fewer_paper)}) " if fewer_paper else "")
                       + "of the paper method (its reconstructions take several seconds each); the statistics below "
                       "carry the matching Monte Carlo uncertainty.\n")
    return f"""{SECTION}

Command: `{command}`
Date: {datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")}; commit {code}
Machine: {platform.machine()}, {os.cpu_count()} cores, {args.workers} worker processes (one BLAS thread each),
Python {platform.python_version()}, NumPy {np.__version__}, OpenCV {cv2.__version__}; wall time {elapsed_s:.0f} s;
load average {load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f} (1 / 5 / 15 min) at the end.
{trials_note}
Scenes: `artsfm.simulate.simulate_scene` with the defaults (20 frames, 12 tracks per link, fx 800 px
on 1280 x 960, object at depth 5, joint angles up to 40 deg, base rotation up to 15 deg) except:

{described}

Seeds {args.seed}.. (trial i uses seed {args.seed} + i for every method, so the methods see the same
scenes). Every method runs through `artsfm.pipeline.reconstruct(..., method=...)` from its own
initialization (no ground truth).

- **success**: status "ok", every frame of the truth in the result, every joint the truth turns
  determined and every one it does not (still-joint) reported undetermined, and
  every observable angle a number (a trial that fails any of these is counted with its cause below;
  its RMSE, over the finite angles, stays in the error columns). "converged" counts the trials
  whose answer's last Levenberg-Marquardt run met its stopping test (`diagnostics["converged"]`)
  instead of ending at its iteration cap, among those whose rows record it (rows before
  2026-12-17 do not). "undetermined from the truth too" counts, of the trials where ba reports
  undetermined a joint the truth turns, those where the truth's own fit with those joints held
  rigid is charged less than turning them, as the search charges its fits (`bundle.charged_costs`):
  the data do not show the turn at the test's level (`sparse_links.TURN_SIGNIFICANCE`), whichever
  start the search had (rows before 2026-12-18 do not record it).
- **angle RMSE** of a trial: over all joints and the non-reference frames of the result, only the
  angles that are observable at all (some point of a link the joint moves is seen in that frame;
  links that leave the image make a few angles of the 8-link chain unobservable), after the sign
  flip of `artsfm.evaluate`. Median / mean over the trials that produced angles (unsuccessful ones
  by missing frames included).
- **CRB**: `artsfm.estimate.crb.cramer_rao`, the Cramer-Rao bound of the angle RMSE over the same
  angles: inverse Fisher information of the reprojection model at the true parameters, all
  parameters unknown (base poses, joint lines, angles, points), reference frame and scale gauge
  removed, at the scenario's noise. It is the bound of the clean scene: for "outliers" the same
  observation rows at their true positions and links (the issue's "clean bound").
- **RMSE / CRB (RMS over trials)**: sqrt(mean over trials of RMSE^2) / sqrt(mean over trials of
  CRB^2), over the trials with angles; "without gross" leaves out trials whose RMSE exceeds
  {GROSS_FACTOR:g} x their CRB (the adjustment ended in a wrong basin). The per-trial median of
  RMSE / CRB is the column after it. Its 68% interval in the targets' table resamples the
  trials (2000 bootstrap draws): a ratio over 200 trials moves by that much with other seeds,
  mostly through its few gross trials.
- **ba errors inside 1 sigma**: fraction of |angle error| < `angles_std` over all trials, frames
  and joints of ba (Gaussian calibration: 68.3%), and the same without the gross trials.
- **time**: one reconstruction, wall (`time.perf_counter`) and CPU of the worker process
  (`time.process_time`); BA iterations: `diagnostics["iterations"]` (all Levenberg-Marquardt runs).

{tables["main"]}

Targets of the issue (ba / CRB: <= 1.15 on the clean Gaussian scenarios, <= 1.3 with outliers and
wrong labels against the clean bound; never worse than the paper method; >= 10 x lower angle RMSE
than the OpenCV baseline; >= 99% of the trials converged):

{tables["targets"]}

Failures and notes (counts, then the first distinct messages):

{tables["failures"]}

Wrong labels and outliers (ba, summed over the trials of the scenarios that have them; successful
trials only). A track is "on its true link" where the result has its point on the link the
simulator put it on; "left out, reported" where it has no point and is in
`diagnostics.outlier_tracks` or `diagnostics.depth_not_observable`. An observation counts as rejected where it is in
`diagnostics.outlier_observation_ids` or its track has no point; "clean" observations are those
neither replaced by a random pixel nor of a wrongly labelled track.

{tables["robust"]}

### Speed: cost as the sequence grows

`reconstruct(..., method="ba")` on 6-link chains with 30 tracks per link (1 px), {args.speed_trials}
trials per size run in the same {args.workers}-worker pool (each solve single-threaded), and the issue's
small problem. Times include the initialization. Sequences longer than 20 frames are solved on 20
keyframes first (`BundleOptions.keyframes`), and that solution adjusted over all frames; "of which
the start" is the CPU time of that keyframe solve (its starts and adjustment), timed again alone on
the keyframes, and for the small problem that of the closed-form initialization
(`artsfm.estimate.initialize.initialize`) alone. The iterations in brackets, and the time per
iteration, are those after the start (for the small problem the start has none of its own: the
adjustments' iterations are all of them). Judge the speed by the CPU times: wall times include waiting for the cores
whenever other jobs share the machine (see the load average above). A sequence whose fit the test
against free links passes at a low p-value (`bundle_select.DOUBT_P`: about one in ten of the correct fits)
gets the top-down starts too, several times the CPU: the maximum shows it where one is among the trials.
Plot: `benchmarks/ba_scaling.png`.

{tables["speed"]}

{tables["slope"]}

Targets: 20 frames x 3 links x 15 tracks per link under 0.2 s; 200 frames x 6 links x 30 tracks per
link under 5 s; cost linear in the number of frames.
"""


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--trials", type=int, default=200, help="seeded trials per scenario (ba and opencv)")
    parser.add_argument("--paper-trials", type=int, default=None,
                        help="trials of the paper method per scenario (default: --trials)")
    parser.add_argument("--methods", default=",".join(METHODS),
                        help="comma-separated methods of the Monte Carlo trials (default all): " + ", ".join(METHODS))
    parser.add_argument("--seed", type=int, default=0, help="seed of the first trial")
    parser.add_argument("--workers", type=int, default=2, help="worker processes")
    parser.add_argument("--scenarios", default=",".join(SCENARIOS),
                        help="comma-separated scenario names (default all): " + ", ".join(SCENARIOS))
    parser.add_argument("--speed-trials", type=int, default=3, help="trials per size of the speed section (0: skip)")
    parser.add_argument("--thorough", action="store_true",
                        help="ba with its thorough search (reconstruct(..., thorough=True): BundleOptions.top_down)")
    parser.add_argument("--json", type=Path, default=None,
                        help="also write every trial's row to this JSON file (gzipped where it ends in .gz); "
                             "rewritten every 50 trials, so an interrupted run keeps the trials it finished")
    parser.add_argument("--out", type=Path, default=Path(__file__).with_name("RESULTS.md"),
                        help="Markdown file whose bundle adjustment section is replaced ('-': write nothing)")
    parser.add_argument("--from-json", type=Path, nargs="+", default=None,
                        help="render the tables from the rows of earlier runs (their --json files; e.g. trials "
                             "0-99 and 100-199 run apart; a trial in several is taken from the last) instead of "
                             "running trials")
    parser.add_argument("--trials-of", type=Path, nargs="+", default=None,
                        help="run the Monte Carlo trials (scenario, method, seed) of these saved runs (--json), of "
                             "the scenarios --scenarios names, instead of --trials from --seed: a change that can "
                             "touch only some trials (those a rule picks) is measured on them")
    args = parser.parse_args(argv)
    scenarios = [s.strip() for s in args.scenarios.split(",") if s.strip()]
    unknown = [s for s in scenarios if s not in SCENARIOS]
    if unknown:
        parser.error(f"unknown scenario(s) {', '.join(unknown)}; choose from {', '.join(SCENARIOS)}")
    paper_trials = args.trials if args.paper_trials is None else args.paper_trials
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    if not methods or [m for m in methods if m not in METHODS]:
        parser.error(f"--methods {args.methods!r}: name one or more of {', '.join(METHODS)}")

    jobs = []
    for f in reversed(SPEED_FRAMES):  # the longest first, for the balance of the pool
        jobs += [("speed", str(f), "ba", args.seed + i, args.thorough) for i in range(args.speed_trials)]
    jobs += [("speed", "small", "ba", args.seed + i, args.thorough)
             for i in range(args.speed_trials and max(args.speed_trials, 5))]
    if args.trials_of:
        listed = {(row["scenario"], row["method"], row["seed"]) for path in args.trials_of
                  for row in _load_run(path)["rows"] if row["kind"] == "mc" and row["scenario"] in scenarios
                  and row["method"] in methods}
        jobs += [("mc", name, method, seed, args.thorough) for name, method, seed in sorted(listed)]
    else:
        for i in range(args.trials):
            for name in scenarios:
                for method in methods:
                    if method == "paper" and i >= paper_trials:
                        continue
                    jobs.append(("mc", name, method, args.seed + i, args.thorough))
    args.commands = ["python benchmarks/bundle_benchmark.py " + " ".join(shlex.quote(a) for a in sys.argv[1:])]
    if args.from_json:
        rows, elapsed, code = _saved_runs(args)
        scenarios = [name for name in SCENARIOS if any(r["kind"] == "mc" and r["scenario"] == name for r in rows)]
    else:
        start = time.perf_counter()
        rows = []
        commit_start = commit()
        with multiprocessing.Pool(args.workers) as pool:
            for k, row in enumerate(pool.imap_unordered(run_trial, jobs, chunksize=1), 1):
                rows.append(row)
                if k % 50 == 0 or k == len(jobs):
                    print(f"  {k}/{len(jobs)} reconstructions, {time.perf_counter() - start:.0f} s", file=sys.stderr,
                          flush=True)
                    if args.json and k < len(jobs):  # an interrupted run keeps the trials it finished
                        _save_run(args, rows, time.perf_counter() - start, commit_start)
        elapsed = time.perf_counter() - start
        code = _code_note(commit_start, commit())
    if args.json:
        _save_run(args, rows, elapsed, code)

    summary = summarize(rows, scenarios)
    speed, points = speed_table(rows)
    slope = plot_scaling(points, Path(__file__).with_name("ba_scaling.png")) if points else "speed section skipped"
    tables = {"main": main_table(summary), "targets": target_table(summary, scenarios),
              "failures": failure_lines(summary), "robust": robustness_table(rows), "speed": speed, "slope": slope}
    print(tables["main"], tables["targets"], tables["failures"], tables["robust"], tables["speed"], tables["slope"],
          sep="\n\n")
    if str(args.out) != "-":
        write_section(args.out, SECTION_PREFIX, section(args, scenarios, summary, tables, elapsed, os.getloadavg(), code))
    return 0


if __name__ == "__main__":
    sys.exit(main())
