"""Windows for sequences of short tracks: the tracks' spans, the first window, its widening, and the
bundle adjustment of such a sequence through them."""

from dataclasses import replace

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from artsfm.estimate import bundle, bundle_fit, bundle_select, bundle_windows
from artsfm.estimate.basins import reflected
from artsfm.estimate.bundle import reconstruct_ba
from artsfm.estimate.crb import cramer_rao
from artsfm.estimate.keyframes import interpolated
from artsfm.estimate.sparse_links import turn_threshold
from artsfm.estimate.windows import MIN_WINDOW, extension_step, start_window, start_windows, track_spans, widened
from artsfm.result import rereference
from artsfm.evaluate import evaluate
from artsfm.observations import Observations
from artsfm.simulate import SceneConfig, simulate_scene


def _observations(runs, frames):
    """Observations of one track per (first, last) run of frame rows, over the frame indices ``frames``."""
    frame, track = [], []
    for k, (first, last) in enumerate(runs):
        frame += list(frames[first:last + 1])
        track += [k] * (last - first + 1)
    n = len(runs)
    return Observations(np.array(frame, np.int64), np.array(track, np.int64), np.zeros((len(frame), 2)),
                        tuple(f"t{k}" for k in range(n)), ("base",) * n)


@settings(max_examples=50, deadline=None)
@given(n_frames=st.integers(2, 60), data=st.data())
def test_spans_count_the_frames_from_first_to_last_sight(n_frames, data):
    frames = np.arange(n_frames) * 3 + 7  # frame indices need not be rows
    runs = data.draw(st.lists(st.tuples(st.integers(0, n_frames - 1), st.integers(0, n_frames - 1))
                              .map(sorted), min_size=1, max_size=20))
    runs[0] = (0, n_frames - 1)  # every frame observed
    spans = track_spans(_observations(runs, frames))
    np.testing.assert_array_equal(spans, [last - first + 1 for first, last in runs])


@settings(max_examples=50, deadline=None)
@given(n_frames=st.integers(MIN_WINDOW + 1, 80), span=st.integers(1, 80), data=st.data())
def test_the_window_is_as_long_as_the_tracks_and_holds_the_reference(n_frames, span, data):
    span = min(span, n_frames)
    rng = np.random.default_rng(n_frames * 100 + span)
    firsts = rng.integers(0, n_frames - span + 1, size=30)
    runs = [(int(f), int(f) + span - 1) for f in firsts]
    runs += [(r, r) for r in range(n_frames)]  # every frame observed (single sightings: span 1)
    frames = np.arange(n_frames)
    observations = _observations(runs, frames)
    ref = data.draw(st.integers(0, n_frames - 1))
    window = start_window(observations, ref)
    median = int(np.median(track_spans(observations)))
    length = max(median, MIN_WINDOW)
    if median >= 0.75 * n_frames or length >= n_frames:
        assert window is None
        return
    rows = np.nonzero(window)[0]
    assert window[ref] and len(rows) == length and np.all(np.diff(rows) == 1)


@settings(max_examples=50, deadline=None)
@given(n_frames=st.integers(MIN_WINDOW + 1, 80), span=st.integers(1, 40), most=st.integers(1, 8), data=st.data())
def test_the_windows_are_the_first_and_others_of_its_length_spread_over_the_sequence(n_frames, span, most, data):
    rng = np.random.default_rng(n_frames * 100 + span)
    span = min(span, n_frames)
    runs = [(int(f), int(f) + span - 1) for f in rng.integers(0, n_frames - span + 1, size=30)]
    observations = _observations(runs + [(r, r) for r in range(n_frames)], np.arange(n_frames))
    ref = data.draw(st.integers(0, n_frames - 1))
    first = start_window(observations, ref)
    windows = start_windows(observations, ref, most)
    if first is None:
        assert windows == []
        return
    np.testing.assert_array_equal(windows[0], first)
    starts = [int(np.argmax(w)) for w in windows]
    assert 1 <= len(windows) <= most and len(set(starts)) == len(starts)
    for w in windows:
        rows = np.nonzero(w)[0]
        assert len(rows) == first.sum() and np.all(np.diff(rows) == 1)
    room = n_frames - int(first.sum())  # the last start
    if most >= 2:  # spread: no gap between the starts (and the ends) above twice their even spacing
        gaps = np.diff(sorted(set(starts) | {0, room}))
        assert gaps.max() <= 2 * room / (most - 1) + 1


