"""Cramer-Rao lower bound of the articulated reconstruction from one calibrated camera.

The bound is the inverse Fisher information of the reprojection model at the TRUE parameters,
with every parameter unknown: the base pose of every frame but the reference, every joint line
(axis on the sphere, point across the axis), every joint angle of every frame but the reference
and every 3D point. The reference frame (base pose identity, angles 0) and the global scale are
the gauge: the scale is fixed by the same mean-log-depth constraint the bundle adjustment uses
(:class:`.bundle_solver.Problem`), which leaves the covariance of scale-free quantities (axes,
angles) unchanged.

For isotropic Gaussian pixel noise of standard deviation ``noise_px`` per coordinate the Fisher
information is ``J^T J / noise_px^2`` with J the Jacobian of the pixel residuals (normalized
coordinates whitened by the 2x2 Jacobian of distortion and intrinsics, :meth:`.Camera.pixels_from_normalized_jacobian`),
so the bound is ``noise_px^2 (J^T J)^-1`` in that gauge.

The bound is that of the clean scene: the rows of the observations are used at the noise-free
projections of the true points, with the tracks on their TRUE links (the truth's point links), so
outliers and wrong labels in ``observations`` do not change it; missing observations are simply
absent rows. ``exclude`` removes rows (for example the outliers) if a bound without them is
wanted.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..camera import Camera
from ..model import KinematicTree
from ..observations import Observations
from ..result import Result
from .bundle_fit import _state_from
from .bundle_model import Layout, State
from .bundle_solver import Observed, Problem


@dataclass(frozen=True)
class CramerRao:
    """Lower bounds (one standard deviation) on the errors of any unbiased estimate.

    angle_rmse_deg: sqrt of the mean angle variance over all non-reference frames and joints
    joint_angle_rmse_deg: (L,) the same per joint (NaN for the base)
    axis_error_deg: (L,) sqrt of the trace of the 2x2 covariance of the axis direction (NaN for
        the base), about the RMS angle between an estimated axis and the true one
    angle_std_deg: (F, L) standard deviation bound of every angle (0 at the reference frame and
        for the base column, NaN where the angle is not observable: no point of a link the joint
        moves is seen in that frame, so no estimator can tell the angle)
    observable: (F, L) bool, the angles with a finite bound (False for the base column and the
        reference frame); angle_rmse_deg and joint_angle_rmse_deg are over these
    frames: (F,) the frames of ``angle_std_deg``; reference_frame: the gauge frame
    noise_px: the noise the bound is for; n_observations: the rows used
    """

    angle_rmse_deg: float
    joint_angle_rmse_deg: np.ndarray
    axis_error_deg: np.ndarray
    angle_std_deg: np.ndarray
    observable: np.ndarray
    frames: np.ndarray
    reference_frame: int
    noise_px: float
    n_observations: int


def true_state(truth: Result, observations: Observations, tree: KinematicTree):
    """The state of the truth over the observed frames and tracks, and the frame rows used.

    returns: State, frames (F,) (the observed frames the truth has), has_point (P,) bool
    """
    frames = np.intersect1d(observations.frames, truth.frames)
    rows = np.searchsorted(truth.frames, frames)
    sub = Result(tree=truth.tree, reference_frame=truth.reference_frame, scale_gauge=truth.scale_gauge,
                 joint_axis=truth.joint_axis, joint_point=truth.joint_point, frames=frames,
                 base_rotation=truth.base_rotation[rows], base_translation=truth.base_translation[rows],
                 angles=truth.angles[rows], point_tracks=truth.point_tracks, point_links=truth.point_links,
                 points=truth.points)
    known = set(observations.track_ids)
    missing = [t for t in truth.point_tracks if t not in known]
    if missing:
        raise ValueError(f"the truth has tracks the observations do not know: {missing[:5]}")
    state, _, has_point = _state_from(sub, frames, observations.track_ids, tree)
    return state, frames, has_point


def true_observed(state: State, truth: Result, observations: Observations, camera: Camera, tree: KinematicTree,
                  frames: np.ndarray, has_point: np.ndarray, exclude=None) -> Observed:
    """The observation rows at the noise-free projections of the true points on their true links.

    Rows of frames the truth lacks, of tracks without a true point and ``exclude`` (n,) bool
    rows are left out.
    """
    true_link = np.full(len(observations.track_ids), -1)
    index = {t: i for i, t in enumerate(observations.track_ids)}
    for t, l in zip(truth.point_tracks, truth.point_links):
        true_link[index[t]] = int(l)
    frame_row = np.searchsorted(frames, observations.frame)
    keep = (np.isin(observations.frame, frames) & has_point[observations.track]
            & (true_link[observations.track] >= 0))
    if exclude is not None:
        keep &= ~np.asarray(exclude, bool)
    frame_row, track = frame_row[keep], observations.track[keep]
    link = true_link[track]
    poses = state.cam_from_ref_link(tree)[frame_row, link]  # (n, 4, 4)
    y = np.einsum("nij,nj->ni", poses[:, :3, :3], state.xyz[track]) + poses[:, :3, 3]
    if not np.all(y[:, 2] > 0.0):
        raise ValueError("a true point is at or behind the camera in a frame that observes it")
    x = y[:, :2] / y[:, 2:3]
    return Observed(frame_row, track, link, x, camera.pixels_from_normalized_jacobian(x))


def cramer_rao(scene_truth: Result, observations: Observations, camera: Camera, tree: KinematicTree,
               noise_px: float, exclude=None) -> CramerRao:
    """Cramer-Rao bound on the joint angles and axes of the scene (module docstring).

    scene_truth: the true Result (its reference frame is the gauge: base pose identity, angles
        0); observations: which track is seen in which frame (their pixels are not used);
    noise_px: standard deviation of the Gaussian pixel noise per coordinate;
    exclude: (n,) bool observation rows to leave out (default none)
    """
    truth = scene_truth
    if truth.tree.names != tree.names:
        raise ValueError("the truth and the tree name different links")
    state, frames, has_point = true_state(truth, observations, tree)
    observed = true_observed(state, truth, observations, camera, tree, frames, has_point, exclude)
    ref = int(np.searchsorted(frames, truth.reference_frame))
    if ref >= len(frames) or frames[ref] != truth.reference_frame:
        raise ValueError(f"the reference frame {truth.reference_frame} is not observed")
    free_frames = np.ones(len(frames), bool)
    free_frames[ref] = False
    # a joint the truth holds rigid (one that never turns) has no axis to bound: the bound is
    # that of the model ML with the right choice of turning joints attains
    free_joints = (np.arange(len(tree)) > 0) & np.array([r is None for r in truth.joint_reason])
    layout = Layout(tree, free_frames, free_joints, has_point.copy())
    z = state.xyz[has_point, 2]
    if not np.all(z > 0.0):
        raise ValueError("a true point is at or behind the reference camera; the scale gauge needs positive depths")
    depth = float(np.exp(np.mean(np.log(z))))  # the gauge holds the true scale
    cov_struct, cov_frame = Problem(layout, observed, None, depth).covariance(state)
    var = noise_px**2

    n_joints = len(tree) - 1
    angle_var = np.zeros((len(frames), len(tree)))
    angle_var[free_frames, 1:] = np.einsum("fii->fi", cov_frame)[:, 6:6 + n_joints] * var
    angle_var = np.maximum(angle_var, 0.0)
    # joint k acts in frame f when a point of a link it moves is seen there
    seen = np.zeros((len(frames), len(tree)), bool)
    seen[observed.frame, observed.link] = True
    observable = (seen.astype(int) @ tree.moved_by().astype(int)) > 0
    observable[:, ~free_joints] = False
    observable[ref] = False
    angle_var[~observable & free_frames[:, None]] = np.nan
    angle_var[:, ~free_joints] = 0.0
    axis = np.full(len(tree), np.nan)
    slot = layout.joint_slot()
    for i in np.nonzero(free_joints)[0]:
        block = cov_struct[4 * slot[i]:4 * slot[i] + 2, 4 * slot[i]:4 * slot[i] + 2] * var
        axis[i] = np.degrees(np.sqrt(max(np.trace(block), 0.0)))
    per_joint = np.full(len(tree), np.nan)
    for k in tree.joints:
        if observable[:, k].any():
            per_joint[k] = np.degrees(np.sqrt(np.mean(angle_var[observable[:, k], k])))
    return CramerRao(
        angle_rmse_deg=float(np.degrees(np.sqrt(np.mean(angle_var[observable])))) if observable.any() else np.nan,
        joint_angle_rmse_deg=per_joint,
        axis_error_deg=axis,
        angle_std_deg=np.degrees(np.sqrt(angle_var)),
        observable=observable,
        frames=frames,
        reference_frame=int(truth.reference_frame),
        noise_px=float(noise_px),
        n_observations=len(observed.frame),
    )

