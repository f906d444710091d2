"""Growing a solution over the tracks and frames its start left out.

A tracker's tracks start and end mid-sequence, so the closed-form starts hold only the frames
that enough of the tracks they reconstruct reach, and the adjustment only the tracks seen there.
The solution is grown as incremental structure from motion grows one: every track seen in two
solved frames is triangulated robustly on its link's motion, or where it does not fit there on
the motion of the link it fits (a wrongly labelled track the start left out, :func:`with_new_tracks`), the frames
that then see enough reconstructed tracks enter the next adjustment from their nearest solved
neighbour (:func:`.bundle_fit._prepare`), and the whole is adjusted again, until neither grows.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..camera import Camera
from ..model import KinematicTree
from ..observations import Observations
from ..result import Result
from .track_labels import point_residuals, robust_points
from .triangulate import triangulate_tracks


def with_new_tracks(result: Result, observations: Observations, camera: Camera, tree: KinematicTree,
                    noise_px: float, exclude=()) -> tuple[Result, int, tuple[str, ...]]:
    """The result with a point for every track it lacks that two of its frames see (robust
    triangulation), how many were added, and the ids of those that fit no link.

    exclude: track ids not to add (those the adjustment left out on purpose). A point fits a
    link where at least two of its observations in solved frames fit within 3 noise sigmas of
    its triangulation on that link's motion (one from outliers does not) and it is in front of
    the camera in all of them. A track is added on its labelled link where it fits there, else
    on the link where it fits with the most observations inside (seen in at least three solved
    frames: two views fit about any motion), the point's link in the result then its new label.
    """
    have = set(result.point_tracks) | set(exclude)
    new = np.array([t not in have for t in observations.track_ids])
    in_result = np.isin(observations.frame, result.frames)
    counts = np.bincount(observations.track[in_result], minlength=len(new))
    candidates = new & (counts >= 2)
    links = tree.link_indices(observations.track_links)
    candidates &= links >= 0
    if not candidates.any():
        return result, 0, ()
    tracks = np.nonzero(candidates)[0]
    points, inside = points_on_links(result, observations, camera, tree, tracks, noise_px)
    own = inside[links[tracks], np.arange(len(tracks))] > 0
    other = np.argmax(inside, axis=0)
    moved = ~own & (inside[other, np.arange(len(tracks))] >= 3)
    fits = own | moved
    chosen = np.where(own, links[tracks], other)
    unexplained = tuple(observations.track_ids[t] for t in tracks[~fits])
    added = tracks[fits]
    if not len(added):
        return result, 0, unexplained
    grown = with_points(result, [observations.track_ids[t] for t in added], chosen[fits],
                        points[chosen[fits], np.nonzero(fits)[0]])
    return grown, len(added), unexplained


def with_points(result: Result, track_ids, links: np.ndarray, xyz: np.ndarray) -> Result:
    """``result`` with points xyz (K, 3) for the tracks ``track_ids`` (K,) on ``links`` (K,) added."""
    return replace(result, point_tracks=tuple(result.point_tracks) + tuple(track_ids),
                   point_links=np.concatenate([np.asarray(result.point_links, np.int64), links]),
                   points=np.concatenate([np.asarray(result.points).reshape(-1, 3), xyz]))


def points_on_links(result: Result, observations: Observations, camera: Camera, tree: KinematicTree,
                    tracks: np.ndarray, noise_px: float, again_in_front: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """The robust triangulation of each of ``tracks`` (T,) (indices into the observations'
    tracks) on each link's motion in ``result``, from its observations in the result's frames:
    points (L, T, 3) (NaN where undetermined) and inside (L, T), how many observations fit
    within 3 noise sigmas (0 where fewer than two do or the point is behind a camera).

    again_in_front: where the triangulation is behind a camera or undetermined, start it again
    on its first ray at the solution's median depth, and take that where it is in front. Rays
    without parallax (a static link's, seen by a fixed camera) hold the point anywhere along
    them, and their linear triangulation is as often behind the camera as in front: the cost
    of such a track on the motion is that of a point in front (static-base seed 170: a base
    track put behind the camera charged the better fit 137 instead of about 36, and it lost;
    :func:`.bundle_select._compared_costs`).
    Not for growing a solution (:func:`with_new_tracks`): a wrongly labelled track started
    again on its label's link fits two of its observations there, enough to be added to it
    (outliers seed 194: 1.32 -> 4.82 times the bound, a joint left undetermined)."""
    in_result = np.isin(observations.frame, result.frames)
    rows = in_result & np.isin(observations.track, tracks)
    frame_row = np.searchsorted(result.frames, observations.frame[rows])
    column = np.searchsorted(tracks, observations.track[rows])
    x = np.full((len(result.frames), len(tracks), 2), np.nan)
    x[frame_row, column] = camera.normalized_from_pixels(observations.uv[rows])
    whiten = np.zeros(x.shape[:2] + (2, 2))
    whiten[frame_row, column] = camera.pixels_from_normalized_jacobian(x[frame_row, column])
    rays = np.concatenate([x, np.ones(x.shape[:2] + (1,))], axis=-1)
    cam_from_ref_link = result.link_poses()
    seen = np.isfinite(x[..., 0])
    depth = _median_depth(result, cam_from_ref_link) if again_in_front else None
    points = np.full((len(tree), len(tracks), 3), np.nan)
    inside = np.zeros((len(tree), len(tracks)), np.int64)
    for link in range(len(tree)):
        poses = cam_from_ref_link[:, link]
        linear, _ = triangulate_tracks(rays, np.zeros(len(tracks), np.int64), poses[:, None])
        xyz = robust_points(poses, np.where(np.isfinite(linear), linear, 0.0), x, whiten, noise_px)
        error, behind = _errors(poses, xyz, x, whiten, seen)
        again = (behind | ~np.isfinite(xyz).all(axis=1)) & again_in_front
        if again.any():
            retry = robust_points(poses, _on_first_rays(poses, rays, seen, depth), x, whiten, noise_px)
            retry_error, retry_behind = _errors(poses, retry, x, whiten, seen)
            better = again & ~retry_behind & np.isfinite(retry).all(axis=1)
            xyz = np.where(better[:, None], retry, xyz)
            error = np.where(better, retry_error, error)
            behind = np.where(better, False, behind)
        count = (seen & (np.nan_to_num(error, nan=np.inf) < 3.0 * noise_px)).sum(axis=0)
        inside[link] = np.where((count >= 2) & ~behind & np.isfinite(xyz).all(axis=1), count, 0)
        points[link] = xyz
    return points, inside


def _errors(cam_from_link, xyz, x, whiten, seen):
    """Pixel errors (F, P) of points xyz (P, 3) on poses (F, 4, 4), and (P,) whether a frame
    that sees the point (seen (F, P)) has it behind the camera."""
    r, _ = point_residuals(cam_from_link, xyz, x, whiten, jacobian=False)
    error = np.linalg.norm(r, axis=-1)
    return error, (seen & ~np.isfinite(error)).any(axis=0)


def _median_depth(result: Result, cam_from_ref_link) -> float:
    """The median camera depth of the result's points over its frames (1 where it has none in front)."""
    links = np.asarray(result.point_links, np.int64)
    points = np.asarray(result.points, float).reshape(-1, 3)
    if not len(points):
        return 1.0
    third_row = cam_from_ref_link[:, links][..., 2, :]  # (F, P, 4): the depth of a point
    z = np.einsum("fpj,pj->fp", third_row[..., :3], points) + third_row[..., 3]
    z = z[np.isfinite(z) & (z > 0)]
    return float(np.median(z)) if len(z) else 1.0


def _on_first_rays(cam_from_link, rays, seen, depth: float):
    """(P, 3) the point of each track on its ray in the first frame that sees it, at ``depth``
    in that camera, in link coordinates (0 where none sees it). cam_from_link: (F, 4, 4);
    rays: (F, P, 3) homogeneous normalized; seen: (F, P)."""
    first = np.argmax(seen, axis=0)
    ray = np.nan_to_num(rays[first, np.arange(rays.shape[1])])
    pose = np.nan_to_num(cam_from_link[first])
    # X = R^T (d ray - T)
    return np.einsum("pji,pj->pi", pose[:, :3, :3], depth * ray - pose[:, :3, 3])
