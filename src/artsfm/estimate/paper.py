"""The method of Zhang & Liu: joint structure from two frames, then 6 + N motion parameters per frame.

1. Every link's motion from the reference frame to every other frame is estimated alone (OpenCV
   5-point, :mod:`.init`). The second frame of the structure step is the one where the smallest
   joint rotation, times the square root of the fewest tracks a link shares with the reference
   frame, is largest: every joint must have turned for its axis to be defined.
2. Each joint's structure is the solution of the system of Eq. 14 for its two links, solved with
   Levenberg-Marquardt from the closed-form joint of :func:`.init.joint_from_two_motions`; the gauge
   of Eq. 9-10 uses z0 = 1 and the c of that initial value. The axis follows from Eq. 15.
3. The scales of the joints are made consistent along the chain and across the branches with
   Eq. 16: a joint point on link p moves with p, so the translations of p in the two pairs that
   contain it must agree, ``s (j2' - R_p j2) = j1' - R_p j1`` (Eq. 17 as printed loses its primes).
4. Every other frame is solved alone against the reference frame from Eq. 26 with 6 + N
   parameters, from the per-link motions (joint angles from the relative rotations, base
   translation in closed form) and from the previous solved frame; the lower cost wins.
5. The paper stops there; to report 3D points and the canonical joint point, every track is
   triangulated from the solved link poses, and the scale is set so that the median depth of the
   points at the reference frame is 1.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..camera import Camera
from ..geometry import se3, so3
from ..model import KinematicTree, forward_kinematics
from ..observations import Observations
from ..result import SCALE_GAUGE, Result, canonical_joint_point, continuous_angles
from . import paper_equations as eqs
from .solve import levenberg_marquardt
from .init import LinkMotions, joint_from_two_motions, noise_px, per_link_motions, signed_angle
from .triangulate import triangulate_tracks

MIN_TRACKS_PER_LINK = 5


@dataclass(frozen=True)
class PaperOptions:
    """structure_frame: frame index of the structure step's second frame (None: automatic: the best
        ``structure_candidates`` frames by joint rotation, tracks and noise are each solved, and
        the one whose whole solution has the fewest failed frames and lowest reprojection error wins).
    inlier_px: inlier threshold of the per-link essential matrices, pixels.
    sigma: width of the degeneracy terms (Eq. 13), in units of z0^2.
    max_rmse_px, max_rmse_noise: a solution whose reprojection RMSE exceeds both this many pixels
        and this many times the image noise is reported as a failure.
    """

    structure_frame: int | None = None
    inlier_px: float = 3.0
    sigma: float = 1e-4
    max_nfev: int = 100
    structure_candidates: int = 10
    max_rmse_px: float = 5.0
    max_rmse_noise: float = 10.0


@dataclass(frozen=True)
class JointPair:
    """Solution of Eq. 14 for one joint: ``point`` at the reference frame, in the pair's own scale."""

    ok: bool
    axis: np.ndarray
    point: np.ndarray
    trans_parent: np.ndarray
    trans_child: np.ndarray
    rms: float
    nfev: int
    reason: str = ""


def _pooled_noise(motions, f) -> float:
    """Image noise of frame row f pooled over the links' fits (5 degrees of freedom each)."""
    dof = np.maximum(motions.common[f] - 5, 0)
    good = np.isfinite(motions.noise[f]) & (dof > 0)
    if not good.any():
        return 1.0
    return float(np.sqrt(np.sum(motions.noise[f, good] ** 2 * dof[good]) / dof[good].sum()))


def _rank_structure_frames(tree, motions, ref) -> list[int]:
    """Frame rows for the structure step, best first.

    A joint's axis is known to about noise / (angle * sqrt(tracks)), so frames are ranked by the
    smallest joint rotation times the square root of the fewest shared tracks of a link, over the
    image noise estimated from the per-link fits.
    """
    scored = []
    for f in range(motions.ok.shape[0]):
        if f == ref or not motions.ok[f].all():
            continue
        rot = motions.rotation[f]
        turns = [so3.axis_angle(rot[tree.parents[i]].T @ rot[i])[1] for i in tree.joints]
        noise = _pooled_noise(motions, f)
        score = min(turns) * np.sqrt(motions.common[f].min()) / max(noise, 1e-12)
        if score > 0:
            scored.append((score, f))
    return [f for _, f in sorted(scored, reverse=True)]


