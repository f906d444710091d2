"""Articulated bundle adjustment: maximum likelihood over all frames at once (``--method ba``).

1. Initial values in closed form over all frames (:mod:`.initialize`): the mirror-image
   hypotheses of the links' rigid reconstructions, those the local search over them finds
   (:mod:`.basins`) and the two-view start each get a short robust adjustment (on at most
   SCREEN_FRAMES frames and SCREEN_TRACKS tracks per link), the best two a full one; the
   paper's method (:mod:`.paper`) is the start tried where none of them lands near the tracks.
   A later start whose first robust run leaves it far above the best one is left there (or
   in that run, once it is clearly above, :func:`_first_run`). Where
   the cheapest fails the test against free links (:mod:`.model_check`) or passes it at a
   p-value below DOUBT_P with its angles uncertain to DOUBT_SIGMA or more (doubted), or none
   of them could be adjusted, the top-down starts,
   which take the children's motions from their joints rather than from their own rigid fits,
   are screened and adjusted too; links with too few tracks for a motion of their own, or seen
   by too few in some frame (with their parents: :func:`.basins.refitted_links`), are
   fitted again through their joints from the adjusted parents (:func:`.basins.refit_choices`),
   and every link is where no fit so far passes the test against free links (or it could not
   be made on the fit taken) or the first was doubted.
   Last, the depth reversal of the fit taken so far, the whole object reflected through a
   plane across the line of sight (:func:`.basins.reversal_choices`), is adjusted too.
   The lowest cost over every track any fit keeps (:func:`charged_costs`) among the fits the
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
   any track, or relabelled one, steps 1-6 are made again over the observations it kept (the
   starts, misled by outliers and wrong labels, can end near the right basin but not in it),
   with more of the starts adjusted in full (``BundleOptions.again_starts``),
   that solution adjusted once more over every observation, and the cheaper fit over every
   track kept (:func:`_or_without_outliers`).

A sequence of more frames than ``BundleOptions.keyframes`` goes through steps 1-5 on that many
keyframes first (:mod:`.keyframes`); their solution, carried to every frame, is adjusted over all
frames (steps 2-5 without scoring the tracks again), then grown (step 6). The starts' cost then
no longer grows with the sequence; the adjustment over all frames does, linearly. A sequence of
tracks short against it goes through all of this on a window about as long as a track first,
and is extended from there a few frames at a time (:mod:`.windows`); that search is made again
without the tracks seen in fewer than 3 frames, and the fit that costs less over every track
is kept (:func:`_or_without_short_tracks`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np
from scipy.stats import chi2

from ..camera import Camera
from ..model import KinematicTree
from ..observations import Observations
from ..result import SCALE_GAUGE, Result, rereference
from . import robust, track_labels
from .bundle_model import Layout, State, depths, residuals
from .bundle_solver import Observed, Problem, levenberg_marquardt
from .basins import align_signs, joint_refit_starts, refit_choices, refitted_links, reversal_choices
from .grow import points_on_links, with_new_tracks, with_points
from .initialize import MirrorStarts, SequenceRays, initializations
from .keyframes import in_frames, interpolated, select_keyframes
from .model_check import FREE_LINKS_P, free_links_test
from .sparse_links import TURN_SIGNIFICANCE, fill_nearest, nearest_index, turn_threshold
from .paper import reconstruct_paper
from .windows import extended, extension_step, start_windows, widened

MIN_JOINT_RANGE = np.deg2rad(0.5)
# The robust runs stop closer than this to their minimum (in the noise variance, as
# :func:`.bundle_solver.levenberg_marquardt` measures it: about 0.045 sigma at worst): they
# decide which observations and tracks to leave out, and the final least squares converges
# fully from where they end.
ROBUST_TOLERANCE = 1e-3


@dataclass(frozen=True)
class BundleOptions:
    """max_iterations: per Levenberg-Marquardt run; robust: use the Cauchy loss and reject
    outliers (off: plain least squares on every observation); robust_rounds: at most this many
    robust runs, each with the noise scale re-estimated from the last; screen_iterations: the
    short robust adjustment that ranks the closed-form starts; adjusted_starts: how many of
    the best ranked are adjusted in full; abandon_ratio: a later start whose cost after the
    short adjustment is above this many times the best start's is not adjusted in full, and
    one whose robust cost after its first robust run is above this many times the best
    finished start's is left there (a wrong basin costs most of the time, and the later runs
    only relabel and re-weight; in that run already where it is clearly above,
    :func:`_first_run`; None: every start runs to the end); screen_stages,
    screen_prune_ratio: the short adjustments stop at these iteration counts, and a start whose
    cost there is above this many times the lowest any start had there is left there (its cost
    stays above it, :func:`_screen`; at least abandon_ratio, so that no start it leaves would
    have been adjusted in full). Two options tried and removed: leaving out a start screened
    into the best one's minimum (tree6 seed 10: both screened to 1847.8, but their full
    adjustments, from the closed forms, ended at robust costs 2167 and 1866, RMSE/CRB 0.86
    against 2.31 without the second), and the full adjustment going on from the screened state
    (mended outliers seeds 7, 9, 10, but made chain3-1px and outliers seed 6 gross).

    The screen stages (5, 10) at ratio 2 were chosen on the traced screens of the benchmark's
    chain3-1px, chain8, tree6, outliers and missing40 scenarios, seeds 0-15: every trial keeps
    the starts of the basin that won, also at ratio 1.5 (stages (3, 8) at 1.5 lost it in 2 of
    80: a start that reaches the best minimum slowly), with 40% fewer screen iterations; in
    42 of the 80 the second full adjustment starts in the first one's screened minimum.

    keyframes: a sequence of more frames is solved on this many spread over it first, and
    that solution, carried to every frame, adjusted over all of them (:mod:`.keyframes`;
    None: every sequence is solved on all of its frames from the start). windows: a sequence
    of tracks short against it is solved on a window of frames first and extended from there
    (:mod:`.windows`; off: on all of its frames from the start). reversal: adjust the depth
    reversal of the fit taken too (:func:`.basins.reversal_choices`; off in the window a
    sequence of short tracks starts from, where on 6-10 frames the reversal can fit better and
    be wrong: tracks-mid seed 4, robust cost 161.7 against 202.3, both accepted by the test
    against free links, RMSE 6.0 against 1.3 times the bound on the window). hold_still: hold
    rigid the joints whose angles the adjustment finds within the noise of 0 (:func:`_still_joints`;
    off in the steps of an extension over part of a sequence, which can show too little of a
    joint's turn: the adjustment over every frame decides). again_without_outliers: a fit that
    leaves out observations or tracks, or moves tracks to other links, is solved again without
    them (:func:`_or_without_outliers`; not for a sequence of short tracks); again_starts: that
    second search adjusts this many of its best ranked starts in full and leaves none of them
    early (abandon_ratio None): the short screens rank the starts of a contaminated sequence
    poorly (outliers seeds 67, 134, 194: 6.4, 7.2, 20.1 times the bound with the default
    ranking, 0.95, 0.90, 2.2 with 6 starts adjusted in full). top_down (the thorough search):
    adjust the top-down starts (:meth:`.initialize.MirrorStarts.top_down_starts`) also where a
    start of the links' own gave a fit the test against free links accepts (off: only where
    none did), each left as abandon_ratio says: such a fit can still be in a wrong basin, at
    noise and accepted, that the top-down starts are not (missing40 seeds 48, 150: 13.0 times
    the bound both, 0.92 and 1.28 from the top-down starts). Off by default for its cost:
    building those starts fits every child through its joint, 3-4 times the CPU of the 20-frame
    speed problem (0.8-1.2 s against 2.9-4.2 s, seeds 0-4) and 5 times that of the 200-frame one
    (4.0 s against 19.8 s). top_down_where_doubtful: adjust them, and refit every link
    through its joint, where the test accepts the fit of lowest cost at a p-value below DOUBT_P
    with angle sigmas of DOUBT_SIGMA or more, or where the test cannot be made on it for a
    link of too few tracks (:func:`_doubtful`), where wrong basins gather.
    doubted_starts: there, and where the first fit fails the test (misled), this many of the
    best ranked top-down starts and joint refits are adjusted in full (adjusted_starts
    elsewhere): the screens rank the start of the truth's basin lower where the fit is doubted
    (chain3-2px seed 168: 4.63 times the bound with 2, 1.06 with 8; chain3-4px 65, 129, 133:
    2.03, 1.80, 2.21 -> 0.87, 0.45, 0.88), at 35-45% more CPU at 2 and 4 px, and where it is
    misled (chain3-2px seed 114: 5.44 -> 1.18).
    refit_thin_links: fit again the links seen by too few of their tracks in some frame, with
    their parents (:func:`.basins.refitted_links`). All three off in the windows a sequence of
    short tracks starts from, each of which gets a search of its own (tracks-mid seed 9: 78 s of
    CPU with the top-down starts, 43 s without; a window's links are thin at its ends)."""

    max_iterations: int = 50
    robust: bool = True
    robust_rounds: int = 4
    screen_iterations: int = 25
    adjusted_starts: int = 2
    abandon_ratio: float | None = 1.5
    screen_stages: tuple[int, ...] = (5, 10)
    screen_prune_ratio: float = 2.0
    keyframes: int | None = 20
    windows: bool = True
    reversal: bool = True
    hold_still: bool = True
    again_without_outliers: bool = True
    again_starts: int = 6
    doubted_starts: int = 8
    top_down: bool = False
    top_down_where_doubtful: bool = True
    refit_thin_links: bool = True


def _state_from(result: Result, frames: np.ndarray, track_ids, tree: KinematicTree) -> tuple[State, np.ndarray, np.ndarray]:
    """Initial state over all observed frames (unsolved ones NaN) and tracks (NaN where missing)."""
    rows = np.searchsorted(frames, result.frames)
    rot = np.full((len(frames), 3, 3), np.nan)
    trans = np.full((len(frames), 3), np.nan)
    angles = np.zeros((len(frames), len(tree)))
    rot[rows], trans[rows], angles[rows] = result.base_rotation, result.base_translation, result.angles
    solved = np.zeros(len(frames), bool)
    solved[rows] = True
    xyz = np.full((len(track_ids), 3), np.nan)
    index = {t: i for i, t in enumerate(track_ids)}
    has_point = np.zeros(len(track_ids), bool)
    for t, p in zip(result.point_tracks, result.points):
        xyz[index[t]] = p
        has_point[index[t]] = True
    axes = np.where(np.isfinite(result.joint_axis), result.joint_axis, [0.0, 0.0, 1.0])
    points = np.nan_to_num(result.joint_point)
    return State(rot, trans, angles, axes, points, xyz), solved, has_point


def reconstruct_ba(observations: Observations, camera: Camera, tree: KinematicTree,
                   reference_frame: int | None = None, options: BundleOptions = BundleOptions()) -> Result:
    """Articulated structure and motion by bundle adjustment over all frames (module docstring).

    Initial values come from :func:`.initialize.initializations` (closed form over all frames)
    and, where no adjustment from them is consistent with the tracks, from the paper's method;
    the adjustment of lowest cost the test against free links accepts wins (:func:`_accepted`).
    """
    clock = time.perf_counter()
    if options.windows:
        windows = start_windows(observations, observations.frames[0] if reference_frame is None else reference_frame)
        result = _from_window(observations, camera, tree, reference_frame, windows, options) if windows else None
        if result is not None:
            result = _or_without_short_tracks(result, observations, camera, tree, reference_frame, options)
            result.diagnostics["runtime_s"] = time.perf_counter() - clock
            return result
        options = replace(options, windows=False)  # long tracks, or the window failed: every frame from the start
    if options.keyframes is not None and len(observations.frames) > options.keyframes:
        result = _from_keyframes(observations, camera, tree, reference_frame, options)
        if result is not None:
            result = _grow(result, observations, camera, tree, options)
            result = _or_without_outliers(result, observations, camera, tree, reference_frame, options)
            result.diagnostics["runtime_s"] = time.perf_counter() - clock
            return result
        options = replace(options, keyframes=None)  # the keyframes alone failed: every frame from the start
    attempts, fits = _adjusted_starts(observations, camera, tree, reference_frame, options)
    if _best(attempts) is None:
        return _no_start(attempts, observations, tree, reference_frame)
    name, result = _accepted(attempts, fits, (observations, camera, tree))
    result = _grow(result, observations, camera, tree, options)
    result.diagnostics.update(_starts_report(name, attempts))
    result = _or_without_outliers(result, observations, camera, tree, reference_frame, options)
    result.diagnostics["runtime_s"] = time.perf_counter() - clock
    return result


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
    observations and outlier tracks left out, the tracks it relabelled on their new links),
    adjusted once more over every observation and grown from there, where that solves as many
    frames and costs less over every track (:func:`_compared_costs`, each turning joint charged
    as :func:`_accepted` charges it); its diagnostics["solved_again_without"] then counts what
    that search was made without, and the starts it reports are that search's. None where it
    is not made (nothing left out, or the same observations as ``searched``, the last search's)
    or not taken; and the observations searched.

    Outliers and wrong labels mislead the starts (the per-link motions, the joint lines in
    closed form), and the robust adjustment from them can find every outlier and still end in
    a basin near the right one but not in it: on outliers seed 65 the fit kept no outlier and
    moved both wrongly labelled tracks to their links, with residuals of 1.44 px at 1 px of
    noise and 4.4 times the bound; solved again without what it left out, 1.02 times the
    bound (benchmarks/HISTORY.md has the trials it changed)."""
    d = result.diagnostics
    left_out = d["outlier_observations"] > AGAIN_OUTLIER_FRACTION * len(observations.frame)
    if not options.again_without_outliers or not (left_out or d["outlier_tracks"] or d["relabelled_tracks"]):
        return None, searched
    kept = _kept_by(result, observations)
    if searched is not None and _same_observations(kept, searched):
        return None, searched
    wide = replace(options, again_without_outliers=False, adjusted_starts=max(options.adjusted_starts, options.again_starts),
                   abandon_ratio=None)
    again = reconstruct_ba(kept, camera, tree, reference_frame, wide)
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
    od["solved_again_without"] = {"outlier_observations": int(len(observations.frame) - len(kept.frame)),
                                  "outlier_tracks": len(d["outlier_tracks"]),
                                  "relabelled_tracks": len(d["relabelled_tracks"])}
    return other, kept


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


def _same_observations(a: Observations, b: Observations) -> bool:
    """Two subsets of one sequence's observations (:func:`_kept_by`) hold the same rows and labels."""
    return (list(a.track_links) == list(b.track_links) and np.array_equal(a.frame, b.frame)
            and np.array_equal(a.track, b.track))


def _kept_by(result: Result, observations: Observations) -> Observations:
    """The observations ``result`` keeps: without its outlier observations and the observations
    of its outlier tracks, the tracks it relabelled on their new links."""
    d = result.diagnostics
    index = {t: i for i, t in enumerate(observations.track_ids)}
    n_tracks = len(observations.track_ids)
    bad = np.array([frame * n_tracks + index[t] for frame, t in d["outlier_observation_ids"]], dtype=np.int64)
    keep = ~np.isin(observations.frame * n_tracks + observations.track, bad)
    out_tracks = np.zeros(n_tracks, bool)
    out_tracks[[index[t] for t in d["outlier_tracks"]]] = True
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
    """``result``, the solution from windows (:func:`_from_window`), or that of the same search
    without the tracks seen in fewer than MIN_TRACK_FRAMES frames where it solves more frames,
    or as many and costs less over every track (:func:`_compared_costs`, the turning joints
    charged as :func:`_from_window` charges them); its diagnostics["short_tracks"] then lists them.

    A short track's depth hangs on the parallax of one pair of views: a window's adjustment
    can put its point at the camera, where its observations pin the motion (tracks-mid seed
    82: a track of 2 frames at depth 3e-4, axis std 0.05 deg against 7 deg of error), and the
    search from the windows is thrown into another basin by a few such tracks. They hold
    little (the 8 of seed 82's 72 tracks seen in 2 frames: the bound 3.82 -> 3.89 deg without
    them), but neither search is the better one everywhere: of tracks-mid seeds 0-29, without
    them seeds 0 and 8 went from 7.4 and 7.8 times the bound to 1.2 and 0.9, and seed 21 from
    1.0 to 20.6. The costs over every track chose the better of the two on all six seeds
    that differed most (0, 2, 6, 8, 11, 21)."""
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


LEFT_OUT = "left out: a higher cost after a short adjustment than the starts adjusted"


def _adjusted_starts(observations: Observations, camera: Camera, tree: KinematicTree, reference_frame: int | None,
                     options: BundleOptions) -> tuple[list, dict]:
    """Every start of :func:`reconstruct_ba` adjusted over all frames: ``attempts`` [(name,
    Result or None, robust cost or why it failed), ...] and ``fits`` {id of a Result: its fit}
    for :func:`_checked`."""
    attempts = []  # (name, Result or None, robust cost or why it failed)
    fits = {}  # id of an adjusted Result: its fit, for the free-links test of the one used (_checked)
    screens = {}  # id of an initial Result: it (kept alive), its usable start or why not, its screened cost

    stage_best = []  # the lowest cost of every screen so far after each stage

    def score(inits):  # the mirror search (:mod:`.basins`) ranks its starts as the screen does
        fresh = {id(init): init for init in inits if id(init) not in screens}
        prepared = {}
        for key, init in fresh.items():
            why = []
            prepared[key] = (init, _usable_start(init.diagnostics.get("method", "closed-form"), init, observations,
                                                 camera, tree, why), why)
        usable = [key for key, (_, start, _) in prepared.items() if start is not None]
        screen_costs = dict(zip(usable, _screen([prepared[key][1][1] for key in usable], options, stage_best)))
        for key, (init, start, why) in prepared.items():
            screens[key] = (init, start, why, screen_costs.get(key, np.inf))
        return [screens[id(init)][3] for init in inits]

    def screened(inits):
        """[(screened cost, (name, _Start)), ...] of the usable ones, lowest cost first."""
        score(inits)
        out = []
        for init in inits:
            _, start, why, cost = screens[id(init)]
            attempts.extend(why)
            if start is not None:
                out.append((cost, start))
        return sorted(out, key=lambda item: item[0])

    mirror = MirrorStarts(observations, camera, tree, reference_frame)
    # A wrong mirror image can fit nearly as well as the right one, so the costs decide; a
    # short adjustment of each is enough to rank them, and only the best are adjusted in full.
    ranked = screened(initializations(observations, camera, tree, reference_frame, score=score, starts=mirror))
    for rank, (cost, (name, start)) in enumerate(ranked):
        if rank >= options.adjusted_starts:
            attempts.append((name, None, LEFT_OUT))
        elif rank > 0 and options.abandon_ratio is not None and cost > options.abandon_ratio * ranked[0][0]:
            attempts.append((name, None, f"left out: its cost after a short adjustment is above {options.abandon_ratio} "
                                         "times the best start's"))
        else:
            _run(name, start, observations, options, attempts, _best_cost(attempts), fits)
    if not any(result is not None and _consistent(result) for _, result, _ in attempts):
        paper = reconstruct_paper(observations, camera, tree, reference_frame)
        # compared at the noise the closed-form starts share, not at its own two-view noise: a
        # robust cost at a smaller scale is lower for the same residuals (static-base seed 48:
        # the paper's fit won at 794 against 911 at scales 0.64 and 0.96 px, RMSE 7.7 against
        # 1.07 times the bound)
        start = _usable_start("paper", paper, observations, camera, tree, attempts, common_px=mirror.noise)
        if start is not None:
            _run(*start, observations, options, attempts, _best_cost(attempts), fits)
    best = _best(attempts)
    misled = best is None or _wrong_basin(_checked(best[2], fits[id(best[2])]))
    doubted = not misled and options.top_down_where_doubtful and _doubtful(best[2], bool(refitted_links(mirror, False)))
    most = options.doubted_starts if misled or doubted else options.adjusted_starts  # top-down starts, refits
    if misled or options.top_down or doubted:
        # children fitted through their joints (dearer) take from a child only its tracks, not
        # its own motion, which can mislead every start of the links' own. Where the joints
        # hold the links where their tracks do not agree, or no start could be adjusted at
        # all, they did: each top-down start runs to its end, the cost of a wrong basin being
        # no measure to leave one by. Outliers seed 133: link2's rigid reconstructions 150-180
        # deg off in both mirror images, every closed-form start and the paper's put points
        # behind the camera; the top-down fit 4.2 times the bound, 1.06 after the searches
        # again without its outliers.
        for rank, (_, (name, start)) in enumerate(screened(mirror.top_down_starts())):
            if rank >= most:
                attempts.append((name, None, LEFT_OUT))
                continue
            _run(name, start, observations, options, attempts, None if misled else _best_cost(attempts), fits)
            if not misled:
                # beside a fit the test accepts, a top-down fit competes on the links' motions,
                # not on whether a joint turns: a joint the top-down start (from the base's rigid
                # reconstruction alone) holds rigid would win by the turn charge where the
                # accepted fit turns it (chain3-4px seeds 40, 55, 68: joint 1 or 2 reported
                # undetermined, each turning 40 deg; robust cost 516 and 602 above the accepted
                # fit's in 40 and 55, 256 above a turning top-down fit's in 68)
                _leave_out_if_held(attempts, best[2], tree)
        if best is None:
            # with no start of the links' own, only a fit at the noise the per-link fits see
            # stands (a motionless sequence has none to see: its top-down fit would make depths up)
            for k, (name, result, _) in enumerate(attempts):
                if result is not None and not _consistent(result):
                    d = result.diagnostics
                    attempts[k] = (name, None, f"its fit does not explain the tracks at the per-link fits' noise "
                                               f"({d['noise_px']:.3g} px against {d['per_link_noise_px']:.3g})")
    if _best(attempts) is None:
        return attempts, fits
    # links fitted through their joints got them from unadjusted parents: again from the adjusted
    # ones, and so are links seen by too few tracks in some frame, with their parents
    # (:func:`.basins.refitted_links`); where no fit passes the test against free links, every
    # link is (missing40 seed 90: link2's refit from the answer's own base reached the truth's
    # basin, 20.8 -> 0.8 times the bound, where no start of the links' own or top-down did),
    # also where the test could not be made (static-base seed 188: the base's depths
    # unobservable, one base track with a point; the refit of link1 reached the truth's basin,
    # 6.08 -> 0.60), and where the first fit is doubted (chain3-4px seeds 119, 122, 131, 132, 142,
    # 158, 175: 1.5-7.0 -> 0.9-1.3 times the bound; chain3-2px 161: 2.22 -> 0.95), each refit
    # there competing on the links' motions as the top-down fits do
    taken = _accepted(attempts, fits, (observations, camera, tree))[1]
    refitted = list(tree.joints) if doubted or not _passes(taken) else refitted_links(mirror, options.refit_thin_links)
    for _, start in refit_choices(mirror, attempts, score, screened, most, refitted):
        _run(*start, observations, options, attempts, _best_cost(attempts), fits)
        if doubted:
            _leave_out_if_held(attempts, best[2], tree)
    if options.reversal:  # the object's depth reversal of the fit taken: no start above is near it
        _run_reversals(mirror, attempts, fits, screened, observations, camera, tree, options)
    return attempts, fits


def _held_where_turning(result: Result, turning: Result, tree: KinematicTree) -> list[str]:
    """The names of the joints ``result`` holds rigid (a reason given) and ``turning`` does not."""
    return [tree.names[j] for j in tree.joints
            if result.joint_reason[j] is not None and turning.joint_reason[j] is None]


def _leave_out_if_held(attempts: list, accepted: Result, tree: KinematicTree) -> None:
    """The last attempt left out (with the reason) where it holds rigid a joint the fit
    ``accepted`` by the test turns."""
    name, result, _ = attempts[-1]
    if result is None:
        return
    held = _held_where_turning(result, accepted, tree)
    if held:
        attempts[-1] = (name, None, f"it holds joint(s) {', '.join(held)} rigid, which the fit of the "
                                    "links' own motions the test accepts turns")


def _no_start(attempts, observations: Observations, tree: KinematicTree, reference_frame: int | None) -> Result:
    """The failed Result where no start could be adjusted, with every start's reason."""
    why = "; ".join(f"{name}: {why}" for name, _, why in attempts)
    ref_frame = observations.frames[0] if reference_frame is None else reference_frame
    return Result.failure(tree, ref_frame, f"no initialization: {why}", {"method": "ba"})


def _starts_report(name: str | None, attempts) -> dict:
    """The diagnostics of the start ``name`` a solution came from and of what became of the others."""
    return {"initialization": name,
            "initializations_tried": [n for n, r, _ in attempts if r is not None],
            "initializations_left": [{"initialization": n, "why": why} for n, r, why in attempts if r is None]}


def _run_reversals(mirror, attempts, fits, screened, observations, camera, tree, options) -> None:
    """Adjust the depth reversals of the fit :func:`_accepted` takes (:func:`.basins.reversal_choices`)
    into ``attempts``, each kept only where the free-links test accepts its fit or rejects it
    less than the fit taken, with the signs of the fit it reverses."""
    taken_name, taken = _accepted(attempts, fits, (observations, camera, tree))
    for _, start in reversal_choices(mirror, taken_name, taken, screened):
        _run(*start, observations, replace(options, abandon_ratio=REVERSAL_ABANDON_RATIO), attempts,
             _best_cost(attempts), fits)
        name, reversal, _ = attempts[-1]
        if reversal is None:
            continue
        p_value = _p_value(_checked(reversal, fits[id(reversal)]))
        taken_p = _p_value(taken)
        if p_value is not None and p_value < FREE_LINKS_P and not (taken_p is not None and taken_p < p_value):
            # a fit the test rejects does not replace the one taken: a cheaper fit in a wrong
            # basin would otherwise win where no fit passes (outliers seed 69: p 3e-20, cost
            # 3844 against 4836 for a fit the test cannot be made on, RMSE 17 against 1.0).
            # One the test cannot be made on competes by its cost, as every fit of links too
            # sparsely tracked to fit alone does (sparse3 seeds 67, 70, 88: 1.0, 0.6, 0.6
            # times the bound so, 8.2, 7.2, 6.1 with such reversals left out). Where the test
            # rejects the fit taken by more, the reversal competes by its cost: at 40% missing
            # the truth's basin itself can fail the test (missing40 seed 88: the reversal at p
            # 9e-4 against 7e-11 for the fit taken, 0.80 times the bound against 8.55)
            attempts[-1] = (name, None, f"its fit fails the test against free links (p-value {p_value})")
        else:
            # the reflection negates the angles (about the reflected axes): where its adjustment
            # comes back to the minimum it was reflected from, the answer keeps its signs
            align_signs(reversal, taken)


# A depth reversal is left after its first robust run where its cost is above this many times
# the best fit's. In the 27 trials traced (chain3-1px, chain3-2px, tree6, missing40), every
# reversal that ended below the best fit's cost was below 0.99 times it after that run (tree6
# seed 12: 0.77), every other one above 1.016 there; none above 1 ended below 1.
REVERSAL_ABANDON_RATIO = 1.0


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
    keyed = reconstruct_ba(in_frames(observations, keys), camera, tree, reference_frame,
                           replace(options, keyframes=None))
    if not keyed.ok:
        return None
    try:
        result, _, _ = _adjusted_from(interpolated(keyed, frames), observations, camera, tree, options, relabel=False)
    except (ValueError, np.linalg.LinAlgError):
        return None  # as a start that breaks down (:func:`_run`)
    d, k = result.diagnostics, keyed.diagnostics
    _carry_left_out(d, k)
    d.update({key: k[key] for key in _START_KEYS})
    d["keyframes"] = [int(f) for f in keys]
    d["iterations"] += k["iterations"]
    return result


def _from_window(observations: Observations, camera: Camera, tree: KinematicTree, reference_frame: int | None,
                 windows: list[np.ndarray], options: BundleOptions) -> Result | None:
    """The solution on one of the frames ``windows`` [(F,) bool, ...] (the starts of
    :func:`reconstruct_ba` adjusted on each), extended to every frame (:func:`_extended_over`);
    None where no window has a solution or every extension breaks down.

    A window of 6-10 frames does not tell the basins apart that the whole sequence does: from
    each window up to WINDOW_CANDIDATES of its distinct fits are extended, the one
    :func:`_accepted` takes first, and the one with the lowest robust cost over the same tracks
    and frames (:func:`_compared_costs`, each turning joint charged as :func:`_accepted` charges
    it) is taken. Not the free-links test first, as :func:`_accepted` ranks fits: it rejected the
    right one where the tracks are short (tracks-mid seed 1: p 3e-7, robust cost 403.3 against
    415.0 for a fit it accepts at p 0.27, RMSE 1.6 against 3.7 times the bound). An extended fit
    that holds joints rigid competes with its refit turning them (:func:`_released`). A window
    without the reference frame is solved with its frame nearest to it as the reference, and
    the fit taken from it adjusted once more over every frame in the reference's gauge
    (:func:`_in_reference`).
    """
    frames = observations.frames
    ref_frame = int(frames[0] if reference_frame is None else reference_frame)
    inner = replace(options, windows=False)
    untested = {}  # id(Result): its fit, for the test against free links of the one taken
    extensions = []  # (name, window, its starts' report, Result over every frame)
    for window in windows:
        in_window = frames[window]
        own_ref = ref_frame if ref_frame in in_window else int(in_window[np.argmin(np.abs(in_window - ref_frame))])
        candidates, starts = _window_fits(in_frames(observations, in_window), camera, tree, own_ref, inner)
        extensions += [(name, window, starts, result) for name, result in
                       _extended_over([(n, r) for n, r in candidates if r.ok], observations, camera, tree, window,
                                      inner, untested)]
    extensions = _distinct(_most_frames(extensions), observations, camera, tree)
    for name, window, starts, result in list(extensions):
        extensions += [(n, window, starts, r)
                       for n, r in _released(name, result, observations, camera, tree, inner, untested)]
    extensions = _most_frames(extensions)
    if not extensions:
        return None
    results = [r for *_, r in extensions]
    costs = _compared_costs(results, observations, camera, tree) if len(results) > 1 else [0.0]
    for k in np.argsort(np.add(costs, _turn_charges(results, _common_noise(results))), kind="stable"):
        name, window, starts, result = extensions[k]
        moved = _in_reference(result, ref_frame, observations, camera, tree, inner)
        if moved is not None:
            if moved is result and id(result) in untested:
                _checked(result, untested[id(result)])
            result = moved
            break
    else:
        return None
    d = result.diagnostics
    if len(extensions) > 1:
        d["window_candidates"] = [{"initialization": n, "window": [int(f) for f in frames[w]], "robust_cost": c}
                                  for (n, w, _, _), c in zip(extensions, costs)]
    d.update(starts)
    d["initialization"] = name
    d["window"] = [int(f) for f in frames[window]]
    return result


def _most_frames(extensions: list[tuple]) -> list[tuple]:
    """The ``extensions`` [(..., Result), ...] whose Result solved the most frames: one that
    solved fewer explains less of the sequence (and the costs are compared over the frames all
    solved: tracks-mid seed 31 had one of a single frame)."""
    most = max((len(r.frames) for *_, r in extensions), default=0)
    return [e for e in extensions if len(e[-1].frames) == most]


def _distinct(extensions: list[tuple], observations: Observations, camera: Camera, tree: KinematicTree) -> list[tuple]:
    """The ``extensions`` [(..., Result), ...] without those that reached the fit of one before
    them (:func:`_same_fit` over the same observations, :func:`_compared_costs`): several
    windows' fits meet over the sequence (tracks-mid seed 2: three of five), and each would be
    released (:func:`_released`) again."""
    if len(extensions) < 2:
        return extensions
    costs = _compared_costs([r for *_, r in extensions], observations, camera, tree)
    keep = []
    for k, e in enumerate(extensions):
        if not any(_same_fit(e[-1], costs[k], extensions[j][-1], costs[j]) for j in keep):
            keep.append(k)
    return [extensions[k] for k in keep]


def _released(name: str, result: Result, observations: Observations, camera: Camera, tree: KinematicTree,
              options: BundleOptions, untested: dict) -> list[tuple[str, Result]]:
    """[(name, Result)]: ``result`` over every frame with the joints it holds rigid fitted again,
    turning, through them from its own poses of their parents (:func:`.basins.joint_refit_starts`),
    the cheapest refit after the short adjustment adjusted in full where its angles are fitted
    and extended from there; [] where it holds none or no refit can be adjusted. A window's few
    frames can show too little of a joint's turn, and the extension keeps the joint held where
    the sequence sees it turn: with these refits tracks-mid seeds 21 and 29 went from 8.0 and
    3.5 (a joint held) to 2.3 and 0.64 times the bound. Fitted turning and held only by the
    adjustment over every frame, seeds 2 and 26 (joint 2 turning 12 deg in every window and 40
    over the sequence) are no longer held; tested as they were (the turn over the refit's
    frames), their refits held the joint again. Untested against free links, as
    :func:`_extended_over`'s."""
    held = [i for i in tree.joints if result.joint_reason[i] is not None]
    if not held:
        return []
    noise = result.diagnostics.get("per_link_noise_px", np.nan)
    rays = SequenceRays.of(observations, camera, tree, result.reference_frame,
                           noise if np.isfinite(noise) else result.diagnostics["noise_px"])
    # The joints are fitted turning: whether they turn is for the adjustment over every frame
    # to tell. A refit has angles where the tracks of the reference frame reach
    # (:func:`.sparse_links.fit_sparse_link`), with short tracks not every frame: it is
    # adjusted there and extended from there (tracks-mid seed 2: adjusted over every frame,
    # link2's angles filled in past frame 9, it took 81 of its observations for outliers).
    groups = {}  # frames reached: (observations there, [(name, _Start)])
    for refit in joint_refit_starts(rays, [(name, result)], held, always_turn=True):
        if not refit.ok:
            continue
        known = _reached_from_reference(refit, observations)
        part = observations if known.all() else in_frames(observations, refit.frames[known])
        start = _usable_start(refit.diagnostics["method"], interpolated(refit, refit.frames[known]), part, camera,
                              tree, [], common_px=noise)
        if start is not None:
            groups.setdefault(tuple(refit.frames[known]), (part, []))[1].append(start)
    out = []
    for known, (part, starts) in groups.items():
        attempts, fits = [], {}
        cheapest = int(np.argmin(_screen([start for _, start in starts], options)))
        _run(*starts[cheapest], part, options if part is observations else replace(options, hold_still=False),
             attempts, fits=fits)
        adjusted = [(n, r) for n, r, _ in attempts if r is not None]
        window = np.isin(observations.frames, known)
        if window.all():
            out += [(n, _grow(r, observations, camera, tree, options, fits[id(r)], test=False, fits=untested))
                    for n, r in adjusted]
        else:
            out += _extended_over(adjusted, observations, camera, tree, window, options, untested)
    return out


def _reached_from_reference(refit: Result, observations: Observations) -> np.ndarray:
    """(F,) bool: the frames of ``refit`` where each link it fitted through its joint
    (diagnostics["refitted_links"]) has a point whose track is seen in the reference frame too:
    its angles are fitted there only, and filled in elsewhere."""
    frames, uv = observations.dense()  # the refit's frames: it is of the same observations
    seen = np.isfinite(uv[..., 0])
    index = {t: k for k, t in enumerate(observations.track_ids)}
    link_of = np.full(len(observations.track_ids), -1)
    link_of[[index[t] for t in refit.point_tracks]] = refit.point_links
    ref = int(np.searchsorted(frames, refit.reference_frame))
    known = np.ones(len(frames), bool)
    for link in refit.diagnostics.get("refitted_links", []):
        known &= seen[:, (link_of == link) & seen[ref]].any(axis=1)
    known[ref] = True
    return known


def _window_fits(part: Observations, camera: Camera, tree: KinematicTree, reference_frame: int,
                 options: BundleOptions) -> tuple[list[tuple[str, Result]], dict]:
    """The distinct fits of one window's observations ``part`` to extend, [(name, Result), ...]
    (:func:`_window_candidates`), and its starts' report."""
    options = replace(options, reversal=False, top_down=False, top_down_where_doubtful=False,
                      refit_thin_links=False)
    if options.keyframes is not None and len(part.frames) > options.keyframes:  # a long window: on its keyframes
        solved = reconstruct_ba(part, camera, tree, reference_frame, options)
        return ([(solved.diagnostics["initialization"], solved)] if solved.ok else [],
                {key: solved.diagnostics.get(key) for key in _START_KEYS})
    attempts, fits = _adjusted_starts(part, camera, tree, reference_frame, options)
    candidates = [] if _best(attempts) is None else [
        (name, _grow(fit, part, camera, tree, options)) for name, fit in _window_candidates(attempts, fits, (part, camera, tree))]
    return candidates, _starts_report(None, attempts)


def _in_reference(result: Result, ref_frame: int, observations: Observations, camera: Camera, tree: KinematicTree,
                  options: BundleOptions) -> Result | None:
    """``result`` over every frame with ``ref_frame`` as its reference: as it is where it has
    that one, else re-expressed in it and adjusted once more, its decisions on the tracks
    standing (None where that adjustment breaks down)."""
    if result.reference_frame == ref_frame:
        return result
    # an angle the fit has none for (it took its link's observations there for outliers)
    # starts at its nearest frame's: at the new reference, else the link's points would keep
    # the configuration of the old one, and those observations stay outliers (tracks-mid seed
    # 29: 14 of link2's in frames 0 and 1, a joint held in the end)
    angles = np.stack([fill_nearest(column) for column in result.angles.T], axis=1)
    moved = rereference(replace(result, angles=angles), ref_frame)
    fitted = _adjusted_or_none(moved, observations, camera, tree, options, relabel=False)
    if fitted is None:
        return None
    adjusted = fitted[0]
    d, before = adjusted.diagnostics, result.diagnostics
    _carry_left_out(d, before)
    d["iterations"] += before["iterations"]
    return adjusted


# At most this many distinct fits of the window are extended to every frame: of the 42 of
# tracks-mid seeds 0-59 traced, the fit the whole sequence prefers was among the first three but
# once (seed 6: fourth of four, 3.2 against 3.8 times the bound for the third).
WINDOW_CANDIDATES = 3


def _window_candidates(attempts, fits: dict, over: tuple | None = None) -> list[tuple[str, Result]]:
    """[(name, Result), ...]: the fit :func:`_accepted` takes, then the other adjusted starts by
    robust cost, each only where it is not the same fit as one before it, at most
    WINDOW_CANDIDATES; over: (observations, camera, tree) of the window, as :func:`_accepted` takes it."""
    _, taken = _accepted(attempts, fits, over)
    done = [k for _, k in sorted((cost, k) for k, (_, result, cost) in enumerate(attempts) if result is not None)]
    first = next(k for k in done if attempts[k][1] is taken)
    out = []
    for k in [first] + [k for k in done if k != first]:
        name, result, cost = attempts[k]
        if len(out) < WINDOW_CANDIDATES and not any(_same_fit(result, cost, r, c) for _, r, c in out):
            out.append((name, result, cost))
    return [(name, result) for name, result, _ in out]


def _same_fit(a: Result, cost_a: float, b: Result, cost_b: float) -> bool:
    """Two adjustments of the same frames that ended at the same minimum (a start and its
    variant that left out a frame often do): the same robust cost and the same turns from the
    first frame to 1e-3 rad (in any reference frame's gauge, about either axis direction)."""
    if abs(cost_a - cost_b) > 1e-6 * max(abs(cost_a), 1.0) or a.angles.shape != b.angles.shape:
        return False
    turns_a, turns_b = (np.nan_to_num(np.abs(r.angles - r.angles[:1])) for r in (a, b))
    return bool(np.allclose(turns_a, turns_b, atol=1e-3))


def _extended_over(solutions: list[tuple[str, Result]], observations: Observations, camera: Camera,
                   tree: KinematicTree, window: np.ndarray, options: BundleOptions,
                   untested: dict) -> list[tuple[str, Result]]:
    """[(name, Result), ...]: the ``solutions`` on the frames ``window`` (F,) extended
    together a few frames at a time on both sides (:func:`.windows.widened`, the new frames
    posed against each by :func:`.windows.extended`), each time adjusted over every frame they
    cover and grown over the tracks they reach (:func:`_grow`); a fit whose extension breaks
    down is dropped, and so is one that joins another's fit on the way (the same robust cost
    and angles, :func:`_same_fit`: tracks-mid seeds 1 and 2, two of a window's fits). The
    Results are not tested against free links (an adjustment per link): their fits go to
    ``untested`` by the Result's id, for the one taken (:func:`_checked`).
    diagnostics["iterations"]: the fit's and those of its extension"""
    frames = observations.frames
    live = [(name, result, result.diagnostics["iterations"]) for name, result in solutions]
    covered, step = window, extension_step(window)
    while live and not covered.all():
        covered = widened(covered, step)
        part = in_frames(observations, frames[covered])
        # a joint that turns too little in the frames covered so far is held only where the
        # sequence shows it (tracks-mid seed 2: joint 2 turns 12 deg in every window, 40 over all)
        step_options = options if covered.all() else replace(options, hold_still=False)
        adjusted = []  # (name, Result, robust cost, iterations, fit)
        for name, result, iterations in live:
            # the tracks the new frames bring are triangulated on their poses before the
            # adjustment, not after it by :func:`_grow` (an adjustment less per step)
            posed, _, _ = with_new_tracks(extended(result, part, camera), part, camera, tree,
                                          result.diagnostics["noise_px"], _left_out(result.diagnostics))
            fitted = _adjusted_or_none(posed, part, camera, tree, step_options, check=False)
            if fitted is not None and not any(_same_fit(fitted[0], fitted[1], r, c) for _, r, c, _, _ in adjusted):
                adjusted.append((name, *fitted[:2], iterations, fitted[2]))
        live = []
        for name, result, _, iterations, fit in adjusted:
            grown = _grow(result, part, camera, tree, step_options, fit, test=False,
                          fits=untested if covered.all() else None)
            live.append((name, grown, iterations + grown.diagnostics["iterations"]))
    for _, result, iterations in live:
        result.diagnostics["iterations"] = iterations
    return [(name, result) for name, result, _ in live]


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
    puts them on (as a link's tracks fit a motion it does not have). Compared on the tracks all of them keep, a fit that left out the
    tracks of a link it holds rigid would cost as little as the base's tracks (tracks-mid seed
    22: both joints held, robust cost 302.9 against 322.3, RMSE 1.75 times the bound for the
    dearer one). The triangulation starts again in front of the camera where it lands behind
    (:func:`.grow.points_on_links`: rays without parallax). An observation of a track that
    cannot be triangulated there, or still behind the camera, costs what one at the outlier
    threshold does: as the 1000 px residual of
    :func:`_robust_cost` it decided against the right fit where a few of its tracks had no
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


# The diagnostics of the starts: a solve from a first solution's (keyframes, window) reports its.
_START_KEYS = ("initialization", "initializations_tried", "initializations_left")


def adjust(init: Result, observations: Observations, camera: Camera, tree: KinematicTree,
           options: BundleOptions = BundleOptions()) -> tuple[Result, float]:
    """Bundle adjustment from one given initial Result (a previous result, a hand-made guess)
    instead of the automatic starts, its tracks on the links it puts them on: the Result and
    its robust cost at the start's noise scale."""
    result, cost, _ = _adjusted_from(init, observations, camera, tree, options)
    return result, cost


def _adjusted_from(init: Result, observations: Observations, camera: Camera, tree: KinematicTree,
                   options: BundleOptions, **how):
    """:func:`_adjust` (``how``: its keywords) from ``init``, its tracks on the links it puts
    them on: Result, robust cost, fit."""
    return _adjust(_prepare(init, observations, camera, tree, _labels(init, observations, tree)), observations,
                   options, **how)


def _adjusted_or_none(init: Result, observations: Observations, camera: Camera, tree: KinematicTree,
                      options: BundleOptions, **how) -> tuple[Result, float, tuple] | None:
    """(Result, robust cost, fit) of :func:`_adjusted_from`, None where the adjustment breaks
    down (as a start that does, :func:`_run`) or its Result is not ok."""
    try:
        fitted = _adjusted_from(init, observations, camera, tree, options, **how)
    except (ValueError, np.linalg.LinAlgError):
        return None
    return fitted if fitted[0].ok else None


def _left_out(d: dict) -> set:
    """The tracks a fit with diagnostics ``d`` left out on purpose (not to be added again)."""
    return set(d["outlier_tracks"]) | set(d["depth_not_observable"])


def _labels(init: Result, observations: Observations, tree: KinematicTree) -> np.ndarray:
    """(P,) the link of each track: the one ``init`` puts its point on, else its label (-1: none)."""
    labels = tree.link_indices(observations.track_links)
    index = {t: i for i, t in enumerate(observations.track_ids)}
    labels[[index[t] for t in init.point_tracks]] = init.point_links
    return labels


def _carry_left_out(d: dict, before: dict) -> None:
    """The tracks an earlier fit (diagnostics ``before``) left out, kept among those ``d`` reports:
    a later adjustment from it has no points for them, so it does not decide on them again."""
    for key in ("outlier_tracks", "depth_not_observable"):
        d[key] = before[key] + [t for t in d[key] if t not in before[key]]


def _grow(result: Result, observations: Observations, camera: Camera, tree: KinematicTree,
          options: BundleOptions, fit=None, test: bool = True, fits: dict | None = None,
          max_rounds: int = 50) -> Result:
    """The adjustment repeated with the tracks two solved frames see and the start left out, and
    so with the frames they reach (:mod:`.grow`), while it gains frames or tracks. Tracks two
    solved frames see that fit no link are reported with the outlier tracks.
    fit: ``result``'s (State, Layout, Observed) where its test against free links is still to
    be made (:func:`_checked`); test: make it, once, of the Result returned where a round ran or
    ``fit`` is given (else none: the caller adjusts the Result again, or makes it of the fit
    ``fits`` gets, by the Result's id, where given).
    diagnostics["growth_rounds"]: how many adjustments it took (0: the start held everything)"""
    result.diagnostics["growth_rounds"] = 0
    for round_ in range(1, max_rounds + 1):
        d = result.diagnostics
        grown, added, unexplained = with_new_tracks(result, observations, camera, tree, d["noise_px"], _left_out(d))
        if not added:
            break
        try:
            candidate, _, candidate_fit = _adjusted_from(grown, observations, camera, tree, options, check=False)
        except (ValueError, np.linalg.LinAlgError):
            break
        if not candidate.ok or (len(candidate.frames) <= len(result.frames)
                                and len(candidate.point_tracks) <= len(result.point_tracks)):
            break
        candidate.diagnostics["growth_rounds"] = round_
        candidate.diagnostics["iterations"] += d["iterations"]
        _carry_left_out(candidate.diagnostics, d)
        result, fit = candidate, candidate_fit
    if test and fit is not None:
        _checked(result, fit)
    if fits is not None and fit is not None:
        fits[id(result)] = fit
    d = result.diagnostics
    d["outlier_tracks"] = d["outlier_tracks"] + [t for t in unexplained if t not in d["outlier_tracks"]]
    return result


def _residual_dof(n_residuals: int, layout: Layout) -> int:
    """The residual degrees of freedom of a fit of ``layout`` to ``n_residuals`` coordinates;
    raises ValueError where there are none: such a fit meets its observations whatever the
    noise, and its noise estimate of 0 would be taken for the scale of what is built on it
    (tracks-mid seed 31: windows' fits of one frame and 2 points, extended over 20 frames and
    still holding 2, their tracks triangulated at a scale of 0)."""
    dof = n_residuals - layout.n_params
    if dof < 1:
        raise ValueError(f"{n_residuals} residual coordinates for {layout.n_params} parameters: "
                         "no degree of freedom left to tell the fit from the noise")
    return dof


def _dof_factor(layout: Layout, n_observations: int) -> float:
    """Residuals of a fit are smaller than the noise by sqrt(dof / n): the noise scale
    estimated from them is corrected by the inverse, so that the outlier test keeps its level."""
    n_res = 2 * n_observations
    return float(np.sqrt(n_res / max(n_res - layout.n_params, 1)))


def _usable_start(name, init, observations, camera, tree, attempts, common_px: float | None = None):
    """(name, _Start) of an initial Result, or None with the reason appended to ``attempts``
    (common_px: as :func:`_prepare` takes it)."""
    # a joint the start reports undetermined (with its reason) stays so; one without is a hole
    holes = [i for i in tree.joints if not np.isfinite(init.joint_point[i]).all() and init.joint_reason[i] is None]
    if not init.ok or holes or len(init.point_tracks) == 0:
        attempts.append((name, None, init.message or "no joint points or 3D points to start from"))
        return None
    return name, _prepare(init, observations, camera, tree, common_px=common_px)


def _best(attempts) -> tuple | None:
    """(robust cost, name, Result) of the start adjusted so far with the lowest cost, None
    before the first."""
    done = [(cost, name, result) for name, result, cost in attempts if result is not None]
    return min(done, key=lambda d: d[0]) if done else None


def _best_cost(attempts) -> float | None:
    """The lowest robust cost of the starts adjusted so far, None before the first."""
    best = _best(attempts)
    return None if best is None else best[0]


def _run(name, start, observations, options, attempts, best_cost: float | None = None, fits: dict | None = None) -> None:
    """Adjust one start in full; its Result and cost, or why it broke down or was left, go to
    ``attempts``. fits: where given, gets the fit of its Result (by id) for :func:`_checked`,
    which the Result then still needs; else the Result has its test."""
    abandon_above = None if best_cost is None or options.abandon_ratio is None else options.abandon_ratio * best_cost
    try:
        result, cost, fit = _adjust(start, observations, options, abandon_above, check=fits is None)
    except (ValueError, np.linalg.LinAlgError) as exc:
        # e.g. outlier rejection left a free frame without observations: a failed start,
        # reported as such rather than raised
        attempts.append((name, None, f"the adjustment broke down ({exc})"))
        return
    except _Abandoned as left:
        if left.iterations is None:
            why = f"left after its first robust run: robust cost {left.cost:.4g}, above"
        else:
            why = (f"left after {left.iterations} iterations of its first robust run: robust cost {left.cost:.4g}, "
                   f"above {EARLY_ABANDON_MARGIN} x")
        attempts.append((name, None, f"{why} {options.abandon_ratio} times the best start's {best_cost:.4g}"))
        return
    if fits is not None:
        fits[id(result)] = fit
    attempts.append((name, result, cost))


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


def _checked(result: Result, fit) -> Result:
    """``result`` with the test of its fit against free links in its diagnostics (:mod:`.model_check`;
    one adjustment per link, so only for the Results that are used). fit: (State, Layout, Observed)"""
    if "free_links_test" not in result.diagnostics:
        result.diagnostics["free_links_test"] = free_links_test(*fit).as_dict()
    return result


class _Abandoned(Exception):
    """A start left in or after its first robust run, its cost far above the best start's;
    iterations: those of the run where it was left in it (None: after it)."""

    def __init__(self, cost: float, iterations: int | None = None):
        super().__init__(cost)
        self.cost, self.iterations = cost, iterations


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
    refit from the first search's reached, 0.60 -> 11.8 times the bound)."""
    p_value = _p_value(result)
    return bool((FREE_LINKS_P <= p_value < DOUBT_P if p_value is not None else sparse)
                and _angle_sigma(result) >= DOUBT_SIGMA)


def _angle_sigma(result: Result) -> float:
    """RMS of the result's joint-angle sigmas (rad) over the turning joints and the frames where
    they are estimated; 0 where it has none."""
    if result.angles_std is None:
        return 0.0
    sigmas = result.angles_std[:, 1:]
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
    return (d["converged"] and d["noise_px"] < 2.0 * d["per_link_noise_px"] + 1e-6
            and d["outlier_observations"] < 0.25 * n_obs)


@dataclass
class _Start:
    """One initial Result set up for adjustment: its state over all frames and tracks, the
    layout of the free parameters, the observations it can explain, and what it leaves out.

    common_px: the noise scale at which starts are compared (the per-link fits', which every
    start shares); behind: observations in front of no camera under the initial values
    """

    init: Result
    state: State
    layout: Layout
    observed: Observed
    solved: np.ndarray
    failed: dict
    reasons: list
    depth: float
    ref: int
    track_link: np.ndarray
    behind: int
    common_px: float
    rows: np.ndarray
    behind_rows: np.ndarray
    screen_tracks: np.ndarray


def _prepare(init: Result, observations: Observations, camera: Camera, tree: KinematicTree,
             labels: np.ndarray | None = None, common_px: float | None = None) -> _Start:
    """The initial Result over all frames and tracks, with the frames and joints it can free.
    labels: (P,) the link of each track where not the observations' (-1: none); common_px: the
    noise scale (px) its robust cost is compared at, where finite (default: the start's
    ``per_link_noise_px``, else its residuals' robust scale)"""
    frames = observations.frames
    ref = int(np.searchsorted(frames, init.reference_frame))
    state, initialized, has_point = _state_from(init, frames, observations.track_ids, tree)
    # Frames the initialization could not solve start from their nearest solved neighbour; the
    # adjustment either pulls them in or they are reported as failed below.
    nearest = nearest_index(initialized)
    # An angle the start does not know (a Result's angle of a joint nothing it kept showed in
    # that frame) starts from the nearest frame's: a NaN would put the observations it moves
    # behind the camera, out of the adjustment for good (chain8 seed 11: a link's only
    # observation in a frame, left out so by the growth's adjustment, its angle reported NaN).
    angles = np.stack([fill_nearest(column) for column in state.angles[nearest].T], axis=1)
    state = replace(state, rot=state.rot[nearest], trans=state.trans[nearest], angles=angles)
    frame_row = np.searchsorted(frames, observations.frame)
    track_link = tree.link_indices(observations.track_links) if labels is None else labels
    on_link = has_point[observations.track] & (track_link[observations.track] >= 0)
    counts = np.bincount(frame_row[on_link], minlength=len(frames))
    solved = counts >= 6 + len(tree) - 1
    solved[ref] = True
    failed = {int(f): f"{counts[f]} observations of reconstructed tracks; the frame needs {6 + len(tree) - 1}"
              for f in np.nonzero(~solved)[0]}

    keep = solved[frame_row] & has_point[observations.track] & (track_link[observations.track] >= 0)
    x = camera.normalized_from_pixels(observations.uv)
    keep &= np.isfinite(x).all(axis=1)
    observed = Observed(frame_row[keep], observations.track[keep], track_link[observations.track[keep]],
                        x[keep], camera.pixels_from_normalized_jacobian(x[keep]))
    # The initial values put some points (nearly) at or behind the camera in some frames: those
    # observations have no image under the model, so they start out as outliers.
    z = depths(state, tree, observed.tuple)
    in_front = z > 1e-3 * np.median(z[z > 0]) if np.any(z > 0) else z > 0
    behind = int(np.sum(~in_front))
    observed = observed.subset(in_front)
    rows = np.nonzero(keep)[0]  # the observation row of each observed one

    angle_range = np.ptp(state.angles[initialized], axis=0)
    free_joints = np.arange(len(tree)) > 0
    reasons = list(init.joint_reason)
    for i in tree.joints:
        if reasons[i] is not None:
            free_joints[i] = False
            state.angles[:, i] = 0.0
        elif angle_range[i] < MIN_JOINT_RANGE:
            free_joints[i] = False
            reasons[i] = f"the joint turns by {np.degrees(angle_range[i]):.2f} deg over the sequence; its axis is not determined"
            state.angles[:, i] = 0.0
    free_frames = solved.copy()
    free_frames[ref] = False
    layout = Layout(tree, free_frames, free_joints, has_point.copy())
    depth = float(np.exp(np.mean(np.log(state.xyz[has_point & (state.xyz[:, 2] > 0), 2]))))
    common = common_px if common_px is not None and np.isfinite(common_px) else init.diagnostics.get(
        "per_link_noise_px", np.nan)
    common = common if np.isfinite(common) else robust.noise_scale(residuals(state, tree, observed.tuple, observed.whiten))
    screen = _screen_frames(len(frames), ref)[frame_row] & (track_link[observations.track] >= 0)
    screen_tracks = _screen_tracks(frame_row[screen], observations.track[screen],
                                   track_link[observations.track[screen]], len(frames), len(track_link))
    return _Start(init, state, layout, observed, solved, failed, reasons, depth, ref, track_link, behind, common,
                  rows[in_front], rows[~in_front], screen_tracks)


def _robust_cost(start: _Start, state: State, observed: Observed, unexplained_px: float = 1000.0) -> float:
    """Cauchy cost of ``observed`` at the common noise scale; an observation with no image
    (behind the camera) costs as much as a residual of ``unexplained_px``."""
    r = residuals(state, start.layout.tree, observed.tuple, observed.whiten)
    rho = robust.cauchy(np.einsum("ni,ni->n", r, r), start.common_px)[0]
    unexplained = float(robust.cauchy(np.array([unexplained_px**2]), start.common_px)[0][0])
    return float(np.sum(np.where(np.isfinite(rho), rho, unexplained))) + start.behind * unexplained


def _screen(starts: list[_Start], options: BundleOptions, stage_best: list[float] | None = None) -> list[float]:
    """Robust costs after a short robust adjustment at the common noise scale (up to
    ``options.screen_iterations`` iterations), each over at most SCREEN_FRAMES frames spread
    evenly over the sequence (the reference among them): ranking the starts, which differ in
    the links' mirror images and joints, needs the whole motion, not every frame of it, and a
    long sequence would make the many screens of the mirror search cost as much as its frames.
    Every start is screened on the same frames, and on the same tracks (at most SCREEN_TRACKS
    per link, :func:`_screen_tracks`).

    Successive halving: the runs stop at the iteration counts ``options.screen_stages``, and a
    start whose cost there is above ``options.screen_prune_ratio`` times the lowest any start
    had there (these or, in ``stage_best``, updated here, those screened before) is left with
    that cost. The lowest cost of all is always a complete run's, and one left is above the
    ratio times it.
    """
    stages = sorted({k for k in options.screen_stages if 0 < k < options.screen_iterations}) + [options.screen_iterations]
    stage_best = [] if stage_best is None else stage_best
    stage_best += [np.inf] * (len(stages) - len(stage_best))
    runs = []
    for start in starts:
        keep = _screen_frames(len(start.solved), start.ref)
        observed = start.observed.subset(keep[start.observed.frame] & start.screen_tracks[start.observed.track])
        layout = replace(start.layout, free_frames=start.layout.free_frames & keep,
                         free_points=start.layout.free_points & start.screen_tracks)
        runs.append((Problem(layout, observed, start.common_px, start.depth), observed))
    sols, costs = [None] * len(starts), [np.inf] * len(starts)
    alive, done = list(range(len(starts))), 0
    for k, stage in enumerate(stages):
        for i in alive:
            if sols[i] is None or not sols[i].converged:
                sols[i] = levenberg_marquardt(runs[i][0], starts[i].state, stage - done, resume=sols[i])
                costs[i] = _robust_cost(starts[i], sols[i].state, runs[i][1])
        done = stage
        stage_best[k] = min([stage_best[k]] + [costs[i] for i in alive])
        if k < len(stages) - 1:
            alive = [i for i in alive if costs[i] <= options.screen_prune_ratio * stage_best[k]]
    return costs


# The screens run on this many frames at most (all of the benchmark's 20-frame scenes), and on
# this many tracks of each link (all of the benchmark's but tracks-mid's 24).
SCREEN_FRAMES = 40
SCREEN_TRACKS = 16


def _screen_frames(n_frames: int, ref: int) -> np.ndarray:
    """(F,) bool: at most SCREEN_FRAMES frames spread evenly, the reference among them."""
    keep = np.zeros(n_frames, bool)
    keep[::-(-n_frames // SCREEN_FRAMES)] = True
    keep[ref] = True
    return keep


def _screen_tracks(frame, track, link, n_frames: int, n_tracks: int) -> np.ndarray:
    """(P,) bool: the tracks of each link the screens use, all where it has at most SCREEN_TRACKS,
    else that many: each time the one that sees the most frames none of those taken sees, then
    the one seen most (each frame keeps what it can of the link, and long tracks hold its shape).

    frame, track, link: (n,) the observations (in the screen frames) and their tracks' links
    """
    seen = np.zeros((n_frames, n_tracks), bool)
    seen[frame, track] = True
    taken = np.zeros(n_tracks, bool)
    for l in np.unique(link):
        mine = np.zeros(n_tracks, bool)
        mine[track[link == l]] = True
        if mine.sum() <= SCREEN_TRACKS:
            taken |= mine
            continue
        covered = np.zeros(n_frames, bool)
        for _ in range(SCREEN_TRACKS):
            gain = np.where(mine & ~taken, (seen & ~covered[:, None]).sum(axis=0) * n_frames + seen.sum(axis=0), -1)
            k = int(np.argmax(gain))
            taken[k] = True
            covered |= seen[:, k]
    return taken


def _adjust(start: _Start, observations: Observations, options: BundleOptions, abandon_above: float | None = None,
            relabel: bool = True, check: bool = True):
    """Robust adjustment, outlier rejection and the final least squares from one start.

    abandon_above: stop after the first robust run if the robust cost is above this (or in it,
    :func:`_first_run`)
    relabel: score the tracks on the links between the robust runs (:func:`_robust_rounds`)
    check: test the fit against free links (else the caller does, :func:`_checked`)
    returns: the Result, the robust cost of its residuals (to compare initializations) and the
    fit (State, Layout, Observed) the test takes
    raises: _Abandoned
    """
    init, state, layout, observed, solved = start.init, start.state, start.layout, start.observed, start.solved.copy()
    failed, reasons, depth, ref, track_link, behind = dict(start.failed), start.reasons, start.depth, start.ref, start.track_link, start.behind
    tree, frames = layout.tree, observations.frames
    diagnostics = {"method": "ba", "structure_frame": init.diagnostics.get("structure_frame")}
    given = tree.link_indices(observations.track_links)  # the tracks' labels, against which moves are reported

    _residual_dof(2 * len(observed.frame), layout)  # before the robust runs, whose noise scale it would make 0
    outlier_obs = np.zeros(len(observed.frame), bool)
    bad_tracks = np.zeros(len(observations.track_ids), bool)
    iterations = 0
    if options.robust:
        state, observed, track_link, bad_tracks, scale, iterations = _robust_rounds(
            start, state, layout, observed, options, abandon_above, relabel)
        layout = replace(layout, free_points=layout.free_points & ~bad_tracks)
        kept = ~bad_tracks[observed.track]
        r = residuals(state, tree, observed.tuple, observed.whiten)
        outlier_obs = robust.outlier_observations(r, scale) | ~kept
        # A frame the adjustment could not fit (most of its observations outliers) is dropped.
        frame_bad = np.bincount(observed.frame[kept], weights=outlier_obs[kept], minlength=len(frames))
        frame_all = np.bincount(observed.frame[kept], minlength=len(frames))
        unfit = solved & (frame_bad > 0.5 * np.maximum(frame_all, 1))
        unfit[ref] = False
        for f in np.nonzero(unfit)[0]:
            failed[int(f)] = f"the adjustment does not fit this frame ({int(frame_bad[f])} of {frame_all[f]} observations are outliers)"
        solved &= ~unfit
        layout = replace(layout, free_frames=layout.free_frames & solved)
        outlier_obs |= unfit[observed.frame]
    far = _receding(state, layout.free_points & ~bad_tracks)
    layout = replace(layout, free_points=layout.free_points & ~bad_tracks & ~far)
    inlier = ~outlier_obs & layout.free_points[observed.track]
    final = Problem(layout, observed.subset(inlier), None, depth)
    reasons = list(reasons)
    turning, held_params = None, 0  # the pass before the last joints were held, their line and angle parameters
    while True:  # each pass holds at least one more joint rigid, or is the last
        sol = levenberg_marquardt(final, state, options.max_iterations)
        state, iterations = sol.state, iterations + sol.iterations
        r = residuals(state, tree, final.observed.tuple, final.observed.whiten)
        if turning is not None and _turn_shows(r, turning[3], turning[4], held_params):
            # the Wald test leaves out the angles' correlations through the axis, and at high
            # noise its linearization: the cost of holding the joints says they turn after all
            # (chain3-4px seed 18, truth-started: joint 1 turning 28 deg, Wald 37.9 against
            # 43.8, and the held fit failed the test against free links at p 7e-7)
            sol, layout, final, r, sigma2, cov_struct, cov_frame, reasons = turning
            state = sol.state
            break
        sigma2 = float(np.sum(r**2) / _residual_dof(r.size, layout))
        cov_struct, cov_frame = final.covariance(state)
        still, why, n_angles = _still_joints(state, layout, cov_frame, sigma2)
        if not still.any() or not options.hold_still:
            break
        turning = (sol, layout, final, r, sigma2, cov_struct, cov_frame, list(reasons))
        held_params = int(np.sum(4 + n_angles[still[1:]]))
        # held rigid to its parent and adjusted again: an axis fitted to the noise is no axis
        for i in np.nonzero(still)[0]:
            reasons[i] = why[i]
        angles = state.angles.copy()
        angles[:, still] = 0.0
        state = replace(state, angles=angles)
        layout = replace(layout, free_joints=layout.free_joints & ~still)
        final = Problem(layout, final.observed, None, depth)
    seen = np.zeros((len(frames), len(tree)), bool)
    seen[final.observed.frame, final.observed.link] = True
    observable = (seen.astype(int) @ tree.moved_by().astype(int)) > 0
    observable[:, 0] = True
    observable[ref] = True
    result = _assemble(state, layout, solved, frames, ref, observations, track_link, reasons, sigma2,
                       cov_struct, cov_frame, observable)
    diagnostics.update(
        reprojection_rmse_px=float(np.sqrt(np.mean(np.sum(r**2, axis=1)))),
        noise_px=float(np.sqrt(sigma2)),
        failed_frames=[{"frame": int(frames[f]), "reason": failed[f]} for f in sorted(failed)],
        outlier_tracks=[observations.track_ids[t] for t in np.nonzero(bad_tracks)[0]],
        depth_not_observable=[observations.track_ids[t] for t in np.nonzero(far)[0]],
        outlier_observations=int(np.sum(outlier_obs & ~bad_tracks[observed.track])) + behind,
        outlier_observation_ids=_observation_ids(
            observations, np.concatenate([start.rows[outlier_obs & ~bad_tracks[observed.track]], start.behind_rows])),
        relabelled_tracks=[{"track": observations.track_ids[t], "from": tree.names[given[t]],
                            "to": tree.names[track_link[t]]}
                           for t in np.nonzero((track_link != given) & (given >= 0) & (track_link >= 0))[0]],
        inlier_observations=int(inlier.sum()),
        angles_not_observed=_angles_not_observed(observable, solved, layout.free_joints, frames, tree),
        per_link_noise_px=init.diagnostics.get("per_link_noise_px", np.nan),
        iterations=iterations, converged=bool(sol.converged),
    )
    result.diagnostics = diagnostics
    fit = (state, layout, final.observed)
    if check:
        _checked(result, fit)
    # Initializations are compared at one noise scale, the per-link fits', which all share, with
    # the links the adjustment decided, and with the points left out as receding fitted to the
    # poses it ended at (they were held where the robust runs left them).
    robust_cost = _robust_cost(start, _receded_points_fitted(state, layout, observed, far, depth), observed)
    return result, robust_cost, fit


def _robust_rounds(start: _Start, state: State, layout: Layout, observed: Observed, options: BundleOptions,
                   abandon_above: float | None = None, relabel: bool = True):
    """Cauchy adjustments with an annealed noise scale, the tracks' links checked after each.

    The scale starts at what the initial values leave and shrinks as the solution improves, so
    outliers lose their pull as it does. After each adjustment every track is scored on every
    link (:mod:`.track_labels`): a wrongly labelled track moves to the link that explains it,
    one no link explains is left out, and the next adjustment runs without their pull; the
    decisions are made afresh each round from the given labels, so an early one at a coarse
    scale is not final. relabel False: the tracks are not scored (their labels stand), the
    rounds only anneal the scale.
    returns: state, observed (with the links decided), track_link (P,), bad_tracks (P,), the
    noise scale (px) of the last adjustment's inliers and the iterations
    raises: _Abandoned where the robust cost is above ``abandon_above`` after the first run
    """
    tree, n_tracks = layout.tree, len(start.track_link)
    given = start.track_link
    link, bad, held = given.copy(), np.zeros(n_tracks, bool), np.zeros(n_tracks, bool)
    scale = robust.noise_scale(residuals(state, tree, observed.tuple, observed.whiten))
    iterations = 0
    for round_ in range(options.robust_rounds):
        out = bad | held
        use = observed.subset(~out[observed.track])
        problem = Problem(replace(layout, free_points=layout.free_points & ~out), use, scale, start.depth)
        if round_ == 0 and abandon_above is not None:
            sol = _first_run(start, problem, state, observed, options.max_iterations, abandon_above)
        else:
            sol = levenberg_marquardt(problem, state, options.max_iterations, ROBUST_TOLERANCE)
        state, iterations = sol.state, iterations + sol.iterations
        r = residuals(state, tree, use.tuple, use.whiten)
        previous, scale = scale, robust.inlier_scale(r)
        n_inliers = int(np.sum(~robust.outlier_observations(r, scale)))
        scale *= _dof_factor(problem.layout, n_inliers)
        changed = False
        if relabel and round_ < options.robust_rounds - 1:
            scores = track_labels.link_scores(state.cam_from_ref_link(tree), state.xyz, observed.frame,
                                              observed.track, observed.x, observed.whiten, n_tracks, scale)
            new_link, new_bad, new_held = track_labels.decide(scores, given)
            new_bad &= layout.free_points
            new_held &= layout.free_points & _few_per_link(new_held, new_link, layout.free_points, len(tree))
            moved = np.nonzero(new_link != link)[0]
            changed = len(moved) > 0 or bool(np.any(new_bad != bad)) or bool(np.any(new_held != held))
            xyz = state.xyz.copy()
            # a track adjusted on another link, or not adjusted, starts from its scored point
            fresh = np.nonzero((new_link != link) | held)[0]
            xyz[fresh] = scores.xyz[fresh, new_link[fresh]]
            state = replace(state, xyz=xyz)
            link, bad, held = new_link, new_bad, new_held
            observed = replace(observed, link=link[observed.track])
        if not changed and scale > 0.9 * previous:
            break
    return state, observed, link, bad, scale, iterations


def _first_run(start: _Start, problem: Problem, state: State, observed: Observed, max_iterations: int,
               abandon_above: float):
    """The first robust run of :func:`_robust_rounds` (its Solution) for a start that is left
    where its robust cost ends above ``abandon_above``, or is already above EARLY_ABANDON_MARGIN
    times that after EARLY_CHECK_FROM iterations or any EARLY_CHECK_EVERY after them: the run
    goes on exactly as one uninterrupted run would (:func:`.bundle_solver.levenberg_marquardt`
    resumed). raises: _Abandoned"""
    done, sol, chunk = 0, None, EARLY_CHECK_FROM
    while True:
        chunk = min(chunk, max_iterations - done)
        sol = levenberg_marquardt(problem, state, chunk, ROBUST_TOLERANCE, resume=sol)
        done += chunk
        finished = sol.converged or done >= max_iterations
        cost = _robust_cost(start, sol.state, observed)
        if cost > (1.0 if finished else EARLY_ABANDON_MARGIN) * abandon_above:
            raise _Abandoned(cost, None if finished else done)
        if finished:
            return replace(sol, iterations=done - chunk + sol.iterations)
        chunk = EARLY_CHECK_EVERY


# A start whose robust cost is above EARLY_ABANDON_MARGIN times the limit of its first robust run
# after EARLY_CHECK_FROM of its iterations (and every EARLY_CHECK_EVERY after them) is left
# there. Traced on 415 first runs with a limit (138 trials of chain3-1px, 2px, 4px, missing40,
# chain8, outliers, tree6, static-base, sparse3): after 15 iterations, the runs that ended
# below their limit were at most 1.29 times it there (chain3-1px seed 1), and those that became
# the best fit at most 1.04 (outliers seed 1); the rule leaves 25% of those runs' iterations
# out, none of a run that ended below its limit.
EARLY_CHECK_FROM = 15
EARLY_CHECK_EVERY = 5
EARLY_ABANDON_MARGIN = 1.3


def _turn_shows(r_held, r_turning, sigma2: float, n_params: int) -> bool:
    """The fit with joints held (its residuals ``r_held`` (n, 2)) costs more than the fit with
    them turning (``r_turning`` (n, 2), noise variance ``sigma2``) by more than TURN_SIGNIFICANCE
    of chi-square with the held joints' ``n_params`` line and angle parameters."""
    increase = float(np.sum(r_held**2) - np.sum(r_turning**2)) / sigma2
    return increase > chi2.ppf(TURN_SIGNIFICANCE, n_params)


def _still_joints(state: State, layout: Layout, cov_frame, sigma2: float):
    """(L,) bool: the free joints whose angles are all within the noise of 0, the reasons, and
    the frames (J,) each joint's test was over.

    A Wald test: the squared angles over their variances (the diagonal of the frames' covariance
    blocks; their correlations through the axis are left out), summed over the free frames, is
    chi-square with that many degrees of freedom where the joint does not turn. A sparse link
    whose joint never turns can otherwise keep a small turn about some axis that fits its few
    tracks' noise.
    """
    n_joints = len(layout.tree) - 1
    var = np.einsum("fii->fi", cov_frame)[:, 6:6 + n_joints] * sigma2  # (F_free, J)
    theta = state.angles[layout.free_frames][:, 1:]
    usable = np.isfinite(var) & (var > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        statistic = np.where(usable, theta**2 / var, 0.0).sum(axis=0)
    n = usable.sum(axis=0)
    threshold = chi2.ppf(TURN_SIGNIFICANCE, np.maximum(n, 1))
    still = np.zeros(len(layout.tree), bool)
    still[1:] = layout.free_joints[1:] & (n > 0) & (statistic < threshold)
    why = [None] + [f"the joint does not turn as far as the data can tell: its angles are within the noise of 0 "
                    f"(Wald statistic {statistic[j]:.1f} over {n[j]} frames; a turn shows above {threshold[j]:.1f})"
                    for j in range(n_joints)]
    return still, why, n


def _few_per_link(flag, link, has_point, n_links: int, fraction: float = 1.0 / 3.0) -> np.ndarray:
    """(P,) bool: the tracks of links on which at most ``fraction`` of the tracks are flagged.
    Where more are ambiguous, two links move alike (a joint that hardly turns): holding them out
    would leave a link without tracks for what is the joint's ambiguity, not the labels'."""
    total = np.bincount(link[has_point], minlength=n_links)
    flagged = np.bincount(link[has_point & flag], minlength=n_links)
    return (flagged <= fraction * total)[np.where(link >= 0, link, 0)]


def _observation_ids(observations: Observations, rows) -> list:
    """[frame, track id] of the given observation rows, in frame then track order."""
    rows = np.asarray(rows, dtype=np.int64)
    rows = rows[np.lexsort((observations.track[rows], observations.frame[rows]))]
    return [[int(observations.frame[k]), observations.track_ids[observations.track[k]]] for k in rows]


def _angles_not_observed(observable, solved, free_joints, frames, tree) -> dict:
    """{joint (child link name): [frames]} where a determined joint's angle is left NaN: no
    inlier observation of a link it moves in that frame (missing, or all rejected as outliers)."""
    missing = solved[:, None] & ~observable & free_joints[None, :]
    return {tree.names[i]: [int(f) for f in frames[missing[:, i]]] for i in tree.joints if missing[:, i].any()}


def _receded_points_fitted(state: State, layout: Layout, observed: Observed, far: np.ndarray, depth: float) -> State:
    """``state`` with the points ``far`` (P,) (left out as receding) fitted alone to their
    observations, everything else held: for the robust cost only, which would otherwise charge
    a fit for the tracks whose depth it found unobservable (static-base seed 80: two such tracks
    cost 92 and 132 against about 25 for any other, and a wrong fit that kept them won at 906
    against 1035, RMSE 24 against 0.8 times the bound)."""
    far = far & (state.xyz[:, 2] > 0)  # (one behind the reference camera stays where it is)
    if not far.any():
        return state
    alone = Layout(layout.tree, np.zeros_like(layout.free_frames), np.zeros_like(layout.free_joints), far)
    # no depth prior: the held poses fix the gauge, and the prior would pull the points in
    problem = Problem(alone, observed.subset(far[observed.track]), None, depth, prior_weight=0.0)
    return levenberg_marquardt(problem, state, RECEDED_ITERATIONS).state


# Levenberg-Marquardt iterations of the receded points' fit (each point a 3 x 3 problem of its own).
RECEDED_ITERATIONS = 20


def _receding(state: State, candidates, factor: float = 20.0) -> np.ndarray:
    """(P,) bool: points the adjustment pushed far beyond the others, whose depth the data does not
    hold (no parallax, or observations the model cannot explain)."""
    z = state.xyz[:, 2]
    median = np.median(z[candidates])
    return candidates & ~((z > median / factor) & (z < median * factor))


def _assemble(state, layout, solved, frames, ref, observations, track_link, reasons, sigma2, cov_struct, cov_frame,
              observable):
    """Result in the spec's gauge (median point depth 1) with canonical joint points and stds.

    observable: (F, L) bool, whether joint k's angle in frame f is seen through some link below it
    """
    tree = layout.tree
    points_ok = layout.free_points
    scale = 1.0 / float(np.median(state.xyz[points_ok, 2]))
    xyz = state.xyz * scale
    axes = np.full((len(tree), 3), np.nan)
    joint_point = np.full((len(tree), 3), np.nan)
    axis_std = np.full(len(tree), np.nan)
    point_std = np.full(len(tree), np.nan)
    slot = layout.joint_slot()
    for i in tree.joints:
        if not layout.free_joints[i]:
            continue
        n, q = state.axes[i], state.points_on_axis[i] * scale
        child = points_ok & (track_link == i)
        if child.any():
            centre = xyz[child].mean(axis=0)
            q = q + n * ((centre - q) @ n)
        axes[i], joint_point[i] = n, q
        block = cov_struct[4 * slot[i]:4 * slot[i] + 4, 4 * slot[i]:4 * slot[i] + 4] * sigma2
        with np.errstate(invalid="ignore"):
            axis_std[i] = np.degrees(np.sqrt(np.trace(block[:2, :2])))
            point_std[i] = np.sqrt(np.trace(block[2:, 2:])) * scale
    n_joints = len(tree) - 1
    angles_std = np.zeros((len(frames), len(tree)))
    var = np.einsum("fii->fi", cov_frame)[:, 6:6 + n_joints] * sigma2
    angles_std[layout.free_frames, 1:] = np.sqrt(np.maximum(var, 0.0))
    angles_std[:, ~layout.free_joints] = np.nan
    angles_std[:, 0] = 0.0
    # A joint none of whose links below it is seen in a frame has no angle there.
    angles = np.where(observable, state.angles, np.nan)
    angles_std = np.where(observable, angles_std, np.nan)
    return Result(
        tree=tree, reference_frame=int(frames[ref]), scale_gauge=SCALE_GAUGE,
        joint_axis=axes, joint_point=joint_point, joint_reason=tuple(reasons),
        axis_std_deg=axis_std, point_std=point_std,
        frames=frames[solved], base_rotation=state.rot[solved], base_translation=state.trans[solved] * scale,
        angles=angles[solved], angles_std=angles_std[solved],
        point_tracks=tuple(t for t, k in zip(observations.track_ids, points_ok) if k),
        point_links=track_link[points_ok], points=xyz[points_ok],
    )
