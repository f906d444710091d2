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
from .bundle_model import ONE_LINK, Layout, State
from .bundle_solver import Observed, Problem, levenberg_marquardt
from .factorization import affine_motions, consensus_inliers
from .init import mean_rotation_axis
from .robust import CHI_2DOF_999, RAYLEIGH_MEDIAN, inlier_scale
from .track_labels import median_over_frames, point_residuals, robust_points
from .triangulate import triangulate_tracks

MIN_OBSERVATIONS = 12
# Stop of the rigid adjustments (:func:`.bundle_solver.levenberg_marquardt`): their poses are
# initial values of the articulated adjustment, ~sqrt(2 tolerance) standard deviations from
# their own minimum is as good as at it
ADJUST_TOLERANCE = 1e-3


@dataclass(frozen=True)
class RigidCandidates:
    """The two mirror-image rigid reconstructions of every link, refined under perspective.

    rotation: (2, F, L, 3, 3) rotation of each link from the reference frame to each frame
        (NaN where unsolved); cost: (2, L) truncated cost of all of each link's observations
        under each fit (px^2, :func:`_judge`; inf where the link could not be reconstructed); inlier: (F, P) the observations its link's rigid
        fit holds (all of a link's observations where it has none), to be used by whatever is
        fitted next by least squares; noise_px: (L,) the noise sigma (px per coordinate) of the
        inliers of each link's better fit, corrected for its degrees of freedom (NaN where none)
    """

    rotation: np.ndarray
    cost: np.ndarray
    inlier: np.ndarray | None = None
    noise_px: np.ndarray | None = None


def _adjust_link(poses, xyz, rays, ref, pixel_scale, noise_px):
    """Rigid bundle adjustment of one link: (F, 4, 4) poses (NaN where unsolved), the robust
    cost and the (P, 3) points (NaN where unused), or the input unchanged and inf where there
    is too little to adjust."""
    solved = np.isfinite(poses[:, 0, 0])
    has_point = np.isfinite(xyz).all(axis=1) & (np.nan_to_num(xyz[:, 2]) > 0)
    seen = np.isfinite(rays[..., 0]) & solved[:, None] & has_point[None, :]
    frame, track = np.nonzero(seen)
    if len(frame) < MIN_OBSERVATIONS:
        return poses, np.inf, xyz
    n_frames = len(poses)
    safe = np.where(solved[:, None, None], poses, np.eye(4))
    state = State(safe[:, :3, :3], safe[:, :3, 3], np.zeros((n_frames, 1)), np.array([[0.0, 0.0, 1.0]]),
                  np.zeros((1, 3)), np.where(has_point[:, None], xyz, 0.0))
    free_frames = solved.copy()
    free_frames[ref] = False
    layout = Layout(ONE_LINK, free_frames, np.zeros(1, bool), has_point)
    whiten = np.broadcast_to(pixel_scale * np.eye(2), (len(frame), 2, 2))
    observed = Observed(frame, track, np.zeros(len(frame), np.int64), rays[frame, track, :2], whiten)
    depth = float(np.exp(np.mean(np.log(xyz[has_point, 2]))))
    sol = levenberg_marquardt(Problem(layout, observed, noise_px, depth), state, max_iterations=30,
                              tolerance=ADJUST_TOLERANCE)
    out = poses.copy()
    out[solved] = se3.make(sol.state.rot[solved], sol.state.trans[solved])
    return out, sol.cost, np.where(has_point[:, None], sol.state.xyz, np.nan)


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
    inlier = np.isfinite(rays[..., 0])
    noise = np.full(n_links, np.nan)
    for link in range(n_links):
        every = rays[:, track_link == link]
        seen = np.isfinite(every[..., 0])
        usable = consensus_inliers(every[..., :2], seen, inlier_px / pixel_scale, seed=link)
        fits = _link_fits(every, usable, ref, pixel_scale, noise_px)
        # each round's fit is judged like a sampled hypothesis, by the truncated cost of all the
        # link's observations at inlier_px; the best is kept (a round can break a fit that was
        # nearly right)
        best, limit = (-np.inf, usable, fits, None), np.inf
        fitted, fitted_scale = usable, noise_px  # what the current fits were fitted to
        for round_ in range(RESELECT_ROUNDS + 1 if fits is not None else 0):
            reselected, next_limit, score, fit_costs = _reselect(fits, every, seen, pixel_scale, noise_px, inlier_px,
                                                                 limit)
            if score > best[0]:
                best = (score, usable if round_ == 0 else reselected, fits, fit_costs)
            if round_ == RESELECT_ROUNDS:
                break
            limit = next_limit
            scale = max(noise_px, limit / CHI_2DOF_999)  # the limit as an outlier test
            changed = int(np.sum(reselected != fitted))
            if changed == 0 and scale == fitted_scale:
                break  # a fixed point: every further round would repeat this one
            if changed <= WARM_FRACTION * np.sum(fitted):
                # the factorization of (nearly) the same observations is (nearly) the same
                # start, from which the adjustment converged with a nearby loss scale: go on
                # from where it ended
                refit = [_adjust_link(poses, xyz, np.where(reselected[..., None], every, np.nan), ref, pixel_scale,
                                      scale) for poses, _, xyz in fits]
            else:
                refit = _link_fits(every, reselected, ref, pixel_scale, scale)
            if refit is None:
                break
            fits, fitted, fitted_scale = refit, reselected, scale
        _, usable, fits, fit_costs = best
        if fits is not None and fit_costs is not None:
            for k, (poses, adjusted, _) in enumerate(fits):
                # a fit whose adjustment had too little to work on is no reconstruction
                rotation[k, :, link] = poses[:, :3, :3]
                cost[k, link] = fit_costs[k] if np.isfinite(adjusted) else np.inf
            inlier[:, track_link == link] = usable
            noise[link] = _fit_noise(fits[int(np.argmin(fit_costs))], every, usable, pixel_scale)
    return RigidCandidates(rotation, cost, inlier, noise)


