"""Initial values for bundle adjustment from the tracks alone, in closed form over all frames.

1. Every link's motion from the reference frame to every frame, alone: from its rigid
   reconstruction over all frames (:mod:`.rigid`: affine factorization, then a rigid bundle
   adjustment; two mirror images, chosen through the joints), or from two views alone (OpenCV
   5-point, polished) where that fails and as a further candidate.
2. Each joint's axis: the principal axis of the relative rotations of its two links over the
   frames; its angle in every frame: the rotation about that axis closest to the relative one.
3. The base rotation of every frame: the chordal mean, over the links, of the base rotation each
   link implies through the joint rotations above it (rotation averaging).
4. With the rotations fixed, the epipolar constraint of every observation is linear in the base
   translation of its frame and in the joint points (a joint point moves with both links it
   joins), so all of them, for all frames at once, are the null vector of one sparse system:
   the global scale is its only freedom.
5. The points, triangulated from the resulting link poses.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import scipy.sparse as sp

from ..camera import Camera
from ..geometry import se3, so3
from ..model import KinematicTree, forward_kinematics
from ..observations import Observations
from ..result import SCALE_GAUGE, Result
from .bundle_model import across_basis
from .init import mean_rotation_axis, noise_px, per_link_motions, signed_angle
from .rigid import choose_mirrors, rigid_link_candidates
from .triangulate import triangulate_tracks


# Each is adjusted in full; with more links more choices are reached, the likely ones first.
MAX_MIRROR_HYPOTHESES = 4


def _joint_rotations(tree, motions):
    """Axes (L, 3) (NaN where undetermined) and angles (F, L) (NaN where unknown)."""
    n_frames = motions.ok.shape[0]
    axes = np.full((len(tree), 3), np.nan)
    angles = np.full((n_frames, len(tree)), np.nan)
    angles[:, 0] = 0.0
    for i in tree.joints:
        p = tree.parents[i]
        both = motions.ok[:, p] & motions.ok[:, i]
        relative = np.swapaxes(motions.rotation[both, p], -1, -2) @ motions.rotation[both, i]
        axis = mean_rotation_axis(relative) if both.any() else None
        if axis is not None:
            axes[i] = axis
            angles[both, i] = signed_angle(relative, axis)
    return axes, angles


def _base_rotations(tree, motions, axes, angles):
    """(F, 3, 3) chordal mean of the base rotations implied by every link; NaN where none."""
    n_frames = motions.ok.shape[0]
    total = np.zeros((n_frames, 3, 3))
    for i in range(len(tree)):
        path = tree.path(i)
        usable = motions.ok[:, i] & np.all(np.isfinite(angles[:, path]), axis=1)
        if path and not np.isfinite(axes[path]).all():
            continue
        below = np.tile(np.eye(3), (n_frames, 1, 1))
        for k in path:
            below = below @ so3.exp(axes[k] * np.nan_to_num(angles[:, k])[:, None])
        implied = motions.rotation[:, i] @ np.swapaxes(below, -1, -2)
        weight = np.where(usable, motions.common[:, i], 0.0)
        total += weight[:, None, None] * np.nan_to_num(implied)
    known = np.abs(total).sum(axis=(1, 2)) > 0
    rot = np.full((n_frames, 3, 3), np.nan)
    rot[known] = so3.project_to_rotation(total[known])
    return rot


def _translations_and_joint_points(tree, rot, axes, angles, solved, ref, rays, track_link):
    """Base translations (F, 3) and joint points (L, 3) up to one scale, from the linear system."""
    n_frames = len(rot)
    joints = [i for i in tree.joints if np.isfinite(axes[i]).all()]
    basis = across_basis(np.where(np.isfinite(axes), axes, [0.0, 0.0, 1.0]))
    frames = [f for f in range(n_frames) if solved[f] and f != ref]
    col_frame = {f: 3 * k for k, f in enumerate(frames)}
    col_joint = {i: 3 * len(frames) + 2 * k for k, i in enumerate(joints)}
    n_cols = 3 * len(frames) + 2 * len(joints)
    safe_axes = np.nan_to_num(axes)
    moves = tree.moved_by()
    rows, cols, vals = [], [], []
    n_rows = 0
    for f in frames:
        base = se3.make(rot[f], np.zeros(3))
        g = forward_kinematics(tree, base, safe_axes, np.zeros((len(tree), 3)), np.nan_to_num(angles[f]))
        parent_rot = g[[max(p, 0) for p in tree.parents], :3, :3]  # (L, 3, 3)
        seen = np.isfinite(rays[ref, :, 0]) & np.isfinite(rays[f, :, 0]) & (track_link >= 0)
        link = track_link[seen]
        a = np.cross(np.einsum("nij,nj->ni", g[link, :3, :3], rays[ref, seen]), rays[f, seen])
        a /= np.maximum(np.linalg.norm(a, axis=1, keepdims=True), 1e-12)
        m = len(a)
        idx = n_rows + np.arange(m)
        rows.append(np.repeat(idx, 3))
        cols.append(np.tile(col_frame[f] + np.arange(3), m))
        vals.append(a.ravel())
        for i in joints:
            # joint i moves a point of link l by R_parent(i) (I - R_i) q_i in this frame
            on = moves[link, i]
            if not on.any():
                continue
            rot_i = so3.exp(axes[i] * angles[f, i])
            m_i = parent_rot[i] @ (np.eye(3) - rot_i) @ basis[i]  # (3, 2)
            coef = a[on] @ m_i
            rows.append(np.repeat(idx[on], 2))
            cols.append(np.tile(col_joint[i] + np.arange(2), on.sum()))
            vals.append(coef.ravel())
        n_rows += m
    if not frames or n_rows < n_cols:
        return None
    mat = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n_rows, n_cols))
    normal = (mat.T @ mat).toarray()
    null = np.linalg.eigh(normal)[1][:, 0]
    trans = np.zeros((n_frames, 3))
    for f in frames:
        trans[f] = null[col_frame[f]:col_frame[f] + 3]
    points = np.zeros((len(tree), 3))
    for i in joints:
        points[i] = basis[i] @ null[col_joint[i]:col_joint[i] + 2]
    return trans, points


def initializations(observations: Observations, camera: Camera, tree: KinematicTree,
                    reference_frame: int | None = None, inlier_px: float = 3.0) -> list[Result]:
    """Candidate initial values in closed form (module docstring), most promising first.

    The links' rotations come from their rigid reconstructions over all frames
    (:mod:`.rigid`), once for each mirror image of the base (the other links' images follow
    from the joints), then from the two-view motions alone. Each Result has status "failed"
    with the reason where the tracks do not determine it.
    """
    frames, uv = observations.dense()
    ref_frame = int(frames[0] if reference_frame is None else reference_frame)
    ref = int(np.searchsorted(frames, ref_frame))
    rays = camera.rays_from_pixels(uv)
    track_link = tree.link_indices(observations.track_links)
    two_view = per_link_motions(rays, track_link, len(tree), ref, inlier_px / camera.pixel_scale)
    noise = noise_px(two_view, camera)
    candidates = rigid_link_candidates(rays, track_link, len(tree), ref, camera.pixel_scale, noise,
                                       max(inlier_px, 4.0 * noise))
    hypotheses = []
    choices = _mirror_choices(tree, candidates)
    for k, choice in enumerate(choices):
        rotation = two_view.rotation.copy()
        ok = two_view.ok.copy()
        for link in np.nonzero(choice >= 0)[0]:
            rigid = candidates.rotation[choice[link], :, link]
            rotation[:, link] = rigid
            ok[:, link] = np.isfinite(rigid).all(axis=(1, 2))
        name = f"closed-form, rigid links (mirror images {k + 1} of {len(choices)})"
        hypotheses.append((name, replace(two_view, rotation=rotation, ok=ok)))
    hypotheses.append(("closed-form, two-view motions", two_view))
    return [_closed_form(name, motions, tree, frames, ref, rays, track_link, observations.track_ids, noise)
            for name, motions in hypotheses]


def _mirror_choices(tree, candidates, most: int = MAX_MIRROR_HYPOTHESES) -> list[np.ndarray]:
    """The distinct mirror-image choices (L,) reached from every link as the anchor, those
    reached from most anchors first, then by the links' rigid costs; at most ``most``."""
    found = {}
    for anchor in range(len(tree)):
        for mirror in (0, 1):
            choice = choose_mirrors(tree, candidates, anchor, mirror)
            if (choice >= 0).any():
                count, _ = found.get(tuple(choice), (0, None))
                cost = float(np.sum(candidates.cost[choice[choice >= 0], np.nonzero(choice >= 0)[0]]))
                found[tuple(choice)] = (count + 1, cost)
    ranked = sorted(found.items(), key=lambda item: (-item[1][0], item[1][1]))
    return [np.array(choice) for choice, _ in ranked[:most]]


