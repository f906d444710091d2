"""Long sequences initialized on keyframes: the frames chosen, and a solution on them carried to
every frame.

The starts of the bundle adjustment (the links' rigid fits, the mirror search and its short
adjustments, the full adjustments of the best starts) cost about as much per frame as the final
adjustment does, many times over. Which basin the solution is in is decided by the whole motion,
not by every frame of it: a solution on keyframes spread evenly over the sequence, carried to
the frames between them (:func:`interpolated`), starts the adjustment over all frames at its
minimum but for the frames' small differences from their neighbours, and that adjustment is the
maximum-likelihood one over every frame.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..geometry import so3
from ..observations import Observations
from ..result import Result


def select_keyframes(frames: np.ndarray, reference_frame: int, count: int) -> np.ndarray:
    """(F,) bool: ``count`` frames spread evenly over ``frames`` (F,) (sorted), the first, the last
    and the reference among them (count + 1 where the reference is not on the spread)."""
    n = len(frames)
    keep = np.zeros(n, bool)
    keep[np.round(np.linspace(0, n - 1, min(count, n))).astype(np.int64)] = True
    keep[np.searchsorted(frames, reference_frame)] = True
    return keep


def in_frames(observations: Observations, frames: np.ndarray) -> Observations:
    """The observations of ``frames`` (k,) only; every track kept (those not seen have no rows)."""
    keep = np.isin(observations.frame, frames)
    return observations.subset(keep)


def interpolated(result: Result, frames: np.ndarray) -> Result:
    """``result`` over all of ``frames`` (F,): each frame between two solved ones gets their
    base poses and joint angles interpolated at its place in the sequence (the rotation along
    the geodesic, translation and angles linearly; an angle not seen in one of the two, the
    other's), and a frame before the first or after the last solved one that frame's values.

    Smooth motion is close to linear between near frames; where it is not, the adjustment that
    follows starts those frames from a neighbour's pose, as it starts any frame it has none for.
    """
    frames = np.asarray(frames, dtype=np.int64)
    known = np.asarray(result.frames, dtype=np.int64)
    after = np.clip(np.searchsorted(known, frames), 1, len(known) - 1) if len(known) > 1 else np.zeros(len(frames), int)
    before = np.maximum(after - 1, 0)
    span = (known[after] - known[before]).astype(float)
    with np.errstate(invalid="ignore", divide="ignore"):
        w = np.clip(np.where(span > 0, (frames - known[before]) / span, 0.0), 0.0, 1.0)
    r0, r1 = result.base_rotation[before], result.base_rotation[after]
    rot = r0 @ so3.exp(w[:, None] * so3.log(np.swapaxes(r0, 1, 2) @ r1))
    trans = (1 - w[:, None]) * result.base_translation[before] + w[:, None] * result.base_translation[after]
    a0, a1 = result.angles[before], result.angles[after]
    a0, a1 = np.where(np.isfinite(a0), a0, a1), np.where(np.isfinite(a1), a1, a0)
    angles = np.nan_to_num((1 - w[:, None]) * a0 + w[:, None] * a1)  # seen in neither: no turn to start from
    return replace(result, frames=frames, base_rotation=rot, base_translation=trans, angles=angles, angles_std=None)
