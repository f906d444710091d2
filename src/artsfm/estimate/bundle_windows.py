"""A sequence of tracks short against it (:mod:`.windows`): solved on windows of frames, each
window's fits extended to every frame, the cheapest over every track taken."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..camera import Camera
from ..model import KinematicTree
from ..observations import Observations
from ..result import Result, rereference
from .basins import align_signs, joint_refit_starts, reflected_starts
from .bundle_local import locally_adjusted
from .bundle_fit import BundleOptions, _adjusted_or_none, _carry_left_out, _checked, _grow
from .bundle_search import _START_KEYS, _adjusted_starts, _best, _run, _screen, _starts_report, _usable_start
from .bundle_select import _accepted, _common_noise, _compared_costs, _turn_charges, charged_costs, competing_among
from .grow import with_new_tracks
from .initialize import SequenceRays
from .keyframes import in_frames, interpolated
from .sparse_links import fill_nearest_columns
from .windows import extended, extension_step, widened


def _from_window(observations: Observations, camera: Camera, tree: KinematicTree, reference_frame: int | None,
                 windows: list[np.ndarray], options: BundleOptions) -> Result | None:
    """The solution on one of the frames ``windows`` [(F,) bool, ...] (the starts of
    :func:`.bundle.reconstruct_ba` adjusted on each), extended to every frame
    (:func:`_extended_over`); None where no window has a solution or every extension breaks down.

    A window of 6-10 frames does not tell the basins apart that the whole sequence does: from
    each window up to WINDOW_CANDIDATES of its distinct fits are extended, the one
    :func:`.bundle_select._accepted` takes first, and the one with the lowest robust cost over
    the same tracks and frames (:func:`.bundle_select._compared_costs`, each turning joint
    charged as :func:`.bundle_select._accepted` charges it) is taken. Not the free-links test
    first, as :func:`.bundle_select._accepted` ranks fits: it rejected the right one where the
    tracks are short (tracks-mid seed 1: p 3e-7, robust cost 403.3 against 415.0 for a fit it
    accepts at p 0.27, RMSE 1.6 against 3.7 times the bound). An extended fit that holds joints
    rigid competes with its refit turning them (:func:`_released`). A window without the
    reference frame is solved with its frame nearest to it as the reference, and the fit taken
    from it adjusted once more over every frame in the reference's gauge (:func:`_in_reference`).
    The fit taken competes last with its depth reversal (:func:`_or_reversed`), and then with its
    refits through each joint (:func:`_or_refitted`).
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
    name, result = _or_reversed(name, result, observations, camera, tree, inner)
    name, result, refits = _or_refitted(name, result, observations, camera, tree, inner)
    d = result.diagnostics
    if len(extensions) > 1:
        d["window_candidates"] = [{"initialization": n, "window": [int(f) for f in frames[w]], "robust_cost": c}
                                  for (n, w, _, _), c in zip(extensions, costs)]
    d.update(starts)
    d["competing_fits"] = competing_among(result, [(n, r) for n, _, _, r in extensions] + refits,
                                          observations, camera, tree)
    d["initialization"] = name
    d["window"] = [int(f) for f in frames[window]]
    return result


def _or_reversed(name: str, result: Result, observations: Observations, camera: Camera, tree: KinematicTree,
                 options: BundleOptions) -> tuple[str, Result]:
    """(name, Result): ``result``, the fit taken from the windows, or its depth reversal over
    every frame (:func:`.basins.reflected_starts`, each adjusted, then adjusted again from there,
    and grown) where that solves as many frames and costs less over every track
    (:func:`.bundle_select.charged_costs`).

    The windows' own searches make no reversal (on 6-10 frames a reversed fit can fit better
    and be wrong, benchmarks/HISTORY.md), but the fit extended from them can still be the
    object's depth reversal of the truth's basin, its turns out of the image plane shrunk
    (tracks-mid seed 42: both axes 72-75 deg off, 3.10 times the bound; reversed, 1.37, 21.4
    px^2 cheaper). The first adjustment from a reflection leaves out observations on its way
    into the basin (seed 42: 27 of five tracks); the second, from its solution, takes them back."""
    rays = SequenceRays.of(observations, camera, tree, result.reference_frame, result.diagnostics["noise_px"])
    best = (name, result)
    for start in reflected_starts(rays, name, result):
        fitted = _adjusted_or_none(start, observations, camera, tree, options, check=False) if start.ok else None
        if fitted is not None:
            fitted = _adjusted_or_none(fitted[0], observations, camera, tree, options, check=False)
        if fitted is None:
            continue
        fits = {}
        reversal = _grow(fitted[0], observations, camera, tree, options, fitted[2], test=False, fits=fits)
        if len(reversal.frames) < len(result.frames):
            continue
        costs = charged_costs([best[1], reversal], observations, camera, tree)
        if costs[1] < costs[0]:
            _checked(reversal, fits[id(reversal)])
            align_signs(reversal, result)
            reversal.diagnostics["iterations"] += result.diagnostics["iterations"]
            best = (start.diagnostics["method"], reversal)
    return best


