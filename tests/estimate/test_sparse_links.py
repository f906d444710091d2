"""Links with fewer than 5 tracks, initialized through their joint from the parent
(estimate/sparse_links.py, step 6 of estimate/initialize.py) and adjusted by the bundle adjustment."""

from __future__ import annotations

import warnings
from dataclasses import replace

import numpy as np
import pytest

from artsfm.estimate.bundle import reconstruct_ba
from artsfm.estimate.crb import cramer_rao
from artsfm.estimate.bundle_model import across_basis
from artsfm.estimate.sparse_links import (GRID_TRACKS, _damped_step, _grid_tracks, _jacobian_blocks, _lifted_circles,
                                          _cost, _normal_blocks, _refine, _residuals, fill_nearest, fit_sparse_link, half_sphere)
from artsfm.geometry import se3, so3
from artsfm.observations import Observations
from artsfm.simulate import SceneConfig, simulate_scene

SPARSE3 = SceneConfig(n_links=3, noise_px=1.0, points_per_link=(12, 3, 3))


def rays_and_links(scene):
    frames, uv = scene.observations.dense()
    return scene.camera.rays_from_pixels(uv), scene.tree.link_indices(scene.observations.track_links)


def axis_error_deg(a, b) -> float:
    return float(np.degrees(np.arccos(min(1.0, abs(float(a @ b))))))


def aligned_angles(axis, angles, true_axis):
    """The angles in the sign of the true axis ((n, theta) and (-n, -theta) are one motion)."""
    return angles * np.sign(axis @ true_axis)


def reprojected(scene, truth, rng, noise_px):
    """Observations of ``truth`` at the rows of the scene's observations, with Gaussian noise."""
    obs = scene.observations
    poses = truth.link_poses()[obs.frame, truth.point_links[obs.track]]
    uv = scene.camera.project(se3.apply(poses, truth.points[obs.track]))
    uv = uv + rng.normal(scale=noise_px, size=uv.shape)
    return Observations(frame=obs.frame, track=obs.track, uv=uv, track_ids=obs.track_ids, track_links=obs.track_links)


def test_half_sphere_is_unit_and_upper():
    axes = half_sphere(200)
    assert np.allclose(np.linalg.norm(axes, axis=1), 1.0) and np.all(axes[:, 2] >= 0.0)
    # every direction of the sphere is within 12 degrees of a sample, up to sign
    probe = np.random.default_rng(0).normal(size=(500, 3))
    probe /= np.linalg.norm(probe, axis=1, keepdims=True)
    assert np.degrees(np.arccos(np.max(np.abs(probe @ axes.T), axis=1))).max() < 12.0


@pytest.mark.parametrize("tracks", [3, 1])
def test_noise_free_fit_from_the_true_parent_is_exact(tracks):
    scene = simulate_scene(replace(SPARSE3, noise_px=0.0, points_per_link=(12, tracks, tracks)), seed=1)
    rays, link = rays_and_links(scene)
    truth = scene.truth
    poses = truth.link_poses()
    for child in (1, 2):
        fit = fit_sparse_link(poses[:, scene.tree.parents[child]], rays[:, link == child], 0,
                              scene.camera.pixel_scale, 1.0)
        assert fit.reason is None
        assert axis_error_deg(fit.axis, truth.joint_axis[child]) < 1e-4
        angles = aligned_angles(fit.axis, fit.angles, truth.joint_axis[child])
        assert np.max(np.abs(angles - truth.angles[:, child])) < 1e-6
        assert np.allclose(fit.xyz, truth.points[truth.point_links == child], atol=1e-6)


def test_noisy_fit_from_the_true_parent_is_close():
    scene = simulate_scene(SPARSE3, seed=0)
    rays, link = rays_and_links(scene)
    poses = scene.truth.link_poses()
    for child in (1, 2):
        fit = fit_sparse_link(poses[:, scene.tree.parents[child]], rays[:, link == child], 0,
                              scene.camera.pixel_scale, 1.0)
        assert fit.reason is None
        assert axis_error_deg(fit.axis, scene.truth.joint_axis[child]) < 8.0
        angles = aligned_angles(fit.axis, fit.angles, scene.truth.joint_axis[child])
        assert np.degrees(np.sqrt(np.mean((angles - scene.truth.angles[:, child]) ** 2))) < 4.0


