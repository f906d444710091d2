"""One start adjusted over a sequence into a Result (:mod:`.bundle`, steps 2-6): the robust rounds
and their decisions on the tracks, the joints that do not turn, the plain least squares on the
inliers, the covariance, the growth over the tracks left out; and the short robust screens' frames
and tracks."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.stats import chi2

from ..camera import Camera
from ..model import KinematicTree
from ..observations import Observations
from ..result import SCALE_GAUGE, Result, canonical_joint_point, continuous_angles
from . import robust, track_labels
from .bundle_model import Layout, State, depths, residuals
from .bundle_solver import Observed, Problem, Solution, levenberg_marquardt
from .grow import with_new_tracks
from .model_check import free_links_test
from .sparse_links import TURN_SIGNIFICANCE, fill_nearest_columns, nearest_index


MIN_JOINT_RANGE = np.deg2rad(0.5)


# The robust runs stop closer than this to their minimum (in the noise variance, as
# :func:`.bundle_solver.levenberg_marquardt` measures it: about 0.045 sigma at worst): they
# decide which observations and tracks to leave out, and the final least squares converges
# fully from where they end.
ROBUST_TOLERANCE = 1e-3


@dataclass(frozen=True)
class BundleOptions:
    """max_iterations: per robust Levenberg-Marquardt run; final_iterations: the cap of the
    final least squares of every fit the search makes (per pass holding still joints), which
    goes on past max_iterations only where its fit can be consistent (:func:`_final_run`). At
    50 (as the robust runs) 14 of the search's answers on chain3-4px seeds 0-39 and 10 on
    static-base seeds 0-19 end short of their minimum, and a fit not converged is not
    consistent (:func:`.bundle_select._consistent`): the search goes on for it. At 500
    (2026-12-17, benchmarks/RESULTS.md) static-base seed 188 lost its refit (0.59 -> 8.9
    times the bound) and tracks-mid seeds 0-19 went 1.26 -> 1.36: the cap is part of the
    search; answer_iterations: the answer's final least squares, where the search left it
    short of its minimum, is continued up to this many iterations over what it keeps, and
    nothing else (:func:`.bundle._converged`: the search as at 50, the answer, its sigmas and
    its test at its minimum); robust: use the Cauchy loss and reject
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
    stays above it, :func:`.bundle_search._screen`; at least abandon_ratio, so that no start it leaves would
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
    them (:func:`.bundle._or_without_outliers`; not for a sequence of short tracks); again_starts: that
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
    with angle sigmas of DOUBT_SIGMA or more (at an F p-value below DOUBT_CERTAIN_P, any
    sigmas), or where the test cannot be made on it for a link of too few tracks
    (:func:`.bundle_select._doubtful`), where wrong basins gather.
    doubted_starts: there, and where the first fit fails the test (misled), this many of the
    best ranked top-down starts and joint refits are adjusted in full (adjusted_starts
    elsewhere): the screens rank the start of the truth's basin lower where the fit is doubted
    (chain3-2px seed 168: 4.63 times the bound with 2, 1.06 with 8; chain3-4px 65, 129, 133:
    2.03, 1.80, 2.21 -> 0.87, 0.45, 0.88), at 35-45% more CPU at 2 and 4 px, and where it is
    misled (chain3-2px seed 114: 5.44 -> 1.18).
    refit_thin_links: fit again the links seen by too few of their tracks in some frame, with
    their parents (:func:`.basins.refitted_links`). All three off in the windows a sequence of
    short tracks starts from, each of which gets a search of its own (tracks-mid seed 9: 78 s of
    CPU with the top-down starts, 43 s without; a window's links are thin at its ends).
    doubt_first_fit: doubt the first fit whatever the test says of it (the top-down starts and
    every link refitted, doubted_starts of them adjusted in full); the search sets it on itself
    where the fit it took could not be tested and fails the test once grown
    (:func:`.bundle._searched`)."""

    max_iterations: int = 50
    final_iterations: int = 50
    answer_iterations: int = 500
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
    doubt_first_fit: bool = False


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
    down (as a start that does, :func:`.bundle_search._run`) or its Result is not ok."""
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
    angles = fill_nearest_columns(state.angles[nearest])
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
        sol = _final_run(final, state, options, init.diagnostics.get("per_link_noise_px", np.nan))
        state, iterations = sol.state, iterations + sol.iterations
        r = residuals(state, tree, final.observed.tuple, final.observed.whiten)
        if turning is not None and _turn_shows(r, turning[3], turning[4], held_params):
            # the Wald test leaves out the angles' correlations through the axis, and at high
            # noise its linearization: the cost of holding the joints says they turn after all
            # (chain3-4px seed 18, truth-started: joint 1 turning 28 deg, Wald 37.9 against
            # 43.8, and the held fit failed the test against free links at p 7e-7)
            sol, layout, final, r, sigma2, cov_struct, cov_frame, reasons, wald = turning
            state = sol.state
            break
        sigma2 = float(np.sum(r**2) / _residual_dof(r.size, layout))
        cov_struct, cov_frame, cov_angles = final.covariance_with_angles(state)
        still, why, n_angles, wald = _still_joints(state, layout, cov_angles, sigma2)
        if not still.any() or not options.hold_still:
            break
        turning = (sol, layout, final, r, sigma2, cov_struct, cov_frame, list(reasons), wald)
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
        turn_test={tree.names[j]: {"statistic": float(wald[0][j - 1]), "threshold": float(wald[1][j - 1])}
                   for j in np.nonzero(layout.free_joints)[0]},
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


# A fit whose residuals are about the noise the per-link fits see (below this many times it) can
# be the answer (:func:`.bundle_select._consistent`).
CONSISTENT_NOISE_RATIO = 2.0


def _final_run(final: Problem, state: State, options: BundleOptions, per_link_noise_px: float) -> Solution:
    """The final least squares from ``state``: ``options.max_iterations``, continued (as one
    run) up to ``options.final_iterations`` where it has not converged and its residuals are
    about the noise the per-link fits see (or they see none). A fit far above that noise is in
    a wrong basin and is not taken as consistent whatever its convergence: going on with it
    costs iterations for nothing (outliers seed 0: a fit with a point at depth 3.5e13 ran to
    500; seeds 0-5 took 28% more iterations in all where every fit went on, 21% with this
    test: fits near the noise whose points recede still go on)."""
    sol = levenberg_marquardt(final, state, options.max_iterations)
    more = options.final_iterations - sol.iterations
    if sol.converged or more <= 0:
        return sol
    noise = np.sqrt(2.0 * sol.cost / _residual_dof(2 * len(final.observed.frame), final.layout))
    if np.isfinite(per_link_noise_px) and not noise < CONSISTENT_NOISE_RATIO * per_link_noise_px + 1e-6:
        return sol
    rest = levenberg_marquardt(final, sol.state, more, resume=sol)
    return replace(rest, iterations=sol.iterations + rest.iterations)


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


def _still_joints(state: State, layout: Layout, cov_angles, sigma2: float):
    """(L,) bool: the free joints whose angles are all within the noise of 0, the reasons, the
    frames (J,) each joint's test was over and the test's statistic and threshold (J,), (J,).

    A Wald test: the angles over the free frames, weighted by the inverse of their covariance
    across the frames (``cov_angles`` (J, F_free, F_free) in units of ``sigma2``), is chi-square
    with that many degrees of freedom where the joint does not turn. A link whose joint never
    turns can otherwise keep a turn about some axis that fits its tracks' noise. The frames'
    correlations count: through the line they share, an offset of all the angles together is
    far less certain than each angle alone (still-joint seeds 2, 4, 5, 6: a still joint fitted
    turning by 2-7 deg lowered the cost by about chi-square's mean for its parameters, yet its
    angles over their variances alone summed to about twice the threshold).
    """
    n_joints = len(layout.tree) - 1
    theta = state.angles[layout.free_frames][:, 1:]  # (F_free, J)
    var = np.einsum("jff->fj", cov_angles) * sigma2
    usable = np.isfinite(var) & (var > 0)
    statistic = np.zeros(n_joints)
    for j in np.nonzero(usable.any(axis=0))[0]:
        rows = usable[:, j]
        weight = np.linalg.pinv(cov_angles[j][np.ix_(rows, rows)] * sigma2, hermitian=True)
        statistic[j] = float(theta[rows, j] @ weight @ theta[rows, j])
    n = usable.sum(axis=0)
    threshold = chi2.ppf(TURN_SIGNIFICANCE, np.maximum(n, 1))
    still = np.zeros(len(layout.tree), bool)
    still[1:] = layout.free_joints[1:] & (n > 0) & (statistic < threshold)
    why = [None] + [f"the joint does not turn as far as the data can tell: its angles are within the noise of 0 "
                    f"(Wald statistic {statistic[j]:.1f} over {n[j]} frames; a turn shows above {threshold[j]:.1f})"
                    for j in range(n_joints)]
    return still, why, n, (statistic, threshold)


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


def _receding(state: State, candidates) -> np.ndarray:
    """(P,) bool: points the adjustment pushed far beyond the others, whose depth the data does not
    hold (no parallax, or observations the model cannot explain): :func:`far_in_depth`."""
    return far_in_depth(state.xyz[:, 2], candidates)


def far_in_depth(z, candidates, factor: float = 20.0) -> np.ndarray:
    """(P,) bool: the ``candidates`` (P,) bool whose depth ``z`` (P,) is not within ``factor``
    of the candidates' median depth, either way."""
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
            q = canonical_joint_point(n, q, xyz[child])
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
    angles = continuous_angles(np.where(observable & solved[:, None], state.angles, np.nan), ref)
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
