"""The smooth-turn test of a joint a fit holds rigid (:mod:`.bundle_search`, the held fits).

A joint is held rigid where its turn does not lower the cost by the turn threshold of its line
and one angle per frame (:func:`.sparse_links.turn_threshold`, 23 parameters over 20 frames).
At high noise a joint that does turn often does not pay that much (chain3-4px: 22 of the 25
joints held in seeds 0-199 are held in the truth's own fit too). A joint of a real object turns
smoothly over a video, and a turn along a few smooth curves of the frame number has to pay for
only its line and those curves' coefficients: the test is the likelihood ratio of the fit held
rigid against the fit turning the joint along them (adjusted over everything else too), at the
turn threshold of 4 + SMOOTH_TERMS parameters. It can only show a turn, not hide one: a joint
that turns by jumps is held or not as before. Where it shows one, the search leaves the held
fit out and adjusts the smooth fit in full (:func:`.bundle_search._leave_out_smooth_turns`).

Measured on the trials whose answer was a held fit (benchmarks/RESULTS.md): chain3-2px 3 of
3 and chain3-4px 18 of 19 then turn the joint, chain8 1 of 1; still-joint none of 17.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..camera import Camera
from ..model import KinematicTree
from ..observations import Observations
from ..result import Result
from .bundle_fit import _labels, _prepare
from .bundle_select import _common_noise, _compared_costs
from .bundle_solver import Problem, levenberg_marquardt
from .sparse_links import turn_threshold

# Polynomials of the frame number the smooth turn is made of (degrees 1..SMOOTH_TERMS): the
# benchmark's joints turn through about one period of a sine over the sequence.
SMOOTH_TERMS = 4
MAX_ITERATIONS = 50


def smooth_basis(frame_numbers, free, ref: int, n_terms: int = SMOOTH_TERMS) -> np.ndarray:
    """(F, K) the smooth curves over the frames ``frame_numbers`` (F,): Legendre polynomials of
    degrees 1..K of the frame number scaled to [-1, 1], less their value at the reference frame
    ``ref`` (an index), orthonormal over the ``free`` (F,) frames and 0 at the others. Fewer
    columns where the free frames hold fewer independent curves."""
    t = np.asarray(frame_numbers, dtype=np.float64)
    span = t.max() - t.min()
    s = 2.0 * (t - t.min()) / span - 1.0 if span > 0 else np.zeros_like(t)
    curves = np.polynomial.legendre.legvander(s, n_terms)[:, 1:]
    curves = curves - curves[ref]
    free = np.asarray(free, dtype=bool)
    q, r = np.linalg.qr(curves[free])
    rank = int(np.sum(np.abs(np.diag(r)) > 1e-9 * max(1.0, np.abs(r).max()))) if len(r) else 0
    out = np.zeros((len(t), rank))
    out[free] = q[:, :rank]
    return out


def smooth_turn_fit(base: Result, turning: Result, joint: int, observations: Observations, camera: Camera,
                    tree: KinematicTree, noise_px: float) -> Result | None:
    """``base`` with joint ``joint`` turning as ``turning`` turns it (its line, and its angles'
    least-squares fit by the curves of :func:`smooth_basis`), adjusted with the joint's angles
    restricted to those curves and its line and everything else free: the robust cost at
    ``noise_px`` over the observations of the tracks ``base`` keeps. None where ``turning``
    does not turn the joint or the curves are none."""
    if turning.joint_reason[joint] is not None:
        return None
    reasons = list(base.joint_reason)
    reasons[joint] = None
    axis, point, angles = base.joint_axis.copy(), base.joint_point.copy(), base.angles.copy()
    axis[joint], point[joint] = turning.joint_axis[joint], turning.joint_point[joint]
    _, rows_base, rows_turning = np.intersect1d(base.frames, turning.frames, return_indices=True)
    angles[:, joint] = np.nan  # the frames only ``base`` solved start from their nearest (_prepare)
    angles[rows_base, joint] = turning.angles[rows_turning, joint]
    base = replace(base, joint_reason=tuple(reasons), joint_axis=axis, joint_point=point, angles=angles)
    start = _prepare(base, observations, camera, tree, _labels(base, observations, tree), common_px=noise_px)
    layout, state = start.layout, start.state
    basis = smooth_basis(observations.frames, layout.free_frames, start.ref)
    if not layout.free_joints[joint] or basis.shape[1] == 0:
        return None
    theta = np.where(layout.free_frames, state.angles[:, joint] - state.angles[start.ref, joint], 0.0)
    angles = state.angles.copy()
    angles[:, joint] = state.angles[start.ref, joint] + basis @ (basis.T @ theta)
    layout = replace(layout, free_joints=layout.free_joints & (np.arange(len(tree)) != joint), smooth_joint=joint,
                     smooth_basis=basis)
    sol = levenberg_marquardt(Problem(layout, start.observed, noise_px, start.depth), replace(state, angles=angles),
                              MAX_ITERATIONS)
    fitted = sol.state
    rows = np.searchsorted(observations.frames, base.frames)
    index = {t: i for i, t in enumerate(observations.track_ids)}
    points = fitted.xyz[[index[t] for t in base.point_tracks]]
    known = np.isfinite(base.angles)
    known[:, joint] = True
    return replace(base, base_rotation=fitted.rot[rows], base_translation=fitted.trans[rows],
                   angles=np.where(known, fitted.angles[rows], np.nan), angles_std=None,
                   joint_axis=np.where(np.isfinite(base.joint_axis), fitted.axes, np.nan),
                   joint_point=np.where(np.isfinite(base.joint_point), fitted.points_on_axis, np.nan),
                   axis_std_deg=None, point_std=None, points=points,
                   diagnostics=dict(base.diagnostics, smooth_turn_iterations=sol.iterations))


def smooth_turn_test(held: Result, turning: Result, joint: int, observations: Observations, camera: Camera,
                     tree: KinematicTree) -> dict | None:
    """The smooth-turn test of joint ``joint``, which ``held`` holds rigid and ``turning`` turns:
    {"cost_drop_px2": the robust cost of ``held`` less that of the cheaper :func:`smooth_turn_fit`
    over the same observations (of ``turning``, and of ``held`` turning the joint as
    ``turning`` does: the two fits can be in different basins), "threshold_px2": the turn
    threshold of the joint's line and the curves, "shows": the drop is above it, "fit": that
    smooth fit} at the fits' common noise; None where it cannot be made."""
    noise = _common_noise([held, turning])
    fits = [fit for fit in (smooth_turn_fit(base, turning, joint, observations, camera, tree, noise)
                            for base in (turning, held)) if fit is not None]
    if not fits:
        return None
    costs = _compared_costs([held] + fits, observations, camera, tree)
    best = int(np.argmin(costs[1:]))
    drop, threshold = float(costs[0] - costs[1 + best]), turn_threshold(SMOOTH_TERMS, noise)
    return {"cost_drop_px2": drop, "threshold_px2": threshold, "shows": bool(drop > threshold), "fit": fits[best]}