def test_joint_that_never_turns_is_undetermined_with_its_reason():
    rng = np.random.default_rng(7)
    scene = simulate_scene(SPARSE3, seed=2)
    angles = scene.truth.angles.copy()
    angles[:, 2] = 0.0
    still = replace(scene.truth, angles=angles)
    obs = reprojected(scene, still, rng, 1.0)
    rays = scene.camera.rays_from_pixels(obs.dense()[1])
    link = scene.tree.link_indices(obs.track_links)
    fit = fit_sparse_link(still.link_poses()[:, 1], rays[:, link == 2], 0, scene.camera.pixel_scale, 1.0)
    assert fit.reason is not None and "does not turn" in fit.reason
    assert np.isnan(fit.axis).all() and np.isnan(fit.point).all()
    assert np.allclose(fit.angles, 0.0)
    # held rigid to its parent, the points are still reconstructed
    assert np.isfinite(fit.xyz).all()
    assert np.linalg.norm(fit.xyz - still.points[still.point_links == 2], axis=1).max() < 0.05 * still.points[:, 2].mean()
    # asked to turn anyway (the caller tests the turn over more frames): an axis, angles near 0
    turning = fit_sparse_link(still.link_poses()[:, 1], rays[:, link == 2], 0, scene.camera.pixel_scale, 1.0,
                              always_turn=True)
    assert turning.reason is None and np.isclose(np.linalg.norm(turning.axis), 1.0)
    assert np.nanmax(np.abs(turning.angles)) < np.radians(10.0)

    # through the bundle adjustment, with a well-tracked parent (link1 has its own motion):
    # here the start's joint fit keeps a small turn, which the adjustment's test of the angles
    # (bundle_fit._still_joints) finds within the noise, or the search's fit turns it 15 deg
    # and more about an axis its 3 tracks hardly see, and that fit held rigid costs less
    # (bundle_search._run_holds: this draw, before it, got a made-up axis). 10 frames: over 20
    # the search, which cannot test a link of 3 tracks against free links, takes 56 s.
    scene = simulate_scene(replace(SPARSE3, points_per_link=(12, 12, 3), n_frames=10), seed=2)
    angles = scene.truth.angles.copy()
    angles[:, 2] = 0.0
    obs = reprojected(scene, replace(scene.truth, angles=angles), rng, 1.0)
    result = reconstruct_ba(obs, scene.camera, scene.tree)
    assert result.ok, result.message
    assert np.isnan(result.joint_axis[2]).all() and "does not turn" in result.joint_reason[2]
    assert np.isfinite(result.joint_axis[1]).all() and result.joint_reason[1] is None


def test_too_few_observations_is_a_reason_not_an_axis():
    scene = simulate_scene(replace(SPARSE3, n_frames=4, points_per_link=(12, 1, 1)), seed=0)
    rays, link = rays_and_links(scene)
    fit = fit_sparse_link(scene.truth.link_poses()[:, 0], rays[:, link == 1], 0, scene.camera.pixel_scale, 1.0)
    # 4 frames of 1 track: 8 coordinates for 4 + 3 + 3 unknowns
    assert fit.reason == "its tracks give 8 coordinates for 10 unknowns of its joint, angles and points"
    assert np.isnan(fit.axis).all()


def test_noise_free_sparse_scene_by_bundle_adjustment():
    scene = simulate_scene(replace(SPARSE3, noise_px=0.0, n_frames=12, points_per_link=(12, 2, 1)), seed=0)
    result = reconstruct_ba(scene.observations, scene.camera, scene.tree)
    assert result.ok, result.message
    for child in (1, 2):
        assert axis_error_deg(result.joint_axis[child], scene.truth.joint_axis[child]) < 1e-5
        angles = aligned_angles(result.joint_axis[child], result.angles[:, child], scene.truth.joint_axis[child])
        assert np.max(np.abs(angles - scene.truth.angles[:, child])) < 1e-6


