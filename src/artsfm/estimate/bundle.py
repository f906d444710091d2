"""Articulated bundle adjustment: maximum likelihood over all frames at once (``--method ba``).

1. Initial values in closed form over all frames (:mod:`.initialize`): the mirror-image
   hypotheses of the links' rigid reconstructions, those the local search over them finds
   (:mod:`.basins`) and the two-view start each get a short robust adjustment (on at most
   SCREEN_FRAMES frames and SCREEN_TRACKS tracks per link), the best two a full one; the
   paper's method (:mod:`.paper`) is the start tried where none of them lands near the tracks.
   A later start whose first robust run leaves it far above the best one is left there (or
   in that run, once it is clearly above, :func:`.bundle_fit._first_run`). Where
   the cheapest fails the test against free links (:mod:`.model_check`) or passes it at a
   p-value below DOUBT_P with its angles uncertain to DOUBT_SIGMA or more, or at an F
   p-value below DOUBT_CERTAIN_P whatever its sigmas (doubted), or none
   of them could be adjusted, the top-down starts,
   which take the children's motions from their joints rather than from their own rigid fits,
   are screened and adjusted too; links with too few tracks for a motion of their own, or seen
   by too few in some frame (with their parents: :func:`.basins.refitted_links`), are
   fitted again through their joints from the adjusted parents (:func:`.basins.refit_choices`),
   and every link is where no fit so far passes the test against free links (or it could not
   be made on the fit taken) or the first was doubted.
   Last, the depth reversal of the fit taken so far, the whole object reflected through a
   plane across the line of sight (:func:`.basins.reversal_choices`), is adjusted too, and the fit
   taken with each turning joint held rigid whose angles it knows to worse than HOLD_SIGMA or
   whose link has too few tracks of its own (:func:`.bundle_search._run_holds`).
   The lowest cost over every track any fit keeps (:func:`.bundle_select.charged_costs`) among the fits the
   test accepts wins (else, among those leaving the fewest angles undetermined).
2. Robust refinement: Levenberg-Marquardt on the reprojection error in pixels with a Cauchy loss
   whose scale, the noise of the inliers (:func:`.robust.inlier_scale`), shrinks round by round;
   after each round every track is scored on every link (:mod:`.track_labels`): wrong labels
   are moved to the link that explains them, tracks no link explains are left out.
3. Outliers: observations beyond the 99.9% quantile of the noise are reported and left out.
4. Maximum likelihood: plain least squares on the inliers, which for Gaussian noise is efficient.
5. Uncertainty: the covariance of the solution, sigma^2 (J^T J)^-1 with sigma estimated from the
   residuals, in the gauge of the reference frame (identity) and the mean point depth.
6. Growth (:mod:`.grow`): tracks the start left out that two solved frames see are triangulated
   (on the link they fit: a wrongly labelled track the start left out comes back on its link)
   and the whole adjusted again, with the frames they reach, while it gains frames or tracks;
   those that fit no link are reported as outlier tracks.
7. Again without the outliers: where the fit left out more than 1% of the observations, or
   any track, or relabelled one, steps 1-6 are made again over the observations it kept,
   without the tracks it relabelled (the starts, misled by outliers and wrong labels, can end
   near the right basin but not in it, and a fit in a wrong basin moves tracks wrongly),
   with more of the starts adjusted in full (``BundleOptions.again_starts``),
   that solution adjusted once more over every observation, and the cheaper fit over every
   track kept (:func:`_or_without_outliers`).
8. Last, where the answer's final least squares stopped at its cap (``BundleOptions.final_iterations``,
   part of the search), it is continued to its minimum over the observations and points it
   keeps (:func:`_converged`); points that run pushed far in depth are left out of the answer
   written (:func:`_without_receded`).

A sequence of more frames than ``BundleOptions.keyframes`` goes through steps 1-5 on that many
keyframes first (:mod:`.keyframes`); their solution, carried to every frame, is adjusted over all
frames (steps 2-5 without scoring the tracks again), then grown (step 6). The starts' cost then
no longer grows with the sequence; the adjustment over all frames does, linearly. A sequence of
tracks short against it goes through all of this on a window about as long as a track first,
and is extended from there a few frames at a time (:mod:`.windows`), the fit taken competing
with its depth reversal over every frame (:func:`.bundle_windows._or_reversed`) and then with its
refits through each joint in turn (:func:`.bundle_windows._or_refitted`); that search
is made again without the tracks seen in fewer than 3 frames, and the fit that costs less over
every track is kept (:func:`_or_without_short_tracks`).

The code: this module holds the entry points and the steps over a whole sequence (keyframes,
windows, the searches again without outliers or short tracks); :mod:`.bundle_search` the
search over one sequence's starts (step 1), :mod:`.bundle_select` the choice among its fits,
:mod:`.bundle_fit` one start's adjustment (steps 2-6), :mod:`.bundle_windows` the windows of
short tracks (:mod:`.bundle_local` their extensions' local steps); :mod:`.bundle_model` and
:mod:`.bundle_solver` the model and the solver.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from ..camera import Camera
from ..model import KinematicTree
from ..observations import Observations
from ..result import Result, canonical_joint_point
from .bundle_fit import BundleOptions, adjust, far_in_depth, _adjusted_from, _adjusted_or_none, _carry_left_out, _grow
from .bundle_search import _START_KEYS, _adjusted_starts, _best, _no_start, _starts_report
from .bundle_select import _accepted, _costs_less, _p_value, _wrong_basin, charged_costs, competing_among
from .bundle_windows import _from_window
from .keyframes import in_frames, interpolated, select_keyframes
from .windows import start_windows

__all__ = ["BundleOptions", "adjust", "charged_costs", "reconstruct_ba"]


def reconstruct_ba(observations: Observations, camera: Camera, tree: KinematicTree,
                   reference_frame: int | None = None, options: BundleOptions = BundleOptions()) -> Result:
    """Articulated structure and motion by bundle adjustment over all frames (module docstring).

    Initial values come from :func:`.initialize.initializations` (closed form over all frames)
    and, where no adjustment from them is consistent with the tracks, from the paper's method;
    the adjustment of lowest cost the test against free links accepts wins (:func:`.bundle_select._accepted`).
    """
    clock = time.perf_counter()
    result = _searched(observations, camera, tree, reference_frame, options)
    if result.ok:
        result = _without_receded(_converged(result, observations, camera, tree, options))
    result.diagnostics["runtime_s"] = time.perf_counter() - clock
    return result


def _converged(result: Result, observations: Observations, camera: Camera, tree: KinematicTree,
               options: BundleOptions) -> Result:
    """``result``, or where its final least squares stopped short of its minimum, that least
    squares continued up to ``options.answer_iterations`` (on the observations it keeps, the
    points it has, its joints held as it holds them; no robust run, no search): the search
    stays as it was, and the answer, its sigmas and its test are those of its minimum."""
    d = result.diagnostics
    if d.get("converged", True) or options.answer_iterations <= options.final_iterations:
        return result
    kept = _kept_by(result, observations)
    plain = replace(options, robust=False, final_iterations=options.answer_iterations)
    fitted = _adjusted_or_none(result, kept, camera, tree, plain)
    if fitted is None:
        return result
    other = fitted[0]
    od = other.diagnostics
    if set(od["depth_not_observable"]) - set(d["depth_not_observable"]):
        # the plain run followed the depths the data do not hold out of their reach (a static
        # base's points: static-base seed 77, 10 base points pushed far in 44 iterations, the
        # test against free links no longer possible, the angles 0.78 -> 4.37 deg RMSE): that
        # is no polish of the answer, which stays as the search left it
        return result
    _carry_left_out(od, d)
    new = dict(d)
    new.update({key: od[key] for key in ("reprojection_rmse_px", "noise_px", "converged", "inlier_observations",
                                         "angles_not_observed", "free_links_test", "depth_not_observable")})
    new["iterations"] = d["iterations"] + od["iterations"]
    other.diagnostics = new
    return other


def _without_receded(result: Result) -> Result:
    """``result`` without the points its final least squares pushed far from the others in depth
    (:func:`.bundle_fit.far_in_depth`, as the points left out before that run): their depth is
    not held by the data, and the number the run left would be made up (static-base seed 7: a
    point at 1e4 times the median depth after the continuation). They are reported with
    ``depth_not_observable``; each canonical joint point is taken again from the child points
    kept, and every length scaled back to the gauge (median depth 1). Only the written answer:
    the fit, its angles and sigmas, are those of every point."""
    z = result.points[:, 2]
    far = far_in_depth(z, np.ones(len(z), bool))
    if not far.any():
        return result
    keep = ~far
    joint_point = result.joint_point.copy()
    for i in result.tree.joints:
        child = keep & (result.point_links == i)
        n, q = result.joint_axis[i], joint_point[i]
        if child.any() and np.all(np.isfinite(n)):
            joint_point[i] = canonical_joint_point(n, q, result.points[child])
    factor = 1.0 / float(np.median(z[keep]))
    d = dict(result.diagnostics)
    d["depth_not_observable"] = d["depth_not_observable"] + [t for t, f in zip(result.point_tracks, far) if f]
    return replace(result, points=result.points[keep] * factor, point_links=result.point_links[keep],
                   point_tracks=tuple(t for t, k in zip(result.point_tracks, keep) if k),
                   joint_point=joint_point * factor, base_translation=result.base_translation * factor,
                   point_std=None if result.point_std is None else result.point_std * factor, diagnostics=d)


def _searched(observations: Observations, camera: Camera, tree: KinematicTree, reference_frame: int | None,
              options: BundleOptions) -> Result:
    """:func:`reconstruct_ba`'s search, its answer as the search leaves it."""
    if options.windows:
        windows = start_windows(observations, observations.frames[0] if reference_frame is None else reference_frame)
        result = _from_window(observations, camera, tree, reference_frame, windows, options) if windows else None
        if result is not None:
            return _or_without_short_tracks(result, observations, camera, tree, reference_frame, options)
        options = replace(options, windows=False)  # long tracks, or the window failed: every frame from the start
    if options.keyframes is not None and len(observations.frames) > options.keyframes:
        result = _from_keyframes(observations, camera, tree, reference_frame, options)
        if result is not None:
            result = _grow(result, observations, camera, tree, options)
            return _or_without_outliers(result, observations, camera, tree, reference_frame, options)
        options = replace(options, keyframes=None)  # the keyframes alone failed: every frame from the start
    attempts, fits = _adjusted_starts(observations, camera, tree, reference_frame, options)
    if _best(attempts) is None:
        return _no_start(attempts, observations, tree, reference_frame)
    name, result = _accepted(attempts, fits, (observations, camera, tree))
    untested = _p_value(result) is None
    result = _grow(result, observations, camera, tree, options)
    if untested and _wrong_basin(result) and not options.doubt_first_fit:
        # the fit was taken where the test could not be made on it (a link left too few tracks
        # with points), and grown to the tracks it had left out, the test rejects it: a wrong
        # basin no test had warned of, so the search is made again with its first fit doubted
        # (outliers seed 194: joint 1 held rigid, 2 of link1's 12 tracks with points, grown
        # rejected at p 5e-19, 7.6 times the bound; doubted, 1.3, at 1.6 times the CPU)
        return _searched(observations, camera, tree, reference_frame, replace(options, doubt_first_fit=True))
    result.diagnostics.update(_starts_report(name, attempts))
    result.diagnostics["competing_fits"] = competing_among(result, [(n, r) for n, r, _ in attempts if r is not None],
                                                           observations, camera, tree)
    return _or_without_outliers(result, observations, camera, tree, reference_frame, options)


