"""Initial values for bundle adjustment from the tracks alone, in closed form over all frames.

1. Every link's motion from the reference frame to every frame, alone: from its rigid
   reconstruction over all frames (:mod:`.rigid`: affine factorization, then a rigid bundle
   adjustment; two mirror images, chosen through the joints, and where a cost is given
   searched further by it, :mod:`.basins`), or from two views alone (OpenCV 5-point, polished)
   where that fails and as a further candidate.
2. Each joint's axis: the principal axis of the relative rotations of its two links over the
   frames; its angle in every frame: the rotation about that axis closest to the relative one
   (in a frame where a link's motion is unknown, the nearest frame's).
3. The base rotation of every frame: the chordal mean, over the links, of the base rotation each
   link implies through the joint rotations above it (rotation averaging).
4. With the rotations fixed, the epipolar constraint of every observation is linear in the base
   translation of its frame and in the joint points (a joint point moves with both links it
   joins), so all of them, for all frames at once, are the null vector of one sparse system:
   the global scale is its only freedom.
5. The points, triangulated from the resulting link poses.
6. Links whose own motion is not known (fewer than ``MIN_OWN_TRACKS`` tracks: too few for
   two-view geometry; or below such a link) are initialized through their joint from their
   parent's poses, parents first (:mod:`.sparse_links`); one whose joint the tracks cannot
   determine keeps a NaN axis and the reason, and is held rigid to its parent.

A link's rigid reconstruction alone can be degrees off in every frame (a small link seen in
perspective trades rotation against translation, the bas-relief ambiguity), and steps 2-5 then
start the adjustment in a wrong basin however the mirror images are chosen. The top-down
starts (:meth:`MirrorStarts.top_down_starts`) fit, from each image of the base, every other
link through its joint as in step 6, which takes from a child only its tracks, not its motion.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable

import numpy as np
import scipy.sparse as sp

from ..camera import Camera
from ..geometry import se3, so3
from ..model import KinematicTree, forward_kinematics
from ..observations import Observations
from ..result import SCALE_GAUGE, Result
from .bundle_model import Layout, State, across_basis
from .bundle_solver import Observed, Problem, levenberg_marquardt
from .init import mean_rotation_axis, noise_px, per_link_motions, signed_angle
from .rigid import choose_mirrors, rigid_link_candidates
from .sparse_links import fill_nearest, fit_sparse_link, turn_threshold
from .triangulate import triangulate_tracks


# Each is adjusted in full; with more links more choices are reached, the likely ones first.
MAX_MIRROR_HYPOTHESES = 4
# A link with fewer tracks has no motion of its own (two-view geometry needs 5): it is
# initialized through its joint from its parent (:mod:`.sparse_links`).
MIN_OWN_TRACKS = 5
# The links are fitted again with the noise their rigid fits see where it is above this many
# times the two-view estimate.
NOISE_REFIT_RATIO = 1.25
# The refit's noise is kept only within this factor of the noise it was fitted with.
REFIT_NOISE_LIMIT = 2.0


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


def _known_links(tree, axes) -> np.ndarray:
    """(L,) bool: links whose every joint above them has an axis (their motion follows)."""
    return np.array([bool(np.isfinite(axes[tree.path(i)]).all()) for i in range(len(tree))])


def _rigid_base_translations(rot, solved, ref, rays, base_tracks):
    """Base translations (F, 3) up to one scale when no joint couples the frames, from the
    base's tracks: ``[x]x (R_f X_p + T_f) = 0`` is linear in the translations and the points
    together (the epipolar form, without the points, leaves every frame its own scale)."""
    n_frames = len(rot)
    frames = [f for f in range(n_frames) if solved[f] and f != ref]
    col_frame = np.full(n_frames, -1)
    col_frame[frames] = 3 * np.arange(len(frames))
    tracks = np.nonzero(base_tracks)[0]
    col_point = 3 * len(frames) + 3 * np.arange(len(tracks))
    f, k = np.nonzero(np.isfinite(rays[:, tracks, 0]) & solved[:, None])
    if not frames or len(f) == 0:
        return None
    unit = rays[f, tracks[k]] / np.linalg.norm(rays[f, tracks[k]], axis=1, keepdims=True)
    skew = so3.skew(unit)  # (n, 3, 3)
    n_cols = 3 * len(frames) + 3 * len(tracks)
    row = 3 * np.arange(len(f))[:, None, None] + np.arange(3)[None, :, None]  # (n, 3, 1)
    blocks = [(skew @ rot[f], col_point[k])]
    moving = f != ref
    blocks.append((skew[moving], col_frame[f[moving]]))
    rows, cols, vals = [], [], []
    for k_block, (block, start) in enumerate(blocks):
        r = row if k_block == 0 else row[moving]
        rows.append(np.broadcast_to(r, block.shape).ravel())
        cols.append(np.broadcast_to(start[:, None, None] + np.arange(3)[None, None, :], block.shape).ravel())
        vals.append(block.ravel())
    if 2 * len(f) < n_cols:
        return None
    mat = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                        shape=(3 * len(f), n_cols))
    null = np.linalg.eigh((mat.T @ mat).toarray())[1][:, 0]
    trans = np.zeros((n_frames, 3))
    trans[frames] = null[:3 * len(frames)].reshape(-1, 3)
    return trans


def _translations_and_joint_points(tree, rot, axes, angles, solved, ref, rays, track_link):
    """Base translations (F, 3) and joint points (L, 3) up to one scale, from the linear system
    of the tracks on links whose motion is known (:func:`_known_links`)."""
    import scipy.linalg as sla  # (local: the module's imports are edited elsewhere)

    # inverse iteration's stop: the null vector (unit) changes by less than this in a step; a
    # slower one (a second eigenvalue near the smallest: a start with a frame or joint the tracks
    # barely hold) is left to the eigenvalues of the assembled matrix, as the null vector the
    # iteration would reach differs from theirs by more than rounding there (the other
    # components decay to nothing instead of to rounding noise)
    NULL_ITERATIONS, NULL_TOLERANCE = 30, 1e-14

    from .bundle_solver import frame_grams

    n_frames = len(rot)
    joints = np.array([i for i in tree.joints if np.isfinite(axes[i]).all()], dtype=np.int64)
    if not len(joints):
        trans = _rigid_base_translations(rot, solved, ref, rays, track_link == 0)
        return None if trans is None else (trans, np.zeros((len(tree), 3)))
    basis = across_basis(np.where(np.isfinite(axes), axes, [0.0, 0.0, 1.0]))
    frames = np.nonzero(solved & (np.arange(n_frames) != ref))[0]
    if not len(frames):
        return None
    n_cols = 3 * len(frames) + 2 * len(joints)
    # every frame's link rotations (the translations are the unknowns), all frames at once
    base = se3.make(rot[frames], np.zeros(3))
    g = forward_kinematics(tree, base, np.nan_to_num(axes), np.zeros((len(tree), 3)), np.nan_to_num(angles[frames]))
    known = _known_links(tree, axes)
    seen = np.isfinite(rays[ref, :, 0])[None, :] & np.isfinite(rays[frames, :, 0]) & (track_link >= 0)[None, :]
    seen &= known[np.maximum(track_link, 0)][None, :]
    k, track = np.nonzero(seen)  # by frame, as frame_grams wants
    link = track_link[track]
    # one row per observation: the epipolar constraint of its ray in the reference and in its frame
    a = so3.cross(np.einsum("nij,nj->ni", g[k, link, :3, :3], rays[ref, track]), rays[frames[k], track])
    a /= np.maximum(np.linalg.norm(a, axis=1, keepdims=True), 1e-12)
    if len(a) < n_cols:
        return None
    # joint i moves a point of link l by R_parent(i) (I - R_i) q_i in each frame, q_i = B_i b_i
    parent_rot = g[:, np.array(tree.parents)[joints], :3, :3]  # (F', K, 3, 3)
    rot_joint = so3.exp(axes[joints][None] * angles[frames][:, joints, None])
    m = parent_rot @ (np.eye(3) - rot_joint) @ basis[joints][None]  # (F', K, 3, 2)
    m = np.swapaxes(m, 1, 2).reshape(len(frames), 3, -1)  # (F', 3, 2 K)
    row = np.empty((len(a), 1, 3 + m.shape[2]))  # [a | its joint coefficients]
    row[:, 0, :3] = a
    bounds = np.searchsorted(k, np.arange(len(frames) + 1))
    for f in np.nonzero(bounds[1:] > bounds[:-1])[0]:  # one product per frame
        np.matmul(a[bounds[f]:bounds[f + 1]], m[f], out=row[bounds[f]:bounds[f + 1], 0, 3:])
    row[:, 0, 3:] *= np.repeat(tree.moved_by()[link][:, joints], 2, axis=1)
    # the normal matrix: each frame's 3 columns meet only themselves and the joints'
    grams = frame_grams(k, row, len(frames))  # (F', 3 + 2 K, 3 + 2 K)
    n3 = 3 * len(frames)
    d, e, c = grams[:, :3, :3], grams[:, :3, 3:], grams[:, 3:, 3:].sum(axis=0)
    # Only its null vector is wanted, the eigenvector of the smallest eigenvalue: by inverse
    # iteration, each solve eliminating the frames' 3 x 3 blocks (a 2 K system left); it
    # converges in a few steps where the noise's eigenvalue is well below the next one, else
    # (or where a frame's block is singular) from the eigenvalues of the assembled matrix.
    null = None
    try:
        d_inv = np.linalg.inv(d)
        d_inv_e = d_inv @ e  # (F', 3, 2 K)
        schur = c - np.einsum("fij,fik->jk", e, d_inv_e)
        x, y = np.ones((len(frames), 3)), np.ones(e.shape[2])
        for _ in range(NULL_ITERATIONS):
            y_next = np.linalg.solve(schur, y - np.einsum("fij,fi->j", d_inv_e, x))
            x_next = np.einsum("fij,fj->fi", d_inv, x) - d_inv_e @ y_next
            norm = np.sqrt(np.sum(x_next**2) + np.sum(y_next**2))
            if not 0.0 < norm < np.inf:
                break
            x_next, y_next = x_next / norm, y_next / norm
            change = max(np.abs(x_next - x).max(), np.abs(y_next - y).max())
            x, y = x_next, y_next
            if change < NULL_TOLERANCE:
                null = np.concatenate([x.ravel(), y])
                break
    except np.linalg.LinAlgError:
        pass
    if null is None or not np.isfinite(null).all():
        normal = np.zeros((n_cols, n_cols))
        block = 3 * np.arange(len(frames))[:, None] + np.arange(3)
        normal[block[:, :, None], block[:, None, :]] = d
        normal[:n3, n3:] = e.reshape(n3, -1)
        normal[n3:, :n3] = normal[:n3, n3:].T
        normal[n3:, n3:] = c
        null = sla.eigh(normal, subset_by_index=[0, 0], check_finite=False)[1][:, 0]
    trans = np.zeros((n_frames, 3))
    trans[frames] = null[:n3].reshape(-1, 3)
    points = np.zeros((len(tree), 3))
    points[joints] = np.einsum("kij,kj->ki", basis[joints], null[n3:].reshape(-1, 2))
    return trans, points


def initializations(observations: Observations, camera: Camera, tree: KinematicTree,
                    reference_frame: int | None = None, inlier_px: float = 3.0,
                    score: Callable[[list[Result]], list[float]] | None = None,
                    starts: "MirrorStarts | None" = None) -> list[Result]:
    """Candidate initial values in closed form (module docstring), most promising first.

    The links' rotations come from their rigid reconstructions over all frames
    (:mod:`.rigid`), once for each mirror image of the base (the other links' images follow
    from the joints), then from the two-view motions alone. Each Result has status "failed"
    with the reason where the tracks do not determine it.

    score: where given, the costs of a batch of starts after a short adjustment (lower is
    better; inf where unusable): the mirror images are then searched further by it
    (:func:`.basins.search_mirrors`) and the starts it finds come first. starts: the
    :class:`MirrorStarts` of these observations where already built (the top-down starts,
    :meth:`MirrorStarts.top_down_starts`, are not among these: they cost more, and the
    bundle adjustment asks for them where its fit fails :mod:`.model_check`).
    """
    starts = MirrorStarts(observations, camera, tree, reference_frame, inlier_px) if starts is None else starts
    choices = _mirror_choices(tree, starts.candidates)
    seeded = [(choice, starts.start(choice, f"mirror images {k + 1} of {len(choices)}"))
              for k, choice in enumerate(choices)]
    found = []
    if score is not None and choices:
        from .basins import search_mirrors  # it builds its starts here

        found = search_mirrors(starts, seeded, score)
    return found + [result for _, results in seeded for result in results] + starts.two_view_starts()


@dataclass(frozen=True)
class SequenceRays:
    """What fitting links through their joints takes of a sequence (:func:`.basins.joint_refit_starts`;
    :class:`MirrorStarts` has the same, there with the links' outliers left out of ``fit_rays``).

    frames: (F,); ref: row of the reference frame; fit_rays: (F, P, 3) NaN where not observed;
    track_link: (P,) link of each track (-1: none); noise: px
    """

    tree: KinematicTree
    frames: np.ndarray
    ref: int
    track_ids: tuple
    track_link: np.ndarray
    fit_rays: np.ndarray
    pixel_scale: float
    noise: float

    @classmethod
    def of(cls, observations: Observations, camera: Camera, tree: KinematicTree, reference_frame: int,
           noise: float) -> "SequenceRays":
        frames, uv = observations.dense()
        return cls(tree, frames, int(np.searchsorted(frames, reference_frame)), observations.track_ids,
                   tree.link_indices(observations.track_links), camera.rays_from_pixels(uv), camera.pixel_scale,
                   float(noise))


class MirrorStarts:
    """The links' rigid reconstructions of one sequence, and closed-form starts (steps 2-6 of
    the module docstring) from any choice of their mirror images.

    candidates: :class:`.rigid.RigidCandidates`; two_view: the two-view motions
    (:class:`.init.LinkMotions`) used where a link has no rigid reconstruction
    """

    def __init__(self, observations: Observations, camera: Camera, tree: KinematicTree,
                 reference_frame: int | None = None, inlier_px: float = 3.0):
        frames, uv = observations.dense()
        ref_frame = int(frames[0] if reference_frame is None else reference_frame)
        self.ref = int(np.searchsorted(frames, ref_frame))
        rays = camera.rays_from_pixels(uv)
        self.track_link = tree.link_indices(observations.track_links)
        self.two_view = per_link_motions(rays, self.track_link, len(tree), self.ref, inlier_px / camera.pixel_scale)
        self.noise = noise_px(self.two_view, camera)
        self.candidates = rigid_link_candidates(rays, self.track_link, len(tree), self.ref, camera.pixel_scale,
                                                self.noise, max(inlier_px, 4.0 * self.noise))
        # the rigid fits over all frames see the noise better than the two-view fits; where they
        # see clearly more, the inlier tests were too tight for it: the links are fitted again
        if _rigid_noise(self.candidates) > NOISE_REFIT_RATIO * self.noise:
            self.noise = _rigid_noise(self.candidates)
            self.candidates = rigid_link_candidates(rays, self.track_link, len(tree), self.ref, camera.pixel_scale,
                                                    self.noise, max(inlier_px, 4.0 * self.noise))
            # a refit that broke a link can see any noise (seen: 6298 px): its estimate is taken
            # only where it is not far above the one it was fitted with (its wider inlier tests
            # do see more: 3.1 -> 4.0 px at 4 px)
            refit_noise = _rigid_noise(self.candidates)
            if np.isfinite(refit_noise) and refit_noise <= REFIT_NOISE_LIMIT * self.noise:
                self.noise = refit_noise
        # The linear steps are least squares: they get only what the links' rigid fits hold (gross
        # outliers and wrongly labelled tracks would put every start far from the basin).
        self.fit_rays = rays if self.candidates.inlier is None else np.where(self.candidates.inlier[..., None],
                                                                             rays, np.nan)
        self.tree, self.frames, self.track_ids, self.pixel_scale = tree, frames, observations.track_ids, camera.pixel_scale

    def start(self, choice: np.ndarray, label: str, top_down: bool = False) -> list[Result]:
        """The closed-form starts from the mirror images ``choice`` (L,) (-1: the two-view
        motion); top_down: every link but the base fitted through its joint (module docstring)."""
        rotation = self.two_view.rotation.copy()
        ok = self.two_view.ok.copy()
        for link in np.nonzero(choice >= 0)[0]:
            rigid = self.candidates.rotation[choice[link], :, link]
            rotation[:, link] = rigid
            ok[:, link] = np.isfinite(rigid).all(axis=(1, 2))
        results = self._closed_form(f"closed-form, rigid links ({label})", replace(self.two_view, rotation=rotation, ok=ok),
                                    top_down)
        for result in results:
            result.diagnostics["mirror_images"] = [int(c) for c in choice]
        return results

    def from_rotations(self, rotation: np.ndarray, label: str) -> list[Result]:
        """The closed-form starts from given rotations (F, L, 3, 3) of every link from the
        reference frame (NaN where unknown) in place of the links' own motions."""
        ok = np.isfinite(rotation).all(axis=(2, 3))
        return self._closed_form(f"closed-form, {label}", replace(self.two_view, rotation=rotation, ok=ok))

    def two_view_starts(self) -> list[Result]:
        return self._closed_form("closed-form, two-view motions", self.two_view)

    def top_down_starts(self) -> list[Result]:
        """The top-down starts from each mirror image of the base that has rotations (its rigid
        adjustment may have failed: the factorization's image can still be the right one)."""
        solved = np.isfinite(self.candidates.rotation[:, :, 0]).all(axis=(2, 3))  # (2, F)
        base_images = np.nonzero(solved.sum(axis=1) > 1)[0]
        return [result for image in base_images
                for result in self.start(np.where(np.arange(len(self.tree)) == 0, image, -1),
                                         f"base image {image + 1}, top-down", top_down=True)]

    def _closed_form(self, name, motions, top_down: bool = False):
        """The closed-form starts with the angles unknown in some frames filled in, and where
        there were any, also those without the frames (either way of starting them can land in
        the wrong basin: chain8 seed 13 only with the frames, seed 14 only without; the
        short adjustment that ranks the starts decides)."""
        args = (motions, self.tree, self.frames, self.ref, self.fit_rays, self.track_link, self.track_ids,
                self.noise, self.pixel_scale)
        results = _closed_form(name, *args, top_down=top_down)
        if any(r.ok and r.diagnostics.get("guessed_angles") for r in results):
            results += _closed_form(name + ", frames with an unknown angle left out", *args, fill_angles=False,
                                    top_down=top_down)
        return results


