"""Initial values from the tracks alone: per-link two-view motions and joints in closed form."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import so3
from .two_view import relative_motions

# Rotation angles below this are rounding, not motion.
ROUNDING_RAD = 1e-9


@dataclass(frozen=True)
class LinkMotions:
    """Each link's rigid motion from the reference frame to every frame, estimated alone.

    rotation: (F, L, 3, 3), translation: (F, L, 3) unit length (scale unknown), NaN where not ok
    ok: (F, L) bool; common: (F, L) number of tracks seen in both frames
    reason: (F, L) why a motion failed ("" where ok)
    noise: (F, L) image noise estimated from the fit, normalized units (NaN where unknown)
    """

    rotation: np.ndarray
    translation: np.ndarray
    ok: np.ndarray
    common: np.ndarray
    reason: np.ndarray
    noise: np.ndarray


def per_link_motions(rays, track_link, n_links: int, ref: int, threshold: float) -> LinkMotions:
    """OpenCV 5-point motion of every link between frame row ``ref`` and every other frame.

    rays: (F, P, 3) normalized rays, NaN where unobserved; track_link: (P,) link index or -1
    threshold: inlier distance in normalized units
    """
    n_frames = rays.shape[0]
    rotation = np.full((n_frames, n_links, 3, 3), np.nan)
    translation = np.full((n_frames, n_links, 3), np.nan)
    ok = np.zeros((n_frames, n_links), bool)
    common = np.zeros((n_frames, n_links), np.int64)
    reason = np.full((n_frames, n_links), "", dtype=object)
    noise = np.full((n_frames, n_links), np.nan)
    seen = np.all(np.isfinite(rays), axis=-1)
    rotation[ref] = np.eye(3)
    ok[ref] = True
    both = seen[ref][None, :, None] & seen[:, :, None] & (track_link[:, None] == np.arange(n_links))  # (F, P, L)
    common[:] = both.sum(axis=1)
    pairs = [(f, link) for link in range(n_links) for f in range(n_frames) if f != ref]
    found = relative_motions([(rays[ref, both[f, :, link], :2], rays[f, both[f, :, link], :2], f) for f, link in pairs],
                             threshold)  # one batch for every polish
    for (f, link), motion in zip(pairs, found):
        ok[f, link] = motion.ok
        reason[f, link] = motion.reason
        noise[f, link] = motion.noise
        if motion.ok:
            rotation[f, link] = motion.rotation
            translation[f, link] = motion.translation
    return LinkMotions(rotation, translation, ok, common, reason, noise)


def mean_rotation_axis(rotations) -> np.ndarray | None:
    """Angle-weighted mean rotation axis of rotations about (nearly) one axis.

    rotations: (F, 3, 3) -> (3,) unit, or None if none of them rotates beyond rounding. With
    noisy motions a joint that did not move gets an axis fitted to the noise: the per-link
    baseline cannot tell the two apart.

    The axis is the principal direction of ``sum theta n n^T``, which ignores the sign ambiguity
    of each (n, theta); the sign is then chosen so that the angles are mostly positive.
    """
    w = so3.log(rotations)  # (F, 3)
    theta = np.linalg.norm(w, axis=-1)
    if not np.any(theta > ROUNDING_RAD):
        return None
    weighted = w[theta > 0.0] / np.sqrt(theta[theta > 0.0])[:, None]
    axis = np.linalg.eigh(weighted.T @ weighted)[1][:, -1]
    return -axis if np.sum(w @ axis) < 0.0 else axis


def signed_angle(rotation, axis) -> np.ndarray:
    """Angle of the rotation about ``axis`` closest to ``rotation``.

    rotation: (..., 3, 3), axis: (..., 3) unit -> (...)
    """
    rotation = np.asarray(rotation, dtype=np.float64)
    axis = np.asarray(axis, dtype=np.float64)
    sin = np.einsum("...i,...i->...", axis, so3.vee(rotation))
    along = np.einsum("...i,...ij,...j->...", axis, rotation, axis)
    cos = 0.5 * (np.trace(rotation, axis1=-2, axis2=-1) - along)
    return np.arctan2(sin, cos)


def joint_from_two_motions(rot_parent, t_parent, rot_child, t_child):
    """A point on the joint line and the translation scales of the two links, in closed form.

    rot_parent, rot_child: (3, 3); t_parent, t_child: (3,) unit translations of the two links.
    The joint point moves with both links: ``(R_p - R_c) q = b t_c - a t_p``. With ``q`` across
    the axis this homogeneous system in (q, a, b) has a one-dimensional solution; it is returned
    with unit norm and the sign that makes the larger of a, b positive (either link may barely
    translate, so neither scale can be the unit).
    returns: axis (3,) unit in reference coordinates, q (3,), a, b, ok (False where degenerate)
    """
    axis, angle = so3.axis_angle(rot_parent.T @ rot_child)
    if not np.isfinite(angle) or angle < 1e-6:
        return np.full(3, np.nan), np.full(3, np.nan), np.nan, np.nan, False
    basis = np.linalg.svd(axis[None, :])[2][1:].T  # (3, 2) orthonormal, across the axis
    m = np.column_stack([(rot_parent - rot_child) @ basis, t_parent, -t_child])
    null = np.linalg.svd(m)[2][-1]
    null = null * np.sign(null[2] if abs(null[2]) > abs(null[3]) else null[3])
    return axis, basis @ null[:2], float(null[2]), float(null[3]), True


def noise_px(motions: LinkMotions, camera) -> float:
    """Image noise seen by the per-link fits, pixels per coordinate (independent of any joint)."""
    noise = motions.noise[np.isfinite(motions.noise)]
    return float(np.median(noise) * camera.pixel_scale) if noise.size else float("nan")