def _or_refitted(name: str, result: Result, observations: Observations, camera: Camera, tree: KinematicTree,
                 options: BundleOptions) -> tuple[str, Result, list[tuple[str, Result]]]:
    """(name, Result, the refits): ``result``, the fit taken from the windows, or the cheapest
    of its refits over every track (:func:`.bundle_select.charged_costs`) where that costs less
    and solves as many frames: each joint in turn fitted again, turning, through it from the
    fit's own poses of its parent (:func:`_released`, as for a joint held rigid), the subtree it
    moves adjusted and extended from there.

    The windows' extensions keep the basin a joint took on a window's few frames: its axis
    tilted out of the image plane and its turns shrunk, or a run of frames in another basin
    (tracks-mid seed 93: joint 1's axis 65 deg off, 5.10 times the bound; its refit of link2
    73.0 px^2 cheaper, where the truth's basin is 73.3 cheaper, and the answer 0.61; seed 44:
    1.84 -> 0.99, the refit of link1 6.8 px^2 cheaper). Each joint alone: refitted together,
    only the refit of lowest cost after the short adjustment is adjusted in full, and on seed
    93 that was link1's (the dearer)."""
    untested = {}
    refits = []
    for joint in tree.joints:
        refits += [(n, r) for n, r in _released(name, result, observations, camera, tree, options, untested, [joint])
                   if len(r.frames) >= len(result.frames)]
    if not refits:
        return name, result, []
    costs = charged_costs([result] + [r for _, r in refits], observations, camera, tree)
    k = int(np.argmin(costs[1:]))
    if costs[1 + k] >= costs[0]:
        return name, result, refits
    refit_name, refit = refits[k]
    if id(refit) in untested:
        _checked(refit, untested[id(refit)])
    align_signs(refit, result)
    refit.diagnostics["iterations"] += result.diagnostics["iterations"]
    return refit_name, refit, [(name, result)] + [item for i, item in enumerate(refits) if i != k]


def _most_frames(extensions: list[tuple]) -> list[tuple]:
    """The ``extensions`` [(..., Result), ...] whose Result solved the most frames: one that
    solved fewer explains less of the sequence (and the costs are compared over the frames all
    solved: tracks-mid seed 31 had one of a single frame)."""
    most = max((len(r.frames) for *_, r in extensions), default=0)
    return [e for e in extensions if len(e[-1].frames) == most]


def _distinct(extensions: list[tuple], observations: Observations, camera: Camera, tree: KinematicTree) -> list[tuple]:
    """The ``extensions`` [(..., Result), ...] without those that reached the fit of one before
    them (:func:`_same_fit` over the same observations, :func:`.bundle_select._compared_costs`): several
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
              options: BundleOptions, untested: dict, joints: list[int] | None = None) -> list[tuple[str, Result]]:
    """[(name, Result)]: ``result`` over every frame with the joints it holds rigid (or ``joints``) fitted again,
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
    held = [i for i in tree.joints if result.joint_reason[i] is not None] if joints is None else joints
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
        from .bundle import _searched  # the whole search, on the window's keyframes

        solved = _searched(part, camera, tree, reference_frame, options)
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
    angles = fill_nearest_columns(result.angles)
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
    """[(name, Result), ...]: the fit :func:`.bundle_select._accepted` takes, then the other
    adjusted starts by robust cost, each only where it is not the same fit as one before it, at
    most WINDOW_CANDIDATES; over: (observations, camera, tree) of the window, as
    :func:`.bundle_select._accepted` takes it."""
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


# Iterations of each run of an extension's steps before the last (against
# BundleOptions.max_iterations). Points the frames covered so far hardly hold recede slowly, run
# after run: tracks-mid seed 4, 57 of the 129 final runs of its extensions at 50 iterations,
# one from depth 12 to 330 (the others about 1), where the angles moved 0.03 deg from its 20th
# iteration to its 50th. The next step starts from where the run stopped. It matters most for the
# tracks each step triangulates again (below), which recede again over a long run and move the
# rest with them: without the cap tracks-mid was at 1.82 times the bound, 1.28 with it.
EXTENSION_STEP_ITERATIONS = 20


