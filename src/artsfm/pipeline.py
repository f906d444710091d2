"""reconstruct(observations, camera, model, method) -> Result: checks, topology, estimator."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from .camera import Camera
from .errors import InputError
from .estimate.baseline import reconstruct_per_link_opencv
from .estimate.bundle import BundleOptions, reconstruct_ba
from .estimate.init import per_link_motions
from .estimate.paper import MIN_TRACKS_PER_LINK, PaperOptions, reconstruct_paper
from .estimate.topology import MIN_FRAMES, infer_tree
from .model import KinematicTree
from .observations import Observations
from .result import Result

METHODS = ("paper", "ba", "opencv")


def check_inputs(observations: Observations, tree: KinematicTree | None, reference_frame: int | None,
                 source: str = "observations", method: str | None = None) -> None:
    """Raise InputError where the observations cannot support a reconstruction.

    source: name of the observations (a file name) for the messages
    method: the estimator the inputs are for; None: whether any can run (the rules of "ba")

    Tracks per link: "paper" and "opencv" estimate every link's motion from its own tracks and
    need ``MIN_TRACKS_PER_LINK`` (5, two-view geometry) on every link; so does any method
    when the topology is found from the motion (no model). "ba" with a model needs them on the
    base only (its motion starts the initialization); every other link is initialized through
    its joint from its parent and needs at least 1 track, seen in the reference frame, with
    at least as many observed coordinates (2 per observation) as its unknowns: 4 for the joint
    line, an angle per frame it is seen in besides the reference, and 3 per track.
    """
    frames = observations.frames
    if len(frames) < 2:
        raise InputError(source, None, f"{len(frames)} frame(s) observed; need at least 2")
    if reference_frame is not None and reference_frame not in frames:
        raise InputError(source, "--reference-frame",
                         f"frame {reference_frame} is not observed; frames run from {frames[0]} to {frames[-1]}")
    names = tree.names if tree is not None else observations.link_names
    if len(names) < 2:
        raise InputError(source, "link", f"tracks are labelled with {len(names)} link(s); an articulated object needs at least 2")
    if tree is None and len(frames) < MIN_FRAMES:
        raise InputError(source, None, f"without a model the topology is found from the motion and needs "
                                       f"{MIN_FRAMES} frames, {len(frames)} observed; give a model file")
    links = np.array(observations.track_links, dtype=object)
    per_link = tree is None or method in ("paper", "opencv")
    for k, name in enumerate(names):
        have = int(np.sum(links == name))
        if per_link and have < MIN_TRACKS_PER_LINK:
            why = " (the topology is found from every link's own motion; give a model file for fewer)" if tree is None else ""
            raise InputError(source, f"link '{name}'", f"has {have} tracks; needs at least {MIN_TRACKS_PER_LINK}{why}")
        if per_link:
            continue
        if k == 0 and have < MIN_TRACKS_PER_LINK:
            raise InputError(source, f"link '{name}'",
                             f"has {have} tracks; the base needs at least {MIN_TRACKS_PER_LINK} "
                             f"(its own motion starts the initialization)")
        if k > 0 and have < MIN_TRACKS_PER_LINK:  # no motion of its own: through its joint
            _check_joint_link(observations, links == name, name, reference_frame, source)


def _check_joint_link(observations: Observations, on_link, name: str, reference_frame: int | None,
                      source: str) -> None:
    """A non-base link for "ba": enough observations for its joint, angles and points."""
    where = f"link '{name}'"
    if not on_link.any():
        raise InputError(source, where, "has 0 tracks; needs at least 1")
    ref = observations.frames[0] if reference_frame is None else reference_frame
    rows = on_link[observations.track]
    in_ref = np.unique(observations.track[rows & (observations.frame == ref)])
    if len(in_ref) == 0:
        raise InputError(source, where, f"has {int(on_link.sum())} track(s), none seen in the reference frame "
                                        f"{ref}; needs at least 1 there")
    used = rows & np.isin(observations.track, in_ref)
    n_obs = int(used.sum())
    n_frames = len(np.unique(observations.frame[used]))
    unknowns = 4 + (n_frames - 1) + 3 * len(in_ref)
    if 2 * n_obs < unknowns:
        raise InputError(source, where,
                         f"has {len(in_ref)} track(s) seen in the reference frame, observed {n_obs} times in "
                         f"{n_frames} frames: {2 * n_obs} coordinates for {unknowns} unknowns (joint 4, "
                         f"angles {n_frames - 1}, points {3 * len(in_ref)}); needs more frames or tracks")


def topology_from_data(observations: Observations, camera: Camera, reference_frame: int | None) -> KinematicTree:
    """The kinematic tree of the labelled links, from their motions (:mod:`.estimate.topology`)."""
    frames, uv = observations.dense()
    ref = 0 if reference_frame is None else int(np.searchsorted(frames, reference_frame))
    names = list(observations.link_names)
    track_link = np.array([names.index(l) if l is not None else -1 for l in observations.track_links])
    motions = per_link_motions(camera.rays_from_pixels(uv), track_link, len(names), ref, 3.0 / camera.pixel_scale)
    tree, _ = infer_tree(motions, names, np.bincount(track_link[track_link >= 0], minlength=len(names)))
    return tree


def reconstruct(observations: Observations, camera: Camera, tree: KinematicTree | None = None,
                method: str = "ba", reference_frame: int | None = None, *,
                structure_frame: int | None = None, source: str = "observations", thorough: bool = False,
                progress: Callable[[str, float | None], None] | None = None) -> Result:
    """Joints, motion and points of an articulated object seen by one calibrated camera.

    observations: tracks with link labels; tree: the kinematic tree (None: found from the data)
    method: "ba" (bundle adjustment over all frames, the default), "paper" (Zhang & Liu) or
        "opencv" (each link alone, the baseline)
    reference_frame: default the smallest observed frame
    thorough: ba only: the top-down starts in every search too (``BundleOptions.top_down``),
        which mends some wrong basins at several times the CPU
    progress: called as ``progress(stage, fraction)`` at the stage boundaries ("checking inputs",
        "topology from the motion", "estimating (METHOD)"); fraction is the part of the stage done
        (0 to 1), or None for a stage just begun whose length is unknown
    Raises InputError for inputs that cannot be used; an estimation that fails returns a Result
    with status "failed" and the reason in ``message``.
    """
    report = progress or (lambda stage, fraction: None)
    if method not in METHODS:
        raise InputError("--method", None, f"unknown method '{method}'; choose one of {', '.join(METHODS)}")
    if thorough and method != "ba":
        raise InputError("--thorough", None, f"applies to --method ba only, not to '{method}'")
    report("checking inputs", 0.0)
    check_inputs(observations, tree, reference_frame, source, method)
    if structure_frame is not None and structure_frame not in observations.frames:
        raise InputError(source, "--structure-frame", f"frame {structure_frame} is not observed")
    report("checking inputs", 1.0)
    inferred = tree is None
    if inferred:
        report("topology from the motion", None)
        tree = topology_from_data(observations, camera, reference_frame)
        report("topology from the motion", 1.0)
    # The estimators report nothing of their own yet: one stage of unknown length.
    report(f"estimating ({method})", None)
    if method == "paper":
        result = reconstruct_paper(observations, camera, tree, reference_frame, PaperOptions(structure_frame=structure_frame))
    elif method == "ba":
        result = reconstruct_ba(observations, camera, tree, reference_frame, BundleOptions(top_down=thorough))
    else:
        result = reconstruct_per_link_opencv(observations, camera, tree, reference_frame)
    result.diagnostics["topology"] = "from the data" if inferred else "from the model"
    report(f"estimating ({method})", 1.0)
    return result