def test_a_sequence_of_long_tracks_has_no_window():
    sc = simulate_scene(SceneConfig(n_links=2, n_frames=12), 0)
    assert start_window(sc.observations, 0) is None
    assert start_windows(sc.observations, 0) == []


def test_widening_adds_frames_on_both_sides_up_to_the_ends():
    covered = np.zeros(10, bool)
    covered[4:6] = True
    np.testing.assert_array_equal(np.nonzero(widened(covered, 3))[0], np.arange(1, 9))
    np.testing.assert_array_equal(np.nonzero(widened(widened(covered, 3), 3))[0], np.arange(10))
    assert extension_step(covered) == 2


def _with_short_tracks(seed=0):
    """A scene of short tracks with some seen in fewer than MIN_TRACK_FRAMES frames."""
    sc = simulate_scene(SceneConfig(n_links=3, points_per_link=12, track_lifetime=0.3, noise_px=1.0), seed)
    seen = np.bincount(sc.observations.track, minlength=len(sc.observations.track_ids))
    short = {sc.observations.track_ids[t] for t in np.nonzero((seen > 0) & (seen < bundle.MIN_TRACK_FRAMES))[0]}
    assert short
    return sc, short


def test_a_search_without_the_short_tracks_is_taken_where_it_costs_less(monkeypatch):
    """The windows' search is made again without the tracks seen in fewer than 3 frames; its fit
    is taken where it costs less over every track, with the short tracks listed, else the first."""
    sc, short = _with_short_tracks()
    first = replace(sc.truth, diagnostics={"noise_px": 1.0})
    other = replace(sc.truth, diagnostics={"noise_px": 1.0})
    searched = []

    def from_window(observations, *args):
        searched.append(observations)
        return other

    monkeypatch.setattr(bundle, "_from_window", from_window)
    for costs, taken in (([500.0, 480.0], other), ([480.0, 500.0], first)):
        monkeypatch.setattr(bundle_select, "_compared_costs", lambda results, *args, c=costs: list(c))
        out = bundle._or_without_short_tracks(first, sc.observations, sc.camera, sc.tree, None, bundle.BundleOptions())
        assert out is taken
    assert set(other.diagnostics["short_tracks"]) == short and "short_tracks" not in first.diagnostics
    kept = searched[0]
    seen_ids = {kept.track_ids[t] for t in np.unique(kept.track)}
    assert not seen_ids & short
    assert len(kept.frame) == len(sc.observations.frame) - sum(
        int(np.sum(sc.observations.track == sc.observations.track_ids.index(t))) for t in short)


def test_a_search_without_the_short_tracks_that_solves_fewer_frames_is_not_taken(monkeypatch):
    sc, _ = _with_short_tracks()
    fewer = interpolated(sc.truth, sc.truth.frames[:-1])
    monkeypatch.setattr(bundle, "_from_window", lambda *args: fewer)
    monkeypatch.setattr(bundle_select, "_compared_costs", lambda *args: [1e9, 0.0])
    out = bundle._or_without_short_tracks(sc.truth, sc.observations, sc.camera, sc.tree, None, bundle.BundleOptions())
    assert out is sc.truth
    monkeypatch.setattr(bundle, "_from_window", lambda *args: None)
    assert bundle._or_without_short_tracks(sc.truth, sc.observations, sc.camera, sc.tree, None,
                                           bundle.BundleOptions()) is sc.truth


def test_without_short_tracks_there_is_no_second_search(monkeypatch):
    sc = simulate_scene(SceneConfig(n_links=3, n_frames=10), 0)
    monkeypatch.setattr(bundle, "_from_window", lambda *args: (_ for _ in ()).throw(AssertionError("searched")))
    assert bundle._or_without_short_tracks(sc.truth, sc.observations, sc.camera, sc.tree, None,
                                           bundle.BundleOptions()) is sc.truth


def _without_track(result, k):
    keep = np.arange(len(result.point_tracks)) != k
    return replace(result, point_tracks=tuple(t for t, m in zip(result.point_tracks, keep) if m),
                   point_links=result.point_links[keep], points=result.points[keep])