def test_sparse3_by_bundle_adjustment_is_near_the_bound():
    scene = simulate_scene(SPARSE3, seed=0)
    result = reconstruct_ba(scene.observations, scene.camera, scene.tree)
    assert result.ok, result.message
    assert result.diagnostics["converged"]
    bound = cramer_rao(scene.truth, scene.observations, scene.camera, scene.tree, 1.0)
    errors = [aligned_angles(result.joint_axis[i], result.angles[1:, i], scene.truth.joint_axis[i])
              - scene.truth.angles[1:, i] for i in (1, 2)]
    rmse = np.degrees(np.sqrt(np.mean(np.concatenate(errors) ** 2)))
    assert rmse < 1.5 * bound.angle_rmse_deg  # 0.84 x the bound on this seed


def test_grid_tracks_cover_every_frame_with_the_longest_tracks():
    rng = np.random.default_rng(3)
    seen = rng.random((12, 20)) < 0.5
    seen[:, 4] = True  # seen in every frame
    seen[11, :] = False
    seen[11, 17] = True  # the only track of the last frame
    usable = np.ones(20, bool)
    usable[9] = False
    taken = _grid_tracks(seen, usable, 6)
    assert taken.sum() == 6 and not taken[9]
    assert taken[4] and taken[17]
    assert np.array_equal(seen[:, taken].any(axis=1), seen[:, usable].any(axis=1))
    # with fewer usable tracks than the grid takes, all of them
    assert np.array_equal(_grid_tracks(seen, usable & (np.arange(20) < 5), 6), usable & (np.arange(20) < 5))


def test_fill_nearest():
    assert np.allclose(fill_nearest(np.array([np.nan, 1.0, np.nan, np.nan, 4.0, np.nan])), [1, 1, 1, 4, 4, 4])
    assert np.allclose(fill_nearest(np.full(3, np.nan)), 0.0)


def test_link_with_many_tracks_is_fitted_on_a_grid_of_them_and_refined_on_all():
    # 15 tracks, 40% of the observations missing: the axis search takes GRID_TRACKS of them
    scene = simulate_scene(SceneConfig(n_links=3, noise_px=1.0, missing_fraction=0.4), seed=13)
    rays, link = rays_and_links(scene)
    poses = scene.truth.link_poses()
    bound = cramer_rao(scene.truth, scene.observations, scene.camera, scene.tree, 1.0)
    for child in (1, 2):
        on_link = link == child
        assert on_link.sum() > GRID_TRACKS
        fit = fit_sparse_link(poses[:, scene.tree.parents[child]], rays[:, on_link], 0, scene.camera.pixel_scale, 1.0)
        assert fit.reason is None
        # the parent's poses are exact here, so the fit is at least as good as the bound of the
        # whole problem; 3 sigma of it
        assert axis_error_deg(fit.axis, scene.truth.joint_axis[child]) < 3.0 * bound.axis_error_deg[child]
        seen_ref = np.isfinite(rays[0, on_link, 0])
        assert np.isfinite(fit.xyz[seen_ref]).all()
        err = np.linalg.norm(fit.xyz[seen_ref] - scene.truth.points[scene.truth.point_links == child][seen_ref], axis=1)
        assert np.median(err) < 0.01 * scene.truth.points[:, 2].mean()


def test_tracks_not_seen_in_the_reference_frame_are_left_out_of_the_fit():
    # 5 tracks, 2 of them not seen in the reference frame: the fit is the 3 others' alone
    scene = simulate_scene(replace(SPARSE3, points_per_link=(12, 5, 5)), seed=6)
    rays, link = rays_and_links(scene)
    child = rays[:, link == 1].copy()
    child[0, :2] = np.nan
    poses = scene.truth.link_poses()[:, 0]
    fit = fit_sparse_link(poses, child, 0, scene.camera.pixel_scale, 1.0)
    alone = fit_sparse_link(poses, child[:, 2:], 0, scene.camera.pixel_scale, 1.0)
    assert fit.reason is None
    assert np.isnan(fit.xyz[:2]).all() and np.allclose(fit.xyz[2:], alone.xyz)
    assert np.allclose(fit.axis, alone.axis) and np.allclose(fit.angles, alone.angles)
    assert axis_error_deg(fit.axis, scene.truth.joint_axis[1]) < 10.0  # 4.5 deg from 3 tracks


