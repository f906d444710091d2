"""What a set of point tracks holds, and what it holds too little of for each method.

:func:`summarize` counts frames, tracks per link, observations and visibility per frame, and lists
the shortages that make a method fail or leave frames out (``artsfm validate`` prints it). It
reads nothing and prints nothing.

What the methods need (the thresholds are the estimators' own constants):

- every method: at least 2 frames (3 without a model, to find the topology from the motion), at
  least 2 links and at least ``MIN_TRACKS_PER_LINK`` (5) tracks on every link;
- ``opencv`` and ``ba`` (whose initialization is the same per-link step): every link's motion
  from the reference frame to frame t comes from the 5-point method, so a frame in which some link
  has fewer than 5 tracks seen both there and in the reference frame is left out;
- ``paper``: the structure step needs one such frame (every link with 5 tracks shared with the
  reference frame); the motion step (Eq. 26) needs, in every frame, ``6 + joints`` tracks shared
  with the reference frame and at least 1 of them on each joint's link or the links below it.
"""

from __future__ import annotations

import numpy as np

from .estimate.paper import MIN_TRACKS_PER_LINK
from .estimate.topology import MIN_FRAMES
from .estimate.two_view import MIN_POINTS
from .model import KinematicTree
from .observations import Observations


def summarize(observations: Observations, tree: KinematicTree | None = None, *, camera=None,
              reference_frame: int | None = None) -> dict:
    """A summary of ``observations`` (plain Python numbers, lists and dicts).

    tree: the model, if there is one (its links are counted even without tracks; without it the
        labelled links are); camera: if given, observations outside its image are counted;
    reference_frame: default the smallest frame.

    Returns a dict with

    - ``frames``: count, first, last, reference, gaps (frame indices missing between first and last)
    - ``tracks``: count, unlabelled (tracks without a link), observations (total)
    - ``links``: one dict per link: name, tracks, and per frame (``per_frame`` min/median/max of the
      tracks seen, ``frames_without``: frames where the link has fewer than 1 track)
    - ``observations_per_frame``: min/median/max; ``visibility``: min/median/max of the fraction of
      all tracks seen in a frame
    - ``outside_image`` (with a camera): observations outside the image
    - ``too_few``: the shortages, each a dict with ``check``, ``methods``, ``need``, ``links`` or
      ``frames`` (where it falls short), ``effect`` and ``fatal`` (no result with these methods)
    - ``ok``: no fatal shortage
    """
    frames, uv = observations.dense()
    seen = np.all(np.isfinite(uv), axis=-1)  # (F, P)
    n_frames, n_tracks = seen.shape
    names = list(tree.names) if tree is not None else list(observations.link_names)
    track_link = np.array([names.index(l) if l in names else -1 for l in observations.track_links], dtype=np.int64)
    if n_frames == 0:
        ref_row = None
    elif reference_frame is None:
        ref_row = 0
    else:
        hits = np.nonzero(frames == reference_frame)[0]
        ref_row = int(hits[0]) if len(hits) else None
    ref = None if ref_row is None else int(frames[ref_row])

    per_frame = seen.sum(axis=1)
    on_link = np.stack([seen[:, track_link == i].sum(axis=1) for i in range(len(names))], axis=1) \
        if names else np.zeros((n_frames, 0), dtype=np.int64)  # (F, L)
    if ref_row is not None:
        shared = seen & seen[ref_row]
        shared_link = np.stack([shared[:, track_link == i].sum(axis=1) for i in range(len(names))], axis=1) \
            if names else np.zeros((n_frames, 0), dtype=np.int64)
    else:
        shared, shared_link = None, None
    tracks_per_link = [int(np.sum(track_link == i)) for i in range(len(names))]

    links = [{
        "name": name,
        "tracks": tracks_per_link[i],
        "per_frame": _stats(on_link[:, i]),
        "frames_without": _frames(frames, on_link[:, i] < 1),
    } for i, name in enumerate(names)]
    summary = {
        "frames": {
            "count": int(n_frames),
            "first": int(frames[0]) if n_frames else None,
            "last": int(frames[-1]) if n_frames else None,
            "reference": ref,
            "gaps": int(frames[-1] - frames[0] + 1 - n_frames) if n_frames else 0,
        },
        "tracks": {"count": int(n_tracks), "unlabelled": int(np.sum(track_link < 0)),
                   "observations": int(seen.sum())},
        "links": links,
        "observations_per_frame": _stats(per_frame),
        "visibility": _stats(per_frame / n_tracks if n_tracks else np.zeros(n_frames)),
    }
    if camera is not None:
        u, v = observations.uv[:, 0], observations.uv[:, 1]
        outside = (u < -0.5) | (v < -0.5) | (u > camera.width - 0.5) | (v > camera.height - 0.5)
        summary["outside_image"] = int(np.sum(outside))

    too_few = []
    need_frames = 2 if tree is not None else MIN_FRAMES
    if n_frames < need_frames:
        too_few.append({
            "check": "frames", "methods": "all", "frames": [],
            "need": (f"at least {need_frames} frames" + ("" if tree is not None
                     else " without a model (to find the topology from the motion)")),
            "effect": f"{n_frames} observed: no reconstruction", "fatal": True})
    if len(names) < 2:
        too_few.append({
            "check": "links", "methods": "all", "links": names,
            "need": "at least 2 links (an articulated object)",
            "effect": f"{len(names)} labelled: no reconstruction", "fatal": True})
    short = [name for name, k in zip(names, tracks_per_link) if k < MIN_TRACKS_PER_LINK]
    # With a model, ba initializes a link through its joint from its parent (pipeline.check_inputs
    # says whether it has enough observations for that); only the base needs its own motion.
    through_joints = tree is not None and bool(names) and tracks_per_link[0] >= MIN_TRACKS_PER_LINK
    if short and not through_joints:
        too_few.append({
            "check": "tracks per link", "methods": "all", "links": short,
            "need": (f"at least {MIN_TRACKS_PER_LINK} tracks on every link" +
                     ("" if tree is not None else " without a model")),
            "effect": "no reconstruction", "fatal": True})
    elif short:
        too_few.append({
            "check": "tracks per link", "methods": "paper, opencv", "links": short,
            "need": f"at least {MIN_TRACKS_PER_LINK} tracks on every link (its own two-view motion)",
            "effect": "paper and opencv refuse these inputs; ba initializes such links through their joints",
            "fatal": False})
    own_motion = np.array([k >= MIN_TRACKS_PER_LINK for k in tracks_per_link]) if through_joints \
        else np.ones(len(names), bool)
    for i, name in enumerate(names):
        if links[i]["frames_without"] and tracks_per_link[i] >= MIN_TRACKS_PER_LINK:
            too_few.append({
                "check": "a link in a frame", "methods": "all", "links": [name],
                "frames": links[i]["frames_without"],
                "need": "at least 1 track of the link in the frame",
                "effect": ("opencv and ba leave these frames out; paper too unless a link below it "
                           "has a track there"),
                "fatal": False})
    if shared_link is not None and n_frames >= 2 and names:
        others = np.arange(n_frames) != ref_row
        weak = others & np.any(shared_link[:, own_motion] < MIN_POINTS, axis=1)
        if np.any(weak):
            fatal = not np.any(others & ~weak)
            too_few.append({
                "check": "per-link two-view motion", "methods": "opencv, ba; paper's structure step",
                "frames": _frames(frames, weak),
                "need": (f"at least {MIN_POINTS} tracks of every link seen in the frame and in the "
                         f"reference frame {ref} (5-point method)"),
                "effect": ("no frame has them: every method fails" if fatal else
                           "opencv and ba leave these frames out; paper cannot take them as structure frame"),
                "fatal": fatal})
        n_joints = len(names) - 1
        need = 6 + n_joints
        motion_short = others & (shared.sum(axis=1) < need)
        if tree is not None:
            for i in tree.joints:
                below = [d for d in range(len(tree)) if i in tree.path(d)]
                motion_short |= others & (shared_link[:, below].sum(axis=1) < 1)
        if np.any(motion_short):
            too_few.append({
                "check": "paper's motion step", "methods": "paper",
                "frames": _frames(frames, motion_short),
                "need": (f"at least {need} tracks (6 + {n_joints} joints) seen in the frame and in the "
                         f"reference frame {ref}, 1 of them on each joint's link or a link below it"),
                "effect": "paper leaves these frames out", "fatal": False})
    summary["too_few"] = too_few
    summary["ok"] = not any(item["fatal"] for item in too_few)
    return summary


def _stats(values) -> dict:
    values = np.asarray(values, dtype=np.float64)
    if len(values) == 0:
        return {"min": None, "median": None, "max": None}
    return {"min": _plain(values.min()), "median": _plain(np.median(values)), "max": _plain(values.max())}


def _plain(x: float):
    x = float(x)
    return int(x) if x.is_integer() else x


def _frames(frames: np.ndarray, mask: np.ndarray) -> list[int]:
    return [int(f) for f in frames[np.asarray(mask, dtype=bool)]]


def frame_ranges(frames) -> str:
    """Frame indices as compact ranges: [0, 1, 2, 3, 5, 7, 8, 9] -> '0-3, 5, 7-9'."""
    frames = [int(f) for f in frames]
    parts, start = [], None
    for k, f in enumerate(frames):
        if start is None:
            start = f
        if k + 1 == len(frames) or frames[k + 1] != f + 1:
            parts.append(str(start) if start == f else f"{start}-{f}")
            start = None
    return ", ".join(parts)
