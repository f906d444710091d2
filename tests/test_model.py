"""Kinematic tree construction and forward kinematics on a branching tree."""

import numpy as np
import pytest

from artsfm.geometry import se3
from artsfm.model import KinematicTree, ModelError, forward_kinematics

# base -> upper -> fore -> hand, base -> head, upper -> elbow_pad; listed out of order on purpose
LINKS = [("fore", "upper"), ("head", "base"), ("upper", "base"), ("base", None),
         ("hand", "fore"), ("elbow_pad", "upper")]


def _tree() -> KinematicTree:
    return KinematicTree.from_parent_names(LINKS)


def test_from_parent_names_orders_parents_first():
    tree = _tree()
    assert tree.names[0] == "base"
    assert sorted(tree.names) == sorted(n for n, _ in LINKS)
    for i in tree.joints:
        assert 0 <= tree.parents[i] < i
        assert tree.parent_name(i) == dict(LINKS)[tree.names[i]]
    assert tree.parents[0] == -1 and tree.parent_name(0) is None
    hand = tree.index("hand")
    assert [tree.names[i] for i in tree.path(hand)] == ["upper", "fore", "hand"]
    assert sorted(tree.names[c] for c in tree.children(tree.index("upper"))) == ["elbow_pad", "fore"]
    assert tree.path(0) == []


@pytest.mark.parametrize("links, message", [
    ([("base", None), ("other", None), ("a", "base")], "exactly one link"),
    ([("a", "base")], "exactly one link"),
    ([("base", None), ("a", "b"), ("b", "a")], "cycle"),
    ([("base", None), ("a", "nowhere")], "not a link"),
    ([("base", None), ("a", "base"), ("a", "base")], "twice"),
])
def test_from_parent_names_errors(links, message):
    with pytest.raises(ModelError, match=message):
        KinematicTree.from_parent_names(links)


def test_chain():
    tree = KinematicTree.chain(["b", "l1", "l2"])
    assert tree.parents == (-1, 0, 1)
    assert len(tree) == 3 and list(tree.joints) == [1, 2]


def test_forward_kinematics_against_per_path_products():
    tree = _tree()
    n = len(tree)
    rng = np.random.default_rng(0)
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    points = rng.normal(size=(n, 3))
    angles = rng.uniform(-2.0, 2.0, size=(5, n))
    cam_from_ref_base = se3.exp(0.5 * rng.normal(size=(5, 6)))
    poses = forward_kinematics(tree, cam_from_ref_base, axes, points, angles)
    assert poses.shape == (5, n, 4, 4)
    np.testing.assert_allclose(poses[:, 0], cam_from_ref_base)
    for i in tree.joints:
        path = tree.path(i)
        expected = se3.product_of_exponentials(cam_from_ref_base, axes[path], points[path], angles[:, path])
        np.testing.assert_allclose(poses[:, i], expected, atol=1e-12)


def test_forward_kinematics_moves_only_the_subtree():
    tree = _tree()
    n = len(tree)
    rng = np.random.default_rng(1)
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    points = rng.normal(size=(n, 3))
    angles = np.zeros(n)
    angles[tree.index("fore")] = 0.8
    poses = forward_kinematics(tree, np.eye(4), axes, points, angles)
    moved = {tree.names[i] for i in range(n) if not np.allclose(poses[i], np.eye(4))}
    assert moved == {"fore", "hand"}


def test_forward_kinematics_broadcasts_a_single_base_pose():
    tree = KinematicTree.chain(["b", "l1"])
    axes = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    poses = forward_kinematics(tree, np.eye(4), axes, np.zeros((2, 3)), np.zeros((3, 2)))
    assert poses.shape == (3, 2, 4, 4)


def test_forward_kinematics_checks_shapes():
    tree = KinematicTree.chain(["b", "l1"])
    with pytest.raises(ValueError, match="2 links"):
        forward_kinematics(tree, np.eye(4), np.zeros((3, 3)), np.zeros((3, 3)), np.zeros(3))
