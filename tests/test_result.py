"""The Result's angles: continuous over the frames, in whole turns of the angles given."""

from dataclasses import replace

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from artsfm.estimate.bundle import adjust
from artsfm.result import continuous_angles
from artsfm.simulate import SceneConfig, simulate_scene


@settings(max_examples=60, deadline=None)
@given(st.data())
def test_whole_turns_added_frame_by_frame_are_taken_back(data):
    """A trajectory whose steps are below pi, each angle then moved by whole turns (and some
    unknown): the trajectory comes back, the reference row's angle as given, every angle the
    given one up to whole turns."""
    n_frames = data.draw(st.integers(2, 30), label="frames")
    n_joints = data.draw(st.integers(1, 4), label="joints")
    steps = data.draw(arrays(np.float64, (n_frames, n_joints), elements=st.floats(-3.0, 3.0)), label="steps")
    truth = np.cumsum(steps, axis=0)
    ref = data.draw(st.integers(0, n_frames - 1), label="reference row")
    truth -= truth[ref]
    turns = data.draw(arrays(np.int64, (n_frames, n_joints), elements=st.integers(-3, 3)), label="turns")
    turns[ref] = 0
    unknown = data.draw(arrays(bool, (n_frames, n_joints)), label="unknown")
    unknown[ref] = False
    given_angles = np.where(unknown, np.nan, truth + 2.0 * np.pi * turns)
    out = continuous_angles(given_angles, ref)
    np.testing.assert_array_equal(np.isnan(out), unknown)
    assert np.array_equal(out[ref], given_angles[ref])
    known = ~unknown
    whole = (out - given_angles)[known] / (2.0 * np.pi)
    np.testing.assert_allclose(whole, np.round(whole), atol=1e-9)
    # the known angles of a joint are the truth's wherever no unknown one hides a step of pi or more
    for col in range(n_joints):
        rows = np.nonzero(known[:, col])[0]
        if np.all(np.abs(np.diff(truth[rows, col])) < np.pi - 1e-9):
            np.testing.assert_allclose(out[rows, col], truth[rows, col], atol=1e-9)


def test_a_row_without_turns_keeps_its_angles_bit_for_bit():
    angles = np.array([[0.0, 0.1], [0.5, 3.0], [1.0, -3.0 + 0.01]])
    out = continuous_angles(angles, 0)
    np.testing.assert_array_equal(out[:, 0], angles[:, 0])
    assert out[2, 1] == angles[2, 1] + 2.0 * np.pi


def test_the_adjusted_angles_are_continuous_over_the_frames():
    """Started at the truth with a whole turn added to a joint's angles in some frames (as
    per-frame starts in (-pi, pi] can be), the adjustment's angles have no such jump and are the
    truth's within the noise."""
    sc = simulate_scene(SceneConfig(n_links=3, noise_px=0.5), 0)
    angles = sc.truth.angles.copy()
    angles[5:9, 1] -= 2.0 * np.pi
    angles[12:, 2] += 2.0 * np.pi
    result, _ = adjust(replace(sc.truth, angles=angles), sc.observations, sc.camera, sc.tree)
    assert np.max(np.abs(np.diff(result.angles[:, 1:], axis=0))) < 0.5
    np.testing.assert_allclose(result.angles, sc.truth.angles, atol=np.radians(3.0))