def test_extended_fits_are_compared_on_every_track_any_of_them_keeps():
    """A fit is charged for the tracks it left out at their triangulation on its own motion:
    the truth without one track costs what the truth costs (to that one point's refit), the
    truth with its angles off costs more, and a fit holding link2 rigid that left out link2's
    tracks costs far more, although on the tracks it kept it fits as well as the truth."""
    sc = simulate_scene(SceneConfig(n_links=3, noise_px=1.0, n_frames=8), 0)
    truth = replace(sc.truth, diagnostics={"per_link_noise_px": 1.0})
    fewer = _without_track(truth, 4)
    off = replace(truth, angles=truth.angles + 0.05)
    rigid = replace(truth, angles=np.where(np.arange(3) == 2, 0.0, truth.angles))
    for k in reversed(np.nonzero(truth.point_links == 2)[0]):
        rigid = _without_track(rigid, k)
    full, left_out, wrong, held = bundle_select._compared_costs([truth, fewer, off, rigid], sc.observations, sc.camera,
                                                         sc.tree)
    # refitting one point can only lower the cost, by sigma^2 times chi-square with its 3 degrees
    # of freedom (3 expected; 2.5 here)
    assert full - 5.0 < left_out <= full
    assert wrong > 2 * full
    assert held > 2 * full
    on_its_tracks = bundle_select._compared_costs([rigid, truth], sc.observations, sc.camera, sc.tree)[1]
    assert on_its_tracks == full


def test_charged_costs_add_each_turning_joints_threshold_to_the_compared_cost():
    sc = simulate_scene(SceneConfig(n_links=3, noise_px=1.0, n_frames=8), 0)
    truth = replace(sc.truth, diagnostics={"noise_px": 1.0})
    held = replace(truth, joint_reason=(None, None, "held"))
    compared = bundle_select._compared_costs([truth, held], sc.observations, sc.camera, sc.tree)
    charged = bundle.charged_costs([truth, held], sc.observations, sc.camera, sc.tree)
    threshold = turn_threshold(len(truth.frames) - 1, 1.0)
    np.testing.assert_allclose(charged, np.add(compared, [2 * threshold, threshold]))


def test_the_window_fits_extended_are_distinct_and_the_one_taken_first():
    sc = simulate_scene(SceneConfig(n_links=2, noise_px=1.0, n_frames=6), 0)
    truth = replace(sc.truth, diagnostics={"free_links_test": {"p_value": 0.5}})
    other = replace(truth, angles=truth.angles + 0.1, diagnostics={"free_links_test": {"p_value": 1e-9}})
    third = replace(truth, angles=truth.angles - 0.1, diagnostics={"free_links_test": {"p_value": 1e-9}})
    same = replace(truth, diagnostics=dict(truth.diagnostics))
    attempts = [("other", other, 5.0), ("left", None, "why"), ("taken", truth, 7.0), ("same", same, 7.0),
                ("third", third, 8.0), ("fourth", replace(third, angles=third.angles - 0.1), 9.0)]
    names = [name for name, _ in bundle_windows._window_candidates(attempts, {})]
    assert names == ["taken", "other", "third"][:bundle_windows.WINDOW_CANDIDATES]


def _scene_and_fitted_truth():
    """A short 3-link scene, its bound at 1 px, and its truth with the diagnostics of a fit."""
    config = SceneConfig(n_links=3, noise_px=1.0, n_frames=8)
    sc = simulate_scene(config, 0)
    bound = cramer_rao(sc.truth, sc.observations, sc.camera, sc.tree, config.noise_px)
    return sc, bound, replace(sc.truth, diagnostics={"per_link_noise_px": 1.0, "iterations": 3,
                                                     "outlier_tracks": [], "depth_not_observable": []})


def test_a_fit_from_a_window_without_the_reference_is_given_in_the_reference_gauge():
    """The truth expressed with frame 5 as its reference, brought back to frame 0: the angles
    of frame 0 are 0 again and the rest within 4 times the bound of the truth's."""
    sc, bound, truth = _scene_and_fitted_truth()
    moved = rereference(truth, 5)
    result = bundle_windows._in_reference(moved, 0, sc.observations, sc.camera, sc.tree, bundle.BundleOptions())
    assert result.reference_frame == 0 and result.angles_std is not None
    np.testing.assert_array_equal(result.angles[0], 0.0)
    assert evaluate(result, sc.truth).angle_rmse_deg < 4.0 * bound.angle_rmse_deg
    assert result.diagnostics["iterations"] > 3
    assert bundle_windows._in_reference(truth, 0, sc.observations, sc.camera, sc.tree, bundle.BundleOptions()) is truth


