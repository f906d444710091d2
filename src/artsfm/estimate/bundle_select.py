"""Which of a sequence's adjusted fits is taken (:mod:`.bundle`, step 1): their costs over the
same observations, each turning joint charged, the test against free links first; and when a
fit is doubted."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..camera import Camera
from ..model import KinematicTree
from ..observations import Observations
from ..result import Result
from . import robust
from .bundle_fit import CONSISTENT_NOISE_RATIO, MIN_JOINT_RANGE, _checked, _labels, _prepare, _robust_cost
from .grow import points_on_links, with_points
from .keyframes import interpolated
from .model_check import EXACT_NOISE_PX, FREE_LINKS_P, f_p_value
from .sparse_links import turn_threshold


def _costs_less(other: Result, result: Result, observations: Observations, camera: Camera,
                tree: KinematicTree) -> bool:
    """``other`` costs less than ``result`` (:func:`charged_costs`)."""
    costs = charged_costs([result, other], observations, camera, tree)
    return bool(costs[1] < costs[0])


def charged_costs(results: list[Result], observations: Observations, camera: Camera, tree: KinematicTree) -> np.ndarray:
    """(n,) the robust costs (px^2) of ``results`` over every track any of them keeps
    (:func:`_compared_costs`), each turning joint charged its turn threshold at their common
    noise (:func:`_turn_charges`), as the search compares its fits: of two fits of one
    sequence, the one of lower charged cost is the one it would take."""
    costs = _compared_costs(results, observations, camera, tree) if len(results) > 1 else [0.0]
    return np.add(costs, _turn_charges(results, _common_noise(results)))


def _compared_costs(results: list[Result], observations: Observations, camera: Camera,
                    tree: KinematicTree) -> list[float]:
    """The robust cost of each of ``results`` over the same observations: those of every track
    any of them has a point for, in the frames every one solved, at one noise scale
    (:func:`_common_noise`).

    A fit is charged for the frames another solved and it did not: each observation there of a
    track one of them keeps costs what one at the outlier threshold does (chain3-1px seed 106:
    a fit without frame 15 cost 1049.5 over the frames both solved against 1057.4 and was
    taken, RMSE 1.67 against 1.57 times the bound). It is charged for the tracks it left out
    too, at their robust triangulation on its motion of the link the first fit that kept them
    puts them on (as a link's tracks fit a motion it does not have). Compared on the tracks all
    of them keep, a fit that left out the tracks of a link it holds rigid would cost as little
    as the base's tracks (tracks-mid seed 22: both joints held, robust cost 302.9 against
    322.3, RMSE 1.75 times the bound for the dearer one). The triangulation starts again in
    front of the camera where it lands behind (:func:`.grow.points_on_links`: rays without
    parallax). An observation of a track that
    cannot be triangulated there, or still behind the camera, costs what one at the outlier
    threshold does: as the 1000 px residual of
    :func:`.bundle_fit._robust_cost` it decided against the right fit where a few of its tracks had no
    parallax (tracks-mid seed 23: 2494 against 775, RMSE 1.6 against 7.2 times the bound). Of
    tracks-mid seeds 0-49, the 36 with several fits: 13 gross with the window's first fit, 11
    compared on the tracks all keep, 10 with the 1000 px charge, 9 with one at 3 or at 5 sigmas
    (the threshold's 3.7 in use was not traced alone).
    """
    solved = [set(int(f) for f in r.frames) for r in results]
    frames = np.array(sorted(set.intersection(*solved)), dtype=np.int64)
    link_of = {}
    for r in results:
        for t, link in zip(r.point_tracks, r.point_links):
            link_of.setdefault(t, int(link))
    index = {t: i for i, t in enumerate(observations.track_ids)}
    kept = np.zeros(len(observations.track_ids), bool)
    kept[[index[t] for t in link_of]] = True
    rows = kept[observations.track] & np.isin(observations.frame, frames)
    common = observations.subset(rows)
    noise = _common_noise(results)
    threshold_px = robust.CHI_2DOF_999 * noise
    at_threshold = float(robust.cauchy(np.array([threshold_px**2]), noise)[0][0])
    seen = np.bincount(common.track, minlength=len(observations.track_ids))
    # a fit that dropped a frame some other fit solved pays for the observations it left
    # unexplained there, as for those of a track it cannot triangulate
    kept_frame = observations.frame[kept[observations.track] & np.isin(observations.frame, sorted(set.union(*solved)))]
    costs = []
    for result in results:
        lost = int(np.sum(~np.isin(kept_frame, result.frames)))
        # its frames in common only (exactly: none is new); where its reference is not among them,
        # another frame is named one: the cost is of its poses as they are, whichever is held
        result = interpolated(result, common.frames)
        if result.reference_frame not in common.frames:
            result = replace(result, reference_frame=int(common.frames[0]))
        missing = np.array(sorted(index[t] for t in set(link_of) - set(result.point_tracks)), dtype=np.int64)
        if len(missing):
            links = np.array([link_of[observations.track_ids[k]] for k in missing], dtype=np.int64)
            points, _ = points_on_links(result, common, camera, tree, missing, noise, again_in_front=True)
            xyz = points[links, np.arange(len(missing))]
            ok = np.isfinite(xyz).all(axis=1)
            lost += int(seen[missing[~ok]].sum())
            result = with_points(result, [observations.track_ids[k] for k in missing[ok]], links[ok], xyz[ok])
        start = _prepare(result, common, camera, tree, _labels(result, common, tree), common_px=noise)
        costs.append(_robust_cost(start, start.state, start.observed, threshold_px) + lost * at_threshold)
    return costs


def _common_noise(results: list[Result]) -> float:
    """One noise scale (px) for fits over the same frames: the median of their adjustments'
    (diagnostics["noise_px"]; where none has one, of their per-link fits'). Not the per-link
    fits' of the windows they came from: on a window's few tracks those can be far too small
    (tracks-mid seed 88: 0.097 px at 1 px of noise, every residual far out on the loss, and a
    fit at 27 times the bound the cheapest)."""
    return _median_noise(results, "noise_px") or _median_noise(results, "per_link_noise_px") or 1.0


def _median_noise(results: list[Result], key: str) -> float | None:
    """The median of the finite diagnostics[key] of ``results``, None where none has one."""
    noises = [n for n in (r.diagnostics.get(key, np.nan) for r in results) if np.isfinite(n)]
    return float(np.median(noises)) if noises else None


def _accepted(attempts, fits: dict, over: tuple | None = None) -> tuple[str, Result]:
    """(name, Result) of the adjusted start of lowest cost among those the test against free
    links accepts, or where it accepts none, of the lowest cost with the fewest angles left
    undetermined; the costs are the :func:`charged_costs` over ``over`` (observations, camera,
    tree; None: the robust costs, each turning joint charged as there).

    The test's verdict on the joints ranks first: the robust cost compares fits of the same
    tracks, but also their decisions on the tracks, and a fit in the right basin that keeps a
    wrongly labelled track its short adjustment did not move pays for it (outliers seed 10:
    robust cost 5789 against 5216, the test's p-value 0.16 against 6e-10, RMSE 0.65 against
    2.85 times the bound). A fit it cannot test (a link with too few tracks to fit alone) is
    not taken for accepted (chain8 seed 51: a top-down fit that left a link too few tracks,
    robust cost 5730 against 2525 and RMSE 15.4 against 2.0 times the bound, won as untested).

    Every turning joint is charged its turn threshold (:func:`_turn_charges`): a fit that turns
    a joint another holds rigid has 4 + one angle per frame more to fit the noise with, and must
    beat it by as much as the start's fit of the joint must beat the link held rigid.

    Each fit's own robust cost is over the tracks and observations it kept, at the starts'
    common noise, so the fits are compared over the same observations (:func:`charged_costs`).
    Among fits the test accepts, static-base seed 101's fit at 18.9 times the bound was the
    cheaper by its own cost, 998.2 against 1001.0, and the dearer over the same observations,
    1101.2 against 1098.9, against the fit at 0.63.
    Where the test accepts none: outliers seed 50, a joint refit from a top-down fit with 9
    tracks left out and 4 angles it could not determine, robust cost 5449 against 6474, charged
    16822 against 12858 over every track either keeps (RMSE 21.2 against 1.19 times the bound).
    There, fewer angles left undetermined in the frames all solve ranks first: a fit that
    rejected every observation of a link in a frame pays only the outlier threshold for each in
    the charged cost (outliers seed 143: charged 11708 with 2 angles undetermined against 12880
    with none, RMSE 28.6 against 1.56)."""
    adjusted = [k for k, (_, result, _) in enumerate(attempts) if result is not None]
    charges = _turn_charges([attempts[k][1] for k in adjusted])
    done = [k for _, k in sorted((attempts[k][2] + charge, k) for k, charge in zip(adjusted, charges))]
    results = [attempts[k][1] for k in done]
    # without observations to compare over, the robust costs' order (that of ``done``)
    costs = charged_costs(results, *over) if over is not None and len(done) > 1 else np.arange(len(done))
    ranked = sorted(range(len(done)), key=lambda i: costs[i])
    for i in ranked:
        if _passes(_checked(results[i], fits.get(id(results[i])))):
            return attempts[done[i]][:2]
    if over is not None and len(done) > 1:
        ranked = sorted(ranked, key=lambda i: _undetermined_angles(results, i))
    return attempts[done[ranked[0]]][:2]


def _undetermined_angles(results: list[Result], i: int) -> int:
    """How many joint angles ``results[i]`` leaves NaN in the frames every one of ``results`` solved."""
    common = set.intersection(*(set(int(f) for f in r.frames) for r in results))
    rows = np.isin(results[i].frames, sorted(common))
    return int(np.sum(~np.isfinite(results[i].angles[rows, 1:])))


def _turn_charges(results: list[Result], noise: float | None = None) -> list[float]:
    """Each of ``results``' turning joints times the turn threshold (:func:`.sparse_links.turn_threshold`,
    over the frames) at one noise for all, ``noise`` where given (that of the costs they are
    added to), else the median of their per-link noises: a joint held
    rigid fits the noise with 4 + one angle per frame fewer (sparse3 seed 2 with joint 2 never
    turning: a fit turning it 10-19 deg cost 706.7, 28 below the one holding it, less than the
    threshold's 50). One noise, as the costs are at one (the paper's start is compared at the
    closed-form starts', not at its own two-view noise: charged at its own 0.64 px against
    their 0.96, it won static-base seed 48 at 7.7 times the bound)."""
    if noise is None:
        noise = _median_noise(results, "per_link_noise_px") or 1.0
    return [sum(reason is None for reason in r.joint_reason[1:]) * turn_threshold(max(len(r.frames) - 1, 0), noise)
            for r in results]


def _wrong_basin(result: Result) -> bool:
    """The fit fails the test against free links (:mod:`.model_check`) at level FREE_LINKS_P."""
    p_value = _p_value(result)
    return p_value is not None and p_value < FREE_LINKS_P


def _doubtful(result: Result, sparse: bool = False) -> bool:
    """The test against free links accepts the fit, at a p-value below DOUBT_P, or where
    ``sparse`` (a link of the sequence has too few tracks to be fitted alone) could not be made
    on it, and the fit's own angle sigmas are at least DOUBT_SIGMA (RMS over its joints and
    frames). Untested, nothing tells a wrong basin from the truth's but the costs: sparse3 (3
    tracks on each non-base link) seeds 26, 72, 84, 165 went from 6.97, 10.2, 2.05, 11.9 times
    the bound to 0.53, 0.47, 1.16, 1.05 with the top-down starts and 8 refits, seed 56 from
    3.45 to 8.81 (a wrong basin 11.6 cheaper than the one taken before), at twice the CPU. Not
    where the fit left a link of enough tracks too few (static-base seed 188, the base's depths
    unobservable: the refits of the doubt, from other fits, missed the truth's basin that a
    refit from the first search's reached, 0.60 -> 11.8 times the bound). Where the test's
    F p-value (:func:`.model_check.f_p_value`) is below DOUBT_CERTAIN_P, the fit is doubted
    whatever its sigmas."""
    if _passes(result) and f_p_value(result.diagnostics["free_links_test"]) < DOUBT_CERTAIN_P:
        return True
    p_value = _p_value(result)
    return bool((FREE_LINKS_P <= p_value < DOUBT_P if p_value is not None else sparse)
                and _angle_sigma(result) >= DOUBT_SIGMA)


def _angle_sigma(result: Result, joint: int | None = None) -> float:
    """RMS of the result's joint-angle sigmas (rad) over the turning joints (or ``joint`` alone)
    and the frames where they are estimated; 0 where it has none."""
    if result.angles_std is None:
        return 0.0
    sigmas = result.angles_std[:, 1:] if joint is None else result.angles_std[:, joint]
    sigmas = sigmas[np.isfinite(sigmas) & (sigmas > 0.0)]
    return float(np.sqrt(np.mean(sigmas ** 2))) if sigmas.size else 0.0


# Where the fit of lowest cost passes the test against free links at a p-value below this, the
# top-down starts are adjusted too (as ``BundleOptions.top_down`` has them everywhere). A wrong
# basin accepted by the test is often at a low p-value: of the trials over 2 times the bound at
# 28e12a2-bea17a9, chain3-2px 5 of 7 below 0.1, chain3-4px 30 of 51, tracks-mid 8 of 11, and
# the top-down starts mend some (chain3-2px seeds 10, 134, 161: 2.2, 3.13, 8.46 -> 0.50, 0.60,
# 2.22 times the bound; chain3-4px 48, 68: 3.19, 3.62 -> 0.59, 1.00, 68 back at 3.62 since the
# fits the test accepts are compared over the same observations). Fits at a higher p-value
# are spared the cost. Below 0.1 are 14-23% of the fits of the clean 1 px scenarios, not 10%,
# and 46% at 4 px; the truth-started maximum-likelihood fits too (15% of chain3-1px seeds 0-99
# and of 6-link seeds 0-39), partly as the chi-square leaves out the noise estimate's own
# variance: under F(dof, residual dof), which counts it, 12%. F's p-values in the decisions,
# with this threshold, lost chain3-2px seed 161's mend (2.22 -> 8.47; benchmarks/RESULTS.md).
DOUBT_P = 0.1


# ... and where the fit's angles are this uncertain (rad; the RMS of its sigmas): where they
# are known to a degree the doubt gained nothing measured (chain8 and tree6: 70 doubted fits of
# 400, 67 of them at 0.67-1.48 deg; no answer moved, at twice the CPU), and every fit it mended
# had 1.58 deg or more (chain3-2px 10, 94: 1.58, 1.79; static-base 37, 101: 1.78, 3.69).
DOUBT_SIGMA = np.radians(1.5)
# ... but not where the test's F p-value is below this: a wrong basin can be accepted with its
# angles known to a degree (chain3-2px seed 114: 18.8 deg RMSE at p 0.0011, F p 0.003, sigmas
# 0.95 deg; the top-down starts and refits never tried, the truth's basin 357 px^2 cheaper;
# doubted, 5.46 -> 1.18 times the bound). The F p-value, not the chi-square's: the chi-square's
# is low too often on many links (chain8 seeds 0-49: 6 first fits below 0.01, each doubt
# 78-214 s of CPU against about 6, no answer moved; by F, 1).
DOUBT_CERTAIN_P = 0.01


def _exact(result: Result) -> bool:
    """The fit explains every track in every frame to rounding (EXACT_NOISE_PX), leaving out no
    frame, track or observation: no other fit can cost less, and the test against free links,
    whose scale is that rounding, says nothing of it (a noise-free 5-link tree: p 0.013, doubted,
    and 18 starts adjusted in full, about 50 s, to the answer of the first; :data:`.model_check.EXACT_NOISE_PX`)."""
    d = result.diagnostics
    return bool(d["noise_px"] < EXACT_NOISE_PX and d["outlier_observations"] == 0 and not d["outlier_tracks"]
                and not d["depth_not_observable"] and not d["failed_frames"])


def _passes(result: Result) -> bool:
    """The test against free links was made on the fit and accepts it at level FREE_LINKS_P."""
    p_value = _p_value(result)
    return p_value is not None and p_value >= FREE_LINKS_P


def _p_value(result: Result) -> float | None:
    """The p-value of the result's free-links test, None where it could not be made."""
    return result.diagnostics["free_links_test"]["p_value"]


def _consistent(result: Result) -> bool:
    """The adjustment found the basin of the solution: its inliers fit to about the noise the
    per-link fits see (which knows nothing of the joints), with few outliers."""
    d = result.diagnostics
    n_obs = d["inlier_observations"] + d["outlier_observations"]
    return (d["converged"] and d["noise_px"] < CONSISTENT_NOISE_RATIO * d["per_link_noise_px"] + 1e-6
            and d["outlier_observations"] < 0.25 * n_obs)


# A fit the search found is listed as competing with the one taken (:func:`competing_fits`)
# where its charged cost is less than this many noise variances above the taken one's (a
# likelihood ratio below e^4.5, about 90, for Gaussian noise) ...
COMPETING_CHI2 = 9.0
# ... and a joint's angles differ from the taken fit's by more than this many of its sigmas
# (RMS over the frames both solve; a joint one of them holds rigid differs by its turns).
COMPETING_SIGMAS = 3.0


def angle_differences(a: Result, b: Result) -> np.ndarray:
    """(L,) the RMS difference (rad) of each joint's turns between ``a`` and ``b``: over the
    frames both solved and where both have the angle, each fit's angles less their mean there
    (fits in different reference frames' gauges differ by a constant per joint), about the axis
    direction that makes it smaller (two fits can turn one joint about opposite directions);
    column 0 and a joint without such frames are NaN."""
    _, rows_a, rows_b = np.intersect1d(a.frames, b.frames, return_indices=True)
    x, y = a.angles[rows_a], b.angles[rows_b]  # (k, L)
    out = np.full(x.shape[1], np.nan)
    for j in range(1, x.shape[1]):
        ok = np.isfinite(x[:, j]) & np.isfinite(y[:, j])
        if ok.any():
            # unwrapped about the first frame, so that a turn through +-pi is not a jump of 2 pi
            xj, yj = (np.unwrap(v[ok, j]) for v in (x, y))
            out[j] = min(np.sqrt(np.mean(((xj - xj.mean()) - sign * (yj - yj.mean())) ** 2)) for sign in (1.0, -1.0))
    return out


def _joint_sigmas(result: Result) -> np.ndarray:
    """(L,) RMS over frames of each joint's angle sigma (rad); 0 where it has none (a joint held
    rigid, or no covariance)."""
    if result.angles_std is None:
        return np.zeros(result.angles.shape[1])
    sigmas = np.where(np.isfinite(result.angles_std), result.angles_std, 0.0)
    return np.sqrt(np.mean(sigmas ** 2, axis=0))


def competing_fits(taken: Result, others: list[tuple[str, Result]], costs, noise: float) -> list[dict]:
    """The fits among ``others`` [(name, Result), ...] that the tracks hardly tell from
    ``taken``, the one the search took: ``costs`` (1 + n,) their charged costs (px^2,
    :func:`charged_costs`, ``taken``'s first) at the noise ``noise`` (px). Listed, cheapest first,
    where a fit costs less than COMPETING_CHI2 noise variances more than ``taken`` (or less: one the
    search did not take, as the test against free links rejected it or it could not be carried
    to the reference's gauge) and turns a joint by more than COMPETING_SIGMAS of its
    sigmas (at least MIN_JOINT_RANGE) otherwise: ``[{"initialization", "cost_above_px2",
    "chi2_above", "angle_rms_difference_deg": {joint: deg}}, ...]``, ``chi2_above`` being the
    cost difference in noise variances (twice the log of the likelihood ratio). The sigmas of
    ``taken`` describe its own basin only; such a fit is another the data nearly allows
    (tracks-mid seed 52: 2.4 noise variances above the fit taken, angles 17 and 12 deg from it
    against sigmas of 1.2 and 1.1)."""
    floor = np.maximum(COMPETING_SIGMAS * _joint_sigmas(taken), MIN_JOINT_RANGE)
    out = []
    for (name, other), cost in zip(others, costs[1:]):
        chi2_above = (cost - costs[0]) / noise ** 2
        diff = angle_differences(taken, other)
        if chi2_above < COMPETING_CHI2 and np.any(diff[1:] > floor[1:]):
            out.append({"initialization": name, "cost_above_px2": float(cost - costs[0]),
                        "chi2_above": float(chi2_above),
                        "angle_rms_difference_deg": {taken.tree.names[j]: float(np.degrees(diff[j]))
                                                     for j in taken.tree.joints if np.isfinite(diff[j])}})
    return sorted(out, key=lambda fit: fit["chi2_above"])


def competing_among(taken: Result, others: list[tuple[str, Result]], observations: Observations, camera: Camera,
                    tree: KinematicTree) -> list[dict]:
    """:func:`competing_fits` of ``taken`` among ``others`` [(name, Result), ...], the fits of the
    search that took it (``taken`` itself, where among them, left out; the fit it was grown or
    moved from is one of the others, and listed only where its angles differ), at their
    :func:`charged_costs` over ``observations``."""
    others = [(name, r) for name, r in others if r is not taken]
    if not others:
        return []
    results = [taken] + [r for _, r in others]
    return competing_fits(taken, others, charged_costs(results, observations, camera, tree), _common_noise(results))
