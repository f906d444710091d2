"""Points on links from their rays in several frames, given every link's pose in every frame."""

from __future__ import annotations

import numpy as np

from ..geometry import so3


def triangulate_tracks(rays, track_link, cam_from_ref_link, min_views: int = 2):
    """Linear multi-view triangulation of every track in reference coordinates.

    rays: (F, P, 3) homogeneous normalized rays (x/z, y/z, 1), NaN where unobserved
    track_link: (P,) link index of each track (-1: not on a known link)
    cam_from_ref_link: (F, L, 4, 4) pose of each link in each frame (NaN rows for unsolved frames)
    returns: points (P, 3) with NaN where it is not determined, and condition (P,) the ratio of the
        largest to the smallest singular value of the normal matrix (inf where undetermined)

    Each view contributes ``[x]x (R X + T) = 0`` (the 3D point lies on the ray); the rays are
    unit-normalized so each view weighs the same.
    """
    n_frames, n_tracks, _ = rays.shape
    ok_link = track_link >= 0
    link = np.where(ok_link, track_link, 0)
    g = cam_from_ref_link[:, link]  # (F, P, 4, 4)
    seen = np.all(np.isfinite(rays), axis=-1) & np.all(np.isfinite(g[..., :3, :]), axis=(-2, -1))
    seen &= ok_link[None, :]
    unit = np.where(seen[..., None], rays, 0.0)
    unit = unit / np.maximum(np.linalg.norm(unit, axis=-1, keepdims=True), 1e-300)
    s = so3.skew(unit)  # (F, P, 3, 3)
    r = np.where(seen[..., None, None], g[..., :3, :3], 0.0)
    t = np.where(seen[..., None], g[..., :3, 3], 0.0)
    a = s @ r
    b = -np.einsum("fpij,fpj->fpi", s, t)
    ata = np.einsum("fpki,fpkj->pij", a, a)
    atb = np.einsum("fpki,fpk->pi", a, b)
    sv = np.linalg.svd(ata, compute_uv=False)
    with np.errstate(divide="ignore", invalid="ignore"):
        condition = np.where(sv[:, 2] > 0, sv[:, 0] / sv[:, 2], np.inf)
    enough = (seen.sum(axis=0) >= min_views) & np.isfinite(condition) & (condition < 1e12)
    points = np.full((n_tracks, 3), np.nan)
    if np.any(enough):
        points[enough] = np.linalg.solve(ata[enough], atb[enough][..., None])[..., 0]
    return points, np.where(enough, condition, np.inf)
