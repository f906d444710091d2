"""A local adjustment: a few frames of a solution and the points they see adjusted, everything
else held.

An extension of a window's fit (:func:`.bundle_windows._extended_over`) adds a few frames at a
time on both sides. Adjusting every frame covered so far at each step makes the extension's cost
grow as the square of the frames (benchmarks/RESULTS.md, "Short tracks over longer
sequences"); as in incremental structure from motion, the new frames and those next to them are
adjusted alone here, with the joint lines and the other frames held (which fixes the gauge),
and the whole only now and then.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..camera import Camera
from ..model import KinematicTree
from ..observations import Observations
from ..result import Result
from .bundle_fit import _labels, _state_from
from . import robust
from .bundle_model import Layout, depths, residuals
from .bundle_solver import Observed, Problem, levenberg_marquardt
from .sparse_links import fill_nearest_columns


def locally_adjusted(result: Result, observations: Observations, camera: Camera, tree: KinematicTree,
                     free: np.ndarray, max_iterations: int) -> tuple[Result, int]:
    """(Result, iterations): ``result`` (solved in every frame of ``observations``) with the
    frames ``free`` (F,) bool and the points of the tracks seen there adjusted, robustly (down
    to its noise scale, diagnostics["noise_px"]), over every observation of those tracks; the joint
    lines, the other frames and every other point held, and so the gauge. A frame of too few
    observations of reconstructed tracks to pose (6 + N) is held as well. The decisions on the
    tracks (outliers, links) are the result's: the adjustment over every frame that follows
    makes them again."""
    frames = observations.frames
    state, _, has_point = _state_from(result, frames, observations.track_ids, tree)
    free_joints = np.array([i > 0 and result.joint_reason[i] is None for i in range(len(tree))])
    angles = fill_nearest_columns(state.angles)
    angles[:, ~free_joints] = 0.0
    state = replace(state, angles=angles)
    row = np.searchsorted(frames, observations.frame)
    link = _labels(result, observations, tree)[observations.track]
    on = has_point[observations.track] & (link >= 0)
    counts = np.bincount(row[on], minlength=len(frames))
    free = free & (counts >= 6 + len(tree) - 1)
    free[np.searchsorted(frames, result.reference_frame)] = False
    free_points = np.zeros(len(has_point), bool)
    free_points[observations.track[on & free[row]]] = True
    x = camera.normalized_from_pixels(observations.uv)
    keep = free_points[observations.track] & np.isfinite(x).all(axis=1)  # a free point's track has a link
    if not free.any() or not keep.any():
        return result, 0
    observed = Observed(row[keep], observations.track[keep], link[keep], x[keep],
                        camera.pixels_from_normalized_jacobian(x[keep]))
    observed = observed.subset(depths(state, tree, observed.tuple) > 0)  # as the start leaves them (_prepare)
    layout = Layout(tree, free, free_joints, free_points, lines_held=True)
    # the scale annealed from what the start leaves down to the result's noise, as the adjustment
    # over every frame anneals it (:func:`.bundle_fit._robust_rounds`): at the noise from the
    # start, the new frames' observations a poor pose leaves far off would count as outliers
    noise = result.diagnostics["noise_px"]
    scale = max(robust.noise_scale(residuals(state, tree, observed.tuple, observed.whiten)), noise)
    iterations = 0
    for _ in range(ANNEALING_RUNS):
        solution = levenberg_marquardt(Problem(layout, observed, scale, 1.0, prior_weight=0.0), state, max_iterations)
        state, iterations = solution.state, iterations + solution.iterations
        previous, scale = scale, max(robust.inlier_scale(residuals(state, tree, observed.tuple, observed.whiten)), noise)
        if scale > 0.9 * previous:
            break
    rows = np.searchsorted(frames, result.frames)
    index = {t: k for k, t in enumerate(observations.track_ids)}
    points = state.xyz[[index[t] for t in result.point_tracks]]
    angles = np.where(free_joints, state.angles[rows], result.angles)
    return replace(result, base_rotation=state.rot[rows], base_translation=state.trans[rows], angles=angles,
                   points=points), iterations


# Robust runs of a local adjustment at most, each at the scale the one before leaves.
ANNEALING_RUNS = 3
