"""Two-view motion: the batched Sampson polish."""

import numpy as np

from artsfm.estimate.two_view import polish, polish_many, relative_motion, relative_motions
from artsfm.geometry import so3


def _two_views(rng, n=20):
    xyz = rng.normal(size=(n, 3)) * 0.5 + [0.0, 0.0, 5.0]
    rot = so3.exp(0.2 * rng.normal(size=3))
    trans = rng.normal(size=3)
    trans /= np.linalg.norm(trans)
    b = xyz @ rot.T + trans
    return xyz[:, :2] / xyz[:, 2:], b[:, :2] / b[:, 2:], rot, trans  # (n, 2) normalized


def _rays(xy):
    return np.column_stack([xy, np.ones(len(xy))])


def test_the_polish_reaches_the_exact_motion_from_a_perturbed_start():
    rng = np.random.default_rng(0)
    a, b, rot, trans = _two_views(rng)
    start_t = trans + 0.05 * rng.normal(size=3)
    r, t, residual = polish(so3.exp(0.03 * rng.normal(size=3)) @ rot, start_t / np.linalg.norm(start_t), _rays(a), _rays(b))
    assert np.linalg.norm(so3.log(r.T @ rot)) < 1e-8
    assert np.linalg.norm(t - trans) < 1e-7
    assert np.max(np.abs(residual)) < 1e-10


def test_a_batch_is_polished_as_each_alone():
    rng = np.random.default_rng(1)
    problems = [_two_views(rng, n) for n in (8, 15, 30)]
    starts = [(so3.exp(0.02 * rng.normal(size=3)) @ rot, trans) for _, _, rot, trans in problems]
    noisy = [(a + 1e-3 * rng.normal(size=a.shape), b + 1e-3 * rng.normal(size=b.shape)) for a, b, _, _ in problems]
    rays = [(_rays(a), _rays(b)) for a, b in noisy]
    group = np.concatenate([np.full(len(ra), g) for g, (ra, _) in enumerate(rays)])
    rot, trans, residual = polish_many(np.stack([r for r, _ in starts]), np.stack([t for _, t in starts]),
                                       np.concatenate([ra for ra, _ in rays]), np.concatenate([rb for _, rb in rays]),
                                       group)
    for g, ((r0, t0), (ra, rb)) in enumerate(zip(starts, rays)):
        r, t, res = polish(r0, t0, ra, rb)
        assert np.linalg.norm(so3.log(r.T @ rot[g])) < 1e-7
        assert np.linalg.norm(t - trans[g]) < 1e-6
        np.testing.assert_allclose(residual[group == g], res, atol=1e-9)


def test_relative_motions_is_relative_motion_of_each():
    rng = np.random.default_rng(2)
    pairs = [(a + 1e-3 * rng.normal(size=a.shape), b + 1e-3 * rng.normal(size=b.shape), seed)
             for seed, (a, b, _, _) in enumerate(_two_views(rng, n) for n in (4, 12, 25))]
    batch = relative_motions(pairs, 3e-3)
    assert not batch[0].ok  # four correspondences
    for motion, (a, b, seed) in zip(batch, pairs):
        alone = relative_motion(a, b, 3e-3, seed)
        assert motion.ok == alone.ok
        if motion.ok:
            np.testing.assert_allclose(motion.rotation, alone.rotation, atol=1e-9)
            np.testing.assert_allclose(motion.noise, alone.noise, rtol=1e-9)
