"""The reprojection model of articulated bundle adjustment and its Jacobian blocks.

Parameters of one state (see :class:`State`): the base pose of every frame, the line (axis and
point) of every joint, the joint angles of every frame and the 3D point of every track. The
Jacobian is taken with respect to local perturbations at the current state:

- frame f: ``omega`` (3, ``R <- exp(omega) R``), ``dT`` (3), ``d theta`` (one per joint);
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

    def cam_from_ref_link(self, tree: KinematicTree) -> np.ndarray:
        """(F, L, 4, 4) pose of every link in every frame."""
        return forward_kinematics(tree, se3.make(self.rot, self.trans), self.axes, self.points_on_axis, self.angles)


def across_basis(axes) -> np.ndarray:
    """(L, 3, 2) orthonormal bases of the planes across the axes (L, 3)."""
    axes = np.asarray(axes, dtype=np.float64)
    helper = np.where(np.abs(axes[:, [0]]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    e1 = np.cross(axes, helper)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(axes, e1)
    return np.stack([e1, e2], axis=-1)


@dataclass(frozen=True)
class Layout:
    """Which parameters are free, and where they sit in the parameter vector.

    free_frames: (F,) bool, the reference frame and unsolved frames are not free
    free_joints: (L,) bool, the base and undetermined joints are not free
    free_points: (P,) bool
    """

    tree: KinematicTree
    free_frames: np.ndarray
    free_joints: np.ndarray
    free_points: np.ndarray

    @property
    def frame_size(self) -> int:
        return 6 + len(self.tree) - 1

    @property
    def n_frames(self) -> int:
        return int(self.free_frames.sum())

    @property
    def n_joint_params(self) -> int:
        return 4 * int(self.free_joints.sum())

    @property
    def n_points(self) -> int:
        return int(self.free_points.sum())

    def frame_slot(self) -> np.ndarray:
        """(F,) position of each frame among the free frames, -1 where fixed."""
        return np.where(self.free_frames, np.cumsum(self.free_frames) - 1, -1)

    def joint_slot(self) -> np.ndarray:
        return np.where(self.free_joints, np.cumsum(self.free_joints) - 1, -1)

    def point_slot(self) -> np.ndarray:
        return np.where(self.free_points, np.cumsum(self.free_points) - 1, -1)


def project(state: State, tree, obs_frame, obs_track, obs_link):
    """Camera-frame points Y (n, 3) of the observations and the link poses (F, L, 4, 4)."""
    g = state.cam_from_ref_link(tree)
    pose = g[obs_frame, obs_link]
    return np.einsum("nij,nj->ni", pose[:, :3, :3], state.xyz[obs_track]) + pose[:, :3, 3], g


def residuals(state: State, tree, obs, whiten) -> np.ndarray:
    """Pixel residuals (n, 2) of the observations.

    obs: (frame row (n,), track (n,), link (n,), normalized observation (n, 2)); whiten: (n, 2, 2)
    """
    frame, track, link, x_obs = obs
    y, _ = project(state, tree, frame, track, link)
    with np.errstate(divide="ignore", invalid="ignore"):
        x = np.where(y[:, 2:3] > 0.0, y[:, :2] / y[:, 2:3], np.nan)  # behind the camera: no image
    return np.einsum("nij,nj->ni", whiten, x - x_obs)


def depths(state: State, tree, obs) -> np.ndarray:
    """(n,) depth of every observed point in its frame's camera."""
    frame, track, link, _ = obs
    return project(state, tree, frame, track, link)[0][:, 2]