def test_angles_a_window_fit_lost_start_at_their_nearest_frames_in_the_reference_gauge():
    """A fit from frame 5 that took link2's observations in frames 0 and 1 for outliers (its
    angles there unknown): brought to frame 0, they start at frame 2's angle, so those
    observations fit again and the angles are known in every frame (started from frame 5's
    configuration, they stay outliers and the angles unknown)."""
    sc, bound, truth = _scene_and_fitted_truth()
    lost = rereference(truth, 5)
    lost.angles[:2, 2] = np.nan
    result = bundle_windows._in_reference(lost, 0, sc.observations, sc.camera, sc.tree, bundle.BundleOptions())
    assert np.isfinite(result.angles).all()
    assert result.diagnostics["outlier_observations"] <= 2
    assert evaluate(result, sc.truth).angle_rmse_deg < 4.0 * bound.angle_rmse_deg


def test_the_fits_of_several_windows_compete_over_the_whole_sequence():
    """tracks-mid seed 20 (tracks each over half the sequence): solved on windows of frames
    first and every frame in the end. The window at the reference frame ends in a wrong basin
    (9.2 times the bound over the sequence); the cheapest of the windows' extended fits comes
    from another window and is right. (A window whose own first fit is wrong, mended by the
    sequence: tracks-mid seed 24 in benchmarks/search_cases.py.)"""
    config = SceneConfig(n_links=3, points_per_link=24, track_lifetime=0.5, noise_px=1.0)
    sc = simulate_scene(config, 20)
    bound = cramer_rao(sc.truth, sc.observations, sc.camera, sc.tree, config.noise_px)
    result = reconstruct_ba(sc.observations, sc.camera, sc.tree)
    assert result.ok
    window = result.diagnostics["window"]
    assert len(window) < len(sc.observations.frames) and np.all(np.diff(window) == 1)
    np.testing.assert_array_equal(result.frames, sc.observations.frames)
    compared = result.diagnostics["window_candidates"]
    assert len({c["window"][0] for c in compared}) >= 2
    cheapest = compared[int(np.argmin([c["robust_cost"] for c in compared]))]
    assert result.diagnostics["window"] == cheapest["window"] and result.diagnostics["window"][0] != 0
    assert result.reference_frame == 0
    assert evaluate(result, sc.truth).angle_rmse_deg < 1.5 * bound.angle_rmse_deg


def test_a_fit_met_again_in_another_gauge_is_the_same_fit():
    """The same fit with another frame as its reference, or with its axis turned over (every
    angle negated), is the same fit; one whose turns differ by 0.01 rad, or whose cost
    differs, is not."""
    _, _, truth = _scene_and_fitted_truth()
    moved = rereference(truth, 5)
    assert bundle_windows._same_fit(truth, 100.0, moved, 100.0)
    assert bundle_windows._same_fit(truth, 100.0, replace(truth, angles=-truth.angles), 100.0)
    turned = replace(moved, angles=moved.angles + np.where(np.arange(len(moved.frames)) == 3, 0.01, 0.0)[:, None])
    assert not bundle_windows._same_fit(truth, 100.0, turned, 100.0)
    assert not bundle_windows._same_fit(truth, 100.0, moved, 100.1)


def test_window_fits_that_meet_over_the_sequence_are_kept_once():
    """Three windows' fits over every frame, the second the first in another gauge: the first
    and the third are kept, in their order."""
    sc, _, truth = _scene_and_fitted_truth()
    window = np.ones(len(sc.observations.frames), bool)
    fits = [("first", window, {}, truth), ("again", window, {}, rereference(truth, 5)),
            ("other", window, {}, replace(truth, angles=truth.angles + 0.05))]
    kept = bundle_windows._distinct(fits, sc.observations, sc.camera, sc.tree)
    assert [name for name, *_ in kept] == ["first", "other"]