# A fit that leaves out more than this fraction of the observations, or any track, or moves a
# track to another link, is solved again without them (:func:`_or_without_outliers`); at the
# outlier threshold clean Gaussian noise leaves out about 0.1%.
AGAIN_OUTLIER_FRACTION = 0.01


def _or_without_outliers(result: Result, observations: Observations, camera: Camera, tree: KinematicTree,
                         reference_frame: int | None, options: BundleOptions) -> Result:
    """``result``, or the fit of the same search made again over the observations it keeps
    (:func:`_solved_again`) where that is taken, and so on from each fit taken, at most
    AGAIN_SEARCHES times: a search over the observations a better fit keeps can find a basin
    the one before did not (outliers seeds 94 and 75: 4.4 and 2.7 times the bound after one
    search again, 0.71 and 0.74 after two; the third was not taken);
    diagnostics["solved_again_without"]["searches"] counts the searches taken."""
    taken, searched = 0, None
    while taken < AGAIN_SEARCHES:
        other, searched = _solved_again(result, observations, camera, tree, reference_frame, options, searched)
        if other is None:
            break
        taken += 1
        other.diagnostics["solved_again_without"]["searches"] = taken
        result = other
    return result


# At most this many searches again without the outliers, each from the fit the one before took.
AGAIN_SEARCHES = 3