def _solve_pair(rays, track_link, parent, child, ref, second, motions, options) -> JointPair:
    rot_p, t_p = motions.rotation[second, parent], motions.translation[second, parent]
    rot_c, t_c = motions.rotation[second, child], motions.translation[second, child]
    axis, q, scale_p, scale_c, ok = joint_from_two_motions(rot_p, t_p, rot_c, t_c)
    nan3 = np.full(3, np.nan)
    if not ok:
        return JointPair(False, nan3, nan3, nan3, nan3, np.nan, 0, "the joint does not turn between the two frames")
    # Start from the point on the axis nearest the child's points, so the gauge point is on the object.
    views = np.stack([np.eye(4), se3.make(rot_c, scale_c * t_c)])[:, None]
    on_child = track_link == child
    pts, _ = triangulate_tracks(rays[[ref, second]][:, on_child], np.zeros(on_child.sum(), np.int64), views)
    centre = np.nanmedian(pts, axis=0) if np.isfinite(pts).all(axis=1).any() else q
    j = q + axis * ((centre - q) @ axis)
    if not j[2] > 1e-6 * np.linalg.norm(j):
        return JointPair(False, axis, nan3, nan3, nan3, np.nan, 0, "the initial joint point is not in front of the camera")
    k = 1.0 / j[2]  # z0 = 1: the global scale is unobservable, any positive depth will do
    j = k * j
    x0 = np.concatenate([np.zeros(6), j, rot_p @ j + k * scale_p * t_p])
    c = j[0] ** 2 + j[1] ** 2
    seen = np.all(np.isfinite(rays[ref]), axis=1) & np.all(np.isfinite(rays[second]), axis=1)
    link_rays = tuple((rays[ref, seen & (track_link == l)], rays[second, seen & (track_link == l)]) for l in (parent, child))
    rot_init = (rot_p, rot_c)

    sol = levenberg_marquardt(lambda x: eqs.eq14(x, link_rays, rot_init, 1.0, c, options.sigma), x0, options.max_nfev)
    rot_p, rot_c, j, j2 = eqs.eq14_unpack(sol.x, *rot_init)
    axis, angle = so3.axis_angle(rot_p.T @ rot_c)  # Eq. 15
    n_epi = sum(len(a) for a, _ in link_rays)
    rms = float(np.sqrt(np.mean(sol.fun[:n_epi] ** 2)))
    if not (np.isfinite(sol.x).all() and angle > 1e-6):
        return JointPair(False, nan3, nan3, nan3, nan3, rms, sol.nfev, "Eq. 14 did not converge")
    return JointPair(True, axis, j, j2 - rot_p @ j, j2 - rot_c @ j, rms, int(sol.nfev))


def _joint_scales(tree, pairs) -> np.ndarray:
    """Scale factor of each joint's pair solution that makes all joints share one scale (Eq. 16)."""
    scale = np.ones(len(tree))
    first_on_base = None
    for i in tree.joints:
        p = tree.parents[i]
        mine = pairs[i].trans_parent
        if p == 0:
            if first_on_base is None:
                first_on_base = i
                continue
            target = pairs[first_on_base].trans_parent * scale[first_on_base]
        else:
            target = pairs[p].trans_child * scale[p]
        scale[i] = (mine @ target) / (mine @ mine)
    return scale


def _frame_motion(x_candidates, tree, axes, points, rays_ref, rays_cur, link, moves, options):
    """Best of several Levenberg-Marquardt runs of Eq. 26 for one frame."""
    best = None
    for rot_init, x0 in x_candidates:
        sol = levenberg_marquardt(
            lambda x, r=rot_init: eqs.eq26(x, tree, axes, points, r, rays_ref, rays_cur, link, moves), x0, options.max_nfev)
        if np.isfinite(sol.x).all() and (best is None or sol.cost < best[1].cost):
            best = (rot_init, sol)
    return best