def initialize(observations: Observations, camera: Camera, tree: KinematicTree,
               reference_frame: int | None = None, inlier_px: float = 3.0) -> Result:
    """The first of :func:`initializations`."""
    return initializations(observations, camera, tree, reference_frame, inlier_px)[0]


def _closed_form(name, motions, tree, frames, ref, rays, track_link, track_ids, noise) -> Result:
    """Steps 2-5 of the module docstring from the links' motions."""
    ref_frame = int(frames[ref])
    axes, angles = _joint_rotations(tree, motions)
    rot = _base_rotations(tree, motions, axes, angles)
    rot[ref] = np.eye(3)
    angles[ref] = 0.0
    solved = np.isfinite(rot).all(axis=(1, 2)) & np.isfinite(angles[:, [i for i in tree.joints if np.isfinite(axes[i]).all()]]).all(axis=1)
    solved[ref] = True
    linear = _translations_and_joint_points(tree, rot, axes, angles, solved, ref, rays, track_link)
    if linear is None:
        return Result.failure(tree, ref_frame, "too few frames with every link's motion to solve for the translations")
    trans, points = linear
    angles = np.nan_to_num(angles)
    axes_fk = np.where(np.isfinite(axes), axes, [0.0, 0.0, 1.0])
    poses = np.full((len(frames), len(tree), 4, 4), np.nan)
    poses[solved] = forward_kinematics(tree, se3.make(rot[solved], trans[solved]), axes_fk, points, angles[solved])
    xyz, _ = triangulate_tracks(rays, track_link, poses)
    ok = np.isfinite(xyz).all(axis=1)
    if not ok.any():
        return Result.failure(tree, ref_frame, "no track could be triangulated")
    if np.median(xyz[ok, 2]) < 0:  # the null vector's sign is arbitrary
        trans, points = -trans, -points
        poses[solved] = forward_kinematics(tree, se3.make(rot[solved], trans[solved]), axes_fk, points, angles[solved])
        xyz, _ = triangulate_tracks(rays, track_link, poses)
        ok = np.isfinite(xyz).all(axis=1)
    scale = 1.0 / np.median(xyz[ok, 2])
    reasons = tuple(None if i == 0 or np.isfinite(axes[i]).all() else "the joint does not turn in any frame"
                    for i in range(len(tree)))
    return Result(
        tree=tree, reference_frame=ref_frame, scale_gauge=SCALE_GAUGE,
        joint_axis=axes, joint_point=np.where(np.isfinite(axes), points * scale, np.nan), joint_reason=reasons,
        frames=frames[solved], base_rotation=rot[solved], base_translation=trans[solved] * scale,
        angles=angles[solved], point_tracks=tuple(t for t, k in zip(track_ids, ok) if k),
        point_links=track_link[ok], points=xyz[ok] * scale,
        diagnostics={"method": name, "per_link_noise_px": noise,
                     "failed_frames": [{"frame": int(frames[f]), "reason": "a link's motion is not known"}
                                       for f in np.nonzero(~solved)[0]]},
    )