def _truth_on_a_window():
    """A tracks-mid scene of 14 frames, its first window (F,) bool and the truth on that window
    as a window's fit (2 iterations)."""
    sc = simulate_scene(SceneConfig(n_links=3, points_per_link=24, track_lifetime=0.5, noise_px=1.0, n_frames=14), 3)
    window = start_window(sc.observations, 0)
    fit = replace(interpolated(sc.truth, sc.observations.frames[window]),
                  diagnostics={"noise_px": 1.0, "per_link_noise_px": 1.0, "iterations": 2,
                               "outlier_tracks": [], "depth_not_observable": []})
    return sc, window, fit


def test_window_fits_that_join_during_their_extension_are_extended_once():
    """Two copies of one fit of a tracks-mid window: extended together, the second joins the
    first at the first step and is dropped; the one kept covers every frame."""
    sc, window, fit = _truth_on_a_window()
    frames = sc.observations.frames
    copy = replace(fit, diagnostics=dict(fit.diagnostics))
    untested = {}
    extended = bundle_windows._extended_over([("fit", fit), ("copy", copy)], sc.observations, sc.camera, sc.tree, window,
                                     bundle.BundleOptions(), untested)
    assert [name for name, _ in extended] == ["fit"]
    result = extended[0][1]
    np.testing.assert_array_equal(result.frames, frames)
    assert result.diagnostics["iterations"] > 2
    # tested against free links only when taken
    assert "free_links_test" not in result.diagnostics and list(untested) == [id(result)]
    assert 0.0 <= bundle_select._p_value(bundle_fit._checked(result, untested[id(result)])) <= 1.0


def _recorded_extension(monkeypatch, sc, window, fit, options):
    """The Result of extending ``fit`` from ``window`` and its steps in order: ("local", frames
    covered, frames free, max_iterations) or ("all", frames covered, max_iterations) of each
    adjustment (the growth's after a step's included)."""
    calls = []
    adjusted_from, locally = bundle_fit._adjusted_from, bundle_windows.locally_adjusted

    def recording(init, observations, camera, tree, options, **how):
        calls.append(("all", len(observations.frames), options.max_iterations))
        return adjusted_from(init, observations, camera, tree, options, **how)

    def recording_local(result, observations, camera, tree, free, max_iterations):
        calls.append(("local", len(observations.frames), observations.frames[free], max_iterations))
        return locally(result, observations, camera, tree, free, max_iterations)

    monkeypatch.setattr(bundle_fit, "_adjusted_from", recording)
    monkeypatch.setattr(bundle_windows, "locally_adjusted", recording_local)
    extended = bundle_windows._extended_over([("fit", fit)], sc.observations, sc.camera, sc.tree, window, options, {})
    return extended[0][1], calls


def test_the_steps_before_the_last_run_fewer_iterations(monkeypatch):
    """Every adjustment of an extension's steps but the last (local or over all the frames
    covered, and the growth after them) runs at most EXTENSION_STEP_ITERATIONS iterations, the
    last step's at most the options' own."""
    sc, window, fit = _truth_on_a_window()
    frames = sc.observations.frames
    result, calls = _recorded_extension(monkeypatch, sc, window, fit, bundle.BundleOptions(max_iterations=60))
    np.testing.assert_array_equal(result.frames, frames)
    assert any(c[0] == "local" for c in calls) and calls[-1][:2] == ("all", len(frames))
    assert all(c[-1] == (60 if c[:2] == ("all", len(frames)) else bundle_windows.EXTENSION_STEP_ITERATIONS)
               for c in calls)
    assert bundle_windows.EXTENSION_STEP_ITERATIONS < bundle.BundleOptions().max_iterations


def test_the_steps_adjust_every_frame_covered_only_when_those_frames_have_doubled(monkeypatch):
    """A 24-frame sequence of tracks followed over 6 frames, extended from its first window of
    6: the steps to 8 and 10 frames adjust the new frames and those within a window's length of
    them alone, the step to 12 every frame covered (twice the window), those to 14-22 alone
    again (below 24) and the last every frame; the extension ends solved in every frame."""
    sc = simulate_scene(SceneConfig(n_links=3, points_per_link=24, track_lifetime=0.25, noise_px=1.0, n_frames=24), 3)
    window = start_window(sc.observations, 0)
    assert np.nonzero(window)[0].tolist() == list(range(6))
    fit = replace(interpolated(sc.truth, sc.observations.frames[window]),
                  diagnostics={"noise_px": 1.0, "per_link_noise_px": 1.0, "iterations": 2,
                               "outlier_tracks": [], "depth_not_observable": []})
    result, calls = _recorded_extension(monkeypatch, sc, window, fit, bundle.BundleOptions())
    steps = [(c[0], c[1]) for c in calls]
    assert [s for s in steps if s[0] == "local"] == [("local", n) for n in (8, 10, 14, 16, 18, 20, 22)]
    assert [n for kind, n in steps if kind == "all"][0] == 12 and steps[-1] == ("all", 24)
    for kind, n, free, _ in (c for c in calls if c[0] == "local"):
        np.testing.assert_array_equal(free, np.arange(max(0, n - 2 - 6), n))  # 2 new frames, 6 before them
    np.testing.assert_array_equal(result.frames, sc.observations.frames)


