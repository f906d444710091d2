"""The reprojection model of articulated bundle adjustment and its Jacobian blocks.

Parameters of one state (see :class:`State`): the base pose of every frame, the line (axis and
point) of every joint, the joint angles of every frame and the 3D point of every track. The
Jacobian is taken with respect to local perturbations at the current state:

- frame f: ``omega`` (3) and ``dT`` (3), a rotation about the frame's pivot ``c_f``
  (``R <- exp(omega) R``, ``T <- c_f + exp(omega) (T - c_f) + dT``, see :func:`frame_pivots`),
  and ``d theta`` (one per joint);
- joint k: ``a`` (2, ``n <- exp(B a) n``) and ``b`` (2, ``q <- q + B b``), with B (3, 2) an
  orthonormal basis across the axis, so the point never slides along its own axis (a gauge);
- point p: ``dX`` (3, reference coordinates).

Residuals are in pixels: ``W (pi(Y) - x_obs)`` with Y the point in the camera frame, pi the
pinhole projection to normalized coordinates and W the 2x2 Jacobian of distortion and
intrinsics at the observation, so the distortion model enters to first order in the residual.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ..geometry import se3, so3
from ..model import KinematicTree, forward_kinematics

# A rigid object alone: the tree of the per-link rigid adjustments.
ONE_LINK = KinematicTree(("link",), (-1,))


@dataclass(frozen=True)
class State:
    """rot (F, 3, 3), trans (F, 3): base pose of each frame; angles (F, L) (column 0 unused);
    axes, points_on_axis (L, 3) joint lines (row 0 unused); xyz (P, 3) reference coordinates."""

    rot: np.ndarray
    trans: np.ndarray
    angles: np.ndarray
    axes: np.ndarray
    points_on_axis: np.ndarray
    xyz: np.ndarray

    def cam_from_ref_link(self, tree: KinematicTree, frames=None) -> np.ndarray:
        """(F, L, 4, 4) pose of every link in every frame, or (F', L, 4, 4) in ``frames`` (F',)."""
        if frames is None:
            return forward_kinematics(tree, se3.make(self.rot, self.trans), self.axes, self.points_on_axis,
                                      self.angles)
        return forward_kinematics(tree, se3.make(self.rot[frames], self.trans[frames]), self.axes, self.points_on_axis,
                                  self.angles[frames])


def across_basis(axes) -> np.ndarray:
    """(L, 3, 2) orthonormal bases of the planes across the axes (L, 3)."""
    axes = np.asarray(axes, dtype=np.float64)
    out = np.empty(axes.shape + (2,))
    helper = np.zeros_like(axes)
    helper[:, 0] = np.abs(axes[:, 0]) < 0.9
    helper[:, 1] = 1.0 - helper[:, 0]
    e1 = so3.cross(axes, helper, out=out[..., 0])
    e1 /= np.sqrt(np.sum(e1 * e1, axis=1, keepdims=True))
    so3.cross(axes, e1, out=out[..., 1])
    return out


def frame_pivots(state: State, layout: "Layout") -> np.ndarray:
    """(F, 3) the centre of the frames' rotation perturbations: the centroid of the free points
    (reference coordinates) carried by each frame's base pose.

    Rotating about the camera (or the base origin, near the reference camera) moves a distant
    object mostly sideways, so a turn of the object about itself is a near cancellation of
    ``omega`` and ``dT``: an ill-conditioned frame block whose weak direction the diagonal
    damping of Levenberg-Marquardt holds back (linear convergence, runs ending at their
    iteration limit). About the object's centre that turn is ``omega`` alone.
    """
    xyz = state.xyz[layout.free_points]
    finite = np.isfinite(xyz).all(axis=1)
    if not finite.all():
        xyz = xyz[finite]
    centre = xyz.sum(axis=0) / len(xyz) if len(xyz) else np.zeros(3)
    return np.einsum("fij,j->fi", state.rot, centre) + state.trans


@dataclass(frozen=True)
class Layout:
    """Which parameters are free, and where they sit in the parameter vector.

    free_frames: (F,) bool, the reference frame and unsolved frames are not free
    free_joints: (L,) bool, the base and undetermined joints are not free: their angles are held
    free_points: (P,) bool
    lines_held: the free joints' angles are free and their lines held (a local adjustment
    inside fixed structure, :mod:`.bundle_local`)
    smooth_joint, smooth_basis: a joint (not among free_joints) whose line is free and whose
    angles move only along the columns of smooth_basis (F, K) (rows of frames that are not
    free 0): ``theta_j += smooth_basis @ c``, its K coefficients c after the lines' parameters
    (:mod:`.smooth_turn`); 0 and None: no such joint
    """

    tree: KinematicTree
    free_frames: np.ndarray
    free_joints: np.ndarray
    free_points: np.ndarray
    lines_held: bool = False
    smooth_joint: int = 0
    smooth_basis: np.ndarray | None = None

    @property
    def frame_size(self) -> int:
        return 6 + len(self.tree) - 1

    @property
    def n_frames(self) -> int:
        return int(np.count_nonzero(self.free_frames))

    @property
    def free_lines(self) -> np.ndarray:
        """(L,) bool: the joints whose lines are free."""
        if self.lines_held:
            return np.zeros_like(self.free_joints)
        if not self.smooth_joint:
            return self.free_joints
        return self.free_joints | (np.arange(len(self.free_joints)) == self.smooth_joint)

    @property
    def n_smooth(self) -> int:
        """K, the smooth joint's angle coefficients (0 without one)."""
        return 0 if not self.smooth_joint else self.smooth_basis.shape[1]

    @property
    def n_joint_params(self) -> int:
        return 4 * int(np.count_nonzero(self.free_lines)) + self.n_smooth

    @property
    def n_points(self) -> int:
        return int(np.count_nonzero(self.free_points))

    @property
    def n_params(self) -> int:
        """Free parameters, less the one scale the depth prior fixes. A frame's angle slots of
        joints that are not free hold no parameter (their columns are 0): counted, they took 19
        degrees of freedom per joint held rigid over 20 frames from the test against free links,
        which then rejected the true model of a joint that never turns (still-joint seed 37:
        p 0.0005 over 184 dof, 0.009 over the 203 it has)."""
        frame_params = 6 + int(np.count_nonzero(self.free_joints))
        return self.n_frames * frame_params + self.n_joint_params + 3 * self.n_points - 1

    def frame_slot(self) -> np.ndarray:
        """(F,) position of each frame among the free frames, -1 where fixed."""
        return np.where(self.free_frames, np.cumsum(self.free_frames) - 1, -1)

    def joint_slot(self) -> np.ndarray:
        return np.where(self.free_lines, np.cumsum(self.free_lines) - 1, -1)

    def point_slot(self) -> np.ndarray:
        return np.where(self.free_points, np.cumsum(self.free_points) - 1, -1)


