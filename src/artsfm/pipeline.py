"""reconstruct(observations, camera, model, method) -> Result: checks, topology, estimator."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from .camera import Camera
from .errors import InputError
from .estimate.baseline import reconstruct_per_link_opencv
from .estimate.bundle import reconstruct_ba
from .estimate.init import per_link_motions
from .estimate.paper import MIN_TRACKS_PER_LINK, PaperOptions, reconstruct_paper
from .estimate.topology import MIN_FRAMES, infer_tree
from .model import KinematicTree
from .observations import Observations
from .result import Result

METHODS = ("paper", "ba", "opencv")


def check_inputs(observations: Observations, tree: KinematicTree | None, reference_frame: int | None,
                 source: str = "observations") -> None:
    """Raise InputError where the observations cannot support a reconstruction.

    source: name of the observations (a file name) for the messages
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
    for name in names:
        have = int(np.sum([l == name for l in observations.track_links]))
        if have < MIN_TRACKS_PER_LINK:
            raise InputError(source, f"link '{name}'", f"has {have} tracks; needs at least {MIN_TRACKS_PER_LINK}")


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
                structure_frame: int | None = None, source: str = "observations",
                progress: Callable[[str, float | None], None] | None = None) -> Result:
    """Joints, motion and points of an articulated object seen by one calibrated camera.

    observations: tracks with link labels; tree: the kinematic tree (None: found from the data)
    method: "ba" (bundle adjustment over all frames, the default), "paper" (Zhang & Liu) or
        "opencv" (each link alone, the baseline)
    reference_frame: default the smallest observed frame
    progress: called as ``progress(stage, fraction)`` at the stage boundaries ("checking inputs",
        "topology from the motion", "estimating (METHOD)"); fraction is the part of the stage done
        (0 to 1), or None for a stage just begun whose length is unknown
    Raises InputError for inputs that cannot be used; an estimation that fails returns a Result
    with status "failed" and the reason in ``message``.
    """
    report = progress or (lambda stage, fraction: None)
    if method not in METHODS:
        raise InputError("--method", None, f"unknown method '{method}'; choose one of {', '.join(METHODS)}")
    report("checking inputs", 0.0)
    check_inputs(observations, tree, reference_frame, source)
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
        result = reconstruct_ba(observations, camera, tree, reference_frame)
    else:
        result = reconstruct_per_link_opencv(observations, camera, tree, reference_frame)
    result.diagnostics["topology"] = "from the data" if inferred else "from the model"
    report(f"estimating ({method})", 1.0)
    return result