def random_child(rng, n_frames=5, n_tracks=4):
    """A child link's model and the rays of its points from random parent poses (some unseen)."""
    parent_rot = so3.exp(rng.normal(scale=0.2, size=(n_frames, 3)))
    parent_trans = np.array([0.0, 0.0, 5.0]) + rng.normal(scale=0.3, size=(n_frames, 3))
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    point, angles, xyz = rng.normal(size=3), rng.normal(scale=0.5, size=n_frames), rng.normal(size=(n_tracks, 3))
    seen = rng.random((n_frames, n_tracks)) < 0.8
    rays = np.concatenate([rng.normal(scale=0.1, size=(n_frames, n_tracks, 2)), np.ones((n_frames, n_tracks, 1))], -1)
    return parent_rot, parent_trans, np.where(seen[..., None], rays, np.nan), seen, axis, point, angles, xyz


def test_the_lifted_circles_of_exact_rays_are_the_true_circles():
    """Noise-free rays of points turning about the true axis: its lifted linear system (solved
    with the tracks eliminated one by one) gives the axis' point, every track's height along
    the axis and its radius; another axis does not."""
    rng = np.random.default_rng(7)
    parent_rot, parent_trans, _, _, axis, point, angles, xyz = random_child(rng, n_frames=8, n_tracks=4)
    turned = (xyz - point)[None] @ np.swapaxes(so3.exp(axis * angles[:, None]), 1, 2) + point  # (F, K, 3)
    centres = -np.einsum("fji,fj->fi", parent_rot, parent_trans)
    rays = turned - centres[:, None]
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    other = np.cross(axis, [0.0, 0.0, 1.0])
    p, heights, radii, basis = _lifted_circles(centres, rays, np.ones((8, 4), bool),
                                               np.stack([axis, other / np.linalg.norm(other)]))
    across = point - axis * (point @ axis)
    off_axis = (xyz - point) - np.outer((xyz - point) @ axis, axis)
    # (to the bias of the small ridge on the normal equations, ~1e-5 here)
    assert np.allclose(basis[0] @ p[0], across, atol=1e-4)
    assert np.allclose(heights[0], xyz @ axis, atol=1e-4)
    assert np.allclose(radii[0], np.linalg.norm(off_axis, axis=1), atol=1e-4)
    assert not np.allclose(heights[1], xyz @ other / np.linalg.norm(other), atol=1e-2)


def dense_jacobian(blocks, free_angles, joint_free=True):
    """(2 F K, n) the Jacobian of :func:`_jacobian_blocks`' blocks, columns [line | free angles | points]."""
    j_line, j_angle, j_point = blocks
    n_frames, n_tracks = j_angle.shape[:2]
    by_angle = np.zeros((n_frames, n_tracks, 2, n_frames))
    by_angle[np.arange(n_frames), :, :, np.arange(n_frames)] = j_angle
    by_point = np.zeros((n_frames, n_tracks, 2, n_tracks, 3))
    by_point[:, np.arange(n_tracks), :, np.arange(n_tracks), :] = np.swapaxes(j_point, 0, 1)
    cols = ([j_line] if joint_free else []) + [by_angle[..., free_angles], by_point.reshape(n_frames, n_tracks, 2, -1)]
    return np.concatenate(cols, axis=-1).reshape(2 * n_frames * n_tracks, -1)


