"""What an estimation returns: the structure, the motion, the points and how it went.

This is the in-memory form of result.json (../docs/formats.md); a truth file has the same form.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from .geometry import se3
from .model import KinematicTree

SCALE_GAUGE = "median depth of the reconstructed points at the reference frame is 1"


@dataclass
class Result:
    """Articulated structure and motion in the reference camera frame.

    tree: the kinematic tree (link 0 is the base)
    reference_frame: frame whose camera coordinates and configuration hold the structure
    scale_gauge: the rule that fixes the global scale
    joint_axis, joint_point: (L, 3) unit axis and canonical point of the joint of each link;
        row 0 (base) and undetermined joints are NaN
    joint_reason: (L,) why a joint is undetermined, else None
    axis_std_deg, point_std: (L,) one standard deviation, NaN where not estimated
    frames: (F,) solved frames, increasing, the reference included
    base_rotation: (F, 3, 3), base_translation: (F, 3) base pose of each frame
    angles: (F, L) joint angles in radians (column 0 is 0), angles_std: (F, L) or None
    point_tracks: (P,) track ids, point_links: (P,) link index, points: (P, 3)
    status: "ok" or "failed"; message: why it failed
    diagnostics: method, reprojection_rmse_px, failed_frames, outlier_tracks, ... (result.json)
    """

    tree: KinematicTree
    reference_frame: int
    scale_gauge: str
    joint_axis: np.ndarray
    joint_point: np.ndarray
    frames: np.ndarray
    base_rotation: np.ndarray
    base_translation: np.ndarray
    angles: np.ndarray
    point_tracks: tuple[str, ...] = ()
    point_links: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    joint_reason: tuple[str | None, ...] | None = None
    axis_std_deg: np.ndarray | None = None
    point_std: np.ndarray | None = None
    angles_std: np.ndarray | None = None
    status: str = "ok"
    message: str = ""
    diagnostics: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.joint_reason is None:
            self.joint_reason = (None,) * len(self.tree)

    @classmethod
    def failure(cls, tree: KinematicTree, reference_frame: int, message: str, diagnostics: dict | None = None,
                scale_gauge: str = SCALE_GAUGE) -> "Result":
        """A failed estimation: no structure, no frames, the reason in ``message``."""
        nan = np.full((len(tree), 3), np.nan)
        return cls(tree=tree, reference_frame=int(reference_frame), scale_gauge=scale_gauge, joint_axis=nan,
                   joint_point=nan.copy(), frames=np.zeros(0, np.int64), base_rotation=np.zeros((0, 3, 3)),
                   base_translation=np.zeros((0, 3)), angles=np.zeros((0, len(tree))), status="failed",
                   message=message, diagnostics=dict(diagnostics or {}))

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    def frame_index(self, frame: int) -> int:
        """Row of ``frame`` in the per-frame arrays; raises KeyError if it was not solved."""
        hits = np.nonzero(self.frames == frame)[0]
        if len(hits) == 0:
            raise KeyError(f"frame {frame} is not in the result")
        return int(hits[0])

    def cam_from_ref_base(self) -> np.ndarray:
        """Base pose of each solved frame, (F, 4, 4)."""
        out = np.zeros((len(self.frames), 4, 4))
        out[:, :3, :3] = self.base_rotation
        out[:, :3, 3] = self.base_translation
        out[:, 3, 3] = 1.0
        return out

    def link_poses(self) -> np.ndarray:
        """``cam_from_ref`` of every link in every solved frame, (F, L, 4, 4).

        Undetermined joints (NaN axis) are treated as rigid (angle 0).
        """
        from .model import forward_kinematics

        rigid = ~np.isfinite(self.joint_axis).all(axis=1)
        axes = np.where(rigid[:, None], (0.0, 0.0, 1.0), self.joint_axis)
        pts = np.nan_to_num(self.joint_point, nan=0.0)
        angles = np.where(rigid[None, :], 0.0, np.nan_to_num(self.angles, nan=0.0))
        return forward_kinematics(self.tree, self.cam_from_ref_base(), axes, pts, angles)


def canonical_joint_point(axis, point_on_axis, child_points) -> np.ndarray:
    """(3,) the formats spec's canonical joint point: the point of the axis line (unit ``axis``
    (3,) through ``point_on_axis`` (3,)) closest to the centroid of ``child_points`` (K, 3)."""
    return point_on_axis + axis * ((child_points.mean(axis=0) - point_on_axis) @ axis)


def continuous_angles(angles, ref_row: int) -> np.ndarray:
    """Each joint's ``angles`` (F, L) (rad, NaN where unknown) moved by whole turns so that no
    two of its consecutive known angles differ by more than pi, the one at row ``ref_row``
    unchanged: the same poses, as a joint turns through them (a start whose angles are each
    frame's own in (-pi, pi] can leave a jump of a whole turn in the adjusted answer: tracks-mid
    seed 11, from 48 deg to -306 and back to 56)."""
    angles = np.asarray(angles, np.float64)
    out = angles.copy()
    for col in range(angles.shape[1]):
        known = np.isfinite(angles[:, col])
        if known.sum() < 2:
            continue
        turns = np.round((np.unwrap(angles[known, col]) - angles[known, col]) / (2.0 * np.pi))
        if known[ref_row]:
            turns -= turns[np.count_nonzero(known[:ref_row])]
        out[known, col] = angles[known, col] + 2.0 * np.pi * turns
    return out


def rereference(result: Result, frame: int) -> Result:
    """The same structure and motion expressed with ``frame`` as the reference frame.

    Link i moves by G_i(t) G_i(K)^-1 from the new reference K: the base pose becomes
    G_0(t) G_0(K)^-1, each joint axis and point is moved by its parent's pose G_p(K), the angles
    become theta(t) - theta(K) and each point is moved by its link's pose. Angle standard
    deviations, which are relative to the old reference, are dropped. An angle unknown at K (its
    link not seen there) is taken as 0 there, as :meth:`Result.link_poses` takes it: that joint
    keeps its old reference position and its angles (else all of them would be unknown).
    """
    if frame == result.reference_frame:
        return result
    k = result.frame_index(frame)
    cam_from_ref_link = result.link_poses()  # (F, L, 4, 4)
    at_k = cam_from_ref_link[k]
    parents = np.array([max(p, 0) for p in result.tree.parents])
    axis = np.einsum("lij,lj->li", at_k[parents, :3, :3], result.joint_axis)
    point = se3.apply(at_k[parents], result.joint_point)
    cam_from_new_base = cam_from_ref_link[:, 0] @ se3.inverse(at_k[0])
    return replace(
        result,
        reference_frame=int(frame),
        joint_axis=axis,
        joint_point=point,
        base_rotation=cam_from_new_base[:, :3, :3],
        base_translation=cam_from_new_base[:, :3, 3],
        angles=result.angles - np.nan_to_num(result.angles[k]),
        points=se3.apply(at_k[result.point_links], result.points),
        angles_std=None,
    )
