"""Kinematic tree: rigid links joined by 1-DOF revolute joints, and its forward kinematics.

Links are stored parents-first; link 0 is the base. Joint arrays are indexed by the child link
(row i is the joint between link i and its parent); row 0, the base, is unused.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import se3


class ModelError(ValueError):
    """The links do not form a tree with one base; the message says why."""


@dataclass(frozen=True)
class KinematicTree:
    """names: link names, parents first; parents: (L,) index of each link's parent, -1 for the base."""

    names: tuple[str, ...]
    parents: tuple[int, ...]

    @classmethod
    def from_parent_names(cls, links: list[tuple[str, str | None]]) -> "KinematicTree":
        """Build from (name, parent name or None) pairs in any order; checks one root and no cycle."""
        names = [n for n, _ in links]
        seen = set()
        for n in names:
            if n in seen:
                raise ModelError(f"link '{n}' is listed twice")
            seen.add(n)
        parent_of = dict(links)
        roots = [n for n, p in links if p is None]
        if len(roots) != 1:
            raise ModelError(
                f"exactly one link must have no parent (the base); found {len(roots)}: {roots}"
            )
        for n, p in links:
            if p is not None and p not in parent_of:
                raise ModelError(f"link '{n}' has parent '{p}', which is not a link of the model")
        order: list[str] = []
        depth_first = [roots[0]]
        children = {n: [c for c, p in links if p == n] for n in names}
        while depth_first:
            n = depth_first.pop()
            order.append(n)
            depth_first.extend(reversed(children[n]))
        if len(order) != len(names):
            cyclic = sorted(set(names) - set(order))
            raise ModelError(f"links {cyclic} form a cycle and are not connected to the base")
        index = {n: i for i, n in enumerate(order)}
        parents = tuple(-1 if parent_of[n] is None else index[parent_of[n]] for n in order)
        return cls(tuple(order), parents)

    @classmethod
    def chain(cls, names) -> "KinematicTree":
        """A serial chain base -> names[1] -> names[2] -> ..."""
        names = tuple(names)
        return cls(names, tuple(range(-1, len(names) - 1)))

    def __len__(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        return self.names.index(name)

    def parent_name(self, i: int) -> str | None:
        return None if self.parents[i] < 0 else self.names[self.parents[i]]

    def path(self, i: int) -> list[int]:
        """Links from the first child of the base down to link i (the joints that move it)."""
        out = []
        while i > 0:
            out.append(i)
            i = self.parents[i]
        return out[::-1]

    def children(self, i: int) -> list[int]:
        return [c for c, p in enumerate(self.parents) if p == i]

    def moved_by(self) -> np.ndarray:
        """(L, L) bool: [i, k] is True where joint k moves link i (k on the path from the base to i)."""
        moves = np.zeros((len(self.names), len(self.names)), bool)
        for i in range(len(self.names)):
            moves[i, self.path(i)] = True
        return moves

    def link_indices(self, labels) -> np.ndarray:
        """(n,) index of each link name in ``labels``, -1 for None or a name the tree lacks."""
        index = {n: i for i, n in enumerate(self.names)}
        return np.array([index.get(l, -1) for l in labels], dtype=np.int64)

    @property
    def joints(self) -> range:
        """Indices of the links that have a joint to their parent (all but the base)."""
        return range(1, len(self.names))


def forward_kinematics(tree: KinematicTree, cam_from_ref_base, axes, points, angles) -> np.ndarray:
    """Pose of every link: ``G_i = G_base exp(xi_a theta_a) ... exp(xi_i theta_i)`` (paper Eq. 23).

    cam_from_ref_base: (..., 4, 4) base pose, maps a base point in reference coordinates to the
        camera frame of each frame
    axes, points: (L, 3) unit joint axis and a point on it, reference coordinates (row 0 unused)
    angles: (..., L) joint angles in radians (column 0 unused)
    returns: (..., L, 4, 4) ``cam_from_ref`` of each link
    """
    base = np.asarray(cam_from_ref_base, dtype=np.float64)
    angles = np.asarray(angles, dtype=np.float64)
    axes = np.asarray(axes, dtype=np.float64)
    points = np.asarray(points, dtype=np.float64)
    n = len(tree)
    if angles.shape[-1] != n or axes.shape != (n, 3) or points.shape != (n, 3):
        raise ValueError(
            f"tree has {n} links; need axes/points (L, 3) and angles (..., L), "
            f"got {axes.shape}, {points.shape}, {angles.shape}"
        )
    out = np.empty(np.broadcast_shapes(base.shape[:-2], angles.shape[:-1]) + (n, 4, 4))
    out[..., 0, :, :] = base
    if n == 1:
        return out
    # every joint's motion in one batch (the solvers call this on small arrays, where the
    # per-call cost of the exponential dominates), then the products down the tree
    motion = se3.revolute_exp(axes[1:], points[1:], angles[..., 1:])  # (..., N, 4, 4)
    for i in tree.joints:
        np.matmul(out[..., tree.parents[i], :, :], motion[..., i - 1, :, :], out=out[..., i, :, :])
    return out
