"""Affine factorization of a rigid object: exact under scaled orthography, both mirror images."""

import numpy as np
import pytest

from artsfm.estimate.factorization import _affine_fit, _pair_inliers, affine_motions, consensus_inliers
from artsfm.geometry import so3

MIRROR = np.diag([1.0, 1.0, -1.0])


def _orthographic_tracks(rng, n_frames=8, n_points=10):
    rot = so3.exp(0.5 * rng.normal(size=(n_frames, 3)))
    scale = rng.uniform(0.15, 0.25, n_frames)
    shift = rng.normal(scale=0.1, size=(n_frames, 2))
    xyz = rng.normal(size=(n_points, 3)) * [1.0, 0.4, 0.3]
    xy = scale[:, None, None] * np.einsum("fij,pj->fpi", rot[:, :2], xyz) + shift[:, None, :]
    return xy, rot


def _relative(poses, ref=0):
    return poses[:, :3, :3] @ poses[ref, :3, :3].T


@pytest.mark.parametrize("seed", range(4))
def test_one_mirror_image_is_exact_under_scaled_orthography(seed):
    rng = np.random.default_rng(seed)
    xy, rot = _orthographic_tracks(rng)
    pair = affine_motions(xy, 0)
    truth = rot @ rot[0].T
    errors = [np.max(np.linalg.norm(so3.log(np.swapaxes(truth, -1, -2) @ _relative(m.cam_from_object)), axis=-1))
              for m in pair]
    assert min(errors) < 1e-6
    assert max(errors) > 1e-3  # the other image is a different motion
    assert pair[0].residual < 1e-9


def test_the_two_images_are_mirrored_in_depth():
    rng = np.random.default_rng(7)
    xy, _ = _orthographic_tracks(rng)
    a, b = affine_motions(xy, 0)
    np.testing.assert_allclose(MIRROR @ a.cam_from_object[:, :3, :3] @ MIRROR, b.cam_from_object[:, :3, :3], atol=1e-9)
    np.testing.assert_allclose(a.points @ MIRROR, b.points, atol=1e-9)


def test_missing_observations_are_filled_by_the_rank_four_fit():
    rng = np.random.default_rng(3)
    xy, rot = _orthographic_tracks(rng, n_frames=12, n_points=14)
    missing = rng.random(xy.shape[:2]) < 0.3
    missing[0] = False  # the reference frame sees every track
    xy[missing] = np.nan
    pair = affine_motions(xy, 0)
    truth = rot @ rot[0].T
    best = min(np.max(np.linalg.norm(so3.log(np.swapaxes(truth, -1, -2) @ _relative(m.cam_from_object)), axis=-1))
               for m in pair)
    assert best < 1e-4


def test_too_little_data_gives_none():
    rng = np.random.default_rng(0)
    xy, _ = _orthographic_tracks(rng, n_frames=2, n_points=10)
    assert affine_motions(xy, 0) is None
    xy, _ = _orthographic_tracks(rng, n_frames=6, n_points=3)
    assert affine_motions(xy, 0) is None
    xy, _ = _orthographic_tracks(rng, n_frames=6, n_points=8)
    xy[0, 5:] = np.nan  # the reference frame sees too few tracks
    xy[0, :2] = np.nan
    assert affine_motions(xy, 0) is None


def test_observations_off_the_fit_are_left_out():
    """Outliers of moderate size (a tracker slipping by 20x the noise) are found and do not
    pull the factors; gross ones are the two-view fits' to find before (see rigid)."""
    rng = np.random.default_rng(5)
    xy, rot = _orthographic_tracks(rng, n_frames=12, n_points=14)
    noisy = xy + rng.normal(scale=1e-3, size=xy.shape)
    bad = rng.random(xy.shape[:2]) < 0.05
    noisy[bad] += rng.choice([-1, 1], size=(bad.sum(), 2)) * 0.02
    clean = affine_motions(xy + rng.normal(scale=1e-3, size=xy.shape), 0)
    pair = affine_motions(noisy, 0)
    truth = rot @ rot[0].T
    def best(p):
        return min(np.median(np.linalg.norm(so3.log(np.swapaxes(truth, -1, -2) @ _relative(m.cam_from_object)), axis=-1))
                   for m in p)
    assert np.degrees(best(pair)) < 2.0 * np.degrees(best(clean)) + 0.2
    assert pair[0].residual < 2e-3


