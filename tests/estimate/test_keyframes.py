"""Keyframes: their choice, a solution carried to every frame, and the adjustment over all frames
from it reaching the minimum the adjustment from all frames reaches."""

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from artsfm.estimate.bundle import BundleOptions, reconstruct_ba
from artsfm.estimate.keyframes import in_frames, interpolated, select_keyframes
from artsfm.evaluate import evaluate
from artsfm.geometry import so3
from artsfm.model import KinematicTree
from artsfm.observations import Observations
from artsfm.result import SCALE_GAUGE, Result
from artsfm.simulate import SceneConfig, simulate_scene


@settings(max_examples=50, deadline=None)
@given(n=st.integers(1, 300), count=st.integers(2, 40), data=st.data())
def test_keyframes_are_spread_and_hold_the_ends_and_the_reference(n, count, data):
    frames = np.sort(np.random.default_rng(n).choice(10 * n, n, replace=False))
    ref = frames[data.draw(st.integers(0, n - 1))]
    keep = select_keyframes(frames, ref, count)
    assert keep[0] and keep[-1] and keep[np.searchsorted(frames, ref)]
    assert min(count, n) <= keep.sum() <= min(count, n) + 1
    k = min(count, n)
    if k > 1:  # evenly: no gap longer than the spread's
        assert np.diff(np.nonzero(keep)[0]).max() <= np.ceil((n - 1) / (k - 1))


def test_in_frames_keeps_the_rows_of_those_frames_and_every_track():
    sc = simulate_scene(SceneConfig(n_links=2, n_frames=6), 0)
    sub = in_frames(sc.observations, np.array([0, 3]))
    assert set(sub.frame) == {0, 3}
    assert sub.track_ids == sc.observations.track_ids
    assert len(sub.frame) == np.isin(sc.observations.frame, [0, 3]).sum()


def _result(rng, frames, n_links=3):
    tree = KinematicTree(tuple(f"l{i}" for i in range(n_links)), tuple(range(-1, n_links - 1)))
    n = len(frames)
    angles = rng.uniform(-1, 1, (n, n_links))
    angles[:, 0] = 0.0
    return Result(tree=tree, reference_frame=int(frames[0]), scale_gauge=SCALE_GAUGE, joint_axis=np.eye(3)[:n_links],
                  joint_point=np.zeros((n_links, 3)), frames=np.asarray(frames),
                  base_rotation=so3.exp(rng.uniform(-1, 1, (n, 3))), base_translation=rng.normal(size=(n, 3)),
                  angles=angles)


@pytest.mark.parametrize("seed", range(3))
def test_interpolation_holds_the_solved_frames_and_goes_along_the_geodesic_between(seed):
    rng = np.random.default_rng(seed)
    result = _result(rng, [2, 6, 10])
    out = interpolated(result, np.arange(0, 13))
    assert np.array_equal(out.frames, np.arange(13))
    np.testing.assert_allclose(out.base_rotation[[2, 6, 10]], result.base_rotation, atol=1e-12)
    np.testing.assert_allclose(out.angles[[2, 6, 10]], result.angles, atol=1e-12)
    # before the first and after the last: that frame's values
    np.testing.assert_allclose(out.base_translation[[0, 1]], result.base_translation[[0, 0]])
    np.testing.assert_allclose(out.angles[[11, 12]], result.angles[[2, 2]])
    # frame 4, halfway: equal rotation angles to both ends, half the translation and angle steps
    r0, r1, r = result.base_rotation[0], result.base_rotation[1], out.base_rotation[4]
    half = np.linalg.norm(so3.log(r0.T @ r))
    assert half == pytest.approx(np.linalg.norm(so3.log(r.T @ r1)), abs=1e-9)
    assert half == pytest.approx(0.5 * np.linalg.norm(so3.log(r0.T @ r1)), abs=1e-9)
    np.testing.assert_allclose(out.base_translation[4], result.base_translation[:2].mean(axis=0))
    np.testing.assert_allclose(out.angles[4], result.angles[:2].mean(axis=0))
    assert out.angles_std is None


def test_an_angle_not_seen_at_one_end_is_taken_from_the_other():
    result = _result(np.random.default_rng(0), [0, 4])
    angles = result.angles.copy()
    angles[1, 2] = np.nan
    out = interpolated(replace(result, angles=angles), np.arange(5))
    np.testing.assert_allclose(out.angles[:, 2], angles[0, 2])
    assert np.isfinite(out.angles).all()


@pytest.mark.parametrize("seed", [0, 1])
def test_a_long_sequence_solved_on_keyframes_reaches_the_all_frame_minimum(seed):
    """The adjustment over all frames from the keyframes' solution is the maximum-likelihood
    one: the same minimum as from all frames, to a small fraction of the angles' sigma."""
    sc = simulate_scene(SceneConfig(n_links=3, n_frames=45, noise_px=1.0), seed)
    keyed = reconstruct_ba(sc.observations, sc.camera, sc.tree, options=BundleOptions(keyframes=12))
    whole = reconstruct_ba(sc.observations, sc.camera, sc.tree, options=BundleOptions(keyframes=None))
    assert keyed.ok and whole.ok
    assert len(keyed.diagnostics["keyframes"]) == 12 and "keyframes" not in whole.diagnostics
    assert np.array_equal(keyed.frames, whole.frames)
    moving = keyed.angles_std[:, 1:] > 0
    shift = np.abs(keyed.angles[:, 1:] - whole.angles[:, 1:])[moving] / keyed.angles_std[:, 1:][moving]
    assert shift.max() < 0.05
    assert evaluate(keyed, sc.truth).angle_rmse_deg < 3 * np.sqrt(np.mean(keyed.angles_std[:, 1:][moving] ** 2)) * 180 / np.pi


def test_where_the_keyframes_alone_have_no_solution_every_frame_is_solved_from_the_start():
    sc = simulate_scene(SceneConfig(n_links=3, n_frames=30, noise_px=1.0), 3)
    obs = sc.observations
    keys = obs.frames[select_keyframes(obs.frames, 0, 10)][1:]
    # the keyframes but the reference see two tracks each: on them alone there is nothing to solve
    first_two = np.isin(obs.track, [0, 1])
    keep = ~np.isin(obs.frame, keys) | first_two
    blind = Observations(obs.frame[keep], obs.track[keep], obs.uv[keep], obs.track_ids, obs.track_links)
    result = reconstruct_ba(blind, sc.camera, sc.tree, options=BundleOptions(keyframes=10))
    assert result.ok and "keyframes" not in result.diagnostics
    assert set(result.frames) == set(obs.frames) - set(keys)