@dataclass(frozen=True)
class Projection:
    """The observations at one state: y (n, 3) their points in the camera, x (n, 2) their
    normalized images (NaN behind the camera), r (n, 2) pixel residuals; g (F, L, 4, 4) the
    link poses (F' frames: those of the :class:`SortedRows` it was made with) and pose (n, 4, 4)
    each observation's link pose."""

    y: np.ndarray
    x: np.ndarray
    r: np.ndarray
    g: np.ndarray
    pose: np.ndarray


def projection(state: State, tree, obs, whiten, rows: "SortedRows | None" = None) -> Projection:
    """:class:`Projection` of the observations obs (frame row (n,), track (n,), link (n,),
    normalized observation (n, 2)); whiten: (n, 2, 2); rows: their :class:`SortedRows` where
    sorted, to pose only the frames observed (a screen holds a few of a long sequence's)."""
    frame, track, link, x_obs = obs
    if rows is None:
        g, at = state.cam_from_ref_link(tree), frame
    else:
        g, at = state.cam_from_ref_link(tree, rows.frames), rows.position
    pose = np.take(g.reshape(-1, 4, 4), at * len(tree) + link, axis=0)  # whole matrices: one gather
    y = np.einsum("nij,nj->ni", pose[:, :3, :3], state.xyz[track]) + pose[:, :3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        x = np.where(y[:, 2:3] > 0.0, y[:, :2] / y[:, 2:3], np.nan)  # behind the camera: no image
    e = x - x_obs
    r = whiten[:, :, 0] * e[:, None, 0] + whiten[:, :, 1] * e[:, None, 1]
    return Projection(y, x, r, g, pose)


def project(state: State, tree, obs_frame, obs_track, obs_link):
    """Camera-frame points Y (n, 3) of the observations and the link poses (F, L, 4, 4)."""
    g = state.cam_from_ref_link(tree)
    pose = np.take(g.reshape(-1, 4, 4), obs_frame * len(tree) + obs_link, axis=0)
    return np.einsum("nij,nj->ni", pose[:, :3, :3], state.xyz[obs_track]) + pose[:, :3, 3], g


def residuals(state: State, tree, obs, whiten) -> np.ndarray:
    """Pixel residuals (n, 2) of the observations (NaN behind the camera).

    obs: (frame row (n,), track (n,), link (n,), normalized observation (n, 2)); whiten: (n, 2, 2)
    """
    return projection(state, tree, obs, whiten).r


def depths(state: State, tree, obs) -> np.ndarray:
    """(n,) depth of every observed point in its frame's camera."""
    frame, track, link, _ = obs
    return project(state, tree, frame, track, link)[0][:, 2]


class SortedRows:
    """What the Jacobian rows of observations sorted by frame share over the states of a
    problem: frame (n,), bounds (F + 1,) the first row (2 per observation) of each frame, frames
    (F',) the frames with observations and position (n,) each observation's among them, mask
    (n, 1, N + 4 K) whether each joint column moves each observation.

    frame, link: (n,) of the observations, ``frame`` sorted; n_frames: F; joints: (K,) joint
    indices (1..N) whose lines get columns
    """

    def __init__(self, tree, frame, link, n_frames: int, joints):
        self.joints = np.asarray(joints, dtype=np.int64)
        self.frame = frame
        self.bounds = 2 * np.searchsorted(frame, np.arange(n_frames + 1))
        self.frames = np.nonzero(self.bounds[1:] > self.bounds[:-1])[0]
        self.position = np.searchsorted(self.frames, frame)
        self.mask = _column_mask(tree, self.joints)[link][:, None, :]
        self._still = {}  # by row width: see still_entries

    def still_entries(self, width: int) -> np.ndarray:
        """Flat positions in an (n, 2, width) row array of the joint columns (from column 6) that
        do not move their observation: zeroing them by one indexed assignment costs a quarter
        of multiplying the strided columns by the mask."""
        if width not in self._still:
            obs, col = np.nonzero(self.mask[:, 0, :] == 0.0)
            self._still[width] = ((2 * obs[:, None] + np.arange(2)) * width + 6 + col[:, None]).ravel()
        return self._still[width]


def jacobian_blocks(state: State, layout: Layout, obs, whiten):
    """Residuals and their Jacobian, split by parameter block.

    returns: r (n, 2); j_frame (n, 2, 6 + N); j_joint (n, 2, 4 N) over all non-base joints
        (fixed joints included); j_point (n, 2, 3)
    """
    frame, track, link, x_obs = obs
    order = np.argsort(frame, kind="stable")  # parameter_jacobians wants the frames sorted
    obs_sorted = (frame[order], track[order], link[order], x_obs[order])
    rows = SortedRows(layout.tree, obs_sorted[0], obs_sorted[2], len(state.rot), np.arange(1, len(layout.tree)))
    p = projection(state, layout.tree, obs_sorted, whiten[order], rows)
    blocks = parameter_jacobians(state, layout, rows, point_jacobian(p, whiten[order]), p)
    back = np.argsort(order)
    return (p.r[back],) + tuple(b[back] for b in blocks)


def point_jacobian(p: Projection, whiten, row_scale=None) -> np.ndarray:
    """dr/dY (n, 2, 3) at the projection p, each observation's rows times row_scale (n,) where
    given (the square roots of robust weights)."""
    # d pi / dY = [I | -x] / z, so W d pi = [W | -W x] / z
    scale = 1.0 / p.y[:, 2] if row_scale is None else row_scale / p.y[:, 2]
    j_y = np.empty((len(p.y), 2, 3))
    j_y[:, :, :2] = whiten * scale[:, None, None]
    j_y[:, :, 2] = -(whiten[:, :, 0] * p.x[:, None, 0] + whiten[:, :, 1] * p.x[:, None, 1]) * scale[:, None]
    return j_y


def _joint_lines(state: State, tree, g):
    """(F, N, 3) axis and (F, N, 3) point of every joint's line in the camera of every frame of
    the poses g (F, L, 4, 4)."""
    joints = np.arange(1, len(tree))
    g_parent = g[:, np.array(tree.parents)[joints]]  # (F, N, 4, 4): each joint's parent link
    r_parent = g_parent[..., :3, :3]
    axis_now = (r_parent @ state.axes[joints, :, None])[..., 0]
    point_now = (r_parent @ state.points_on_axis[joints, :, None])[..., 0] + g_parent[..., :3, 3]
    return axis_now, point_now


def line_bases(state: State, joints) -> np.ndarray:
    """(K, 3, 2) :func:`across_basis` of the axes of ``joints`` (K,), an undetermined (NaN)
    axis taken as z."""
    axes = state.axes[joints]
    return across_basis(np.where(np.isfinite(axes), axes, [0.0, 0.0, 1.0]))


def _line_motions(state: State, tree, g, frames, joints, basis):
    """How the points move with the lines of ``joints`` (K,), per frame of ``frames`` (F,) (g:
    their poses (F, L, 4, 4); basis: their :func:`line_bases`): m_axis (F, K, 2, 3) and
    m_point (F, K, 2, 3) with ``dY = m_axis[j] x (Y - point_now) da_j`` and ``dY = m_point[j] db_j``."""
    r_parent = g[:, np.array(tree.parents)[joints], :3, :3]  # (F, K, 3, 3)
    angles = state.angles[frames][:, joints]
    # n <- exp(B a) n: dn = -[n]x B a turns the joint rotation by J_l(theta n) theta dn, so
    # dY = -[Y - q']x R_parent J_l theta dn, where -[n]x B = (-e2, e1) for B = (e1, e2 = n x e1).
    # Across the unit axis J_l(theta n) theta v = sin(theta) v + (1 - cos theta) n x v, so
    # J_l theta (-e2, e1) = B [[1 - cos, sin], [-sin, 1 - cos]]: no left Jacobian to form.
    sin, one_cos = np.sin(angles), 1.0 - np.cos(angles)
    turn = np.empty(angles.shape + (2, 2))
    turn[..., 0, 0] = turn[..., 1, 1] = one_cos
    turn[..., 0, 1], turn[..., 1, 0] = sin, -sin
    m_axis = r_parent @ (basis[None] @ turn)
    # q <- q + B b: dY = R_parent (I - R_joint) B b = (R_parent - R_child) B b
    m_point = (r_parent - g[:, joints, :3, :3]) @ basis[None]
    return np.swapaxes(m_axis, -1, -2), np.swapaxes(m_point, -1, -2)


def _joint_twists(state: State, tree, g, frames, joints, basis, out) -> None:
    """Twists ``(omega, v)`` of the joint parameters, ``dY = omega x Y + v``, in the frames
    ``frames`` (F,) (g: their poses), written into out (F, N + 4 K, 6): the N angles, then per
    joint of ``joints`` (K,) its line's (a_1, a_2, b_1, b_2) (basis: their :func:`line_bases`)."""
    n_frames, n_joints, k = len(g), len(tree) - 1, len(joints)
    if not n_joints:
        return
    axis_now, point_now = _joint_lines(state, tree, g)
    # a turn about the line (axis n, point q): dY = n x (Y - q) = n x Y + q x n
    out[:, :n_joints, :3] = axis_now
    so3.cross(point_now, axis_now, out=out[:, :n_joints, 3:])
    if not k:
        return
    m_axis, m_point = _line_motions(state, tree, g, frames, joints, basis)
    line = out[:, n_joints:].reshape(n_frames, k, 4, 6)
    q = point_now[:, joints - 1, None, :]  # (F, K, 1, 3)
    line[:, :, :2, :3] = m_axis
    so3.cross(q, m_axis, out=line[:, :, :2, 3:])
    line[:, :, 2:, :3] = 0.0
    line[:, :, 2:, 3:] = m_point


def _column_mask(tree, joints) -> np.ndarray:
    """(L, N + 4 K) whether each joint column of :func:`_joint_twists` moves a link's points."""
    moves = tree.moved_by()
    return np.concatenate([moves[:, 1:], np.repeat(moves[:, joints], 4, axis=1)], axis=1).astype(np.float64)


def _frame_twists(state: State, layout: Layout, g, frames, joints, pivots, basis) -> np.ndarray:
    """(F, 6, 6 + N + 4 K) twists ``(omega, v)`` of every parameter of a frame of ``frames``
    (F,) (g: their poses) and of the joint lines, ``dY = omega x Y + v``: the rotation about the
    frame's pivot c (``omega x (Y - c)``, so ``v = c x omega``; pivots: (F_all, 3)
    :func:`frame_pivots`), the translation, then :func:`_joint_twists` (basis: the
    :func:`line_bases` of ``joints``)."""
    n_frames = len(g)
    twists = np.zeros((n_frames, 6 + len(layout.tree) - 1 + 4 * len(joints), 6))  # by parameter
    twists[:, :3, :3] = np.eye(3)
    twists[:, :3, 3:] = so3.skew(-pivots[frames])  # row i: c x e_i
    twists[:, 3:6, 3:] = np.eye(3)
    _joint_twists(state, layout.tree, g, frames, joints, basis, twists[:, 6:])
    return np.swapaxes(twists, 1, 2)  # a view: BLAS takes the transposed blocks as they are


def parameter_jacobians(state: State, layout: Layout, rows: SortedRows, j_y, p: Projection, out=None,
                        pivots=None, basis=None):
    """Jacobian blocks from dr/dY (:func:`point_jacobian`), by the chain rule.

    rows: the observations' :class:`SortedRows` (sorted by frame); p: their projection (made
    with rows); out:
    optional (n, 2, W) array to write into, ``W >= 6 + N + 4 K + 3``: columns ``[0, 6 + N)``
    j_frame, then ``4 K`` j_joint, the last 3 j_point (the ones between are the caller's);
    pivots, basis: the state's :func:`frame_pivots` and the :func:`line_bases` of rows.joints
    where the caller has them (:func:`retract` wants them too).
    returns views: j_frame (n, 2, 6 + N); j_joint (n, 2, 4 K), per joint the columns (a_1, a_2,
    b_1, b_2); j_point (n, 2, 3)
    """
    n, fs, nj = len(p.y), layout.frame_size, 4 * len(rows.joints)
    if out is None:
        out = np.empty((n, 2, fs + nj + 3))
    if pivots is None:
        pivots = frame_pivots(state, layout)
    np.matmul(j_y, p.pose[:, :3, :3], out=out[:, :, -3:])
    if fs + nj == 6:  # a rigid object: R <- exp(omega) R about the pivot c, dY = omega x (Y - c)
        so3.cross((p.y - pivots[rows.frame])[:, None, :], j_y, out=out[:, :, :3])
        out[:, :, 3:6] = j_y
        return out[:, :, :6], out[:, :, 6:6], out[:, :, -3:]
    # Each frame or joint parameter moves every point of a frame by one twist, dY = omega x Y + v,
    # so its column is u.(omega x Y + v) = (Y x u).omega + u.v with u a row of dr/dY: one
    # (2 n_f, 6) x (6, columns) product per frame instead of per-observation cross products.
    wu = np.empty((n, 2, 6))
    so3.cross(p.y[:, None, :], j_y, out=wu[:, :, :3])
    wu[:, :, 3:] = j_y
    wu = wu.reshape(2 * n, 6)
    if basis is None:
        basis = line_bases(state, rows.joints)
    twists = _frame_twists(state, layout, p.g, rows.frames, rows.joints, pivots, basis)
    flat = out.reshape(2 * n, -1)
    bounds = rows.bounds
    for i, f in enumerate(rows.frames):
        np.matmul(wu[bounds[f]:bounds[f + 1]], twists[i], out=flat[bounds[f]:bounds[f + 1], :fs + nj])
    out.reshape(-1)[rows.still_entries(out.shape[2])] = 0.0
    return out[:, :, :fs], out[:, :, fs:fs + nj], out[:, :, -3:]


def retract(state: State, layout: Layout, delta, pivots=None, basis=None) -> State:
    """The state moved by the parameter step ``delta`` (layout order: frames, joints, points).

    pivots: (F, 3) :func:`frame_pivots` of the state and basis: (K, 3, 2) the :func:`line_bases`
    of its free joints, where the caller has them (they are those of the Jacobian)."""
    tree = layout.tree
    n_joints = len(tree) - 1
    fs = layout.frame_size
    nf, nl = layout.n_frames, layout.n_joint_params - layout.n_smooth
    d_frame = delta[: nf * fs].reshape(nf, fs)
    d_joint = delta[nf * fs: nf * fs + nl].reshape(-1, 4)
    d_smooth = delta[nf * fs + nl: nf * fs + layout.n_joint_params]
    d_point = delta[nf * fs + layout.n_joint_params:].reshape(-1, 3)
    rot, trans, angles = state.rot.copy(), state.trans.copy(), state.angles.copy()
    ff = layout.free_frames
    turn = so3.exp(d_frame[:, 0:3])
    pivot = (frame_pivots(state, layout) if pivots is None else pivots)[ff]
    rot[ff] = turn @ rot[ff]
    trans[ff] = pivot + np.einsum("fij,fj->fi", turn, trans[ff] - pivot) + d_frame[:, 3:6]
    angles[ff, 1:] += d_frame[:, 6:6 + n_joints]
    if layout.smooth_joint:
        angles[:, layout.smooth_joint] += layout.smooth_basis @ d_smooth
    axes, points_on_axis = state.axes.copy(), state.points_on_axis.copy()
    fj = layout.free_lines
    if fj.any():
        if basis is None:
            basis = across_basis(axes[fj])
        axes[fj] = np.einsum("lij,lj->li", so3.exp(np.einsum("lij,lj->li", basis, d_joint[:, :2])), axes[fj])
        points_on_axis[fj] += np.einsum("lij,lj->li", basis, d_joint[:, 2:])
    xyz = state.xyz.copy()
    xyz[layout.free_points] += d_point
    return replace(state, rot=rot, trans=trans, angles=angles, axes=axes, points_on_axis=points_on_axis, xyz=xyz)