def _rigid_noise(candidates) -> float:
    """Median over the links of the noise their rigid fits see, px (NaN where none has one)."""
    noise = candidates.noise_px
    return float(np.median(noise[np.isfinite(noise)])) if np.isfinite(noise).any() else np.nan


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


def _closed_form(name, motions, tree, frames, ref, rays, track_link, track_ids, noise, pixel_scale,
                 fill_angles: bool = True, top_down: bool = False) -> list[Result]:
    """Steps 2-6 of the module docstring from the links' motions: one Result, or with links
    fitted through their joints (top_down: all but the base) the few best of step 6 (lowest
    cost first)."""
    ref_frame = int(frames[ref])
    n_links = len(tree)
    axes, angles = _joint_rotations(tree, motions)
    reasons = [None if i == 0 or np.isfinite(axes[i]).all() else "the joint does not turn in any frame"
               for i in range(n_links)]
    counts = np.bincount(track_link[track_link >= 0], minlength=n_links)
    for i in tree.joints:
        if counts[i] < MIN_OWN_TRACKS or top_down:  # its own motion is no better than a guess
            axes[i], angles[:, i], reasons[i] = np.nan, np.nan, None
    known = _known_links(tree, axes)
    for i in tree.joints:
        if not known[i]:
            reasons[i] = None  # decided by its joint fit below
    rot = _base_rotations(tree, motions, axes, angles)
    rot[ref] = np.eye(3)
    angles[ref] = 0.0
    determined = [i for i in tree.joints if np.isfinite(axes[i]).all()]
    # A link out of view (or left unsolved by its rigid fit) in a frame leaves its joint's angle
    # unknown there. With fill_angles the frame is solved all the same from the other links,
    # with that angle from the nearest frame, and the guessed links' observations in those
    # frames left out of the linear steps (which take the angles as exact); without, the frame
    # is left out, and the adjustment starts it from the nearest solved frame's base pose too.
    guessed_angle = np.zeros_like(angles, dtype=bool)
    if fill_angles:
        for i in determined:
            guessed_angle[:, i] = ~np.isfinite(angles[:, i])
            angles[:, i] = fill_nearest(angles[:, i])
        guessed_angle[ref] = False
        guessed = guessed_angle.astype(int) @ tree.moved_by().T.astype(int) > 0  # (F, L): a link's pose
        rays = np.where(guessed[:, np.maximum(track_link, 0), None] & (track_link >= 0)[None, :, None], np.nan, rays)
    solved = np.isfinite(rot).all(axis=(1, 2)) & np.isfinite(angles[:, determined]).all(axis=1)
    solved[ref] = True
    linear = _translations_and_joint_points(tree, rot, axes, angles, solved, ref, rays, track_link)
    if linear is None:
        return [Result.failure(tree, ref_frame, "too few frames with every link's motion to solve for the translations")]
    trans, points = linear

    def link_poses():
        out = np.full((len(frames), n_links, 4, 4), np.nan)
        fk_axes = np.where(np.isfinite(axes), axes, [0.0, 0.0, 1.0])
        fk_points = np.where(np.isfinite(points), points, 0.0)
        out[solved] = forward_kinematics(tree, se3.make(rot[solved], trans[solved]), fk_axes, fk_points,
                                         np.nan_to_num(angles[solved]))
        return out

    def triangulated(poses, links):
        xyz, _ = triangulate_tracks(rays, np.where(links[np.maximum(track_link, 0)], track_link, -1), poses)
        return xyz, np.isfinite(xyz).all(axis=1)

    poses = link_poses()
    xyz, ok = triangulated(poses, known)
    if not ok.any():
        return [Result.failure(tree, ref_frame, "no track could be triangulated")]
    if np.median(xyz[ok, 2]) < 0:  # the null vector's sign is arbitrary
        trans, points = -trans, -points
        poses = link_poses()
        xyz, ok = triangulated(poses, known)
    depth = np.median(xyz[ok, 2]) if ok.any() else 0.0
    with np.errstate(over="ignore", divide="ignore"):
        scale = 1.0 / depth
    # a median depth of the order of the smallest float has no finite inverse (seen once, in
    # a tracks-mid trial with an experimental patch: an overflow, then not-a-number poses)
    if not (depth > 0 and np.isfinite(scale)):
        return [Result.failure(tree, ref_frame, "the linear translations put the points at or behind the camera")]
    trans, points = trans * scale, points * scale
    poses = link_poses()
    # links without a motion of their own, parents first, through their joints
    xyz, ok = triangulated(poses, known)
    outcomes = [(rot, trans, angles, axes, points, xyz, ok, reasons, "")]
    if not known.all():
        fits = {}  # the modes share the fits from identical parent poses
        outcomes = [outcome for adjust in JOINT_FIT_MODES
                    for outcome in fit_through_joints(tree, known, reasons, rot, trans, angles, axes, points, xyz,
                                                       solved, ref, rays, track_link, pixel_scale, noise, adjust, fits)]
    diagnostics = {"per_link_noise_px": noise, "guessed_angles": int(guessed_angle.sum()),
                   "joint_fits": [tree.names[i] for i in tree.joints if not known[i]],
                   "failed_frames": [{"frame": int(frames[f]), "reason": "a link's motion is not known"}
                                     for f in np.nonzero(~solved)[0]]}
    return [fitted_start(tree, ref_frame, frames, solved, track_ids, track_link, *outcome[:-1],
                         dict(diagnostics, method=name + outcome[-1])) for outcome in outcomes]