def test_jacobian_blocks_match_central_differences():
    rng = np.random.default_rng(4)
    parent_rot, parent_trans, rays, seen, axis, point, angles, xyz = random_child(rng)
    scale, eps = 800.0, 1e-6
    basis = across_basis(axis[None])[0]
    _, y, rv, rot = _residuals(parent_rot, parent_trans, rays, seen, axis, point, angles, xyz, scale)
    analytic = dense_jacobian(_jacobian_blocks(parent_rot, seen, axis, angles, y, rv, rot, scale, basis),
                              np.ones(len(angles), bool))

    def moved(k, h):
        a, q, an, x = axis, point, angles.copy(), xyz.copy()
        if k < 2:
            a = so3.exp(basis[:, k] * h) @ axis
        elif k < 4:
            q = point + basis[:, k - 2] * h
        elif k < 4 + len(angles):
            an[k - 4] += h
        else:
            x.reshape(-1)[k - 4 - len(angles)] += h
        return _residuals(parent_rot, parent_trans, rays, seen, a, q, an, x, scale)[0].ravel()

    numeric = np.stack([(moved(k, eps) - moved(k, -eps)) / (2 * eps) for k in range(analytic.shape[1])], axis=1)
    assert np.abs(analytic).max() > 10.0
    assert np.allclose(analytic, numeric, rtol=1e-6, atol=1e-4)


@pytest.mark.parametrize("joint_free", [True, False])
def test_damped_step_with_the_points_eliminated_is_the_dense_solve(joint_free):
    rng = np.random.default_rng(5)
    parent_rot, parent_trans, rays, seen, axis, point, angles, xyz = random_child(rng)
    r, y, rv, rot = _residuals(parent_rot, parent_trans, rays, seen, axis, point, angles, xyz, 800.0)
    blocks = _jacobian_blocks(parent_rot, seen, axis, angles, y, rv, rot, 800.0, across_basis(axis[None])[0],
                              joint_free)
    free_angles = seen.any(axis=1) & joint_free
    free_angles[0] = False
    weight = seen * rng.uniform(0.2, 1.0, size=seen.shape)
    jac = dense_jacobian(blocks, free_angles, joint_free)
    wt = np.repeat(weight.ravel(), 2)
    h, g = jac.T @ (jac * wt[:, None]), jac.T @ (wt * r.ravel())
    for damping in (1e-9, 1e-3, 10.0):
        dense = -np.linalg.solve(h + damping * (np.diag(np.diag(h)) + 1e-9 * np.eye(len(h))), g)
        d_u, d_point = _damped_step(*_normal_blocks(*blocks, weight, r, joint_free, free_angles), damping)
        assert np.allclose(np.concatenate([d_u, d_point.ravel()]), dense, rtol=1e-7, atol=1e-10 * np.abs(dense).max())


def test_refinement_moves_a_point_off_the_reference_camera_centre():
    """A start with a point at the reference camera's centre (a circle model through it) has no
    finite residual there: the refinement steps without it (no division by its depth of 0) and
    brings the point back in front of the camera."""
    rng = np.random.default_rng(11)
    parent_rot, parent_trans, _, _, axis, point, angles, xyz = random_child(rng, n_frames=6, n_tracks=3)
    parent_rot[0], parent_trans[0], angles[0] = np.eye(3), 0.0, 0.0  # the reference frame
    xyz = xyz + np.array([0.0, 0.0, 5.0])
    _, y, _, _ = _residuals(parent_rot, parent_trans, np.zeros((6, 3, 3)), np.ones((6, 3), bool), axis, point,
                            angles, xyz, 800.0)
    rays = y / y[..., 2:3]
    seen = np.ones((6, 3), bool)
    start = xyz.copy()
    start[0] = 0.0
    r0, y0, *_ = _residuals(parent_rot, parent_trans, rays, seen, axis, point, angles, start, 800.0)
    assert y0[0, 0, 2] == 0.0 and not np.isfinite(r0[0, 0]).all()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        *_, moved, cost = _refine(parent_rot, parent_trans, rays, seen, 0, axis, point, angles, start, 800.0, 1.0,
                                  joint_free=False)
    assert np.isfinite(moved).all() and moved[0, 2] > 0.0
    assert np.allclose(moved[1:], xyz[1:], atol=1e-6)
    assert cost < _cost(r0, y0, seen, 1.0)
