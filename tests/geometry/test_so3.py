"""SO(3): exp/log round trips (random, near 0, near pi), batch shapes, left Jacobian."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from artsfm.geometry import so3

unit_vectors = st.tuples(*[st.floats(-1.0, 1.0)] * 3).map(np.array).filter(
    lambda v: np.linalg.norm(v) > 1e-3
).map(lambda v: v / np.linalg.norm(v))


def _rotvecs(rng, shape, low, high):
    """Random rotation vectors with angle uniform in [low, high]: shape + (3,)."""
    n = rng.normal(size=shape + (3,))
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    return n * rng.uniform(low, high, size=shape)[..., None]


def _assert_rotation(r):
    eye = np.broadcast_to(np.eye(3), r.shape)
    np.testing.assert_allclose(np.swapaxes(r, -1, -2) @ r, eye, atol=1e-13)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-13)


@settings(max_examples=200, deadline=None)
@given(unit_vectors, st.floats(0.0, np.pi - 1e-3))
def test_exp_log_round_trip_random(axis, angle):
    w = axis * angle
    r = so3.exp(w)
    _assert_rotation(r)
    np.testing.assert_allclose(so3.log(r), w, atol=1e-12)


@pytest.mark.parametrize("angle", np.logspace(-12, -5, 8))
def test_exp_log_round_trip_near_zero(angle):
    w = _rotvecs(np.random.default_rng(1), (20,), angle, angle)
    r = so3.exp(w)
    _assert_rotation(r)
    np.testing.assert_allclose(so3.log(r), w, rtol=1e-10, atol=1e-20)
    # sin(theta)/theta needs its series here, the rotation of a vector must still be first order
    np.testing.assert_allclose(r @ [1.0, 0.0, 0.0] - [1.0, 0.0, 0.0], np.cross(w, [1.0, 0.0, 0.0]),
                               atol=angle * angle + 1e-16)


@pytest.mark.parametrize("gap", np.logspace(-9, -3, 7))
def test_exp_log_round_trip_near_pi(gap):
    w = _rotvecs(np.random.default_rng(2), (20,), np.pi - gap, np.pi - gap)
    r = so3.exp(w)
    _assert_rotation(r)
    np.testing.assert_allclose(so3.log(r), w, atol=1e-10)


def test_log_at_pi_gives_an_equivalent_rotation():
    w = np.array([0.0, 0.6, 0.8]) * np.pi
    back = so3.log(so3.exp(w))
    assert np.isclose(np.linalg.norm(back), np.pi)
    np.testing.assert_allclose(so3.exp(back), so3.exp(w), atol=1e-12)


@pytest.mark.parametrize("shape", [(), (5,), (2, 3)])
def test_batch_shapes(shape):
    w = _rotvecs(np.random.default_rng(3), shape, 0.0, 3.0)
    r = so3.exp(w)
    assert r.shape == shape + (3, 3)
    assert so3.log(r).shape == shape + (3,)
    assert so3.left_jacobian(w).shape == shape + (3, 3)
    np.testing.assert_allclose(so3.log(r), w, atol=1e-12)
    for index in np.ndindex(shape):
        np.testing.assert_allclose(r[index], so3.exp(w[index]), atol=1e-15)


def test_exp_matches_rodrigues_on_a_vector():
    rng = np.random.default_rng(4)
    for _ in range(20):
        n = rng.normal(size=3)
        n /= np.linalg.norm(n)
        theta = rng.uniform(-3, 3)
        v = rng.normal(size=3)
        expected = v * np.cos(theta) + np.cross(n, v) * np.sin(theta) + n * np.dot(n, v) * (1 - np.cos(theta))
        np.testing.assert_allclose(so3.exp(n * theta) @ v, expected, atol=1e-12)


def test_skew_and_vee():
    rng = np.random.default_rng(5)
    v, u = rng.normal(size=(2, 4, 3))
    np.testing.assert_allclose(np.einsum("nij,nj->ni", so3.skew(v), u), np.cross(v, u), atol=1e-14)
    np.testing.assert_allclose(so3.vee(so3.skew(v)), v, atol=1e-15)


@pytest.mark.parametrize("angle", [1e-7, 1e-3, 0.5, 2.0, 3.0])
def test_left_jacobian_against_central_differences(angle):
    rng = np.random.default_rng(6)
    w = _rotvecs(rng, (), angle, angle)
    h = 1e-6
    r0t = so3.exp(w).T
    numeric = np.stack([
        (so3.log(so3.exp(w + h * e) @ r0t) - so3.log(so3.exp(w - h * e) @ r0t)) / (2 * h)
        for e in np.eye(3)
    ], axis=-1)
    np.testing.assert_allclose(so3.left_jacobian(w), numeric, atol=1e-8)


def test_axis_angle():
    axis, angle = so3.axis_angle(so3.exp([0.0, -0.3, 0.4]))
    np.testing.assert_allclose(axis, [0.0, -0.6, 0.8], atol=1e-14)
    np.testing.assert_allclose(angle, 0.5, atol=1e-14)
    axis, angle = so3.axis_angle(np.eye(3))
    assert angle == 0.0 and np.all(np.isnan(axis))


def test_project_to_rotation():
    rng = np.random.default_rng(7)
    r = so3.exp(_rotvecs(rng, (6,), 0.0, 3.0))
    np.testing.assert_allclose(so3.project_to_rotation(r), r, atol=1e-13)
    noisy = so3.project_to_rotation(r + 0.05 * rng.normal(size=r.shape))
    _assert_rotation(noisy)
    reflected = so3.project_to_rotation(-np.eye(3))
    _assert_rotation(reflected)


def test_shape_errors():
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        so3.exp(np.zeros(4))
    with pytest.raises(ValueError, match=r"\(\.\.\., 3, 3\)"):
        so3.log(np.zeros((3, 4)))
