"""The search over starts of one sequence (:mod:`.bundle`, step 1): the closed-form starts screened
and the best adjusted in full, the top-down starts and joint refits where the first fit is
misled or doubted, the depth reversals of the fit taken, its joints held rigid (and the
smooth-turn test of a held fit it would take, :mod:`.smooth_turn`)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..camera import Camera
from ..model import KinematicTree
from ..observations import Observations
from ..result import Result
from .basins import align_signs, refit_choices, refitted_links, reversal_choices
from .bundle_fit import (BundleOptions, EARLY_ABANDON_MARGIN, _Abandoned, _Start, _adjust, _checked, _prepare,
                         _robust_cost, _screen_frames)
from .bundle_select import _accepted, _angle_sigma, _consistent, _doubtful, _exact, _p_value, _passes, _wrong_basin
from .bundle_solver import Problem, levenberg_marquardt
from .initialize import MirrorStarts, initializations
from .model_check import FREE_LINKS_P
from .paper import reconstruct_paper
from .smooth_turn import SMOOTH_TERMS, smooth_turn_test


LEFT_OUT = "left out: a higher cost after a short adjustment than the starts adjusted"
BROKE_DOWN = "the adjustment broke down"


def _adjusted_starts(observations: Observations, camera: Camera, tree: KinematicTree, reference_frame: int | None,
                     options: BundleOptions) -> tuple[list, dict]:
    """Every start of :func:`.bundle.reconstruct_ba` adjusted over all frames: ``attempts`` [(name,
    Result or None, robust cost or why it failed), ...] and ``fits`` {id of a Result: its fit}
    for :func:`.bundle_fit._checked`."""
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
    _adjust_ranked(ranked, observations, options, attempts, fits)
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
    if best is not None and _exact(best[2]):
        return attempts, fits  # no start can end below an exact fit
    misled = best is None or _wrong_basin(_checked(best[2], fits[id(best[2])]))
    doubted = not misled and (options.doubt_first_fit or (options.top_down_where_doubtful and
                                                          _doubtful(best[2], bool(refitted_links(mirror, False)))))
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
                # accepted fit turns it (chain3-4px seeds 40, 55, 68 before 54e475b: joint 1 or 2
                # reported undetermined, each turning 40 deg; robust cost 516 and 602 above the
                # accepted fit's in 40 and 55, 256 above a turning top-down fit's in 68; since
                # 54e475b the accepted fit of 40 holds joint 1 itself, and so does the truth's
                # fit charged as the search charges: its turn shows by less than its threshold)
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
        _run(*start, observations, options, attempts, _refit_bar(taken, attempts), fits)
        if doubted:
            _leave_out_if_held(attempts, best[2], tree)
    if options.reversal:  # the object's depth reversal of the fit taken: no start above is near it
        _run_reversals(mirror, attempts, fits, screened, observations, camera, tree, options)
    _run_holds(attempts, fits, observations, camera, tree, options, refitted_links(mirror, False))
    return attempts, fits


def _adjust_ranked(ranked, observations: Observations, options: BundleOptions, attempts, fits) -> None:
    """The best ``options.adjusted_starts`` of the screened starts ``ranked`` [(screened cost,
    (name, _Start)), ...] (lowest first) adjusted in full into ``attempts``, but not one whose
    screened cost is above ``options.abandon_ratio`` times the best adjusted one's.

    A start whose adjustment broke down is neither one of those adjusted nor the best one the
    others are measured by (outliers seed 135 on the AMD EPYC: the best-screened start broke
    down in its covariance, a point at a camera, and the next was left out as above 1.5 times
    its screened cost; every other start left out or broken down, the search failed)."""
    lead, adjusted = None, 0  # the screened cost of the best start adjusted, how many were
    for cost, (name, start) in ranked:
        if adjusted >= options.adjusted_starts:
            attempts.append((name, None, LEFT_OUT))
        elif lead is not None and options.abandon_ratio is not None and cost > options.abandon_ratio * lead:
            attempts.append((name, None, f"left out: its cost after a short adjustment is above {options.abandon_ratio} "
                                         "times the best start's"))
        else:
            _run(name, start, observations, options, attempts, _best_cost(attempts), fits)
            if not str(attempts[-1][2]).startswith(BROKE_DOWN):
                adjusted += 1
                if lead is None:
                    lead = cost


def _refit_bar(taken: Result, attempts) -> float | None:
    """The cost a joint refit is left above (as :func:`_run` takes it): the best so far, but none
    where the test against free links rejects the fit ``taken``. There each refit runs to its
    end, as the top-down starts do where the first fit is misled: the cost of a wrong basin is
    no measure to leave one by (missing40 seed 88 on the AMD EPYC: a refit of link1 left after
    its first robust run at 459.6, 1.6 times the fit taken, in a wrong basin at p 1.6e-14,
    reaches the truth's basin run to its end, 11.3 -> 0.80 times the bound)."""
    return None if _wrong_basin(taken) else _best_cost(attempts)


# A turning joint whose angles the fit knows to worse than this (rad, the RMS of their sigmas) is
# also tried held rigid, as is that of every link of too few tracks to be fitted alone: such a
# link whose joint never turns can be fitted turning by 15-145 deg about an axis its 3 tracks
# hardly see, the angles 4-45 deg uncertain, at a cost below the rigid link's that the turn
# threshold does not pay for (3 tracks held still relative to the parent, at 1 px: 2 of 6 noise
# draws over 20 frames, 3 of 6 over 10; the start's fit of the joint, with its parent fixed,
# had beaten its threshold).
HOLD_SIGMA = np.radians(5.0)
# So is one whose angles' Wald statistic against 0 (diagnostics "turn_test") is below this many
# times its threshold: in a wrong basin the statistic says little of whether the joint turns. A
# fit there can turn a joint that never turns by 35 deg with 3 deg sigmas, its statistic 86
# against 43.8 over 19 frames, where the joint held rigid costs 65 px^2 less (still-joint seed
# 1, before its charge), or by 86 deg at 272, 6.2 times the threshold (seed 40: held, 26.8 px^2
# less, charged). At 3 times, still-joint seeds 0-199 had 199 of 200 held; at 7, 200, with 3%
# more CPU, and on chain3-4px seeds 0-199 one answer moved (seed 103: 1.73 -> 1.36 times the
# bound).
HOLD_WALD_FACTOR = 7.0


def _run_holds(attempts, fits, observations, camera, tree, options, sparse: list[int]) -> None:
    """The fit taken, adjusted again with each of its turning joints held rigid whose angles it
    knows to worse than HOLD_SIGMA, whose turn their Wald statistic shows by less than
    HOLD_WALD_FACTOR times its threshold or whose link is in ``sparse``, to compete with it
    (each turning joint charged its turn threshold, :func:`.bundle_select._accepted`)."""
    if not any(_to_hold(result, tree, sparse) for _, result, _ in attempts if result is not None):
        return  # none could be the one taken: the choice, over every track, is not made twice
    name, taken = _accepted(attempts, fits, (observations, camera, tree))
    holds = []  # (index in attempts, joint) of each held fit adjusted
    for j, sigma in _to_hold(taken, tree, sparse):
        reasons = list(taken.joint_reason)
        test = _turn_test(taken, tree, j)
        wald = f", Wald statistic {test['statistic']:.1f} against 0 (threshold {test['threshold']:.1f})" if test else ""
        reasons[j] = (f"the joint does not turn as far as the data can tell: turning, its angles were known to "
                      f"{np.degrees(sigma):.0f} deg RMS{wald}, and held rigid the fit costs less, each turning joint "
                      "charged its turn threshold")
        start = _usable_start(f"{name}, joint {tree.names[j]} held rigid", replace(taken, joint_reason=tuple(reasons)),
                              observations, camera, tree, attempts)
        if start is not None:
            _run(*start, observations, options, attempts, _best_cost(attempts), fits)
            if attempts[-1][1] is not None:
                holds.append((len(attempts) - 1, j))
    _leave_out_smooth_turns(attempts, fits, holds, taken, observations, camera, tree, options)


def _leave_out_smooth_turns(attempts, fits, holds, turning: Result, observations, camera, tree,
                            options: BundleOptions) -> None:
    """While the fit the search takes is one of ``holds`` [(index in attempts, joint), ...],
    fits of ``turning`` with that joint held rigid, it is left out (with the reason) where the
    smooth-turn test (:func:`.smooth_turn.smooth_turn_test`) shows the joint turning, and the
    test's smooth fit, adjusted in full, competes (where it holds the joint again, it is tested
    in turn); where the test does not show the turn, the held joint's reason says what it found.

    The smooth fit competes, not only ``turning``: the held fit and the turning fit it came from
    can be in different basins, and the smooth fit is the cheaper of those from each. A first
    version fitted it from ``turning`` alone and only left the held fit out: chain3-4px seeds 7
    and 194 ended at 3.46 and 5.63 times the bound (2.34 and 3.92 now), and chain3-2px seed 120
    kept its joint held, the test not showing the turn (1.46; now turned, 0.79)."""
    if not holds:
        return  # no held fit to test: the choice is not made an extra time
    over = (observations, camera, tree)
    tested = set()
    while True:
        name, accepted = _accepted(attempts, fits, over)
        hold = next(((k, j) for k, j in holds if attempts[k][1] is accepted and k not in tested), None)
        if hold is None:
            return
        k, j = hold
        tested.add(k)
        test = smooth_turn_test(accepted, turning, j, *over)
        if test is None:
            return
        found = (f"turning along smooth curves of the frame number ({SMOOTH_TERMS} polynomials) lowers the cost "
                 f"by {test['cost_drop_px2']:.1f} px^2 (a turn shows above {test['threshold_px2']:.1f})")
        if not test["shows"]:
            reasons = list(accepted.joint_reason)
            reasons[j] = f"{reasons[j]}; {found}"
            accepted.joint_reason = tuple(reasons)
            return
        attempts[k] = (name, None, f"the joint {tree.names[j]} it holds rigid turns: {found}")
        start = _usable_start(f"{name}, turned along smooth curves", test["fit"], observations, camera, tree, attempts)
        if start is not None:
            _run(*start, observations, options, attempts, _best_cost(attempts), fits)
            if attempts[-1][1] is not None and attempts[-1][1].joint_reason[j] is not None:
                holds = holds + [(len(attempts) - 1, j)]


def _to_hold(result: Result, tree: KinematicTree, sparse: list[int]) -> list[tuple[int, float]]:
    """(joint, RMS of its angle sigmas in rad) of ``result``'s turning joints that
    :func:`_run_holds` tries held rigid."""
    sigmas = {j: _angle_sigma(result, j) for j in tree.joints if result.joint_reason[j] is None}

    def weak(j):
        test = _turn_test(result, tree, j)
        return test is not None and test["statistic"] < HOLD_WALD_FACTOR * test["threshold"]

    return [(j, sigma) for j, sigma in sigmas.items()
            if sigma > 0.0 and (j in sparse or sigma >= HOLD_SIGMA or weak(j))]


def _turn_test(result: Result, tree: KinematicTree, j: int) -> dict | None:
    """The Wald test of joint ``j``'s angles against 0 in ``result`` (diagnostics "turn_test":
    statistic, threshold), None where the fit did not report it."""
    return (result.diagnostics.get("turn_test") or {}).get(tree.names[j])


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
    """Adjust the depth reversals of the fit :func:`.bundle_select._accepted` takes
    (:func:`.basins.reversal_choices`) into ``attempts``, each kept only where the free-links
    test accepts its fit or rejects it less than the fit taken, with the signs of the fit it
    reverses."""
    taken_name, taken = _accepted(attempts, fits, (observations, camera, tree))
    for _, start in reversal_choices(mirror, taken_name, taken, screened):
        _run(*start, observations, replace(options, abandon_ratio=REVERSAL_ABANDON_RATIO), attempts,
             _best_cost(attempts), fits)
        name, reversal, _ = attempts[-1]
        if reversal is None:
            continue
        p_value = _p_value(_checked(reversal, fits[id(reversal)]))
        if not _reversal_competes(p_value, _p_value(taken)):
            attempts[-1] = (name, None, f"its fit fails the test against free links (p-value {p_value})")
        else:
            # the reflection negates the angles (about the reflected axes): where its adjustment
            # comes back to the minimum it was reflected from, the answer keeps its signs
            align_signs(reversal, taken)


def _reversal_competes(p_value: float | None, taken_p: float | None) -> bool:
    """Whether a depth reversal whose fit the test against free links gives ``p_value``
    competes by its cost with the fit taken (``taken_p``; None: the test cannot be made).

    A fit the test rejects does not replace the one taken: a cheaper fit in a wrong basin
    would otherwise win where no fit passes (outliers seed 69: p 3e-20, cost 3844 against 4836
    for a fit the test cannot be made on, RMSE 17 against 1.0). One the test cannot be made on
    competes, as every fit of links too sparsely tracked to fit alone does (sparse3 seeds 67,
    70, 88: 1.0, 0.6, 0.6 times the bound so, 8.2, 7.2, 6.1 with such reversals left out). So
    does one the test rejects by less than the fit taken: at 40% missing the truth's basin
    itself can fail the test (missing40 seed 88: the reversal at p 9e-4 against 7e-11 for the
    fit taken, 0.80 times the bound against 8.55)."""
    return p_value is None or p_value >= FREE_LINKS_P or (taken_p is not None and taken_p < p_value)


# A depth reversal is left after its first robust run where its cost is above this many times
# the best fit's. In the 27 trials traced at 1-2 px (chain3-1px, chain3-2px, tree6, missing40),
# every reversal that ended below the best fit's cost was below 0.99 times it after that run
# (tree6 seed 12: 0.77), every other one above 1.016 there. At 4 px one 0.9% above ended 494 px^2
# below it, in the truth's basin (chain3-4px seed 51: 4.50 -> 1.51 times the bound; at 1.0 it
# was left). Run every reversal to its end instead, the 200-frame problem took 1.6 times the CPU.
REVERSAL_ABANDON_RATIO = 1.02


# The diagnostics of the starts: a solve from a first solution's (keyframes, window) reports its.
_START_KEYS = ("initialization", "initializations_tried", "initializations_left", "competing_fits")


def _usable_start(name, init, observations, camera, tree, attempts, common_px: float | None = None):
    """(name, _Start) of an initial Result, or None with the reason appended to ``attempts``
    (common_px: as :func:`.bundle_fit._prepare` takes it)."""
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
    ``attempts``. fits: where given, gets the fit of its Result (by id) for :func:`.bundle_fit._checked`,
    which the Result then still needs; else the Result has its test."""
    abandon_above = None if best_cost is None or options.abandon_ratio is None else options.abandon_ratio * best_cost
    try:
        result, cost, fit = _adjust(start, observations, options, abandon_above, check=fits is None)
    except (ValueError, np.linalg.LinAlgError) as exc:
        # e.g. outlier rejection left a free frame without observations: a failed start,
        # reported as such rather than raised
        attempts.append((name, None, f"{BROKE_DOWN} ({exc})"))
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


def _screen(starts: list[_Start], options: BundleOptions, stage_best: list[float] | None = None) -> list[float]:
    """Robust costs after a short robust adjustment at the common noise scale (up to
    ``options.screen_iterations`` iterations), each over at most SCREEN_FRAMES frames spread
    evenly over the sequence (the reference among them): ranking the starts, which differ in
    the links' mirror images and joints, needs the whole motion, not every frame of it, and a
    long sequence would make the many screens of the mirror search cost as much as its frames.
    Every start is screened on the same frames, and on the same tracks (at most SCREEN_TRACKS
    per link, :func:`.bundle_fit._screen_tracks`).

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
