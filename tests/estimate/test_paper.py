"""The paper's method: its equations' Jacobians, exact recovery without noise, accuracy with noise."""

import numpy as np
import pytest

from artsfm.estimate import paper, paper_equations as eqs
from artsfm.estimate.epipolar import sampson
from artsfm.estimate.init import joint_from_two_motions, signed_angle
from artsfm.evaluate import evaluate
from artsfm.geometry import so3
from artsfm.model import KinematicTree
from artsfm.simulate import SceneConfig, simulate_paper, simulate_scene


def central_differences(fun, x, h=1e-6):
    return np.stack([(fun(x + e) - fun(x - e)) / (2 * h) for e in np.eye(len(x)) * h], axis=1)


def random_rays(rng, m):
    return np.column_stack([rng.uniform(-0.8, 0.8, size=(m, 2)), np.ones(m)])


@pytest.mark.parametrize("seed", range(3))
def test_sampson_derivatives_match_finite_differences(seed):
    rng = np.random.default_rng(seed)
    a, b = random_rays(rng, 7), random_rays(rng, 7)
    rot, trans = so3.exp(rng.normal(size=3)), rng.normal(size=3)
    r, d_omega, d_trans = sampson(rot, trans, a, b)
    num_omega = central_differences(lambda w: sampson(so3.exp(w) @ rot, trans, a, b)[0], np.zeros(3))
    num_trans = central_differences(lambda t: sampson(rot, t, a, b)[0], trans)
    np.testing.assert_allclose(d_omega, num_omega, atol=1e-7)
    np.testing.assert_allclose(d_trans, num_trans, atol=1e-7)


def test_sampson_is_invariant_to_the_scale_of_e():
    rng = np.random.default_rng(3)
    a, b = random_rays(rng, 5), random_rays(rng, 5)
    rot, trans = so3.exp(rng.normal(size=3)), rng.normal(size=3)
    np.testing.assert_allclose(sampson(rot, trans, a, b)[0], sampson(rot, 7.5 * trans, a, b)[0], rtol=1e-12)


@pytest.mark.parametrize("seed", range(3))
def test_eq14_jacobian_matches_finite_differences(seed):
    rng = np.random.default_rng(seed)
    rays = tuple((random_rays(rng, 6), random_rays(rng, 6)) for _ in range(2))
    rot_init = (so3.exp(rng.normal(size=3)), so3.exp(rng.normal(size=3)))
    x = np.concatenate([0.3 * rng.normal(size=6), [0.2, 0.1, 1.0], [0.3, 0.1, 1.1] + 0.1 * rng.normal(size=3)])
    _, jac = eqs.eq14(x, rays, rot_init, 1.0, 0.05, 0.5)
    num = central_differences(lambda y: eqs.eq14(y, rays, rot_init, 1.0, 0.05, 0.5)[0], x)
    np.testing.assert_allclose(jac, num, atol=1e-7 * max(1.0, np.abs(num).max()))


