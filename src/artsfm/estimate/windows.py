"""Sequences of short tracks initialized on a window of frames and extended from it.

A tracker follows a point for a while, not for the whole sequence. Where the tracks are short
against the sequence, each link's observations over all frames form a band, and the links'
rigid reconstructions over all frames (:mod:`.rigid`) fail on it: the affine factorization of a
band has many minima (tracks-mid seed 12, noise-free: from the usual starts one link's fit
ends at 50 times the cost the true shape's start reaches), and even at that cost the rotations
can be wrong (another link: rotations 170 deg off past the middle of the sequence). Over a window about as long as the tracks, most of them
are seen in most of its frames: the sequence is solved there first (:func:`start_window`, and
others spread over it, :func:`start_windows`), and each solution is extended a few frames at a
time on both sides (:func:`widened`), the new frames posed against it (:func:`extended`), and
each time adjusted over every frame it covers, new tracks triangulated on the way.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..camera import Camera
from ..errors import InputError
from ..observations import Observations
from ..result import Result
from .keyframes import interpolated
from .track_pose import track_pose_sequence

# Tracks are short where their median span is below this fraction of the sequence.
SHORT_TRACKS = 0.75
# The first window has at least this many frames (a joint's turn needs some motion to be seen).
MIN_WINDOW = 6


def track_spans(observations: Observations) -> np.ndarray:
    """(P,) frames from the first to the last observation of each track (rows of
    ``observations.frames``, both ends included; 0 for a track never observed)."""
    row = np.searchsorted(observations.frames, observations.frame)
    n = len(observations.track_ids)
    first = np.full(n, np.iinfo(np.int64).max)
    last = np.full(n, -1)
    np.minimum.at(first, observations.track, row)
    np.maximum.at(last, observations.track, row)
    return np.where(last >= 0, last - first + 1, 0)


def start_window(observations: Observations, reference_frame: int) -> np.ndarray | None:
    """(F,) bool: the frames to solve first, or None where the tracks are not short against the
    sequence (median span at least SHORT_TRACKS of it) or a window would hold every frame.

    The window is as long as the median span (at least MIN_WINDOW frames), contains the reference
    frame and, among such placements, holds the most observations.
    """
    frames = observations.frames
    spans = track_spans(observations)
    span = int(np.median(spans[spans > 0])) if np.any(spans > 0) else 0
    length = max(span, MIN_WINDOW)
    if span >= SHORT_TRACKS * len(frames) or length >= len(frames):
        return None
    ref = int(np.searchsorted(frames, reference_frame))
    counts = np.bincount(np.searchsorted(frames, observations.frame), minlength=len(frames))
    window_sums = np.convolve(counts, np.ones(length, np.int64), mode="valid")  # (F - length + 1,)
    starts = np.arange(max(0, ref - length + 1), min(ref, len(frames) - length) + 1)
    first = int(starts[np.argmax(window_sums[starts])])
    out = np.zeros(len(frames), bool)
    out[first:first + length] = True
    return out


# Windows solved at most (:func:`start_windows`): the one at the reference frame and others spread
# over the sequence. Traced with b4aab53's extension on tracks-mid seeds 0, 2, 10, 13, 20, 21,
# 30, 45, 54, 85, 89 and 92 (failed or gross from the reference's window alone), the cheapest of
# five windows' extended fits mended 0, 10, 20, 30, 45, 89 and 92 (seed 20: 0.60 against 9.2
# times the bound); of three (first, middle, last) only 10, 30, 45, 89 and 92. (With the
# extension as it is now, 0 and 30 stay gross: 7.4 and 15.2.)
WINDOWS = 5


def start_windows(observations: Observations, reference_frame: int, most: int = WINDOWS) -> list[np.ndarray]:
    """[(F,) bool, ...]: :func:`start_window` first, then the other windows of its length of
    ``most`` spread evenly over the sequence, the one nearest to it replaced by it (distinct
    placements, at most ``most``); [] where it is None.

    One window can fail where another does not: its motion is small, or its few tracks of a
    link fit a wrong basin as well as the right one, and its extension over the sequence keeps
    that basin (tracks-mid seed 85: a joint turning 34-38 deg inside the first window held
    rigid there, 21 times the bound; from the last window 2.1).
    """
    first = start_window(observations, reference_frame)
    if first is None:
        return []
    n_frames, length = len(first), int(first.sum())
    spread = np.round(np.linspace(0, n_frames - length, most)).astype(int)
    own = int(np.argmax(first))
    spread[np.argmin(np.abs(spread - own))] = own
    starts = [own] + [int(s) for s in np.unique(spread) if s != own]
    out = []
    for s in starts:
        window = np.zeros(n_frames, bool)
        window[s:s + length] = True
        out.append(window)
    return out


def widened(covered: np.ndarray, step: int) -> np.ndarray:
    """(F,) bool: the contiguous frames ``covered`` (F,) and ``step`` more on each side."""
    rows = np.nonzero(covered)[0]
    out = np.zeros_like(covered)
    out[max(0, rows[0] - step):rows[-1] + step + 1] = True
    return out


def extension_step(window: np.ndarray) -> int:
    """Frames added on each side per extension: a third of the window, so that most tracks seen
    in the new frames are already reconstructed (at least 2)."""
    return max(2, int(window.sum()) // 3)


def extended(result: Result, observations: Observations, camera: Camera) -> Result:
    """``result`` over every frame of ``observations``: each frame before its first solved frame
    or after its last is posed against it by articulated PnP (:func:`.track_pose.track_pose_sequence`,
    outwards from the solved frames, each started from the one before); a frame PnP does not
    solve, an angle it does not determine and a frame between solved ones take the values of
    :func:`.keyframes.interpolated` (the nearest solved frame's beyond the ends).

    The new frames' tracks are mostly ones the result has points for, but their motion is not
    the nearest frame's: started there, the adjustment can take the new frames' turns for
    outliers or fit them in a wrong basin (tracks-mid seed 8: angle RMSE 2.9 times the bound
    from the nearest frames' values, 0.8 times from PnP).
    """
    frames = observations.frames
    out = interpolated(result, frames)
    rot, trans, angles = out.base_rotation.copy(), out.base_translation.copy(), out.angles.copy()
    for side in (np.nonzero(frames < result.frames[0])[0][::-1], np.nonzero(frames > result.frames[-1])[0]):
        if not len(side):
            continue
        try:
            poses = track_pose_sequence(result, observations, camera, frames[side])
        except InputError:  # the result holds too little to pose a frame against
            return out
        for row, pose in zip(side, poses):
            if pose.ok and np.isfinite(pose.base_rotation).all():
                rot[row], trans[row] = pose.base_rotation, pose.base_translation
                angles[row] = np.where(np.isfinite(pose.angles), pose.angles, angles[row])
    return replace(out, base_rotation=rot, base_translation=trans, angles=angles)
