"""The kinematic tree from the tracks when no model is given.

Two links joined by a revolute joint turn relative to each other about one fixed axis, so the
axis of ``R_a(t)^T R_b(t)`` stays put over the frames; for links that are not neighbours it
wanders. The tree is the minimum spanning tree of that axis spread; the link with the most
tracks is the base.
"""

from __future__ import annotations

import numpy as np

from ..geometry import so3
from ..model import KinematicTree
from .init import LinkMotions

MIN_FRAMES = 3


def axis_spread(motions: LinkMotions, a: int, b: int) -> float:
    """1 - the share of the relative rotations' weight along their principal axis, in [0, 1].

    Each frame's relative rotation axis counts with weight sin^2(angle / 2), so frames where the
    links barely turned, whose axes are noise, count little. inf where fewer than two frames
    have both motions.
    """
    ok = motions.ok[:, a] & motions.ok[:, b]
    rel = np.swapaxes(motions.rotation[ok, a], -1, -2) @ motions.rotation[ok, b]
    axis, angle = so3.axis_angle(rel)
    moved = angle > 1e-9
    if moved.sum() < 2:
        return np.inf
    w = np.sin(angle[moved] / 2.0) ** 2
    scatter = np.einsum("t,ti,tj->ij", w, axis[moved], axis[moved])
    return float(1.0 - np.linalg.eigvalsh(scatter)[-1] / w.sum())


def infer_tree(motions: LinkMotions, names: list[str], track_counts) -> tuple[KinematicTree, np.ndarray]:
    """Prim's minimum spanning tree of :func:`axis_spread` rooted at the link with most tracks.

    names: (L,) link names in the order of the motions' link axis; track_counts: (L,)
    returns: the tree and the (L, L) spread matrix, for diagnostics
    """
    n = len(names)
    spread = np.full((n, n), np.inf)
    for a in range(n):
        for b in range(a + 1, n):
            spread[a, b] = spread[b, a] = axis_spread(motions, a, b)
    root = int(np.argmax(track_counts))
    parent = {root: None}
    while len(parent) < n:
        inside = list(parent)
        outside = [k for k in range(n) if k not in parent]
        sub = spread[np.ix_(inside, outside)]
        i, o = np.unravel_index(np.argmin(sub), sub.shape)
        parent[outside[o]] = inside[i]
    return KinematicTree.from_parent_names(
        [(names[k], None if p is None else names[p]) for k, p in parent.items()]), spread