def fitted_start(tree, ref_frame: int, frames, solved, track_ids, track_link, rot, trans, angles, axes, points, xyz,
                 ok, reasons, diagnostics: dict) -> Result:
    """A start (Result) from the closed form's or a joint fit's values over all frames (F,)
    ``frames``: rot (F, 3, 3), trans (F, 3), angles (F, L) of the ``solved`` frames, joint
    lines axes, points (L, 3) (NaN axis: undetermined, with ``reasons``), the points xyz (P, 3)
    of the tracks ``ok`` (P,), all rescaled to median point depth 1; a failure where no point
    is triangulated or their median depth is not in front of the camera (a joint fit that put
    a child's points at the camera)."""
    if not ok.any():
        return Result.failure(tree, ref_frame, "no track could be triangulated")
    depth = np.median(xyz[ok, 2])
    if not depth > 0:
        return Result.failure(tree, ref_frame, "the fits put the points at or behind the camera")
    rescale = 1.0 / depth
    determined = np.isfinite(axes).all(axis=1)
    return Result(
        tree=tree, reference_frame=ref_frame, scale_gauge=SCALE_GAUGE,
        joint_axis=axes, joint_point=np.where(determined[:, None], points * rescale, np.nan),
        joint_reason=tuple(reasons), frames=frames[solved], base_rotation=rot[solved],
        base_translation=trans[solved] * rescale, angles=np.nan_to_num(angles)[solved],
        point_tracks=tuple(t for t, k in zip(track_ids, ok) if k), point_links=track_link[ok],
        points=xyz[ok] * rescale, diagnostics=diagnostics)


