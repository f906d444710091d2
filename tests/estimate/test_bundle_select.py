"""Competing fits: those the search found that the tracks hardly tell from the one taken."""

from dataclasses import replace

import numpy as np
import pytest

from artsfm.estimate import bundle_select
from artsfm.estimate.bundle_fit import MIN_JOINT_RANGE
from artsfm.estimate.bundle_select import COMPETING_CHI2, COMPETING_SIGMAS, angle_differences, competing_fits
from artsfm.estimate.keyframes import interpolated
from artsfm.simulate import SceneConfig, simulate_scene

SIGMA = 0.01  # rad, every angle's sigma in the fit taken


def _taken():
    truth = simulate_scene(SceneConfig(n_links=3, n_frames=8), 0).truth
    return replace(truth, angles_std=np.where(np.arange(3) > 0, SIGMA, 0.0) * np.ones_like(truth.angles))


def _turned(result, joint, turns):
    angles = result.angles.copy()
    angles[:, joint] += turns
    return replace(result, angles=angles)


def test_angle_differences_ignore_the_gauge_offset_and_the_axis_direction():
    taken = _taken()
    frames = np.arange(len(taken.frames))
    offset = _turned(taken, 1, 0.3)  # another reference frame's gauge
    reversed_axis = replace(taken, angles=taken.angles * np.array([1.0, -1.0, 1.0]))
    for other in (taken, offset, reversed_axis):
        diff = angle_differences(taken, other)
        assert np.isnan(diff[0])
        np.testing.assert_allclose(diff[1:], 0.0, atol=1e-12)
    turns = 0.1 * (frames - frames.mean())
    diff = angle_differences(taken, _turned(taken, 2, turns))
    assert diff[1] == pytest.approx(0.0, abs=1e-12)
    assert diff[2] == pytest.approx(np.sqrt(np.mean(turns ** 2)))


def test_angle_differences_are_over_the_frames_and_angles_both_have_and_unwrapped():
    taken = _taken()
    near_pi = replace(taken, angles=np.where(np.arange(3) > 0, np.pi - 0.01 + 0.004 * np.arange(8)[:, None], 0.0))
    wrapped = replace(near_pi, angles=(near_pi.angles + np.pi) % (2 * np.pi) - np.pi)  # crosses +-pi at frame 3
    np.testing.assert_allclose(angle_differences(near_pi, wrapped)[1:], 0.0, atol=1e-12)
    angles = taken.angles.copy()
    angles[5, 1] = np.nan  # not compared for joint 1
    angles[5:, 2] += 1.0  # joint 2 turns otherwise from frame 5 on
    other = replace(taken, angles=angles)
    diff = angle_differences(taken, other)
    assert diff[1] == pytest.approx(0.0, abs=1e-12)
    assert diff[2] > 0.4
    first_five = interpolated(other, taken.frames[:5])  # solved in the frames before only
    np.testing.assert_allclose(angle_differences(taken, first_five)[1:], 0.0, atol=1e-12)


def test_a_fit_close_in_cost_with_other_angles_is_listed_cheapest_first():
    taken = _taken()
    frames = np.arange(len(taken.frames))
    apart = 1.5 * COMPETING_SIGMAS * SIGMA * np.sign(frames - 3.5)  # RMS 1.5 times the listing's floor
    near = 0.5 * COMPETING_SIGMAS * SIGMA * np.sign(frames - 3.5)
    others = [("close and apart", _turned(taken, 1, apart)), ("same basin", _turned(taken, 2, near)),
              ("dear and apart", _turned(taken, 2, apart)), ("cheaper and apart", _turned(taken, 2, -apart))]
    noise = 2.0
    costs = [100.0, 100.0 + 3.0 * noise ** 2, 100.0 + 0.1, 100.0 + (COMPETING_CHI2 + 0.1) * noise ** 2, 100.0 - 4.0]
    listed = competing_fits(taken, others, costs, noise)
    assert [fit["initialization"] for fit in listed] == ["cheaper and apart", "close and apart"]
    assert listed[0]["chi2_above"] == pytest.approx(-1.0) and listed[0]["cost_above_px2"] == pytest.approx(-4.0)
    assert listed[1]["chi2_above"] == pytest.approx(3.0)
    assert listed[1]["angle_rms_difference_deg"]["link1"] == pytest.approx(np.degrees(1.5 * COMPETING_SIGMAS * SIGMA))
    assert listed[1]["angle_rms_difference_deg"]["link2"] == pytest.approx(0.0, abs=1e-9)


def test_a_joint_the_taken_fit_holds_rigid_differs_by_the_turns_of_the_other():
    taken = _taken()
    held_angles = taken.angles.copy()
    held_angles[:, 2] = 0.0
    std = taken.angles_std.copy()
    std[:, 2] = np.nan
    held = replace(taken, angles=held_angles, angles_std=std, joint_reason=(None, None, "it does not turn"))
    small = 0.5 * MIN_JOINT_RANGE * np.sign(np.arange(8) - 3.5)
    costs = [10.0, 11.0]
    assert competing_fits(held, [("turns a little", _turned(held, 2, small))], costs, 1.0) == []
    assert len(competing_fits(held, [("turns", _turned(held, 2, 4.0 * small))], costs, 1.0)) == 1


def test_the_fit_taken_is_not_its_own_competitor(monkeypatch):
    taken = _taken()
    assert bundle_select.competing_among(taken, [("itself", taken)], None, None, None) == []
    monkeypatch.setattr(bundle_select, "charged_costs", lambda results, *over: [5.0, 6.0][:len(results)])
    other = _turned(taken, 1, np.linspace(-0.5, 0.5, 8))
    listed = bundle_select.competing_among(taken, [("itself", taken), ("other", other)], None, None, None)
    assert [fit["initialization"] for fit in listed] == ["other"]