def _fit_noise(fit, every, usable, pixel_scale) -> float:
    """Noise sigma (px per coordinate) of a rigid fit's residuals on its ``usable`` observations,
    robust to what it kept wrongly and corrected for the fit's degrees of freedom (6 per free
    frame, 3 per point, 1 scale gauge): the noise the per-link two-view fits see is biased low
    (by ~20% at 1 px, ~50% at 4 px with the 3 px RANSAC threshold)."""
    poses, _, xyz = fit
    solved = np.isfinite(poses[:, 0, 0])
    has_point = np.isfinite(xyz).all(axis=1)
    use = usable & solved[:, None] & has_point[None, :]
    if not use.any():
        return np.nan
    safe = np.where(solved[:, None, None], poses, np.eye(4))
    x = np.where(use[..., None], every[..., :2], np.nan)
    whiten = np.broadcast_to(pixel_scale * np.eye(2), x.shape[:2] + (2, 2))
    r, _ = point_residuals(safe, np.where(has_point[:, None], xyz, 0.0), x, whiten)
    n_res = 2 * int(use.sum())
    n_params = 6 * (int(use.any(axis=1).sum()) - 1) + 3 * int(use.any(axis=0).sum()) - 1
    if n_res <= n_params:
        return np.nan
    return inlier_scale(r[use]) * float(np.sqrt(n_res / (n_res - n_params)))


# Rounds of choosing the inliers again under full perspective after the first rigid fits.
RESELECT_ROUNDS = 3
# A round whose inliers differ from the last fit's in at most this fraction of them refines
# that fit instead of factorizing again.
WARM_FRACTION = 0.02