def fit_through_joints(tree, known, reasons, rot, trans, angles, axes, points, xyz, solved, ref, rays, track_link,
                        pixel_scale, noise, adjust: bool, fits: dict, always_turn: bool = False) -> list[tuple]:
    """Step 6: every link not ``known`` from its parent's poses, parents first.

    The joint fits of :func:`.sparse_links.fit_sparse_link` hold the parent's poses fixed,
    and those carry the errors of a reconstruction of the parent alone (degrees, on a small
    base), which can favour a wrong axis. So each of the fit's best few candidates is adjusted
    with everything fitted so far (a short robust articulated adjustment, the parent's poses
    free), and the ``JOINT_BEAM`` partial solutions of lowest cost are carried on to the next
    link (a beam search): the tracks of the links below, and in the end the full adjustment's
    ranking of its starts, decide among them. always_turn: every joint fitted turning, its turn
    not tested (:func:`.sparse_links.fit_sparse_link`; for a caller that tests it over more frames).
    returns: the outcomes, lowest cost first, each (rot, trans, angles, axes, points, xyz, ok,
    reasons, label)
    """
    n_frames, n_links = len(rot), len(tree)
    noise = float(noise) if np.isfinite(noise) and noise > 0 else 1.0
    state = State(np.where(solved[:, None, None], rot, np.eye(3)), np.where(solved[:, None], trans, 0.0),
                  np.nan_to_num(angles), np.where(np.isfinite(axes), axes, [0.0, 0.0, 1.0]),
                  np.where(np.isfinite(points), points, 0.0), np.where(np.isfinite(xyz), xyz, 0.0))
    f_obs, t_obs = np.nonzero(np.isfinite(rays[..., 0]) & solved[:, None] & (track_link >= 0)[None])
    observed_all = Observed(f_obs, t_obs, track_link[t_obs], rays[f_obs, t_obs, :2],
                            np.broadcast_to(pixel_scale * np.eye(2), (len(f_obs), 2, 2)))
    free_joints = np.isfinite(axes).all(axis=1)
    free_joints[0] = False
    # a partial solution: state, has_point, free_joints, reasons, cost, label
    beam = [(state, np.isfinite(xyz).all(axis=1), free_joints, list(reasons), 0.0, "" if adjust else ", parents fixed")]
    fitted = known.copy()
    for i in tree.joints:
        if known[i]:
            continue
        p = tree.parents[i]
        if not fitted[p]:
            beam = [(st, hp, fj, rs[:i] + [f"its parent '{tree.names[p]}' could not be initialized"] + rs[i + 1:], c, lb)
                    for st, hp, fj, rs, c, lb in beam]
            continue
        fitted[i] = True
        on_link = np.nonzero(track_link == i)[0]
        grown = []
        for st, hp, fj, rs, base_cost, label in beam:
            parent_poses = st.cam_from_ref_link(tree)[:, p]
            parent_poses[~solved] = np.nan
            key = (i, parent_poses.tobytes(), always_turn)
            if key not in fits:
                fits[key] = fit_sparse_link(parent_poses, rays[:, on_link], ref, pixel_scale, noise,
                                            always_turn=always_turn)
            fit = fits[key]
            rs = rs[:i] + [fit.reason] + rs[i + 1:]
            if fit.reason is not None:  # held rigid to its parent: angle 0, axis NaN
                got = np.isfinite(fit.xyz).all(axis=1)
                hp = hp.copy()
                hp[on_link[got]] = True
                st = replace(st, xyz=_with_rows(st.xyz, on_link[got], fit.xyz[got]),
                             angles=_with_column(st.angles, i, np.zeros(n_frames)))
                if adjust:
                    adjusted, cost = _adjust_fitted(tree, st, fitted, fj, hp, solved, ref, observed_all, noise)
                else:
                    adjusted, cost = st, base_cost + fit.cost
                grown.append((adjusted, hp, fj, rs, cost, label))
                continue
            fj = fj.copy()
            fj[i] = True
            if adjust:
                # the parent's poses were fixed in the fit's test of the turn: the link held
                # rigid is adjusted as well, and the turn must beat it with the parent free
                got = np.isfinite(fit.rigid_xyz).all(axis=1)
                rigid_points = hp.copy()
                rigid_points[on_link[got]] = True
                rigid_joints = fj.copy()
                rigid_joints[i] = False
                rigid = replace(st, xyz=_with_rows(st.xyz, on_link[got], fit.rigid_xyz[got]),
                                angles=_with_column(st.angles, i, np.zeros(n_frames)))
                rigid_state, rigid_cost = _adjust_fitted(tree, rigid, fitted, rigid_joints, rigid_points, solved, ref,
                                                         observed_all, noise)
                n_angles = int(np.sum(np.isfinite(fit.angles))) - 1
                threshold = turn_threshold(n_angles, noise)
            for k, candidate in enumerate(_distinct((fit,) + fit.alternatives)[:MAX_JOINT_CANDIDATES]):
                got = np.isfinite(candidate.xyz).all(axis=1)
                with_points = hp.copy()
                with_points[on_link[got]] = True
                trial = replace(st, xyz=_with_rows(st.xyz, on_link[got], candidate.xyz[got]),
                                angles=_with_column(st.angles, i, fill_nearest(candidate.angles)),
                                axes=_with_rows(st.axes, i, candidate.axis),
                                points_on_axis=_with_rows(st.points_on_axis, i, candidate.point))
                if adjust:
                    adjusted, cost = _adjust_fitted(tree, trial, fitted, fj, with_points, solved, ref, observed_all, noise)
                else:
                    adjusted, cost = trial, base_cost + candidate.cost
                grown.append((adjusted, with_points, fj, rs, cost, label + (f", {tree.names[i]} joint fit {k + 1}" if k else "")))
            if adjust and not always_turn and 2.0 * (rigid_cost - min(entry[4] for entry in grown[-k - 1:])) < threshold:
                # (Problem.cost is half the sum of the losses)
                del grown[-k - 1:]
                reason = (f"the joint does not turn as far as its tracks can tell: held rigid to its parent the link "
                          f"fits them within the noise (a turn needs to lower the cost by {threshold:.1f} px^2)")
                grown.append((rigid_state, rigid_points, rigid_joints, rs[:i] + [reason] + rs[i + 1:], rigid_cost, label))
        beam = sorted(grown, key=lambda entry: entry[4])[:JOINT_BEAM]
    outcomes = []
    for st, hp, fj, rs, _, label in beam:
        axes_out = np.where(fj[:, None], st.axes, np.nan)
        points_out = np.where(fj[:, None], st.points_on_axis, np.nan)
        angles_out = np.where(fj[None, :] | (np.arange(n_links) == 0)[None, :], st.angles, 0.0)
        ok = hp & fitted[np.maximum(track_link, 0)] & (track_link >= 0)
        outcomes.append((st.rot, st.trans, angles_out, axes_out, points_out, np.where(hp[:, None], st.xyz, np.nan),
                         ok, rs, label))
    return outcomes