def _solved_again(result: Result, observations: Observations, camera: Camera, tree: KinematicTree,
                  reference_frame: int | None, options: BundleOptions,
                  searched: Observations | None = None) -> tuple[Result | None, Observations | None]:
    """The solution of the same search over the observations ``result`` keeps (its outlier
    observations, outlier tracks and the tracks it relabelled left out), adjusted once more
    over every observation and grown from there, where that solves as many
    frames and costs less over every track (:func:`.bundle_select._compared_costs`, each turning joint charged
    as :func:`.bundle_select._accepted` charges it); its diagnostics["solved_again_without"] then counts what
    that search was made without, and the starts it reports are that search's. None where it
    is not made (nothing left out, or the same observations as ``searched``, the last search's)
    or not taken; and the observations searched.

    Outliers and wrong labels mislead the starts (the per-link motions, the joint lines in
    closed form), and the robust adjustment from them can find every outlier and still end in
    a basin near the right one but not in it: on outliers seed 65 the fit kept no outlier and
    moved both wrongly labelled tracks to their links, with residuals of 1.44 px at 1 px of
    noise and 4.4 times the bound; solved again without what it left out, 1.02 times the
    bound (benchmarks/HISTORY.md has the trials it changed).

    The tracks it relabelled are left out of that search, not carried on their new links: a
    fit in a wrong basin moves tracks to the links its wrong motions explain (outliers seeds
    169 and 127, 2 wrongly labelled tracks each: their first fits, 6.5 and 42 times the bound,
    moved 4 and 8 tracks), and on their new links they mislead the search again as the wrong
    labels misled the first (169 and 127 ended at 2.27 and 10.2 times the bound; without them,
    0.87 and 1.08). The adjustment over every observation and the growth that follow put them
    back on the links they fit (outliers seeds 0-199: 1.552 -> 1.374 times the bound,
    benchmarks/RESULTS.md)."""
    d = result.diagnostics
    left_out = d["outlier_observations"] > AGAIN_OUTLIER_FRACTION * len(observations.frame)
    if not options.again_without_outliers or not (left_out or d["outlier_tracks"] or d["relabelled_tracks"]):
        return None, searched
    kept = _kept_by(result, observations, relabelled=False)
    if searched is not None and _same_observations(kept, searched):
        return None, searched
    wide = replace(options, again_without_outliers=False, adjusted_starts=max(options.adjusted_starts, options.again_starts),
                   abandon_ratio=None)
    again = _searched(kept, camera, tree, reference_frame, wide)
    if not again.ok:
        return None, kept
    fitted = _adjusted_or_none(again, observations, camera, tree, options, check=False)
    if fitted is None:
        return None, kept
    other = _grow(fitted[0], observations, camera, tree, options, fitted[2])
    if len(other.frames) < len(result.frames):
        return None, kept
    if not _costs_less(other, result, observations, camera, tree):
        return None, kept
    # The first fit's track decisions were made on its way into its basin, the second's from a
    # start in its own: the second is taken only where it also costs less than the first
    # adjusted once more over every observation from its solution (outliers seed 40: the
    # second, in a wrong basin at 3.2 times the bound, cost less than the first, 1.2, as it was
    # but not once adjusted again).
    again_first = _adjusted_or_none(result, observations, camera, tree, options, check=False)
    if again_first is not None:
        again_first = _grow(again_first[0], observations, camera, tree, options, test=False)
        if len(again_first.frames) >= len(result.frames) and not _costs_less(other, again_first, observations,
                                                                             camera, tree):
            return None, kept
    od = other.diagnostics
    od.update({key: again.diagnostics.get(key) for key in _START_KEYS})
    od["iterations"] += again.diagnostics["iterations"]
    n_outliers = len(observations.frame) - len(_kept_by(result, observations).frame)  # relabelled tracks are no outliers
    od["solved_again_without"] = {"outlier_observations": int(n_outliers),
                                  "outlier_tracks": len(d["outlier_tracks"]),
                                  "relabelled_tracks": len(d["relabelled_tracks"])}
    return other, kept