def jacobian_blocks(state: State, layout: Layout, obs, whiten):
    """Residuals and their Jacobian, split by parameter block.

    returns: r (n, 2); j_frame (n, 2, 6 + N); j_joint (n, 2, 4 N) over all non-base joints
        (columns of fixed joints are zero); j_point (n, 2, 3)
    """
    tree = layout.tree
    frame, track, link, x_obs = obs
    y, g = project(state, tree, frame, track, link)
    z = y[:, 2]
    x = y[:, :2] / z[:, None]
    r = np.einsum("nij,nj->ni", whiten, x - x_obs)
    d_pi = np.zeros((len(z), 2, 3))
    d_pi[:, 0, 0] = d_pi[:, 1, 1] = 1.0 / z
    d_pi[:, :, 2] = -x / z[:, None]
    j_y = whiten @ d_pi  # (n, 2, 3)

    n_joints = len(tree) - 1
    j_frame = np.zeros((len(z), 2, 6 + n_joints))
    j_frame[:, :, 0:3] = j_y @ -so3.skew(y - state.trans[frame])
    j_frame[:, :, 3:6] = j_y

    parent = np.array([max(p, 0) for p in tree.parents])
    g_parent = g[:, parent]  # (F, L, 4, 4): pose of each joint's parent link
    axis_now = np.einsum("flij,lj->fli", g_parent[..., :3, :3], state.axes)
    point_now = np.einsum("flij,lj->fli", g_parent[..., :3, :3], state.points_on_axis) + g_parent[..., :3, 3]
    moves = tree.moved_by()
    lever = y[:, None, :] - point_now[frame]  # (n, L, 3)
    d_theta = np.einsum("nij,nlj->nil", j_y, np.cross(axis_now[frame], lever)) * moves[link][:, None, :]
    j_frame[:, :, 6:] = d_theta[:, :, 1:]

    basis = across_basis(np.where(np.isfinite(state.axes), state.axes, [0.0, 0.0, 1.0]))  # (L, 3, 2)
    w = state.axes[None] * state.angles[:, :, None]  # (F, L, 3)
    rot_joint = so3.exp(w)
    r_parent = g_parent[..., :3, :3]
    # n <- exp(B a) n: dn = -[n]x B a turns the joint rotation by J_l(theta n) theta dn, so
    # dY = -[Y - q']x R_parent J_l theta dn; q <- q + B b: dY = R_parent (I - R_joint) B b
    m_axis = r_parent @ so3.left_jacobian(w) @ (-so3.skew(state.axes))[None] @ basis[None] * state.angles[:, :, None, None]
    m_point = r_parent @ (np.eye(3) - rot_joint) @ basis[None]  # (F, L, 3, 2)
    d_axis = np.einsum("nij,nljk->nlik", j_y, -np.einsum("nlab,nlbk->nlak", so3.skew(lever), m_axis[frame]))
    d_point = np.einsum("nij,nljk->nlik", j_y, m_point[frame])
    mask = moves[link][:, :, None, None]
    j_joint = np.concatenate([d_axis * mask, d_point * mask], axis=-1)[:, 1:]  # (n, N, 2, 4)
    j_joint = np.moveaxis(j_joint, 2, 1).reshape(len(z), 2, 4 * n_joints)
    j_point = j_y @ g[frame, link, :3, :3]
    return r, j_frame, j_joint, j_point


def retract(state: State, layout: Layout, delta) -> State:
    """The state moved by the parameter step ``delta`` (layout order: frames, joints, points)."""
    tree = layout.tree
    n_joints = len(tree) - 1
    fs = layout.frame_size
    nf, nj = layout.n_frames, layout.n_joint_params
    d_frame = delta[: nf * fs].reshape(nf, fs)
    d_joint = delta[nf * fs: nf * fs + nj].reshape(-1, 4)
    d_point = delta[nf * fs + nj:].reshape(-1, 3)
    rot, trans, angles = state.rot.copy(), state.trans.copy(), state.angles.copy()
    ff = layout.free_frames
    rot[ff] = so3.exp(d_frame[:, 0:3]) @ rot[ff]
    trans[ff] += d_frame[:, 3:6]
    angles[ff, 1:] += d_frame[:, 6:6 + n_joints]
    axes, points_on_axis = state.axes.copy(), state.points_on_axis.copy()
    fj = layout.free_joints
    if fj.any():
        basis = across_basis(axes[fj])
        axes[fj] = np.einsum("lij,lj->li", so3.exp(np.einsum("lij,lj->li", basis, d_joint[:, :2])), axes[fj])
        points_on_axis[fj] += np.einsum("lij,lj->li", basis, d_joint[:, 2:])
    xyz = state.xyz.copy()
    xyz[layout.free_points] += d_point
    return replace(state, rot=rot, trans=trans, angles=angles, axes=axes, points_on_axis=points_on_axis, xyz=xyz)