def test_tracks_whose_depth_the_window_did_not_hold_are_triangulated_again_as_it_widens(monkeypatch):
    """A window's fit that left out one track as of unobservable depth and another as an outlier
    (no points for either): the start of the first step's adjustment has a point for the first
    (the new frames can hold its depth), none for the second."""
    sc, window, fit = _truth_on_a_window()
    seen = np.isfinite(sc.observations.dense()[1][..., 0])  # (F, P)
    # tracks with a point in the fit, seen in the window and in at least 2 frames beyond it
    both = [k for k, t in enumerate(fit.point_tracks)
            if seen[window, sc.observations.track_ids.index(t)].any()
            and seen[~window, sc.observations.track_ids.index(t)].sum() >= 2]
    far, outlier = fit.point_tracks[both[0]], fit.point_tracks[both[1]]
    left = _without_track(_without_track(fit, both[1]), both[0])
    left.diagnostics.update(depth_not_observable=[far], outlier_tracks=[outlier])
    starts = []  # the tracks with a point in each adjustment's start
    locally = bundle_windows.locally_adjusted

    def recording(init, observations, camera, tree, *args):
        starts.append(set(init.point_tracks))
        return locally(init, observations, camera, tree, *args)

    monkeypatch.setattr(bundle_windows, "locally_adjusted", recording)
    bundle_windows._extended_over([("fit", left)], sc.observations, sc.camera, sc.tree, window,
                                  bundle.BundleOptions(), {})
    assert far in starts[0] and outlier not in starts[0]