def _link_fits(every, usable, ref, pixel_scale, noise_px):
    """Both mirror-image rigid fits [(poses (F, 4, 4), cost, points (P, 3)), ...] of one link on its ``usable``
    observations (every: (F, P, 3) rays, NaN where unobserved), or None if too little data."""
    sub = np.where(usable[..., None], every, np.nan)
    pair = affine_motions(sub[..., :2], ref)
    if pair is None:
        return None
    fits = []
    for affine in pair:
        ref_from_object = affine.cam_from_object[ref]
        poses = affine.cam_from_object @ se3.inverse(ref_from_object)
        xyz = affine.points @ ref_from_object[:3, :3].T + ref_from_object[:3, 3]
        fits.append(_adjust_link(poses, _start_points(poses, xyz, sub, pixel_scale, noise_px), sub, ref,
                                 pixel_scale, noise_px))
    return fits


def _start_points(poses, shape_xyz, sub, pixel_scale, noise_px):
    """(P, 3) start of each track's point for the rigid adjustment from the affine poses (F, 4, 4):
    its point of the affine shape (P, 3), or its robust triangulation on the poses where the
    shape's point is missing, behind the camera in a frame that sees it, or reprojects more
    than START_SHAPE_RATIO times worse (truncated cost, :func:`_truncated_cost`).

    The metric upgrade of a link that turns little barely sees the depth: a few bad
    observations left in the factorization can stretch the shape's depth a hundredfold and put
    points behind the camera (seen: a third of the links of the outliers scenario), while the
    rotations stay within degrees. The adjustment would drop such points and could end on the
    few left; triangulated on the poses they are in front and near the observations. Elsewhere
    the shape is kept: taking every triangulation that reprojects a little better moved the
    starts of clean scenes out of the basin (chain3-4px seed 1: 0.87 -> 15x the CRB, CPU 3x).
    """
    solved = np.isfinite(poses[:, 0, 0])
    safe = np.where(solved[:, None, None], poses, np.eye(4))
    seen = np.isfinite(sub[..., 0]) & solved[:, None]
    x = np.where(seen[..., None], sub[..., :2], np.nan)
    whiten = np.broadcast_to(pixel_scale * np.eye(2), seen.shape + (2, 2))
    linear, _ = triangulate_tracks(np.where(seen[..., None], sub, np.nan), np.zeros(seen.shape[1], np.int64),
                                   safe[:, None])
    triangulated = robust_points(safe, np.nan_to_num(linear), x, whiten, noise_px)
    limit = CHI_2DOF_999 * noise_px
    cost_shape = _truncated_cost(safe, np.nan_to_num(shape_xyz), x, whiten, limit)
    cost_tri = np.where(np.isfinite(linear).all(axis=1), _truncated_cost(safe, triangulated, x, whiten, limit), np.inf)
    depth = np.einsum("fj,pj->fp", safe[:, 2, :3], np.nan_to_num(shape_xyz)) + safe[:, 2, 3][:, None]  # (F, P)
    in_front = np.where(seen, depth > 0, True).all(axis=0)
    use_shape = np.isfinite(shape_xyz).all(axis=1) & in_front & (cost_shape <= START_SHAPE_RATIO * cost_tri)
    use_tri = ~use_shape & np.isfinite(cost_tri)
    return np.where(use_shape[:, None], shape_xyz, np.where(use_tri[:, None], triangulated, np.nan))


# A point of the affine shape in front of the camera is the start unless it reprojects this many
# times worse than its triangulation (a point pulled away by bad observations, not the noise).
START_SHAPE_RATIO = 4.0


def _truncated_cost(poses, xyz, x, whiten, limit):
    """(P,) sum over each track's observations x (F, P, 2) of min(|r|, limit)^2 (pixels) of its
    point xyz (P, 3) under the poses (F, 4, 4); an observation behind the camera costs the limit."""
    r, _ = point_residuals(poses, xyz, x, whiten)
    error = np.linalg.norm(r, axis=-1)
    observed = np.isfinite(x[..., 0])
    return np.where(observed, np.minimum(np.nan_to_num(error, nan=limit), limit) ** 2, 0.0).sum(axis=0)


