"""Online mode for known structure: the base pose and joint angles of one new frame.

Given a solved model (a :class:`~artsfm.result.Result`: joint axes and points, and the 3D point of
every track in the reference frame) and the pixels of some of its tracks in a new frame, this is
articulated PnP: the unknowns are the base pose (6) and the angle of every joint the frame
determines; the 3D points and joints stay as the result has them.

1. **Start.** From ``initial`` (the previous frame of a stream) when given; else robust PnP
   (``cv2.solvePnPRansac`` on undistorted normalized points) on the link with the most tracks
   seen, then every other joint's angle by a 1-D grid search over [-pi, pi), joint by joint
   outwards from that link, on the tracks of the link the joint moves. A warm start that fails
   (fewer than half the observations fit, say) is retried from PnP.
2. **Robust fit.** Levenberg-Marquardt on the reprojection error in pixels through the
   distortion model, Cauchy loss with the noise scale re-estimated from the residuals (median
   absolute deviation) each round.
3. **Outliers**: observations beyond the 99.9% quantile of the noise (chi, 2 dof) are left out
   and reported; then plain least squares on the inliers (maximum likelihood for Gaussian noise),
   with the outlier test repeated once at that solution.
4. **Uncertainty**: ``sigma^2 (J^T J)^-1`` of the frame parameters, sigma from the residuals, or
   ``result.diagnostics["noise_px"]`` when the frame has few observations to spare. It is the
   uncertainty given the structure: the error of the result's 3D points and joints is not in it.

Which angles a frame determines: joint k needs ``min_tracks_per_side`` inlier tracks on the links
below it (its subtree) and as many elsewhere; with nothing below, its angle is NaN ("not seen");
with nothing above (every seen link is below joint k), its angle and the base pose cannot be told
apart: both are NaN and only the poses of the links below are reported. Joints without an axis in
the result are rigid (angle 0, as :meth:`Result.link_poses` treats them) and reported NaN.

Data problems (too few tracks, no consensus, a degenerate configuration) come back as a
:class:`PoseResult` with ``status == "failed"`` and the reason; a result that cannot serve as a
model raises :class:`~artsfm.errors.InputError`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from ..camera import Camera
from ..errors import InputError
from ..geometry import se3, so3
from ..model import KinematicTree
from ..observations import Observations
from ..result import Result
from . import robust

# PnP needs 4 points (P3P and one to choose among its solutions).
MIN_PNP_TRACKS = 4
# Fewest inlier observations of a frame; with the 6 base parameters that leaves 2 residuals spare.
MIN_OBSERVATIONS = 4
# Below this many residuals to spare (2n - parameters) the residuals say little about the noise,
# and the result's noise estimate is used instead when it has one.
FEW_SPARE_RESIDUALS = 10
# Levenberg-Marquardt stops when Gauss-Newton predicts a gain below this fraction of the cost
# (plus this many px^2 per observation: the rounding of a noise-free fit)
_CONVERGED = 1e-10
_CONVERGED_ROBUST = 1e-6
_CONVERGED_ABS = 1e-24
# Eigenvalues of J^T J below this, relative to the largest, are directions the frame does not hold.
COVARIANCE_RCOND = 1e-10


@dataclass(frozen=True)
class TrackPoseOptions:
    """Knobs of :func:`track_pose`.

    min_tracks_per_side: inlier tracks a joint needs below it and elsewhere to have an angle
    pnp_threshold_px: inlier threshold of the PnP RANSAC of the cold start (pixels, after
        undistortion); the robust fit then decides the outliers at the noise level
    search_steps: grid of the angle search of the cold start over [-pi, pi) (180: 2 degrees)
    max_iterations: per Levenberg-Marquardt run
    robust_rounds: Cauchy rounds, each with the noise scale re-estimated
    noise_px: prior noise per coordinate (pixels); None takes ``result.diagnostics["noise_px"]``
    min_inlier_fraction: fewer inliers than this fraction of the observations is a failed frame
        (and makes a warm start retry from PnP)
    """

    min_tracks_per_side: int = 2
    pnp_threshold_px: float = 8.0
    search_steps: int = 180
    max_iterations: int = 30
    robust_rounds: int = 2
    noise_px: float | None = None
    min_inlier_fraction: float = 0.5


@dataclass(frozen=True)
class PoseResult:
    """The pose of one frame against a known structure. L links, n observations with a 3D point.

    status: "ok" or "failed"; message: why it failed, or what is not determined
    frame: the frame index, if known
    link_names: (L,) the result's links, base first
    base_rotation (3, 3), base_translation (3,): the base pose ``cam_from_ref`` in the result's
        gauge (reference frame, scale); NaN when failed or not determined
    angles (L,): joint angles in radians, 0 at the reference frame (column 0, the base, is 0);
        NaN where not determined, with the reason in ``angle_reasons``
    angles_std (L,): one standard deviation (radians), NaN where not determined
    angle_reasons (L,): why an angle is NaN, else None
    covariance (6 + L - 1, 6 + L - 1): of (omega, T, theta_1 .. theta_{L-1}), omega the rotation
        perturbation ``R <- exp(omega) R`` about the camera axes; NaN rows where not determined
    link_poses (L, 4, 4): ``cam_from_ref`` of every link; NaN where not determined
    track_ids (n,): the observations used, in the order given (tracks without a 3D point left out)
    inlier (n,), outlier (n,): bool; neither for observations on links whose pose is not determined
    unknown_tracks: tracks given that have no 3D point in the result (ignored)
    reprojection_rmse_px: RMS length of the inlier residuals (pixels)
    noise_px: the noise sigma per coordinate behind ``covariance`` and the outlier test
    iterations: Levenberg-Marquardt iterations in all
    start: "initial" (warm start), "pnp" (cold start) or "" (none)
    runtime_s: wall time of the estimate
    """

    status: str
    message: str
    link_names: tuple[str, ...]
    base_rotation: np.ndarray
    base_translation: np.ndarray
    angles: np.ndarray
    angles_std: np.ndarray
    angle_reasons: tuple[str | None, ...]
    covariance: np.ndarray
    link_poses: np.ndarray
    track_ids: tuple[str, ...] = ()
    inlier: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    outlier: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    unknown_tracks: tuple[str, ...] = ()
    reprojection_rmse_px: float = float("nan")
    noise_px: float = float("nan")
    iterations: int = 0
    start: str = ""
    frame: int | None = None
    runtime_s: float = 0.0

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    @property
    def base_determined(self) -> bool:
        return bool(np.all(np.isfinite(self.base_rotation)))

    @property
    def base_covariance(self) -> np.ndarray:
        """(6, 6) covariance of (omega, T)."""
        return self.covariance[:6, :6]

    @property
    def base_std(self) -> np.ndarray:
        """(6,) one standard deviation of (omega (radians), T (result units))."""
        return np.sqrt(np.diag(self.base_covariance))

    @property
    def outlier_tracks(self) -> tuple[str, ...]:
        return tuple(t for t, o in zip(self.track_ids, self.outlier) if o)

    def cam_from_ref_base(self) -> np.ndarray:
        """(4, 4) the base pose."""
        return se3.make(self.base_rotation, self.base_translation)


# ---------------------------------------------------------------------------------------------
# The model and the observations of one frame


@dataclass(frozen=True)
class KnownStructure:
    """What a Result holds for pose tracking, prepared once (a stream reuses it).

    tree: the links; axes, points_on_axis (L, 3): joint lines with rigid joints given a dummy axis
    rigid (L,): joint has no axis in the result (row 0, the base, True); rigid_reasons (L,)
    point_row: track id -> row of xyz; xyz (P, 3) reference coordinates; point_link (P,)
    subtree (L, L) bool: [k, i] link i is below joint k (k itself included; row 0 all True)
    noise_px: the result's noise estimate per coordinate, NaN if it has none
    axis_skew, axis_skew2 (L, 3, 3): [n]x and [n]x^2 of each axis (Rodrigues' formula)
    parent_of (L,): parent index (0 for the base); moves (L, L): [i, k] joint k moves link i
    angle_centre (L,): the median of each joint's angles over the result's frames (0 where it has
        none): the whole turn a start without a previous frame takes (:func:`_in_turn`)
    """

    tree: KinematicTree
    axes: np.ndarray
    points_on_axis: np.ndarray
    rigid: np.ndarray
    rigid_reasons: tuple[str | None, ...]
    point_row: dict
    xyz: np.ndarray
    point_link: np.ndarray
    subtree: np.ndarray
    noise_px: float
    axis_skew: np.ndarray
    axis_skew2: np.ndarray
    parent_of: np.ndarray
    moves: np.ndarray
    angle_centre: np.ndarray

    @classmethod
    def from_result(cls, result: Result, source: str = "result") -> "KnownStructure":
        """Raises InputError if the result cannot serve as a model (failed, no points)."""
        if not result.ok:
            raise InputError(source, "status", f"the result is a failed estimation ({result.message}); "
                                               "needs a solved model")
        if len(result.point_tracks) == 0:
            raise InputError(source, "points", "the result has no 3D points; needs the points of its tracks")
        tree = result.tree
        axis = np.asarray(result.joint_axis, dtype=np.float64)
        rigid = ~np.isfinite(axis).all(axis=1)
        rigid[0] = True
        reasons = tuple(None if i == 0 or not rigid[i] else
                        f"the result has no axis for this joint ({result.joint_reason[i] or 'undetermined'})"
                        for i in range(len(tree)))
        xyz = np.asarray(result.points, dtype=np.float64)
        good = np.isfinite(xyz).all(axis=1)
        rows = np.nonzero(good)[0]
        noise = result.diagnostics.get("noise_px") if isinstance(result.diagnostics, dict) else None
        noise = float(noise) if isinstance(noise, (int, float)) and np.isfinite(noise) and noise > 0 else np.nan
        axes = np.where(rigid[:, None], (0.0, 0.0, 1.0), axis)
        skew = so3.skew(axes)
        return cls(
            tree=tree,
            axes=axes,
            points_on_axis=np.nan_to_num(np.asarray(result.joint_point, dtype=np.float64), nan=0.0),
            rigid=rigid,
            rigid_reasons=reasons,
            point_row={result.point_tracks[p]: k for k, p in enumerate(rows)},
            xyz=xyz[rows],
            point_link=np.asarray(result.point_links, dtype=np.int64)[rows],
            subtree=tree.moved_by().T | (np.arange(len(tree)) == 0)[:, None],
            noise_px=noise,
            axis_skew=skew,
            axis_skew2=skew @ skew,
            parent_of=np.maximum(np.asarray(tree.parents), 0),
            moves=tree.moved_by(),
            angle_centre=_angle_centre(np.asarray(result.angles, dtype=np.float64)),
        )

    def __len__(self) -> int:
        return len(self.tree)


def _angle_centre(angles) -> np.ndarray:
    """(L,) the median of each column of ``angles`` (F, L) over its finite rows, 0 where none."""
    return np.array([np.median(column[np.isfinite(column)]) if np.isfinite(column).any() else 0.0
                     for column in angles.T])


def _in_turn(angles, reference) -> np.ndarray:
    """(L,) ``angles`` (L,) moved by whole turns to within pi of ``reference`` (L,) (the same
    poses): the starts' angle search is over [-pi, pi), and the model's and a stream's angles
    are continuous over their frames, beyond it where a joint turns through pi (a cold start
    would make the stream jump by a whole turn against them)."""
    return angles + 2.0 * np.pi * np.round((reference - angles) / (2.0 * np.pi))


@dataclass(frozen=True)
class _Frame:
    """The usable observations of one frame: track_ids (n,), xyz (n, 3), link (n,), uv (n, 2) pixels,
    x (n, 2) undistorted normalized coordinates."""

    track_ids: tuple[str, ...]
    xyz: np.ndarray
    link: np.ndarray
    uv: np.ndarray
    x: np.ndarray

    def __len__(self) -> int:
        return len(self.track_ids)

    def subset(self, keep) -> "_Frame":
        keep = np.asarray(keep, bool)
        return _Frame(tuple(t for t, k in zip(self.track_ids, keep) if k), self.xyz[keep], self.link[keep],
                      self.uv[keep], self.x[keep])


@dataclass
class _Pose:
    """rot (3, 3), trans (3,) base pose; angles (L,) (rigid and undetermined joints 0)."""

    rot: np.ndarray
    trans: np.ndarray
    angles: np.ndarray

    def copy(self) -> "_Pose":
        return _Pose(self.rot.copy(), self.trans.copy(), self.angles.copy())


def _frame_data(structure: KnownStructure, camera: Camera, track_ids, uv) -> tuple[_Frame, tuple[str, ...], str]:
    """The observations with a 3D point, the unknown track ids, and a problem with the data ('' if none)."""
    ids = [str(t) for t in track_ids]
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2) if len(ids) else np.zeros((0, 2))
    if len(uv) != len(ids):
        raise ValueError(f"track_ids has {len(ids)} entries but uv has {len(uv)} rows")
    seen: set[str] = set()
    for t in ids:
        if t in seen:
            empty = _Frame((), np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros((0, 2)))
            return empty, (), f"track '{t}' is given twice in one frame"
        seen.add(t)
    finite = np.isfinite(uv).all(axis=1)
    known = np.array([t in structure.point_row for t in ids], bool)
    unknown = tuple(t for t, k in zip(ids, known) if not k)
    keep = known & finite
    rows = np.array([structure.point_row[t] for t, k in zip(ids, keep) if k], dtype=np.int64)
    uv_kept = uv[keep]
    frame = _Frame(tuple(t for t, k in zip(ids, keep) if k), structure.xyz[rows], structure.point_link[rows],
                   uv_kept, camera.normalized_from_pixels(uv_kept))
    return frame, unknown, ""


# ---------------------------------------------------------------------------------------------
# Residuals and Jacobian


def _link_poses(structure: KnownStructure, pose: _Pose) -> tuple[np.ndarray, np.ndarray]:
    """Rotation (L, 3, 3) and translation (L, 3) of every link's ``cam_from_ref`` (paper Eq. 23).

    The same forward kinematics as model.forward_kinematics, written for one frame with the joint
    rotations in Rodrigues' closed form: per-call overhead is what a live stream pays for.
    """
    n_links = len(structure)
    s, c = np.sin(pose.angles), 1.0 - np.cos(pose.angles)
    joint_rot = np.eye(3) + s[:, None, None] * structure.axis_skew + c[:, None, None] * structure.axis_skew2
    joint_trans = structure.points_on_axis - np.einsum("lij,lj->li", joint_rot, structure.points_on_axis)
    rot, trans = np.empty((n_links, 3, 3)), np.empty((n_links, 3))
    rot[0], trans[0] = pose.rot, pose.trans
    for i in range(1, n_links):  # parents come first
        p = structure.tree.parents[i]
        rot[i] = rot[p] @ joint_rot[i]
        trans[i] = rot[p] @ joint_trans[i] + trans[p]
    return rot, trans


def _camera_points(rot, trans, data: _Frame) -> np.ndarray:
    """(n, 3) the observed points in the camera frame."""
    return np.einsum("nij,nj->ni", rot[data.link], data.xyz) + trans[data.link]


def _pixels(camera: Camera, y: np.ndarray, data: _Frame):
    """Residuals in pixels ``distort(pi(Y)) - uv`` (n, 2), NaN behind the camera, and pi(Y) (n, 2)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        x = np.where(y[:, 2:3] > 0.0, y[:, :2] / y[:, 2:3], np.nan)
    return camera.pixels_from_normalized(x) - data.uv, x


def pixel_residuals(structure: KnownStructure, camera: Camera, pose: _Pose, data: _Frame):
    """Residuals in pixels, ``project(distort(Y)) - uv``, (n, 2), NaN for points behind the camera,
    and the predicted normalized coordinates (n, 2)."""
    rot, trans = _link_poses(structure, pose)
    return _pixels(camera, _camera_points(rot, trans, data), data)


def pose_jacobian(structure: KnownStructure, camera: Camera, pose: _Pose, data: _Frame, free: np.ndarray,
                  pivot=None):
    """Pixel residuals (n, 2) and their Jacobian (n, 2, 6 + k) over (omega, T, the k free angles).

    Perturbations (see :func:`_retract`): ``R <- exp(omega) R`` and ``T <- c + exp(omega) (T - c) + dT``,
    a turn about the pivot c (camera frame, default the camera centre 0), and
    ``theta <- theta + d theta``. Joint k turns the points below it about its axis
    in the camera frame, ``dY = a_k x (Y - p_k) d theta``. The chain ends in W, the Jacobian of
    distortion and intrinsics at the *predicted* point, so this is the exact Jacobian of the pixel
    projection and the fit runs on true pixel residuals through the distortion model.
    """
    rot, trans = _link_poses(structure, pose)
    y = _camera_points(rot, trans, data)
    r, x = _pixels(camera, y, data)
    ok = np.isfinite(x).all(axis=1)
    cols = np.nonzero(free)[0]
    jac = np.zeros((len(data), 2, 6 + len(cols)))
    if not ok.any():
        return r, jac
    y, link = y[ok], data.link[ok]
    parent = structure.parent_of[cols]
    axis_cam = np.einsum("kij,kj->ki", rot[parent], structure.axes[cols])  # (k, 3)
    point_cam = np.einsum("kij,kj->ki", rot[parent], structure.points_on_axis[cols]) + trans[parent]
    d_y = np.zeros((len(y), 3, 6 + len(cols)))
    d_y[:, :, 0:3] = -so3.skew(y - (np.zeros(3) if pivot is None else pivot))
    d_y[:, :, 3:6] = np.eye(3)
    turn = np.cross(axis_cam[None], y[:, None, :] - point_cam[None])  # (n, k, 3)
    d_y[:, :, 6:] = np.swapaxes(turn * structure.moves[link][:, cols, None], 1, 2)
    z = y[:, 2]
    d_pi = np.zeros((len(y), 2, 3))
    d_pi[:, 0, 0] = d_pi[:, 1, 1] = 1.0 / z
    d_pi[:, :, 2] = -x[ok] / z[:, None]
    jac[ok] = camera.pixels_from_normalized_jacobian(x[ok]) @ d_pi @ d_y
    return r, jac


def _retract(pose: _Pose, delta: np.ndarray, free: np.ndarray, pivot=None) -> _Pose:
    """The pose moved by delta = (omega, dT, d theta of the free joints), turned about ``pivot`` (3,)."""
    angles = pose.angles.copy()
    angles[free] += delta[6:]
    turn = so3.exp(delta[:3])
    pivot = np.zeros(3) if pivot is None else pivot
    return _Pose(turn @ pose.rot, pivot + turn @ (pose.trans - pivot) + delta[3:6], angles)


def _pivot(structure: KnownStructure, pose: _Pose, data: _Frame) -> np.ndarray:
    """(3,) centroid of the observed points in the camera frame.

    Turning a distant object about the camera moves it mostly sideways, so its turn about itself is
    a near cancellation of omega and dT: an ill-conditioned system that the damping slows to linear
    convergence. About the object's centre that turn is omega alone (as bundle adjustment does).
    """
    rot, trans = _link_poses(structure, pose)
    y = _camera_points(rot, trans, data)
    y = y[np.isfinite(y).all(axis=1)]
    return y.mean(axis=0) if len(y) else np.zeros(3)


# ---------------------------------------------------------------------------------------------
# Levenberg-Marquardt (robust by iteratively reweighted Gauss-Newton, or plain)


def _cost(r: np.ndarray, scale: float | None) -> float:
    """Sum of the Cauchy loss (scale given) or of squares (scale None); inf if a residual is not finite."""
    sq = np.sum(r * r, axis=1)
    if not np.all(np.isfinite(sq)):
        return float("inf")
    return float(np.sum(robust.cauchy(sq, scale)[0]) if scale is not None else np.sum(sq))


def _levenberg_marquardt(structure, camera, pose: _Pose, data: _Frame, free: np.ndarray, scale: float | None,
                         max_iterations: int) -> tuple[_Pose, int]:
    """Minimize the (Cauchy or squared) pixel reprojection cost over (omega, T, free angles).

    The robust runs (``scale`` given) only have to find the basin and the outliers, so they stop
    at a looser relative gain than the final plain run.
    """
    tolerance = _CONVERGED_ROBUST if scale is not None else _CONVERGED
    lam = 1e-3
    pivot = _pivot(structure, pose, data)
    r, jac = pose_jacobian(structure, camera, pose, data, free, pivot)
    cost = _cost(r, scale)
    if not np.isfinite(cost):
        return pose, 0
    iterations = 0
    for iterations in range(1, max_iterations + 1):
        sq = np.sum(r * r, axis=1)
        w = robust.cauchy(sq, scale)[1] if scale is not None else np.ones(len(sq))
        jw = jac * w[:, None, None]
        h = np.einsum("nia,nib->ab", jw, jac)
        g = np.einsum("nia,ni->a", jw, r)
        # Gauss-Newton's own prediction of the gain: below rounding of the cost there is nothing to win
        # (this ends the loop in a few iterations instead of raising the damping until it gives up)
        step = -np.linalg.lstsq(h, g, rcond=None)[0]
        if -2.0 * (g @ step + 0.5 * step @ h @ step) <= tolerance * cost + _CONVERGED_ABS * len(sq):
            break
        improved = False
        while lam < 1e10:
            damped = h + lam * np.diag(np.maximum(np.diag(h), 1e-12 * max(np.max(np.diag(h)), 1e-300)))
            try:
                delta = -np.linalg.solve(damped, g)
            except np.linalg.LinAlgError:
                lam *= 10.0
                continue
            trial = _retract(pose, delta, free, pivot)
            r_trial, _ = pixel_residuals(structure, camera, trial, data)
            cost_trial = _cost(r_trial, scale)
            if cost_trial <= cost:
                improved = True
                break
            lam *= 10.0
        if not improved:
            break
        pose, cost = trial, cost_trial
        lam = max(lam / 10.0, 1e-12)
        pivot = _pivot(structure, pose, data)
        r, jac = pose_jacobian(structure, camera, pose, data, free, pivot)
    return pose, iterations


# ---------------------------------------------------------------------------------------------
# Which joints the observations determine


@dataclass(frozen=True)
class _Determined:
    """free (L,): angle estimated; placed (L,): link pose determined; base: base pose determined;
    reasons (L,): why an angle is not estimated."""

    free: np.ndarray
    placed: np.ndarray
    base: bool
    reasons: tuple[str | None, ...]


def _determined(structure: KnownStructure, links: np.ndarray, need: int) -> _Determined:
    """Joints and link poses that the tracks on ``links`` (n,) determine.

    Joint k is free with ``need`` tracks below it and ``need`` elsewhere, on links whose poses are
    themselves determined (the tracks of an undetermined link would only pull the fit).
    """
    n_links = len(structure)
    use = np.ones(len(links), bool)
    for _ in range(n_links + 1):
        counts = np.bincount(links[use], minlength=n_links)
        below = structure.subtree.astype(np.int64) @ counts  # (L,) tracks in each joint's subtree
        above = counts.sum() - below
        unseen_below = (below < need) & ~structure.rigid
        unseen_above = (above < need) & ~unseen_below & ~structure.rigid
        unseen_below[0] = unseen_above[0] = False
        # a link is placed unless a joint above it is unseen below, or it lies outside the
        # subtree of a joint unseen above (that joint's angle trades with the base pose)
        placed = ~(structure.subtree[unseen_below].any(axis=0))
        for k in np.nonzero(unseen_above)[0]:
            placed &= structure.subtree[k]
        new_use = placed[links]
        if np.array_equal(new_use, use):
            break
        use = new_use
    free = ~structure.rigid & ~unseen_below & ~unseen_above
    reasons = []
    for k in range(n_links):
        if k == 0:
            reasons.append(None)
        elif structure.rigid[k]:
            reasons.append(structure.rigid_reasons[k])
        elif unseen_below[k]:
            reasons.append(f"not seen: the links below the joint have {below[k]} tracks in this frame; needs {need}")
        elif unseen_above[k]:
            reasons.append(f"not separable from the base pose: the links above the joint have {above[k]} tracks "
                           f"in this frame; needs {need}")
        else:
            reasons.append(None)
    return _Determined(free, placed, bool(not unseen_above.any() and placed[0]), tuple(reasons))


# ---------------------------------------------------------------------------------------------
# Starts: PnP on one link and a 1-D search per joint, or a previous estimate


def _pnp(data: _Frame, on_link: np.ndarray, threshold_px: float, camera: Camera):
    """cam_from_ref (4, 4) of the link from its tracks ``on_link`` (n,) bool, or None."""
    obj = data.xyz[on_link].reshape(-1, 1, 3)
    img = data.x[on_link].reshape(-1, 1, 2)
    try:
        ok, rvec, tvec, inliers = cv2.solvePnPRansac(
            obj, img, np.eye(3), None, iterationsCount=200, reprojectionError=threshold_px / camera.pixel_scale,
            confidence=0.999, flags=cv2.SOLVEPNP_SQPNP)
    except cv2.error:
        # SQPnP asserts on some degenerate minimal samples (seen: "++num_null_vectors_ <= 6" and
        # "s_(0) >= 1e-7" on a link seen by few tracks): no pose, as when RANSAC finds none
        return None
    if not ok or inliers is None or len(inliers) < MIN_PNP_TRACKS:
        return None
    idx = inliers.ravel()
    rvec, tvec = cv2.solvePnPRefineLM(obj[idx], img[idx], np.eye(3), None, rvec, tvec)
    return se3.make(so3.exp(rvec.ravel()), tvec.ravel())


def _poses_from_anchor(structure: KnownStructure, anchor: int, cam_from_ref_anchor, angles) -> np.ndarray:
    """Link poses (..., L, 4, 4) with link ``anchor`` held at its pose, for angles (..., L)."""
    rel = _fk(structure, np.eye(4), angles)  # base at identity
    base = cam_from_ref_anchor @ se3.inverse(rel[..., anchor, :, :])
    return base[..., None, :, :] @ rel


def _fk(structure: KnownStructure, base, angles) -> np.ndarray:
    from ..model import forward_kinematics

    return forward_kinematics(structure.tree, base, structure.axes, structure.points_on_axis, angles)


def _search_order(tree: KinematicTree, anchor: int) -> list[tuple[int, int]]:
    """(joint, the link it places) for every joint, breadth first from the anchor link."""
    order, placed, queue = [], {anchor}, [anchor]
    while queue:
        i = queue.pop(0)
        neighbours = [(c, c) for c in tree.children(i)] + ([(i, tree.parents[i])] if i > 0 else [])
        for joint, link in neighbours:
            if link not in placed:
                placed.add(link)
                order.append((joint, link))
                queue.append(link)
    return order


def _search_angles(structure, camera, data: _Frame, anchor: int, cam_from_ref_anchor, angles, todo: np.ndarray,
                   determined: _Determined, options: TrackPoseOptions) -> np.ndarray:
    """Angles (L,) with each joint of ``todo`` (L,) bool set by a grid search, outwards from the anchor.

    Each joint is scored on the tracks of the link it places (or, if that link has too few,
    every link beyond it) with a truncated squared pixel error, the other angles held.
    """
    grid = np.linspace(-np.pi, np.pi, options.search_steps, endpoint=False)
    tau2 = options.pnp_threshold_px ** 2
    angles = angles.copy()
    use = determined.placed[data.link]
    for joint, link in _search_order(structure.tree, anchor):
        if not todo[joint]:
            continue
        beyond = structure.subtree[link] if link == joint else ~structure.subtree[joint]
        rows = use & (data.link == link)
        if rows.sum() < options.min_tracks_per_side:
            rows = use & beyond[data.link]
        if not rows.any():
            continue
        trial = np.repeat(angles[None], len(grid), axis=0)
        trial[:, joint] = grid
        g = _poses_from_anchor(structure, anchor, cam_from_ref_anchor, trial)[:, data.link[rows]]  # (G, m, 4, 4)
        y = se3.apply(g, data.xyz[rows][None])
        with np.errstate(divide="ignore", invalid="ignore"):
            x = np.where(y[..., 2:3] > 0.0, y[..., :2] / y[..., 2:3], np.nan)
        uv = camera.pixels_from_normalized(x)
        sq = np.nan_to_num(np.sum((uv - data.uv[rows]) ** 2, axis=-1), nan=tau2)
        angles[joint] = grid[int(np.argmin(np.minimum(sq, tau2).sum(axis=1)))]
    return angles


def _cold_start(structure, camera, data: _Frame, determined: _Determined, options,
                reference) -> tuple[_Pose | None, str]:
    """Start by PnP on the best-seen link and the angle search, each angle in the turn of
    ``reference`` (L,) (:func:`_in_turn`); (None, reason) if PnP finds nothing."""
    counts = np.bincount(data.link[determined.placed[data.link]], minlength=len(structure))
    candidates = [i for i in np.argsort(-counts, kind="stable") if counts[i] >= MIN_PNP_TRACKS]
    if not candidates:
        best = int(np.argmax(counts))
        return None, (f"too few tracks for a start without a prior: the most-seen link '{structure.tree.names[best]}' "
                      f"has {counts[best]} tracks with a 3D point in this frame; needs {MIN_PNP_TRACKS}")
    for anchor in candidates[:2]:
        cam_from_ref_anchor = _pnp(data, data.link == anchor, options.pnp_threshold_px, camera)
        if cam_from_ref_anchor is None:
            continue
        angles = _search_angles(structure, camera, data, anchor, cam_from_ref_anchor, np.zeros(len(structure)),
                                determined.free, determined, options)
        base = _poses_from_anchor(structure, anchor, cam_from_ref_anchor, angles)[0]
        return _Pose(base[:3, :3].copy(), base[:3, 3].copy(), _in_turn(angles, reference)), ""
    names = ", ".join(f"'{structure.tree.names[i]}'" for i in candidates[:2])
    return None, f"PnP found no consistent pose of link {names} (RANSAC at {options.pnp_threshold_px:g} px)"


def _warm_start(structure, camera, data: _Frame, initial: PoseResult, determined: _Determined, options) -> _Pose | None:
    """The previous estimate, with the joints it lacked searched from its base pose (in the
    model's turn, :func:`_turn_reference`); None if unusable."""
    if not initial.ok or not initial.base_determined or len(initial.angles) != len(structure):
        return None
    angles = np.where(structure.rigid, 0.0, initial.angles)
    missing = ~np.isfinite(angles)
    angles = np.nan_to_num(angles, nan=0.0)
    base = initial.cam_from_ref_base()
    if (missing & determined.free).any():
        angles = _search_angles(structure, camera, data, 0, base, angles, missing & determined.free, determined, options)
        angles = _in_turn(angles, _turn_reference(structure, initial))
    return _Pose(initial.base_rotation.copy(), initial.base_translation.copy(), angles)


# ---------------------------------------------------------------------------------------------
# The estimate


def _failed(structure: KnownStructure, message: str, **extra) -> PoseResult:
    n = len(structure)
    nan_angles = np.full(n, np.nan)
    return PoseResult(status="failed", message=message, link_names=structure.tree.names,
                      base_rotation=np.full((3, 3), np.nan), base_translation=np.full(3, np.nan),
                      angles=nan_angles, angles_std=nan_angles.copy(), angle_reasons=(None,) * n,
                      covariance=np.full((5 + n, 5 + n), np.nan), link_poses=np.full((n, 4, 4), np.nan), **extra)


def _sigma(r: np.ndarray, n_params: int, prior: float, use_mad: bool) -> float:
    """Noise per coordinate: from the residuals (n, 2) with their spare degrees of freedom, or the prior."""
    spare = r.size - n_params
    if spare < FEW_SPARE_RESIDUALS and np.isfinite(prior):
        return prior
    if spare <= 0:
        return float("nan")
    if use_mad:  # median absolute deviation, for residuals that may still hold outliers
        return max(robust.noise_scale(r) * np.sqrt(r.size / spare), robust.MIN_SCALE_PX)
    return max(float(np.sqrt(np.sum(r * r) / spare)), robust.MIN_SCALE_PX)


def _estimate(structure: KnownStructure, camera: Camera, data: _Frame, pose: _Pose, options: TrackPoseOptions,
              prior: float):
    """Robust fit, outliers, plain fit on the inliers from ``pose``.

    returns: (pose, determined, inlier (n,), outlier (n,), sigma, iterations) or a failure message
    """
    need = options.min_tracks_per_side
    determined = _determined(structure, data.link, need)
    iterations = 0
    for _ in range(options.robust_rounds):
        r, _ = pixel_residuals(structure, camera, pose, data)
        # points behind the camera at this pose have no residual; the outlier test decides on them later
        usable = determined.placed[data.link] & np.isfinite(r).all(axis=1)
        if usable.sum() < MIN_OBSERVATIONS:
            return f"the start puts all but {int(usable.sum())} of the {len(data)} tracked points behind the camera"
        scale = max(robust.noise_scale(r[usable]), prior if np.isfinite(prior) else 0.0, robust.MIN_SCALE_PX)
        pose, it = _levenberg_marquardt(structure, camera, pose, data.subset(usable), determined.free, scale,
                                        options.max_iterations)
        iterations += it
    inlier = None
    for _ in range(2):  # the outlier test at the robust solution, then once more at the plain one
        r, _ = pixel_residuals(structure, camera, pose, data)
        length = np.linalg.norm(np.nan_to_num(r, nan=np.inf), axis=1)
        candidates = determined.placed[data.link] & np.isfinite(length)
        n_params = 6 + int(determined.free.sum())
        if inlier is None:  # residuals that may still hold outliers: a robust scale
            sigma = _sigma(r[candidates], n_params, prior, use_mad=True)
        else:
            sigma = _sigma(r[inlier], n_params, prior, use_mad=False)
        new_inlier = candidates & (length <= robust.CHI_2DOF_999 * sigma) if np.isfinite(sigma) else candidates
        if inlier is not None and np.array_equal(new_inlier, inlier):
            break
        determined = _determined(structure, data.link[new_inlier], need)
        inlier = new_inlier & determined.placed[data.link]
        if inlier.sum() < MIN_OBSERVATIONS:
            return (f"too few observations fit the model: {int(inlier.sum())} of {len(data)} tracks with a 3D "
                    f"point; needs {MIN_OBSERVATIONS}")
        pose, it = _levenberg_marquardt(structure, camera, pose, data.subset(inlier), determined.free, None,
                                        options.max_iterations)
        iterations += it
    r, _ = pixel_residuals(structure, camera, pose, data.subset(inlier))
    sigma = _sigma(r, 6 + int(determined.free.sum()), prior, use_mad=False)
    outlier = determined.placed[data.link] & ~inlier
    return pose, determined, inlier, outlier, sigma, iterations


def _result(structure, camera, data, unknown, pose, determined, inlier, outlier, sigma, iterations, start,
            options) -> PoseResult:
    n_links = len(structure)
    n_in = int(inlier.sum())
    free = determined.free
    n_params = 6 + int(free.sum())
    extra = dict(track_ids=data.track_ids, inlier=inlier, outlier=outlier, unknown_tracks=unknown,
                 iterations=iterations, start=start)
    considered = int((inlier | outlier).sum())  # observations on links whose pose is determined
    if n_in < options.min_inlier_fraction * considered:
        return _failed(structure, f"only {n_in} of {considered} observations fit the model; needs "
                                  f"{options.min_inlier_fraction:.0%} (wrong start, or tracks of another object)", **extra)
    if 2 * n_in - n_params < 2:
        return _failed(structure, f"too few observations: {n_in} inlier tracks give {2 * n_in} residuals for "
                                  f"{n_params} unknowns; needs {n_params + 2}", **extra)
    inliers = data.subset(inlier)
    r, jac = pose_jacobian(structure, camera, pose, inliers, free)
    j = jac.reshape(-1, n_params)
    h = j.T @ j
    eig = np.linalg.eigvalsh(h)
    if not np.isfinite(sigma) or eig[0] <= COVARIANCE_RCOND * eig[-1]:
        # an exactly singular J^T J has a rounding-size or negative smallest eigenvalue
        condition = f"{eig[-1] / eig[0]:.1e}" if eig[0] > eig[-1] / 1e300 else "infinite"
        return _failed(structure, "the observations do not determine the pose (degenerate configuration: "
                                  f"condition number of J^T J {condition})", **extra)
    cov_free = sigma ** 2 * np.linalg.inv(h)
    slots = np.concatenate([np.arange(6), 6 + np.nonzero(free[1:])[0]])
    covariance = np.full((5 + n_links, 5 + n_links), np.nan)
    covariance[np.ix_(slots, slots)] = cov_free
    angles = np.where(free, pose.angles, np.nan)
    angles[0] = 0.0
    angles_std = np.full(n_links, np.nan)
    angles_std[0] = 0.0
    angles_std[1:][free[1:]] = np.sqrt(np.diag(cov_free)[6:])
    links = _fk(structure, se3.make(pose.rot, pose.trans), pose.angles)
    links[~determined.placed] = np.nan
    rot, trans = (pose.rot, pose.trans) if determined.base else (np.full((3, 3), np.nan), np.full(3, np.nan))
    if not determined.base:
        covariance[:6, :] = covariance[:, :6] = np.nan
    not_determined = [structure.tree.names[k] for k in range(1, n_links) if not free[k]]
    message = "" if determined.base else "the base pose is not determined: every seen link is below one joint"
    if not_determined:
        message = "; ".join(filter(None, [message, "no angle for joint " + ", ".join(f"'{n}'" for n in not_determined)]))
    return PoseResult(status="ok", message=message, link_names=structure.tree.names, base_rotation=rot.copy(),
                      base_translation=trans.copy(), angles=angles, angles_std=angles_std,
                      angle_reasons=determined.reasons, covariance=covariance, link_poses=links,
                      reprojection_rmse_px=float(np.sqrt(np.mean(np.sum(r * r, axis=1)))), noise_px=float(sigma),
                      **extra)


def _track_pose(structure: KnownStructure, camera: Camera, track_ids, uv, initial: PoseResult | None,
                options: TrackPoseOptions, frame: int | None) -> PoseResult:
    started = time.perf_counter()
    data, unknown, problem = _frame_data(structure, camera, track_ids, uv)
    prior = options.noise_px if options.noise_px is not None else structure.noise_px
    prior = float(prior) if prior is not None else float("nan")
    if problem:
        out = _failed(structure, problem, unknown_tracks=unknown)
    elif len(data) < MIN_OBSERVATIONS:
        out = _failed(structure, f"too few observations: {len(data)} tracks with a 3D point in this frame; needs "
                                 f"{MIN_OBSERVATIONS}", track_ids=data.track_ids, inlier=np.zeros(len(data), bool),
                      outlier=np.zeros(len(data), bool), unknown_tracks=unknown)
    else:
        out = None
        determined = _determined(structure, data.link, options.min_tracks_per_side)
        start = _warm_start(structure, camera, data, initial, determined, options) if initial is not None else None
        if start is not None:
            out = _solve(structure, camera, data, unknown, start, "initial", options, prior)
        if out is None or not out.ok:
            cold, reason = _cold_start(structure, camera, data, determined, options,
                                       _turn_reference(structure, initial))
            if cold is None:
                out = out if out is not None else _failed(structure, reason, track_ids=data.track_ids,
                                                          inlier=np.zeros(len(data), bool),
                                                          outlier=np.zeros(len(data), bool), unknown_tracks=unknown)
            else:
                cold_out = _solve(structure, camera, data, unknown, cold, "pnp", options, prior)
                out = cold_out if out is None or cold_out.ok else out
    return _with(out, frame=frame, runtime_s=time.perf_counter() - started)


def _turn_reference(structure: KnownStructure, initial: PoseResult | None) -> np.ndarray:
    """(L,) the angles a start takes its whole turns from (:func:`_in_turn`): the previous
    frame's where it has them, else the model's (``structure.angle_centre``)."""
    if initial is None or len(initial.angles) != len(structure):
        return structure.angle_centre
    return np.where(np.isfinite(initial.angles), initial.angles, structure.angle_centre)


def _solve(structure, camera, data, unknown, pose, start, options, prior) -> PoseResult:
    fit = _estimate(structure, camera, data, pose, options, prior)
    if isinstance(fit, str):
        return _failed(structure, fit, track_ids=data.track_ids, inlier=np.zeros(len(data), bool),
                       outlier=np.zeros(len(data), bool), unknown_tracks=unknown, start=start)
    return _result(structure, camera, data, unknown, *fit, start, options)


def _with(pose: PoseResult, **changes) -> PoseResult:
    from dataclasses import replace

    return replace(pose, **changes)


# ---------------------------------------------------------------------------------------------
# Public entry points


def track_pose(result: Result, track_ids, uv, camera: Camera, initial: PoseResult | None = None,
               options: TrackPoseOptions | None = None, frame: int | None = None) -> PoseResult:
    """Base pose and joint angles of one frame from its tracks, against the solved model ``result``.

    track_ids: (n,) ids of the tracks seen (as in result.points); uv: (n, 2) their pixels (OpenCV
        convention; NaN rows are ignored, as are tracks without a 3D point in the result)
    camera: the camera of the new frame (the result's structure is in its reference camera frame)
    initial: a previous estimate to start from (the last frame of a stream); None starts by PnP
    returns: a PoseResult; ``status == "failed"`` with the reason for data that do not determine
        the pose. Raises InputError if ``result`` cannot serve as a model.
    """
    structure = KnownStructure.from_result(result)
    return _track_pose(structure, camera, track_ids, uv, initial, options or TrackPoseOptions(), frame)


class PoseTracker:
    """Pose tracking on a live stream: the model prepared once, each frame started from the last::

        tracker = PoseTracker(result, camera)
        for frame, (ids, uv) in enumerate(stream):
            pose = tracker.update(ids, uv, frame=frame)
            if pose.ok:
                draw(pose.link_poses)

    warm_start: start each frame from the last successful one (False: every frame by PnP)
    source: the result's name in the InputError raised if it cannot serve as a model
    """

    def __init__(self, result: Result, camera: Camera, options: TrackPoseOptions | None = None,
                 warm_start: bool = True, source: str = "result"):
        self.structure = KnownStructure.from_result(result, source)
        self.camera = camera
        self.options = options or TrackPoseOptions()
        self.warm_start = warm_start
        self.last: PoseResult | None = None

    def update(self, track_ids, uv, frame: int | None = None) -> PoseResult:
        """The pose of the next frame; see :func:`track_pose` for the arguments."""
        initial = self.last if self.warm_start else None
        pose = _track_pose(self.structure, self.camera, track_ids, uv, initial, self.options, frame)
        if pose.ok and pose.base_determined:
            self.last = pose
        return pose

    def reset(self) -> None:
        """Forget the last frame (the next one starts by PnP)."""
        self.last = None


def frame_observations(observations: Observations, frame: int) -> tuple[tuple[str, ...], np.ndarray]:
    """Track ids (n,) and pixels (n, 2) of one frame of ``observations``."""
    rows = np.nonzero(observations.frame == frame)[0]
    return tuple(observations.track_ids[t] for t in observations.track[rows]), observations.uv[rows]


def track_pose_sequence(result: Result, observations: Observations, camera: Camera, frames=None, *,
                        warm_start: bool = True, options: TrackPoseOptions | None = None,
                        source: str = "result") -> list[PoseResult]:
    """:func:`track_pose` of every frame (or of ``frames``, in the order given), each started from the
    last successful one when ``warm_start``; one PoseResult per frame, its ``frame`` set."""
    tracker = PoseTracker(result, camera, options, warm_start, source)
    frames = observations.frames if frames is None else np.asarray(frames, dtype=np.int64)
    return [tracker.update(*frame_observations(observations, int(f)), frame=int(f)) for f in frames]
