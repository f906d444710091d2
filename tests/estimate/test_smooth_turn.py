"""The smooth-turn test of a joint held rigid: its curves, its fit, its verdict on a joint that
turns and on one that never does, and the search leaving out a held fit it shows turning."""

from dataclasses import replace

import numpy as np
import pytest

from artsfm.estimate import bundle, bundle_search
from artsfm.estimate.bundle import BundleOptions, reconstruct_ba
from artsfm.estimate.smooth_turn import SMOOTH_TERMS, smooth_basis, smooth_turn_fit, smooth_turn_test
from artsfm.estimate.sparse_links import turn_threshold
from artsfm.simulate import SceneConfig, simulate_scene


@pytest.mark.parametrize("frames,ref,fixed", [(np.arange(10), 3, [7]), (np.array([2, 3, 5, 8, 13, 21, 34]), 0, []),
                                              (np.arange(20) * 2.5, 19, [0, 4])])
def test_the_curves_are_orthonormal_polynomials_of_the_frame_number_zero_at_the_reference(frames, ref, fixed):
    free = np.ones(len(frames), bool)
    free[[ref] + fixed] = False
    basis = smooth_basis(frames, free, ref)
    assert basis.shape == (len(frames), SMOOTH_TERMS)
    np.testing.assert_array_equal(basis[~free], 0.0)
    np.testing.assert_allclose(basis.T @ basis, np.eye(SMOOTH_TERMS), atol=1e-12)
    # every polynomial of degree <= SMOOTH_TERMS that is 0 at the reference frame, on the free frames
    t = frames.astype(float)
    curve = 0.3 * (t - t[ref]) - 0.01 * (t - t[ref]) ** 2 + 1e-4 * (t**4 - t[ref] ** 4)
    np.testing.assert_allclose(basis @ (basis.T @ curve), np.where(free, curve, 0.0),
                               atol=1e-9 * np.abs(curve).max())


def test_too_few_free_frames_give_fewer_curves():
    free = np.array([False, True, True, False, False])
    basis = smooth_basis(np.arange(5), free, 0)
    assert basis.shape == (5, 2)
    np.testing.assert_allclose(basis[free].T @ basis[free], np.eye(2), atol=1e-12)
    assert smooth_basis(np.arange(3), np.zeros(3, bool), 0).shape == (3, 0)


def _held(result, joint, inputs):
    """``result`` adjusted again over ``inputs`` (observations, camera, tree) with ``joint`` held rigid."""
    reasons = list(result.joint_reason)
    reasons[joint] = "held rigid for the test"
    held, _ = bundle.adjust(replace(result, joint_reason=tuple(reasons)), *inputs)
    return held


def test_a_joint_that_turns_shows_its_turn_along_the_curves():
    """1 px, joint 2 turning up to 40 deg: held rigid, the fit costs far more than the smooth
    turn's threshold; the smooth fit turns the joint along the curves, about as the free fit."""
    sc = simulate_scene(SceneConfig(n_links=3, noise_px=1.0), 1)
    inputs = (sc.observations, sc.camera, sc.tree)
    turning, _ = bundle.adjust(sc.truth, *inputs)
    held = _held(turning, 2, inputs)
    test = smooth_turn_test(held, turning, 2, *inputs)
    assert test["shows"] and test["cost_drop_px2"] > 10 * test["threshold_px2"]
    noise = np.median([fit.diagnostics["noise_px"] for fit in (held, turning)])  # as the search compares them
    assert test["threshold_px2"] == pytest.approx(turn_threshold(SMOOTH_TERMS, noise), rel=1e-12)
    smooth = smooth_turn_fit(held, turning, 2, *inputs, noise)
    assert np.sqrt(np.mean((smooth.angles[:, 2] - turning.angles[:, 2]) ** 2)) < np.radians(3.0)
    np.testing.assert_allclose(smooth.angles[turning.frame_index(turning.reference_frame)], 0.0, atol=1e-12)


def test_a_joint_that_never_turns_does_not_show_a_turn():
    """A joint that never turns, fitted turning by the noise (the Wald test off) and held rigid:
    the smooth turn lowers the cost by less than its threshold (a chi-square of 8 degrees of
    freedom where it is right, above the threshold once in a thousand)."""
    sc = simulate_scene(SceneConfig(n_links=3, still_joints=(2,)), 0)
    inputs = (sc.observations, sc.camera, sc.tree)
    axis, point = sc.truth.joint_axis.copy(), sc.truth.joint_point.copy()
    axis[2], point[2] = (0.6, 0.0, 0.8), sc.truth.joint_point[1]
    angles = sc.truth.angles.copy()
    angles[1:, 2] = np.radians(1.0) * np.sin(np.arange(1, len(angles)))
    start = replace(sc.truth, joint_axis=axis, joint_point=point, angles=angles, joint_reason=(None,) * 3)
    turning, _ = bundle.adjust(start, *inputs, BundleOptions(hold_still=False))
    assert turning.joint_reason == (None, None, None)
    test = smooth_turn_test(_held(turning, 2, inputs), turning, 2, *inputs)
    assert not test["shows"] and test["cost_drop_px2"] < test["threshold_px2"]