def _base_translation(tree, axes, points, rot_base, angles, rays_ref, rays_cur, link):
    """Base translation in closed form: the epipolar constraints are linear in it (Eq. 25)."""
    g = forward_kinematics(tree, se3.make(rot_base, np.zeros(3)), axes, points, angles)
    a = np.cross(np.einsum("mij,mj->mi", g[link, :3, :3], rays_ref), rays_cur)
    y = -np.einsum("mi,mi->m", a, g[link, :3, 3])
    t, *_ = np.linalg.lstsq(a, y, rcond=None)
    return t


def _frame_check(tree, link, n_obs) -> str:
    need = 6 + len(tree) - 1
    if n_obs < need:
        return f"{n_obs} tracks are seen in this frame and the reference frame; the motion step needs {need}"
    counts = np.bincount(link, minlength=len(tree))
    for i in tree.joints:
        below = [d for d in range(len(tree)) if i in tree.path(d)]
        if counts[below].sum() == 0:
            return f"link '{tree.names[i]}' and the links below it have no track seen in this frame and the reference frame; need 1"
    return ""


@dataclass(frozen=True)
class _Data:
    """What every step reads: rays (F, P, 3), track_link (P,), row of the reference frame."""

    tree: KinematicTree
    frames: np.ndarray
    uv: np.ndarray
    rays: np.ndarray
    track_link: np.ndarray
    ref: int
    motions: LinkMotions


def _structure(data: _Data, second: int, options: PaperOptions):
    """Joint axes and points (L, 3) from the frame rows ref and ``second``, or the reason it fails."""
    tree = data.tree
    pairs = {}
    for i in tree.joints:
        pairs[i] = _solve_pair(data.rays, data.track_link, tree.parents[i], i, data.ref, second, data.motions, options)
        if not pairs[i].ok:
            return f"joint of link '{tree.names[i]}': {pairs[i].reason}"
    scale = _joint_scales(tree, pairs)
    axes = np.full((len(tree), 3), np.nan)
    points = np.full((len(tree), 3), np.nan)
    for i in tree.joints:
        axes[i], points[i] = pairs[i].axis, scale[i] * pairs[i].point
    return axes, points, float(np.mean([p.rms for p in pairs.values()]))