def _same_observations(a: Observations, b: Observations) -> bool:
    """Two subsets of one sequence's observations (:func:`_kept_by`) hold the same rows and labels."""
    return (list(a.track_links) == list(b.track_links) and np.array_equal(a.frame, b.frame)
            and np.array_equal(a.track, b.track))


def _kept_by(result: Result, observations: Observations, relabelled: bool = True) -> Observations:
    """The observations ``result`` keeps: without its outlier observations and the observations
    of its outlier tracks, the tracks it relabelled on their new links (``relabelled`` False:
    without them too)."""
    d = result.diagnostics
    index = {t: i for i, t in enumerate(observations.track_ids)}
    n_tracks = len(observations.track_ids)
    bad = np.array([frame * n_tracks + index[t] for frame, t in d["outlier_observation_ids"]], dtype=np.int64)
    keep = ~np.isin(observations.frame * n_tracks + observations.track, bad)
    out_tracks = np.zeros(n_tracks, bool)
    out_tracks[[index[t] for t in d["outlier_tracks"]]] = True
    if not relabelled:
        out_tracks[[index[move["track"]] for move in d["relabelled_tracks"]]] = True
    keep &= ~out_tracks[observations.track]
    links = list(observations.track_links)
    for move in d["relabelled_tracks"]:
        links[index[move["track"]]] = move["to"]
    kept = observations.subset(keep)
    return replace(kept, track_links=links)