@pytest.mark.parametrize("seed, fraction", [(11, 0.3), (11, 0.5), (18, 0.3)])
def test_the_affine_fit_with_missing_entries_is_exact_on_exact_data(seed, fraction):
    """Variable projection reaches the exact factors with up to half the entries missing
    (seed 18: from the mean-filled SVD alone it stalls 0.03 off; the random start finds it)."""
    rng = np.random.default_rng(seed)
    xy, rot = _orthographic_tracks(rng, n_frames=20, n_points=12)
    seen = rng.random(xy.shape[:2]) >= fraction
    seen[0] = True
    seen[:, :4] |= seen.sum(axis=1, keepdims=True) < 4  # as affine_motions: 4 tracks a frame
    w = np.moveaxis(np.where(seen[..., None], xy, 0.0), -1, 0)  # (2, F, P)
    m, s = _affine_fit(w, seen)
    np.testing.assert_allclose(s[3], 1.0)
    assert np.max(np.abs(np.where(seen, m @ s - w, 0.0))) < 1e-9
    xy[~seen] = np.nan
    truth = rot @ rot[0].T
    best = min(np.max(np.linalg.norm(so3.log(np.swapaxes(truth, -1, -2) @ _relative(m.cam_from_object)), axis=-1))
               for m in affine_motions(xy, 0))
    assert best < 1e-6


def _clean_noisy_tracks(seed):
    rng = np.random.default_rng(seed)
    xy, _ = _orthographic_tracks(rng, n_frames=15, n_points=12)
    return rng, xy + rng.normal(scale=1e-3, size=xy.shape)


def test_consensus_keeps_everything_of_a_clean_link():
    _, xy = _clean_noisy_tracks(2)
    seen = np.ones(xy.shape[:2], bool)
    assert consensus_inliers(xy, seen, 5e-3).all()


def test_consensus_leaves_out_gross_outliers():
    rng, xy = _clean_noisy_tracks(4)
    seen = np.ones(xy.shape[:2], bool)
    bad = rng.random(seen.shape) < 0.1
    xy[bad] = rng.uniform(-0.5, 0.5, size=(bad.sum(), 2))
    inlier = consensus_inliers(xy, seen, 5e-3)
    assert np.sum(inlier & bad) <= 0.1 * bad.sum()
    assert np.sum(~inlier & ~bad) <= 0.1 * np.sum(~bad)


def test_a_track_seen_only_by_the_pair_is_not_judged():
    """The pair's own observations are judged by the votes of the other frames; a track no
    other frame sees has none and is kept (it used to be dropped)."""
    rng, xy = _clean_noisy_tracks(6)
    seen = np.ones(xy.shape[:2], bool)
    seen[2:, :3] = False  # tracks 0-2 only in frames 0 and 1
    inlier = _pair_inliers(np.where(seen[..., None], xy, np.nan), seen, 0, 1, 5e-3, 40, rng)
    assert inlier[:2, :3].all()


def test_a_point_far_beyond_the_object_is_left_out():
    """A track whose point sits a hundred times the object's size away (what a track of bad
    observations can take where the rotations barely hold depth) is left out and the object
    factorized without it: the rotations of the others stay exact, their points keep their
    median centre at the origin."""
    rng = np.random.default_rng(4)
    n_frames, n_points = 12, 12
    rot = so3.exp(0.5 * rng.normal(size=(n_frames, 3)))
    scale = rng.uniform(0.15, 0.25, n_frames)
    shift = rng.normal(scale=0.1, size=(n_frames, 2))
    xyz = rng.normal(size=(n_points, 3)) * [1.0, 0.4, 0.3]
    xyz[0] = [0.0, 0.0, 200.0]
    xy = scale[:, None, None] * np.einsum("fij,pj->fpi", rot[:, :2], xyz) + shift[:, None, :]
    pair = affine_motions(xy, 0)
    for m in pair:
        assert np.isnan(m.points[0]).all() and np.isfinite(m.points[1:]).all()
        np.testing.assert_allclose(np.median(m.points[1:], axis=0), 0.0, atol=1e-9)
    truth = rot @ rot[0].T
    best = min(np.max(np.linalg.norm(so3.log(np.swapaxes(truth, -1, -2) @ _relative(m.cam_from_object)), axis=-1))
               for m in pair)
    assert best < 1e-6