def _with_rows(a, rows, values):
    out = a.copy()
    out[rows] = values
    return out


# Candidate joint fits of a link adjusted with the rest (step 6), and the adjustment's length.
MAX_JOINT_CANDIDATES = 3
JOINT_FIT_ITERATIONS = 15
JOINT_BEAM = 3
JOINT_FIT_MODES = (True, False)


def _distinct(fits, min_deg: float = 3.0) -> list:
    """The fits whose axes differ from every earlier one's by more than ``min_deg`` (up to sign)."""
    out = []
    for fit in fits:
        if all(abs(fit.axis @ other.axis) < np.cos(np.radians(min_deg)) for other in out):
            out.append(fit)
    return out


def _with_column(a, i, values):
    out = a.copy()
    out[:, i] = values
    return out


def _adjust_fitted(tree, state, fitted, free_joints, has_point, solved, ref, observed_all, noise):
    """Short robust articulated adjustment over the links ``fitted`` so far: the state and its
    robust cost (the observations of the other links left out)."""
    on = fitted[observed_all.link] & has_point[observed_all.track]
    if not on.any():  # nothing of the fitted links is observed: no fit, not a crash
        return state, np.inf
    observed = observed_all.subset(on)
    points = has_point.copy()
    free_frames = solved.copy()
    free_frames[ref] = False
    layout = Layout(tree, free_frames, free_joints & fitted, points & np.isin(np.arange(len(points)), observed.track))
    z = state.xyz[layout.free_points, 2]
    depth = float(np.exp(np.mean(np.log(z[z > 0])))) if np.any(z > 0) else 1.0
    problem = Problem(layout, observed, noise, depth)
    sol = levenberg_marquardt(problem, state, JOINT_FIT_ITERATIONS)
    return sol.state, sol.cost

