"""Which link explains each track: wrongly labelled tracks found and relabelled, and tracks no
link explains (a tracker that jumped between objects) found, from the adjusted link motions.

Every track is triangulated robustly on every link's motion (Gauss-Newton on its reprojection
error with a Cauchy loss, from two starts) and scored by a truncated quadratic cost: an
observation within the 99.9% quantile of the noise costs its squared residual in noise units,
one beyond it the quantile. A gross outlier in a track thus costs the same on every link, and a
link that does not carry the track pays for nearly all of its observations.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import robust
from .triangulate import triangulate_tracks

# A track moves to another link when that link's cost is below this fraction of its own label's
# and lower by at least RELABEL_MARGIN (in squared noise units: two observations' worth of the
# truncation, so that links moving alike, near a joint, do not trade tracks on noise).
RELABEL_RATIO = 0.8
RELABEL_MARGIN = 2.0 * robust.CHI_2DOF_999**2
# A track is an outlier when, on its best link, fewer than this fraction of its observations fit.
TRACK_INLIER_FRACTION = 0.5
_GAUSS_NEWTON_STEPS = 8


@dataclass(frozen=True)
class LinkScores:
    """cost: (P, L) truncated cost of each track on each link (inf where it cannot be placed);
    inliers: (P, L) its observations within the outlier test; seen: (P,) its observations;
    xyz: (P, L, 3) its robust point on each link, reference coordinates"""

    cost: np.ndarray
    inliers: np.ndarray
    seen: np.ndarray
    xyz: np.ndarray


def _dense(frame, track, values, shape, fill=np.nan):
    """Scatter per-observation ``values`` (n, ...) into a (F, P, ...) array."""
    out = np.full(shape + values.shape[1:], fill)
    out[frame, track] = values
    return out


def _images(cam_from_link, xyz):
    """Normalized images (F, P, 2) of points xyz (P, 3) of one link carried by its poses
    cam_from_link (F, 4, 4), and their inverse depths (F, P); NaN behind the camera."""
    y = xyz[None] @ np.swapaxes(cam_from_link[:, :3, :3], 1, 2) + cam_from_link[:, None, :3, 3]
    z = y[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.where(z > 0, 1.0 / z, np.nan)
    return y[..., :2] * inv[..., None], inv


def _rotated_whitening(cam_from_link, whiten):
    """(F, P, 2, 3) ``W R[:2]`` of every observation (R its frame's rotation): the part of the
    point Jacobian :func:`_point_jacobian` that does not move with the point."""
    rot = cam_from_link[:, :3, :3]
    return (whiten.reshape(len(rot), -1, 2) @ rot[:, :2]).reshape(whiten.shape[:2] + (2, 3))


def _point_jacobian(cam_from_link, w_rot, w_proj, scale):
    """(F, P, 2, 3) Jacobians by the point of pixel residuals ``W (proj - x)``: d proj / dY =
    [I | -proj] / z, so the rows are ``(W R[:2] - (W proj) R[2]) / z``; here times ``scale``
    (F, P) (the inverse depth, times any weight). w_rot: :func:`_rotated_whitening`; w_proj
    (F, P, 2): ``W proj``. The outer product is one (2 P, 1) x (1, 3) product per frame."""
    rot = cam_from_link[:, :3, :3]
    jac = (w_proj.reshape(len(rot), -1, 1) @ rot[:, None, 2]).reshape(w_rot.shape)
    np.subtract(w_rot, jac, out=jac)
    jac *= scale[..., None, None]
    return jac


def point_residuals(cam_from_link, xyz, x, whiten, jacobian: bool = True):
    """Pixel residuals (F, P, 2) of points xyz (P, 3) of one link, carried by its poses
    cam_from_link (F, 4, 4), and (where ``jacobian``, else None) their Jacobians (F, P, 2, 3) by
    the point; NaN where unobserved or behind the camera. x: (F, P, 2) normalized observations;
    whiten: (F, P, 2, 2)."""
    proj, inv = _images(cam_from_link, xyz)
    r = np.einsum("fpij,fpj->fpi", whiten, proj - x)
    if not jacobian:
        return r, None
    w_proj = np.einsum("fpij,fpj->fpi", whiten, proj)
    return r, _point_jacobian(cam_from_link, _rotated_whitening(cam_from_link, whiten), w_proj, inv)


def median_over_frames(values, ok):
    """(P,) median over the frames of values (F, P) where ok (F, P), NaN where none: a sort
    with the missing last, which np.nanmedian does several times slower."""
    n = ok.sum(axis=0)
    ordered = np.sort(np.where(ok, values, np.inf), axis=0)
    cols = np.arange(values.shape[1])
    lo = ordered[np.maximum(n - 1, 0) // 2, cols]
    hi = ordered[n // 2 - (n == 0), cols]
    return np.where(n > 0, 0.5 * (lo + hi), np.nan)


def robust_points(cam_from_link, xyz, x, whiten, scale: float, steps: int = _GAUSS_NEWTON_STEPS):
    """Points (P, 3) of one link minimizing a Cauchy loss of their reprojection errors, from
    ``xyz``.

    cam_from_link: (F, 4, 4) the link's pose in each frame; x: (F, P, 2) normalized
    observations (NaN where unobserved); whiten: (F, P, 2, 2) pixels per normalized unit (finite,
    also where unobserved);
    scale: noise sigma, px. The loss scale of a track starts at its median residual (a start
    off by tens of pixels would otherwise give every observation the weight of an outlier) and
    never goes below ``scale``.
    """
    xyz = xyz.copy()
    n_frames, n_tracks = x.shape[:2]
    # what does not move with the points: W R[:2] and W x, so that W proj = r + W x
    w_rot = _rotated_whitening(cam_from_link, whiten)
    w_x = np.einsum("fpij,fpj->fpi", whiten, x)
    for _ in range(steps):
        proj, inv = _images(cam_from_link, xyz)
        r = np.einsum("fpij,fpj->fpi", whiten, proj - x)
        sq = np.einsum("fpi,fpi->fp", r, r)
        ok = np.isfinite(sq)
        median = median_over_frames(np.sqrt(np.where(ok, sq, 0.0)), ok)
        median = np.where(np.isfinite(median), median, scale * robust.RAYLEIGH_MEDIAN)
        track_scale = np.fmax(median / robust.RAYLEIGH_MEDIAN, scale)
        sw = np.where(ok, 1.0 / np.sqrt(1.0 + np.where(ok, sq, 0.0) / (robust.CAUCHY_C * track_scale) ** 2), 0.0)
        # each track's weighted rows (2 F, 3) and residuals (2 F): batched BLAS products; the
        # rows of observations left out (unobserved, behind the camera) are zero
        w_proj = np.where(ok[..., None], r + w_x, 0.0)
        jw = _point_jacobian(cam_from_link, w_rot, w_proj, np.where(ok, sw * inv, 0.0))
        jw = np.ascontiguousarray(np.swapaxes(jw, 0, 1)).reshape(n_tracks, 2 * n_frames, 3)
        rw = np.multiply(r, sw[..., None], out=np.zeros_like(r), where=ok[..., None])
        rw = np.ascontiguousarray(np.swapaxes(rw, 0, 1)).reshape(n_tracks, 2 * n_frames, 1)
        with np.errstate(all="ignore"):
            h = np.swapaxes(jw, 1, 2) @ jw
            g = (np.swapaxes(jw, 1, 2) @ rw)[..., 0]
        # a point at the camera (huge Jacobian) or without observations takes no step; the
        # ridge relative to the trace keeps every system positive definite
        usable = np.isfinite(h).all(axis=(1, 2)) & np.isfinite(g).all(axis=1)
        h = np.where(usable[:, None, None], h, np.eye(3))
        g = np.where(usable[:, None], g, 0.0)
        h = h + (1e-12 * np.trace(h, axis1=1, axis2=2) + 1e-12)[:, None, None] * np.eye(3)
        with np.errstate(all="ignore"):
            step = np.linalg.solve(h, -g[..., None])[..., 0]
        xyz = np.where(np.isfinite(step).all(axis=1, keepdims=True) & (ok.sum(axis=0) >= 2)[:, None], xyz + step, xyz)
    return xyz


def _truncated(cam_from_link, xyz, x, whiten, scale):
    """Truncated cost (P,) and inlier count (P,) of points xyz (P, 3) of one link with poses
    (F, 4, 4); inf where a point has no image in a frame that observes it (behind the camera)."""
    r, _ = point_residuals(cam_from_link, xyz, x, whiten, jacobian=False)
    observed = np.isfinite(x[..., 0])
    sq = np.einsum("fpi,fpi->fp", r, r) / max(scale, robust.MIN_SCALE_PX) ** 2
    limit = robust.CHI_2DOF_999**2
    inside = observed & (sq <= limit)
    per = np.where(inside, sq, limit)
    cost = np.where(observed, per, 0.0).sum(axis=0)
    return cost, inside.sum(axis=0)


def link_scores(cam_from_ref_link, xyz, frame, track, x, whiten, n_tracks: int, scale: float) -> LinkScores:
    """Every track's truncated cost on every link (module docstring).

    cam_from_ref_link: (F, L, 4, 4); xyz: (P, 3) the adjusted points (on their own links, NaN
    where none); frame, track: (n,) rows of the observations;
    x: (n, 2) normalized; whiten: (n, 2, 2); scale: noise sigma, px.
    """
    n_frames, n_links = cam_from_ref_link.shape[:2]
    xd = _dense(frame, track, x, (n_frames, n_tracks))
    wd = _dense(frame, track, whiten, (n_frames, n_tracks), fill=0.0)
    rays = np.concatenate([xd, np.ones(xd.shape[:2] + (1,))], axis=-1)
    seen = np.isfinite(xd[..., 0]).sum(axis=0)
    cost = np.full((n_tracks, n_links), np.inf)
    inliers = np.zeros((n_tracks, n_links), np.int64)
    points = np.full((n_tracks, n_links, 3), np.nan)
    # at the reference frame every link is where the reference coordinates are, so the
    # adjusted point is a start on every link; the linear triangulation is the other
    adjusted = np.where(np.isfinite(xyz), xyz, 0.0)
    # the tracks are independent: both starts go in one batch of 2 P tracks (half the calls,
    # which on these small arrays cost more than the arithmetic)
    x2, w2 = np.concatenate([xd, xd], axis=1), np.concatenate([wd, wd], axis=1)
    for link in range(n_links):
        poses = cam_from_ref_link[:, link]
        linear, _ = triangulate_tracks(rays, np.full(n_tracks, link), cam_from_ref_link)
        starts = np.concatenate([adjusted, np.where(np.isfinite(linear), linear, adjusted)])
        both = robust_points(poses, starts, x2, w2, scale)
        c_both, n_both = _truncated(poses, both, x2, w2, scale)
        for half in (slice(0, n_tracks), slice(n_tracks, 2 * n_tracks)):
            p, c, n_in = both[half], c_both[half], n_both[half]
            c = np.where(np.isfinite(c), c, np.inf)
            better = c < cost[:, link]
            cost[better, link], inliers[better, link], points[better, link] = c[better], n_in[better], p[better]
    return LinkScores(cost, inliers, seen, points)


def decide(scores: LinkScores, own: np.ndarray):
    """Each track's link after the scores, the tracks no link explains, and the ambiguous ones.

    own: (P,) the given link of each track (-1: none) -> link (P,), outlier (P,) bool,
    ambiguous (P,) bool: another link explains the track within RELABEL_MARGIN of its link. A
    track the adjustment has fitted pulls its link's motion towards it, so its own cost is
    too low: an ambiguous track is judged again after an adjustment without it.
    """
    n_tracks = len(own)
    rows = np.arange(n_tracks)
    safe = np.where(own >= 0, own, 0)
    own_cost = scores.cost[rows, safe]
    best = np.argmin(scores.cost, axis=1)
    best_cost = scores.cost[rows, best]
    move = (own >= 0) & (best != own) & (best_cost < RELABEL_RATIO * own_cost) & (best_cost < own_cost - RELABEL_MARGIN)
    link = np.where(move, best, own)
    chosen = np.where(link >= 0, link, 0)
    fits = scores.inliers[rows, chosen]
    outlier = (own >= 0) & (scores.seen > 0) & (fits < TRACK_INLIER_FRACTION * scores.seen)
    others = scores.cost.copy()
    others[rows, chosen] = np.inf
    ambiguous = (own >= 0) & ~outlier & (others.min(axis=1) < scores.cost[rows, chosen] + RELABEL_MARGIN)
    return link, outlier, ambiguous