def test_a_held_fit_is_left_out_where_its_joint_turns_smoothly():
    """Chain3-4px seed 22: held rigid, joint 1 costs less than turning it by the turn threshold
    of its line and 19 angles (the truth's own fit too), but more than turning it along the
    curves by their threshold: the held fit is left out, and the answer turns the joint."""
    sc = simulate_scene(SceneConfig(n_links=3, noise_px=4.0), 22)
    result = reconstruct_ba(sc.observations, sc.camera, sc.tree)
    assert result.ok and result.joint_reason == (None, None, None)
    left = [fit["why"] for fit in result.diagnostics["initializations_left"]]
    assert any(why.startswith("the joint link1 it holds rigid turns: turning along smooth curves") for why in left)


def test_a_held_fit_the_test_does_not_show_turning_keeps_its_reason_with_what_it_found(monkeypatch):
    """The held fit taken stays, its joint's reason extended by the test's numbers; a held fit
    the search would not take is not tested."""
    sc = simulate_scene(SceneConfig(n_links=3, n_frames=6), 0)
    turning = replace(sc.truth, joint_reason=(None, None, None))
    held = replace(sc.truth, joint_reason=(None, None, "held rigid"))
    other = replace(sc.truth, joint_reason=(None, "held rigid", None))
    calls = []
    monkeypatch.setattr(bundle_search, "smooth_turn_test", lambda *args: calls.append(args[2]) or {
        "cost_drop_px2": 3.24, "threshold_px2": 20.5, "shows": False, "fit": turning})
    monkeypatch.setattr(bundle_search, "_accepted", lambda attempts, *args: attempts[1][:2])
    attempts = [("fit", turning, 10.0), ("held", held, 9.0), ("other", other, 11.0)]
    inputs = (sc.observations, sc.camera, sc.tree, BundleOptions())
    bundle_search._leave_out_smooth_turns(attempts, {}, [(1, 2), (2, 1)], turning, *inputs)
    assert calls == [2] and attempts[1][1] is held
    assert held.joint_reason[2] == ("held rigid; turning along smooth curves of the frame number (4 polynomials) "
                                    "lowers the cost by 3.2 px^2 (a turn shows above 20.5)")


def test_a_held_fit_shown_turning_is_left_out_and_its_smooth_fit_adjusted_in_full(monkeypatch):
    """Left out with the test's numbers; the smooth fit adjusted in full competes, and where it
    holds the joint again it is tested in turn, as is the next held fit taken."""
    sc = simulate_scene(SceneConfig(n_links=3, n_frames=6), 0)
    turning = replace(sc.truth, joint_reason=(None, None, None))
    held = replace(sc.truth, joint_reason=(None, None, "held rigid"))
    other = replace(sc.truth, joint_reason=(None, "held rigid", None))
    again = replace(sc.truth, joint_reason=(None, None, "held by its Wald test"))
    calls, started = [], []
    monkeypatch.setattr(bundle_search, "smooth_turn_test", lambda *args: calls.append(args[2]) or {
        "cost_drop_px2": 30.0, "threshold_px2": 20.5, "shows": True, "fit": turning})
    monkeypatch.setattr(bundle_search, "_usable_start", lambda name, init, *args: started.append((name, init)) or
                        (name, "start"))
    monkeypatch.setattr(bundle_search, "_run", lambda name, start, obs, options, attempts, *args:
                        attempts.append((name, again if len(started) == 1 else turning, 8.0)))
    taken = iter([1, 3, 2])  # the held fit, the smooth fit holding the joint again, the other held fit
    monkeypatch.setattr(bundle_search, "_accepted", lambda attempts, *args: attempts[next(taken, 0)][:2])
    attempts = [("fit", turning, 10.0), ("held", held, 9.0), ("other", other, 11.0)]
    bundle_search._leave_out_smooth_turns(attempts, {}, [(1, 2), (2, 1)], turning, sc.observations, sc.camera,
                                          sc.tree, BundleOptions())
    assert calls == [2, 2, 1]
    assert attempts[1][1] is None and attempts[1][2].startswith("the joint link2 it holds rigid turns: turning")
    assert attempts[2][1] is None and "by 30.0 px^2 (a turn shows above 20.5)" in attempts[2][2]
    assert [name for name, _ in started] == ["held, turned along smooth curves",
                                             "held, turned along smooth curves, turned along smooth curves",
                                             "other, turned along smooth curves"]
    assert all(init is turning for _, init in started)
    assert attempts[3][1] is None and attempts[4][1] is turning and attempts[5][1] is turning