def _motion(data: _Data, axes, points, options: PaperOptions):
    """Eq. 26 for every frame; returns cam_from_ref_link (F, L, 4, 4) (NaN where unsolved),
    angles (F, L), solved (F,), failed frames and the function evaluations per frame.

    Each frame starts from the per-link motions and from the nearest solved frame. (Restarting
    frames from their solved neighbours lowers the epipolar cost but, on 60 seeds of the paper's
    protocol, made the choice of the structure frame worse: median angle RMSE 7.1 against 5.8 deg.)
    """
    tree, rays, track_link, ref, motions = data.tree, data.rays, data.track_link, data.ref, data.motions
    n_frames = len(data.frames)
    axes_fk, points_fk = np.nan_to_num(axes), np.nan_to_num(points)
    moves = tree.moved_by()
    seen = np.all(np.isfinite(rays), axis=-1) & (track_link >= 0)[None]
    base_pose = np.full((n_frames, 4, 4), np.nan)
    base_pose[ref] = np.eye(4)
    angles = np.zeros((n_frames, len(tree)))
    cost = np.full(n_frames, np.inf)
    failed_frames, nfev = [], []
    problem = {}

    def solve(f, candidates):
        best = _frame_motion(candidates, tree, axes_fk, points_fk, *problem[f], moves, options)
        if best is None or not best[1].cost < cost[f]:
            return False
        rot_init, sol = best
        base_pose[f], angles[f] = eqs.motion_unpack(sol.x, tree, rot_init)
        cost[f] = sol.cost
        nfev.append(int(sol.nfev))
        return True

    def start_from(g):
        return base_pose[g, :3, :3], np.concatenate([np.zeros(3), base_pose[g, :3, 3], angles[g, 1:]])

    for f in list(range(ref + 1, n_frames)) + list(range(ref - 1, -1, -1)):
        both = seen[ref] & seen[f]
        link = track_link[both]
        why = _frame_check(tree, link, int(both.sum()))
        if why:
            failed_frames.append({"frame": int(data.frames[f]), "reason": why})
            continue
        problem[f] = (rays[ref, both], rays[f, both], link)
        near = np.array([g for g in range(n_frames) if np.isfinite(cost[g])])
        warm = near[np.argmin(np.abs(near - f))] if len(near) else ref
        # The reference frame is no warm start: at T_base = 0 the base residuals are undefined.
        candidates = [] if warm == ref else [start_from(warm)]
        rot_ok = motions.ok[f]
        rot_base = motions.rotation[f, 0] if rot_ok[0] else base_pose[warm, :3, :3]
        theta = angles[warm].copy()
        for i in tree.joints:
            p = tree.parents[i]
            if rot_ok[i] and rot_ok[p]:
                theta[i] = signed_angle(motions.rotation[f, p].T @ motions.rotation[f, i], axes[i])
        t_base = _base_translation(tree, axes_fk, points_fk, rot_base, theta, *problem[f])
        candidates.append((rot_base, np.concatenate([np.zeros(3), t_base, theta[1:]])))
        if not solve(f, candidates):
            failed_frames.append({"frame": int(data.frames[f]), "reason": "Eq. 26 did not converge"})
            del problem[f]
    solved = np.isfinite(cost)
    solved[ref] = True
    cam_from_ref_link = np.full((n_frames, len(tree), 4, 4), np.nan)
    cam_from_ref_link[solved] = forward_kinematics(tree, base_pose[solved], axes_fk, points_fk, angles[solved])
    return cam_from_ref_link, angles, solved, sorted(failed_frames, key=lambda d: d["frame"]), nfev


def _assemble(data: _Data, observations, camera, axes, points, motion, diagnostics) -> Result:
    """Triangulate the tracks, fix the scale gauge and the canonical joint points."""
    tree, track_link, ref = data.tree, data.track_link, data.ref
    cam_from_ref_link, angles, solved, failed_frames, nfev = motion
    xyz, _ = triangulate_tracks(data.rays, track_link, cam_from_ref_link)
    depth = np.nanmedian(xyz[:, 2]) if np.isfinite(xyz).all(axis=1).any() else np.nan
    if not depth > 0:
        return Result.failure(tree, data.frames[ref], "the triangulated points are not in front of the camera", diagnostics)
    xyz, points = xyz / depth, points / depth
    cam_from_ref_link = cam_from_ref_link.copy()
    cam_from_ref_link[..., :3, 3] /= depth
    for i in tree.joints:
        child = np.isfinite(xyz).all(axis=1) & (track_link == i)
        if child.any():
            points[i] = canonical_joint_point(axes[i], points[i], xyz[child])
    keep = np.isfinite(xyz).all(axis=1)
    diagnostics = dict(diagnostics, failed_frames=failed_frames,
                       reprojection_rmse_px=_reprojection_rmse(camera, data.uv, track_link, cam_from_ref_link, xyz),
                       motion_nfev_mean=float(np.mean(nfev)) if nfev else 0.0)
    return Result(
        tree=tree, reference_frame=int(data.frames[ref]), scale_gauge=SCALE_GAUGE,
        joint_axis=axes, joint_point=points, frames=data.frames[solved],
        base_rotation=cam_from_ref_link[solved, 0, :3, :3], base_translation=cam_from_ref_link[solved, 0, :3, 3],
        angles=continuous_angles(np.where(solved[:, None], angles, np.nan), ref)[solved],
        point_tracks=tuple(t for t, k in zip(observations.track_ids, keep) if k),
        point_links=track_link[keep], points=xyz[keep], diagnostics=diagnostics,
    )