@pytest.mark.parametrize("seed", range(3))
def test_eq26_jacobian_matches_finite_differences_on_a_branching_tree(seed):
    rng = np.random.default_rng(seed)
    tree = KinematicTree.from_parent_names([("b", None), ("a", "b"), ("c", "a"), ("d", "b")])
    axes = rng.normal(size=(4, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    points = rng.normal(size=(4, 3))
    link = rng.integers(0, 4, size=20)
    ref, cur = random_rays(rng, 20), random_rays(rng, 20)
    moves = tree.moved_by()
    rot = so3.exp(rng.normal(size=3))
    x = 0.4 * rng.normal(size=9)
    _, jac = eqs.eq26(x, tree, axes, points, rot, ref, cur, link, moves)
    num = central_differences(lambda y: eqs.eq26(y, tree, axes, points, rot, ref, cur, link, moves)[0], x)
    np.testing.assert_allclose(jac, num, atol=1e-7 * max(1.0, np.abs(num).max()))


def test_joint_from_two_motions_is_exact_without_noise():
    rng = np.random.default_rng(4)
    n = rng.normal(size=3)
    n /= np.linalg.norm(n)
    q = np.array([0.3, -0.2, 3.0])
    rot_p, t_p = so3.exp(rng.normal(size=3) * 0.2), np.array([0.1, 0.2, -0.1])
    rot_rel = so3.exp(0.6 * n)
    rot_c = rot_p @ rot_rel
    t_c = rot_p @ (q - rot_rel @ q) + t_p  # G_c = G_p exp(xi theta)
    axis, point, a, b = joint_from_two_motions(rot_p, t_p / np.linalg.norm(t_p), rot_c, t_c / np.linalg.norm(t_c))[:4]
    assert abs(abs(axis @ n) - 1) < 1e-12
    scale = np.linalg.norm(t_p) / a
    off_line = np.cross(scale * point - q, n)
    assert np.linalg.norm(off_line) < 1e-9
    assert abs(b * scale - np.linalg.norm(t_c)) < 1e-9


def test_signed_angle_recovers_the_rotation_about_its_axis():
    n = np.array([0.0, 0.6, 0.8])
    for angle in (-2.5, -0.3, 0.0, 1e-7, 1.2, np.pi - 1e-6):
        assert abs(signed_angle(so3.exp(angle * n), n) - angle) < 1e-9


def test_joint_scales_make_every_branch_share_one_scale():
    """Eq. 16: s (j2' - R_p j2) = j1' - R_p j1, across a chain and the branches of the base."""
    tree = KinematicTree.from_parent_names([("base", None), ("a", "base"), ("b", "a"), ("c", "base")])
    rng = np.random.default_rng(5)
    translation = rng.normal(size=(4, 3))  # each link's true translation in the structure frame
    true_scale = np.array([1.0, 1.0, 0.3, 4.0])  # each pair solution comes in its own scale
    pairs = {
        i: paper.JointPair(True, np.zeros(3), np.zeros(3), translation[tree.parents[i]] / true_scale[i],
                           translation[i] / true_scale[i], 0.0, 0)
        for i in tree.joints
    }
    np.testing.assert_allclose(paper._joint_scales(tree, pairs)[1:], true_scale[1:], rtol=1e-12)


@pytest.mark.parametrize("seed", range(3))
def test_paper_scenario_without_noise_is_recovered_exactly(seed):
    scene = simulate_paper(seed, structure_noise_px=0.0, motion_noise_px=0.0)
    result = paper.reconstruct_paper(scene.observations, scene.camera, scene.tree)
    assert result.ok, result.message
    ev = evaluate(result, scene.truth)
    assert not ev.missing_frames
    assert np.deg2rad(ev.angle_rmse_deg) < 1e-6
    for joint in ev.joints:
        assert np.deg2rad(joint.axis_error_deg) < 1e-6
        assert joint.line_distance < 1e-6
    assert result.diagnostics["reprojection_rmse_px"] < 1e-4
    assert abs(np.median(result.points[:, 2]) - 1.0) < 1e-12  # the scale gauge


@pytest.mark.parametrize("seed", range(2))
def test_branching_tree_without_noise_is_recovered(seed):
    scene = simulate_scene(SceneConfig(n_links=5, topology="tree", noise_px=0.0, n_frames=8), seed)
    result = paper.reconstruct_paper(scene.observations, scene.camera, scene.tree)
    assert result.ok, result.message
    ev = evaluate(result, scene.truth)
    # LM stops at its relative tolerance (1e-8) on the cost, which leaves ~1e-6 rad here
    assert np.deg2rad(ev.angle_rmse_deg) < 1e-5
    assert max(j.axis_error_deg for j in ev.joints) < 1e-3


def test_paper_scenario_with_little_noise_stays_within_its_band():
    """Errors grow linearly with the noise: about 3 deg RMSE at +-1.5 px (benchmarks/RESULTS.md,
    scenario B), so about 0.3 deg at +-0.15 px; the band allows twice that for the median."""
    rmse = []
    for seed in range(5):
        scene = simulate_paper(seed, structure_noise_px=0.15, motion_noise_px=0.15, motion_points=15)
        result = paper.reconstruct_paper(scene.observations, scene.camera, scene.tree)
        assert result.ok, result.message
        rmse.append(evaluate(result, scene.truth).angle_rmse_deg)
    assert np.median(rmse) < 0.6
    assert max(rmse) < 1.5


def test_a_joint_that_never_turns_fails_with_its_reason():
    scene = simulate_paper(0, structure_noise_px=0.0, motion_noise_px=0.0)
    obs = scene.observations
    frames, uv = obs.dense()
    still = uv.copy()
    still[:, :, :] = uv[0]  # nothing moves at all
    rng = np.random.default_rng(0)
    still += rng.uniform(-0.01, 0.01, size=still.shape)
    from artsfm.observations import Observations

    static = Observations.from_dense(frames, np.where(np.isfinite(uv), still, np.nan), obs.track_ids, obs.track_links)
    result = paper.reconstruct_paper(static, scene.camera, scene.tree)
    assert not result.ok
    assert "structure step" in result.message
    assert len(result.frames) == 0
