"""Points on links from their rays in several frames, given every link's pose in every frame."""

from __future__ import annotations

import numpy as np


def triangulate_tracks(rays, track_link, cam_from_ref_link, min_views: int = 2):
    """Linear multi-view triangulation of every track in reference coordinates.

    rays: (F, P, 3) homogeneous normalized rays (x/z, y/z, 1), NaN where unobserved
    track_link: (P,) link index of each track (-1: not on a known link)
    cam_from_ref_link: (F, L, 4, 4) pose of each link in each frame (NaN rows for unsolved frames;
        rigid motions: the normal equations below take the rotations as orthonormal)
    returns: points (P, 3) with NaN where it is not determined, and condition (P,) the ratio of the
        largest to the smallest singular value of the normal matrix (inf where undetermined)

    Each view contributes ``[x]x (R X + T) = 0`` (the 3D point lies on the ray); the rays are
    unit-normalized so each view weighs the same.
    """
    n_frames, n_tracks, _ = rays.shape
    ok_link = track_link >= 0
    link = np.where(ok_link, track_link, 0)
    posed = np.isfinite(cam_from_ref_link[..., :3, :]).all(axis=(-2, -1))  # (F, L)
    seen = np.all(np.isfinite(rays), axis=-1) & posed[:, link] & ok_link[None, :]
    unit = np.where(seen[..., None], rays, 0.0)
    unit = unit / np.maximum(np.linalg.norm(unit, axis=-1, keepdims=True), 1e-300)
    rot = np.where(posed[..., None, None], cam_from_ref_link[..., :3, :3], 0.0)
    trans = np.where(posed[..., None], cam_from_ref_link[..., :3, 3], 0.0)
    back = np.einsum("flji,flj->fli", rot, trans)  # R^T T
    # A view's rows s (R X + T) with s = [u]x and a unit ray u: since s^T s = I - u u^T and R is
    # a rotation, its normal matrix is I - v v^T with v = R^T u, and its right-hand side
    # -(R^T T - v (u.T)): 3-vectors per view, one batched product per link
    v = np.zeros_like(unit)
    along = np.zeros((n_frames, n_tracks))
    atb = np.zeros((n_tracks, 3))
    for k in np.unique(link[ok_link]):
        on = link == k
        v[:, on] = unit[:, on] @ rot[:, k]
        along[:, on] = (unit[:, on] @ trans[:, k, :, None])[..., 0]
        atb[on] = -(seen[:, on].T.astype(np.float64) @ back[:, k])
    vt = np.ascontiguousarray(np.swapaxes(v, 0, 1))  # (P, F, 3)
    ata = seen.sum(axis=0)[:, None, None] * np.eye(3) - np.swapaxes(vt, 1, 2) @ vt
    atb += np.einsum("fpi,fp->pi", v, along)
    sv = np.linalg.svd(ata, compute_uv=False)
    with np.errstate(divide="ignore", invalid="ignore"):
        condition = np.where(sv[:, 2] > 0, sv[:, 0] / sv[:, 2], np.inf)
    enough = (seen.sum(axis=0) >= min_views) & np.isfinite(condition) & (condition < 1e12)
    points = np.full((n_tracks, 3), np.nan)
    if np.any(enough):
        points[enough] = np.linalg.solve(ata[enough], atb[enough][..., None])[..., 0]
    return points, np.where(enough, condition, np.inf)