def _extended_over(solutions: list[tuple[str, Result]], observations: Observations, camera: Camera,
                   tree: KinematicTree, window: np.ndarray, options: BundleOptions,
                   untested: dict) -> list[tuple[str, Result]]:
    """[(name, Result), ...]: the ``solutions`` on the frames ``window`` (F,) extended
    together a few frames at a time on both sides (:func:`.windows.widened`, the new frames
    posed against each by :func:`.windows.extended`). Where the frames covered have grown to
    GLOBAL_GROWTH times those of the last adjustment over all of them, and at the end, each is
    adjusted over every frame it covers and grown over the tracks it reaches
    (:func:`.bundle_fit._grow`); at the steps between, only the new frames and those within a
    window's length of them are adjusted (:func:`_locally`). A fit whose extension breaks
    down is dropped, and so is one that joins another's fit on the way (the same robust cost
    and angles, :func:`_same_fit`: tracks-mid seeds 1 and 2, two of a window's fits). The
    Results are not tested against free links (an adjustment per link): their fits go to
    ``untested`` by the Result's id, for the one taken (:func:`.bundle_fit._checked`).
    diagnostics["iterations"]: the fit's and those of its extension"""
    frames = observations.frames
    live = [(name, result, result.diagnostics["iterations"]) for name, result in solutions]
    covered, step = window, extension_step(window)
    adjusted_over = int(window.sum())  # frames of the last adjustment over all the frames covered
    while live and not covered.all():
        before, covered = covered, widened(covered, step)
        part = in_frames(observations, frames[covered])
        if not covered.all() and covered.sum() < GLOBAL_GROWTH * adjusted_over:
            free = _near_new(before, covered, int(window.sum()))[covered]
            live = [(name, *_locally(result, part, camera, tree, free, iterations)) for name, result, iterations in live]
            continue
        adjusted_over = int(covered.sum())
        # a joint that turns too little in the frames covered so far is held only where the
        # sequence shows it (tracks-mid seed 2: joint 2 turns 12 deg in every window, 40 over all);
        # a step before the last is adjusted again by the next (EXTENSION_STEP_ITERATIONS)
        step_options = options if covered.all() else replace(options, hold_still=False,
                                                             max_iterations=EXTENSION_STEP_ITERATIONS,
                                                             final_iterations=EXTENSION_STEP_ITERATIONS)
        adjusted = []  # (name, Result, robust cost, iterations, fit)
        for name, result, iterations in live:
            # the tracks the new frames bring are triangulated on their poses before the
            # adjustment, not after it by :func:`.bundle_fit._grow` (an adjustment less per step),
            # and so at once are those whose depth the frames covered so far did not hold (the
            # last step left them out as receding): the new frames can hold it (tracks-mid seed
            # 49: the truth's fit on frames 12-19, extended, ended with 3 tracks fewer and 19.0
            # px^2 above the truth's basin, and in it with them; the trial 4.33 -> 2.72 deg of
            # RMSE, the truth-started fit's 2.73)
            fitted = _adjusted_or_none(_posed(result, part, camera, tree), part, camera, tree, step_options,
                                       check=False)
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


# An extension's step is adjusted over every frame covered once these many times the frames of
# the last such adjustment are covered, and at its end; the steps between adjust the frames near
# the new ones alone (:func:`_locally`) instead of every frame covered each time.
GLOBAL_GROWTH = 2.0


def _near_new(before: np.ndarray, covered: np.ndarray, reach: int) -> np.ndarray:
    """(F,) bool: the frames ``covered`` (F,) adds to ``before`` (F,) and those of ``before``
    within ``reach`` frames of them: where the tracks the new frames see were seen too."""
    new = np.nonzero(covered & ~before)[0]
    if not len(new):
        return np.zeros_like(covered)
    near = np.abs(np.arange(len(covered))[:, None] - new[None, :]).min(axis=1) <= reach
    return near & covered


def _locally(result: Result, part: Observations, camera: Camera, tree: KinematicTree, free: np.ndarray,
             iterations: int) -> tuple[Result, int]:
    """(Result, iterations): ``result`` :func:`_posed` over ``part`` and adjusted on the frames
    ``free`` (``part``'s, (F',) bool) alone (:func:`.bundle_local.locally_adjusted`)."""
    adjusted, spent = locally_adjusted(_posed(result, part, camera, tree), part, camera, tree, free,
                                       EXTENSION_STEP_ITERATIONS)
    return adjusted, iterations + spent


def _posed(result: Result, part: Observations, camera: Camera, tree: KinematicTree) -> Result:
    """``result`` posed in the frames of ``part`` it lacks (:func:`.windows.extended`) and the
    tracks it has no point for triangulated there, but for its outlier tracks."""
    d = result.diagnostics
    posed, _, _ = with_new_tracks(extended(result, part, camera), part, camera, tree, d["noise_px"],
                                  set(d["outlier_tracks"]))
    return posed
