"""SE(3): exp/log, inverse, revolute twists and products of exponentials against direct formulas."""

import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from artsfm.geometry import se3

twists = arrays(np.float64, (6,), elements=st.floats(-2.0, 2.0)).filter(
    lambda xi: np.linalg.norm(xi[3:]) < np.pi - 1e-3
)


def _unit(rng, shape=()):
    n = rng.normal(size=shape + (3,))
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def _rotate_about_line(x, axis, point, angle):
    """x rotated by ``angle`` about the line through ``point`` along unit ``axis`` (Rodrigues)."""
    v = x - point
    return point + (v * np.cos(angle) + np.cross(axis, v) * np.sin(angle)
                    + axis * np.dot(axis, v) * (1.0 - np.cos(angle)))


@settings(max_examples=200, deadline=None)
@given(twists)
def test_exp_log_round_trip(xi):
    g = se3.exp(xi)
    np.testing.assert_allclose(g, scipy.linalg.expm(se3.hat(xi)), atol=1e-11)
    np.testing.assert_allclose(se3.log(g), xi, atol=1e-10)


@pytest.mark.parametrize("shape", [(), (5,), (2, 3)])
def test_batch_shapes(shape):
    rng = np.random.default_rng(0)
    xi = np.concatenate([rng.normal(size=shape + (3,)), 2.5 * _unit(rng, shape)], axis=-1)
    g = se3.exp(xi)
    assert g.shape == shape + (4, 4)
    np.testing.assert_allclose(se3.log(g), xi, atol=1e-10)
    np.testing.assert_allclose(g @ se3.inverse(g), np.broadcast_to(np.eye(4), g.shape), atol=1e-13)
    x = rng.normal(size=shape + (3,))
    homogeneous = np.einsum("...ij,...j->...i", g, np.concatenate([x, np.ones(shape + (1,))], -1))
    np.testing.assert_allclose(se3.apply(g, x), homogeneous[..., :3], atol=1e-13)


def test_exp_near_zero_rotation_is_a_translation():
    xi = np.array([0.3, -0.2, 0.1, 1e-12, 0.0, 0.0])
    g = se3.exp(xi)
    np.testing.assert_allclose(g[:3, 3], xi[:3], atol=1e-12)
    np.testing.assert_allclose(se3.log(g), xi, atol=1e-15)


@pytest.mark.parametrize("shape", [(), (7,), (2, 3)])
def test_revolute_exp_equals_exp_of_scaled_twist(shape):
    rng = np.random.default_rng(1)
    axis, point = _unit(rng, shape), rng.normal(size=shape + (3,))
    angle = rng.uniform(-3.0, 3.0, size=shape)
    expected = se3.exp(se3.revolute_twist(axis, point) * angle[..., None])
    np.testing.assert_allclose(se3.revolute_exp(axis, point, angle), expected, atol=1e-12)


def test_revolute_motion_rotates_about_the_line():
    rng = np.random.default_rng(2)
    axis, point = _unit(rng), rng.normal(size=3)
    g = se3.revolute_exp(axis, point, 0.7)
    for x in rng.normal(size=(5, 3)):
        np.testing.assert_allclose(se3.apply(g, x), _rotate_about_line(x, axis, point, 0.7), atol=1e-12)
    on_axis = point + 2.3 * axis
    np.testing.assert_allclose(se3.apply(g, on_axis), on_axis, atol=1e-12)
    np.testing.assert_allclose(se3.revolute_twist(axis, point), np.r_[-np.cross(axis, point), axis])


def test_product_of_exponentials_against_direct_composition():
    rng = np.random.default_rng(3)
    axes, points = _unit(rng, (3,)), rng.normal(size=(3, 3))
    angles = rng.uniform(-2.0, 2.0, size=(4, 3))
    base = se3.exp(rng.normal(size=(4, 6)) * 0.5)
    g = se3.product_of_exponentials(base, axes, points, angles)
    assert g.shape == (4, 4, 4)
    for t in range(4):
        for x in rng.normal(size=(3, 3)):
            # G = G_base exp(xi_1 th_1) exp(xi_2 th_2) exp(xi_3 th_3): the last joint acts first
            y = x
            for k in reversed(range(3)):
                y = _rotate_about_line(y, axes[k], points[k], angles[t, k])
            y = base[t, :3, :3] @ y + base[t, :3, 3]
            np.testing.assert_allclose(se3.apply(g[t], x), y, atol=1e-12)


def test_product_of_exponentials_checks_shapes():
    with pytest.raises(ValueError, match="joints"):
        se3.product_of_exponentials(np.eye(4), np.eye(3), np.zeros((3, 3)), np.zeros(2))


def test_make_and_inverse():
    rng = np.random.default_rng(4)
    g = se3.exp(rng.normal(size=6))
    np.testing.assert_allclose(se3.make(g[:3, :3], g[:3, 3]), g)
    np.testing.assert_allclose(se3.inverse(g), np.linalg.inv(g), atol=1e-13)
