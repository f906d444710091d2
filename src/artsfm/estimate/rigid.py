"""Each link's motion over all frames at once, as a rigid object of its own.

Two-view motions from the reference frame (:func:`.init.per_link_motions`) are each no better
than one essential matrix; on a small link (a narrow field of view) their rotations err by
degrees, and the joint axes and angles computed from them by more. Here every link is
reconstructed as a rigid scene over the whole sequence: affine factorization
(:mod:`.factorization`) gives all its rotations at once in two mirror-image solutions, each is
refined by a rigid bundle adjustment of the link under full perspective, and the joints decide
between the mirror images (:func:`choose_mirrors`): a joint turns its child about one fixed
axis of the parent, which the wrong mirror image of either link breaks.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import se3, so3
from ..model import KinematicTree
from .bundle_model import Layout, State
from .bundle_solver import Observed, Problem, levenberg_marquardt
from .factorization import affine_motions, consensus_inliers
from .init import mean_rotation_axis

MIN_OBSERVATIONS = 12
_ONE_LINK = KinematicTree(("link",), (-1,))


@dataclass(frozen=True)
class RigidCandidates:
    """The two mirror-image rigid reconstructions of every link, refined under perspective.

    rotation: (2, F, L, 3, 3) rotation of each link from the reference frame to each frame
        (NaN where unsolved); cost: (2, L) robust cost of each link's adjustment (inf where
        the link could not be reconstructed)
    """

    rotation: np.ndarray
    cost: np.ndarray


def _adjust_link(poses, xyz, rays, ref, pixel_scale, noise_px):
    """Rigid bundle adjustment of one link: (F, 4, 4) poses (NaN where unsolved) and the robust
    cost, or the poses unchanged and inf where there is too little to adjust."""
    solved = np.isfinite(poses[:, 0, 0])
    has_point = np.isfinite(xyz).all(axis=1) & (np.nan_to_num(xyz[:, 2]) > 0)
    seen = np.isfinite(rays[..., 0]) & solved[:, None] & has_point[None, :]
    frame, track = np.nonzero(seen)
    if len(frame) < MIN_OBSERVATIONS:
        return poses, np.inf
    n_frames = len(poses)
    safe = np.where(solved[:, None, None], poses, np.eye(4))
    state = State(safe[:, :3, :3], safe[:, :3, 3], np.zeros((n_frames, 1)), np.array([[0.0, 0.0, 1.0]]),
                  np.zeros((1, 3)), np.where(has_point[:, None], xyz, 0.0))
    free_frames = solved.copy()
    free_frames[ref] = False
    layout = Layout(_ONE_LINK, free_frames, np.zeros(1, bool), has_point)
    whiten = np.broadcast_to(pixel_scale * np.eye(2), (len(frame), 2, 2))
    observed = Observed(frame, track, np.zeros(len(frame), np.int64), rays[frame, track, :2], whiten)
    depth = float(np.exp(np.mean(np.log(xyz[has_point, 2]))))
    sol = levenberg_marquardt(Problem(layout, observed, noise_px, depth), state, max_iterations=30)
    out = poses.copy()
    out[solved] = se3.make(sol.state.rot[solved], sol.state.trans[solved])
    return out, sol.cost


def rigid_link_candidates(rays, track_link, n_links: int, ref: int, pixel_scale: float,
                          noise_px: float, inlier_px: float) -> RigidCandidates:
    """Both mirror-image reconstructions of every link (module docstring).

    rays: (F, P, 3) normalized rays, NaN where unobserved; track_link: (P,) link index or -1;
    ref: reference frame row; pixel_scale: pixels per normalized unit; noise_px: robust loss
    scale; inlier_px: how far an observation may be from the sampled consensus of its link
    (:func:`.factorization.consensus_inliers`) to enter the factorization, a least-squares
    fit that gross outliers would pull
    """
    n_frames = rays.shape[0]
    rotation = np.full((2, n_frames, n_links, 3, 3), np.nan)
    cost = np.full((2, n_links), np.inf)
    for link in range(n_links):
        sub = rays[:, track_link == link]
        seen = np.isfinite(sub[..., 0])
        usable = consensus_inliers(sub[..., :2], seen, inlier_px / pixel_scale, seed=link)
        sub = np.where(usable[..., None], sub, np.nan)
        pair = affine_motions(sub[..., :2], ref)
        if pair is None:
            continue
        for k, affine in enumerate(pair):
            ref_from_object = affine.cam_from_object[ref]
            poses = affine.cam_from_object @ se3.inverse(ref_from_object)
            xyz = affine.points @ ref_from_object[:3, :3].T + ref_from_object[:3, 3]
            poses, cost[k, link] = _adjust_link(poses, xyz, sub, ref, pixel_scale, noise_px)
            rotation[k, :, link] = poses[:, :3, :3]
    return RigidCandidates(rotation, cost)


def _off_axis(rot_parent, rot_child) -> float:
    """How far the relative rotations (F, 3, 3) pairs are from turns about one fixed axis:
    mean squared rotation-vector component across the best common axis (inf if unknown)."""
    ok = np.isfinite(rot_parent).all(axis=(1, 2)) & np.isfinite(rot_child).all(axis=(1, 2))
    if ok.sum() < 2:
        return np.inf
    relative = np.swapaxes(rot_parent[ok], -1, -2) @ rot_child[ok]
    axis = mean_rotation_axis(relative)
    if axis is None:
        return 0.0
    w = so3.log(relative)
    return float(np.mean(np.sum((w - np.outer(w @ axis, axis)) ** 2, axis=1)))


def choose_mirrors(tree: KinematicTree, candidates: RigidCandidates, anchor: int, mirror: int) -> np.ndarray:
    """(L,) mirror index of every link given the anchor link's: outwards from the anchor along
    the joints, each link takes the image whose turns relative to its neighbour's are closest
    to one fixed axis (-1 where a link has no reconstruction or is not reached)."""
    choice = np.full(len(tree), -1)
    if not np.isfinite(candidates.cost[mirror, anchor]):
        return choice
    choice[anchor] = mirror
    neighbours = {i: [] for i in range(len(tree))}
    for i in tree.joints:
        neighbours[i].append(tree.parents[i])
        neighbours[tree.parents[i]].append(i)
    frontier = [anchor]
    while frontier:
        known = frontier.pop()
        for i in neighbours[known]:
            if choice[i] >= 0 or not np.isfinite(candidates.cost[:, i]).any():
                continue
            fixed = candidates.rotation[choice[known], :, known]
            off = [_off_axis(fixed, candidates.rotation[k, :, i]) for k in (0, 1)]
            choice[i] = int(np.argmin(off))
            frontier.append(i)
    return choice