def test_a_refit_is_solved_where_the_reference_frames_tracks_reach():
    """link2's tracks seen in frame 0 are seen up to frame 4, its others from frame 3 on: a
    refit of link2's joint has its angles fitted in frames 0-4 only (the base's and link1's
    tracks, seen everywhere, do not widen that)."""
    sc, _, truth = _scene_and_fitted_truth()
    obs = sc.observations
    link = sc.tree.link_indices(obs.track_links)[obs.track]
    on_link2 = np.unique(obs.track[link == 2])
    early = np.isin(obs.track, on_link2[: len(on_link2) // 2])
    late = np.isin(obs.track, on_link2[len(on_link2) // 2:])
    keep = ~((early & (obs.frame > 4)) | (late & (obs.frame < 3)))
    part = Observations(obs.frame[keep], obs.track[keep], obs.uv[keep], obs.track_ids, obs.track_links)
    refit = replace(truth, diagnostics={"refitted_links": [2]})
    np.testing.assert_array_equal(bundle_windows._reached_from_reference(refit, part), np.arange(8) <= 4)
    np.testing.assert_array_equal(bundle_windows._reached_from_reference(replace(truth, diagnostics={}), part), True)


def test_fits_from_windows_are_compared_at_the_median_of_their_own_noise():
    """Not at a window's per-link noise (0.097 px on tracks-mid seed 88, at 1 px of noise):
    the median of the adjustments' noise, else of the per-link fits', else 1 px."""
    _, _, truth = _scene_and_fitted_truth()
    fits = [replace(truth, diagnostics={"noise_px": n, "per_link_noise_px": 0.097}) for n in (1.0, 1.2, 5.0)]
    assert bundle_select._common_noise(fits) == 1.2
    assert bundle_select._common_noise([replace(truth, diagnostics={"per_link_noise_px": n}) for n in (0.5, 0.7)]) == 0.6
    assert bundle_select._common_noise([replace(truth, diagnostics={})]) == 1.0


def test_the_fit_from_the_windows_is_taken_back_from_its_depth_reversal():
    # chain3-2px seed 0: the truth's fit reflected and adjusted ends in the depth-reversed basin
    # (joint 2's axis 54 deg off, 293 px^2 dearer); its own reversal, adjusted twice and grown,
    # is back in the truth's basin, and the truth's fit keeps itself
    sc = simulate_scene(SceneConfig(n_links=3, noise_px=2.0), 0)
    options = bundle.BundleOptions(windows=False)
    fit, _ = bundle.adjust(sc.truth, sc.observations, sc.camera, sc.tree, options)
    wrong, _ = bundle.adjust(reflected(fit), sc.observations, sc.camera, sc.tree, options)
    assert max(j.axis_error_deg for j in evaluate(wrong, sc.truth).joints) > 30.0

    name, back = bundle_windows._or_reversed("wrong", wrong, sc.observations, sc.camera, sc.tree, options)
    assert name == "depth reversal of wrong"
    assert max(j.axis_error_deg for j in evaluate(back, sc.truth).joints) < 5.0
    assert back.diagnostics["free_links_test"]["p_value"] is not None
    costs = bundle.charged_costs([wrong, back, fit], sc.observations, sc.camera, sc.tree)
    assert costs[1] < costs[0] and costs[1] <= costs[2] + 1e-3

    name, kept = bundle_windows._or_reversed("fit", fit, sc.observations, sc.camera, sc.tree, options)
    assert name == "fit" and kept is fit


def _refits_costing(monkeypatch, result, costs, frames=None):
    """bundle_windows._released stubbed to refit each joint into a copy of ``result`` (on
    ``frames[joint]`` frames where given), and the charged costs stubbed to ``costs``; the
    joints asked for."""
    asked = []

    def released(name, fit, observations, camera, tree, options, untested, joints=None):
        asked.append(joints)
        (joint,) = joints
        refit = replace(fit, diagnostics={**fit.diagnostics, "iterations": 10})
        if frames is not None and frames[joint] is not None:
            refit = interpolated(refit, fit.frames[:frames[joint]])
        return [(f"refit of {joint}", refit)]

    monkeypatch.setattr(bundle_windows, "_released", released)
    monkeypatch.setattr(bundle_windows, "charged_costs", lambda results, *over: np.array(costs[:len(results)]))
    return asked


def test_the_fit_taken_is_refitted_through_each_joint_and_the_cheapest_refit_taken(monkeypatch):
    sc = simulate_scene(SceneConfig(n_links=3, n_frames=8), 0)
    taken = replace(sc.truth, diagnostics={"iterations": 100})
    asked = _refits_costing(monkeypatch, taken, [50.0, 49.0, 45.0])
    name, result, others = bundle_windows._or_refitted("taken", taken, sc.observations, sc.camera, sc.tree, None)
    assert asked == [[1], [2]]
    assert name == "refit of 2" and result.diagnostics["iterations"] == 110
    assert [n for n, _ in others] == ["taken", "refit of 1"] and others[0][1] is taken

    _refits_costing(monkeypatch, taken, [50.0, 51.0, 50.0])
    name, result, others = bundle_windows._or_refitted("taken", taken, sc.observations, sc.camera, sc.tree, None)
    assert name == "taken" and result is taken and [n for n, _ in others] == ["refit of 1", "refit of 2"]


def test_a_refit_that_solves_fewer_frames_is_not_taken(monkeypatch):
    sc = simulate_scene(SceneConfig(n_links=3, n_frames=8), 0)
    taken = replace(sc.truth, diagnostics={"iterations": 100})
    _refits_costing(monkeypatch, taken, [50.0, 55.0], frames={1: 6, 2: None})  # refit 1 not even costed
    name, result, others = bundle_windows._or_refitted("taken", taken, sc.observations, sc.camera, sc.tree, None)
    assert name == "taken" and result is taken and [n for n, _ in others] == ["refit of 2"]


def test_the_truths_fit_refitted_through_its_joints_stays_in_its_basin():
    sc = simulate_scene(SceneConfig(n_links=3, noise_px=1.0), 0)
    options = bundle.BundleOptions(windows=False)
    fit, _ = bundle.adjust(sc.truth, sc.observations, sc.camera, sc.tree, options)
    name, result, refits = bundle_windows._or_refitted("fit", fit, sc.observations, sc.camera, sc.tree, options)
    assert refits  # each joint was refitted
    assert np.nanmax(np.abs(result.angles - fit.angles)) < np.radians(0.1)