def reconstruct_paper(
    observations: Observations, camera: Camera, tree: KinematicTree,
    reference_frame: int | None = None, options: PaperOptions = PaperOptions(),
) -> Result:
    """Articulated structure and motion with the paper's method (see the module docstring).

    The observations' link labels must name links of ``tree``; unlabelled tracks are ignored.
    Returns a Result with status "failed" and a message when the structure cannot be estimated;
    frames whose motion cannot be estimated are listed in ``diagnostics["failed_frames"]``.
    """
    start = time.perf_counter()
    frames, uv = observations.dense()
    ref_frame = int(frames[0] if reference_frame is None else reference_frame)
    ref = int(np.searchsorted(frames, ref_frame))
    rays = camera.rays_from_pixels(uv)
    track_link = tree.link_indices(observations.track_links)
    motions = per_link_motions(rays, track_link, len(tree), ref, options.inlier_px / camera.pixel_scale)
    data = _Data(tree, frames, uv, rays, track_link, ref, motions)
    diagnostics: dict = {"method": "paper", "outlier_tracks": [], "outlier_observations": 0}

    if options.structure_frame is None:
        candidates = _rank_structure_frames(tree, motions, ref)[: options.structure_candidates]
        if not candidates:
            return Result.failure(tree, ref_frame, (
                "structure step: no frame where every link's motion from the reference frame can be "
                f"estimated (each link needs {MIN_TRACKS_PER_LINK} tracks seen in both frames) and every joint turns"),
                diagnostics)
    else:
        candidates = [int(np.searchsorted(frames, options.structure_frame))]
    best, tried = None, []
    for second in candidates:
        structure = _structure(data, second, options)
        if isinstance(structure, str):
            tried.append({"frame": int(frames[second]), "reason": structure})
            continue
        axes, points, rms = structure
        result = _assemble(data, observations, camera, axes, points, _motion(data, axes, points, options),
                           dict(diagnostics, structure_frame=int(frames[second]), structure_residual_rms=rms))
        rmse = result.diagnostics.get("reprojection_rmse_px", np.inf)
        tried.append({"frame": int(frames[second]), "reprojection_rmse_px": rmse} if result.ok
                     else {"frame": int(frames[second]), "reason": result.message})
        # The frames that fail, then the reprojection error, decide between structure frames.
        key = (len(result.diagnostics.get("failed_frames", [])), rmse) if result.ok else (np.inf, np.inf)
        if best is None or key < best[0]:
            best = (key, result)
    if best is None or not best[1].ok:
        why = "; ".join(f"frame {t['frame']}: {t['reason']}" for t in tried)
        return Result.failure(tree, ref_frame, f"structure step: {why}", dict(diagnostics, structure_candidates=tried))
    result = best[1]
    # A solution far off the tracks is no answer; the noise comes from the per-link fits.
    result.diagnostics["per_link_noise_px"] = noise_px(motions, camera)
    noise = np.sqrt(2.0) * result.diagnostics["per_link_noise_px"] if np.isfinite(motions.noise).any() else 1.0
    limit = max(options.max_rmse_px, options.max_rmse_noise * noise)
    if not result.diagnostics["reprojection_rmse_px"] <= limit:
        return Result.failure(tree, ref_frame, (
            f"no structure frame gives a consistent solution: the best reprojection RMSE is "
            f"{result.diagnostics['reprojection_rmse_px']:.1f} px, more than {limit:.1f} px "
            f"({options.max_rmse_noise:g} x the noise of {noise:.2f} px seen by the per-link fits)"),
            dict(diagnostics, structure_candidates=tried))
    result.diagnostics["structure_candidates"] = tried
    result.diagnostics["runtime_s"] = time.perf_counter() - start
    return result


def _reprojection_rmse(camera, uv, track_link, cam_from_ref_link, xyz) -> float:
    g = cam_from_ref_link[:, np.maximum(track_link, 0)]  # (F, P, 4, 4)
    predicted = camera.project(np.einsum("fpij,pj->fpi", g[..., :3, :3], xyz) + g[..., :3, 3])
    err = np.sum((predicted - uv) ** 2, axis=-1)
    err = err[np.isfinite(err) & (track_link >= 0)[None]]
    return float(np.sqrt(err.mean())) if err.size else float("nan")