def _reselect(fits, every, seen, pixel_scale, noise_px, inlier_px, previous):
    """(F, P) bool: the link's observations near its better rigid fit, the limit (px), the
    fit's score (higher is better) and the truncated cost (2,) of each fit.

    The sampled consensus judges under weak perspective and from few frames; the rigid fit
    under full perspective, from all frames and robust to what it kept wrongly, judges every
    observation again: each track is triangulated robustly on the fit's poses (so a track
    left out before is judged by all of its observations), and the fit redone on the result.
    A fit degrees off leaves good observations pixels off, so the limit starts at a few times
    the median residual (gross outliers are hundreds of pixels off) and shrinks, round by
    round, to ``inlier_px``.

    Fits are compared by the same measure, the truncated cost of all the link's observations
    (:func:`_judge`): their adjustment costs are not comparable where the adjustments held
    different observations (a broken fit that kept few points costs nearly nothing). A track
    whose residuals are large over most of its frames (:func:`_wrong_tracks`) is left out as a
    whole: a track of another link fits this one where the joint between them is near its
    reference angle, and those observations would pull the fit towards the other link.
    """
    judged = [_judge(fit, every, seen, pixel_scale, noise_px, inlier_px) for fit in fits]
    costs = np.array([c for _, c in judged])
    error = judged[int(np.argmin(costs))][0]
    finite = error[np.isfinite(error)]
    if not finite.size:
        return seen, previous, -np.inf, costs
    limit = min(previous, max(inlier_px, RESELECT_MEDIANS * float(np.median(finite))))
    keep = np.isfinite(error) & (error < limit) & ~_wrong_tracks(error, noise_px)[None, :]
    return keep, limit, -float(costs.min()), costs


def _judge(fit, every, seen, pixel_scale, noise_px, inlier_px):
    """Residual lengths (F, P) of every observation (px; NaN where its frame is unsolved or its
    point undetermined) of one fit, the tracks triangulated robustly on its poses, and their
    truncated cost: sum of min(error, inlier_px)^2, unjudged observations at the limit."""
    poses = fit[0]
    n_frames, n_tracks = seen.shape
    solved = np.isfinite(poses[:, 0, 0])
    safe = np.where(solved[:, None, None], poses, np.eye(4))
    x = np.where((seen & solved[:, None])[..., None], every[..., :2], np.nan)
    whiten = np.broadcast_to(pixel_scale * np.eye(2), (n_frames, n_tracks, 2, 2))
    linear, _ = triangulate_tracks(every, np.zeros(n_tracks, np.int64), safe[:, None])
    xyz = robust_points(safe, np.nan_to_num(linear), x, whiten, noise_px)
    r, _ = point_residuals(safe, xyz, x, whiten)
    error = np.where(np.isfinite(linear).all(axis=1)[None, :], np.linalg.norm(r, axis=-1), np.nan)
    cost = float(np.sum(np.where(seen, np.minimum(np.nan_to_num(error, nan=inlier_px), inlier_px) ** 2, 0.0)))
    return error, cost


def _wrong_tracks(error, noise_px) -> np.ndarray:
    """(P,) bool: tracks whose median residual length over their frames, of error (F, P) (px,
    NaN where unjudged), is beyond TRACK_MEDIAN_RATIO times what the link's noise gives.

    A gross outlier moves one observation, so the median of a track holding a few is that of
    the noise; a track that moves with another link is off in most of its frames. The noise is
    that of the fit's residuals, which a fit still degrees off inflates for every track alike.
    """
    ok = np.isfinite(error)
    if not ok.any():
        return np.zeros(error.shape[1], bool)
    lengths = error[ok]
    sigma = max(noise_px, inlier_scale(np.column_stack([lengths, np.zeros_like(lengths)])))  # (n, 2): their lengths
    median = median_over_frames(np.where(ok, error, 0.0), ok)
    return np.isfinite(median) & (median > TRACK_MEDIAN_RATIO * RAYLEIGH_MEDIAN * sigma)


# A track's median residual beyond this many times the noise's median (Rayleigh, ~6 standard
# deviations of the median of 20 observations, ~3 of 4) marks it as moving with another object.
TRACK_MEDIAN_RATIO = 2.0
RESELECT_MEDIANS = 3.0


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