# Tracks seen in fewer frames than this are the short tracks of :func:`_or_without_short_tracks`.
MIN_TRACK_FRAMES = 3


def _or_without_short_tracks(result: Result, observations: Observations, camera: Camera, tree: KinematicTree,
                             reference_frame: int | None, options: BundleOptions) -> Result:
    """``result``, the solution from windows (:func:`.bundle_windows._from_window`), or that of
    the same search without the tracks seen in fewer than MIN_TRACK_FRAMES frames where it
    solves more frames, or as many and costs less over every track
    (:func:`.bundle_select._compared_costs`, the turning joints charged as
    :func:`.bundle_windows._from_window` charges them); its diagnostics["short_tracks"] then
    lists them.

    A short track's depth hangs on the parallax of one pair of views: a window's adjustment
    can put its point at the camera, where its observations pin the motion (tracks-mid seed
    82: a track of 2 frames at depth 3e-4, axis std 0.05 deg against 7 deg of error), and the
    search from the windows is thrown into another basin by a few such tracks. They hold
    little (the 8 of seed 82's 72 tracks seen in 2 frames: the bound 3.82 -> 3.89 deg without
    them), but neither search is the better one everywhere: of tracks-mid seeds 0-29, without
    them seeds 0 and 8 went from 7.4 and 7.8 times the bound to 1.2 and 0.9, and seed 21 from
    1.0 to 20.6. The costs over every track chose the better of the two on all six seeds
    that differed most (0, 2, 6, 8, 11, 21). At d09b55d this search's fit was taken in 29 of
    tracks-mid's 100 seeds (1.808 times the bound without it, 1.328 with it); it is made
    everywhere, as it mends trials whose short tracks all lie among the other points (seed 47:
    4.15 -> 1.07), and a rule making it only where one is off in depth lost that (1.39 over
    the 100, benchmarks/RESULTS.md)."""
    seen = np.bincount(observations.track, minlength=len(observations.track_ids))
    keep = seen[observations.track] >= MIN_TRACK_FRAMES
    if keep.all() or len(observations.frames) < MIN_TRACK_FRAMES:
        return result
    kept = observations.subset(keep)
    ref_frame = observations.frames[0] if reference_frame is None else reference_frame
    windows = start_windows(kept, ref_frame)
    other = _from_window(kept, camera, tree, reference_frame, windows, options) if windows else None
    if other is None or len(other.frames) < len(result.frames):
        return result
    if len(other.frames) == len(result.frames) and not _costs_less(other, result, observations, camera, tree):
        return result
    short = np.nonzero((seen > 0) & (seen < MIN_TRACK_FRAMES))[0]
    other.diagnostics["short_tracks"] = [observations.track_ids[t] for t in short]
    return other


def _from_keyframes(observations: Observations, camera: Camera, tree: KinematicTree, reference_frame: int | None,
                    options: BundleOptions) -> Result | None:
    """The solution on ``options.keyframes`` keyframes (:func:`reconstruct_ba` on them), carried
    to every frame and adjusted over all of them; None where the keyframes have no solution or
    its adjustment over all frames breaks down.

    The keyframes' decisions on the tracks (links, tracks no link explains, points whose depth
    is not observed) stand: the adjustment over all frames re-weights and rejects observations,
    but scores no track again (that is most of its cost, and the keyframes saw every track
    they decided on).
    """
    frames = observations.frames
    ref_frame = int(frames[0] if reference_frame is None else reference_frame)
    keys = frames[select_keyframes(frames, ref_frame, options.keyframes)]
    keyed = _searched(in_frames(observations, keys), camera, tree, reference_frame, replace(options, keyframes=None))
    if not keyed.ok:
        return None
    try:
        result, _, _ = _adjusted_from(interpolated(keyed, frames), observations, camera, tree, options, relabel=False)
    except (ValueError, np.linalg.LinAlgError):
        return None  # as a start that breaks down (:func:`.bundle_search._run`)
    d, k = result.diagnostics, keyed.diagnostics
    _carry_left_out(d, k)
    d.update({key: k[key] for key in _START_KEYS})
    d["keyframes"] = [int(f) for f in keys]
    d["iterations"] += k["iterations"]
    return result
