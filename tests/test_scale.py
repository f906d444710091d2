"""Metric scale: a truth scaled by an unknown factor comes back metric from each one fact."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from artsfm.errors import InputError
from artsfm.io import read_result, write_result
from artsfm.scale import apply_metric_scale
from artsfm.simulate import SceneConfig, simulate_paper, simulate_scene

UNKNOWN = 0.0123456789  # the factor between the "result units" and metres


def _truth():
    truth = simulate_scene(SceneConfig(n_links=4, topology="chain", n_frames=6, noise_px=0.0), seed=3).truth
    n = len(truth.tree)
    # Standard deviations, to see that lengths among them scale and angles do not.
    return dataclasses.replace(truth, point_std=np.linspace(0.01, 0.02, n), axis_std_deg=np.full(n, 0.5),
                               angles_std=np.full(truth.angles.shape, 0.001))


def _unknown_units(truth):
    """The truth as an estimate would give it: every length multiplied by an unknown factor."""
    return dataclasses.replace(
        truth, scale_gauge="median depth of the reconstructed points at the reference frame is 1",
        points=truth.points * UNKNOWN, joint_point=truth.joint_point * UNKNOWN,
        base_translation=truth.base_translation * UNKNOWN, point_std=None if truth.point_std is None else truth.point_std * UNKNOWN,
    )


def _assert_metric(got, truth):
    for key in ("points", "joint_point", "base_translation", "point_std"):
        np.testing.assert_allclose(getattr(got, key), getattr(truth, key), rtol=1e-9, atol=1e-12, err_msg=key)
    for key in ("joint_axis", "base_rotation", "angles", "axis_std_deg", "angles_std"):
        np.testing.assert_array_equal(getattr(got, key), getattr(truth, key), err_msg=key)
    assert got.diagnostics["metric_scale_factor"] == pytest.approx(1.0 / UNKNOWN, rel=1e-9)


def test_track_distance():
    truth = _truth()
    a, b = 3, 40
    metres = float(np.linalg.norm(truth.points[a] - truth.points[b]))
    estimate = _unknown_units(truth)
    got = apply_metric_scale(estimate, track_distance=(str(a), b, metres))
    _assert_metric(got, truth)
    assert got.scale_gauge == f"metric: distance between tracks 3 and 40 is {metres!r} m"
    # The input is not changed.
    np.testing.assert_array_equal(estimate.points, truth.points * UNKNOWN)
    assert "metric_scale_factor" not in estimate.diagnostics


def test_link_length_between_joint_points():
    truth = _truth()
    metres = float(np.linalg.norm(truth.joint_point[2] - truth.joint_point[1]))
    got = apply_metric_scale(_unknown_units(truth), link_length=("link1", metres))
    _assert_metric(got, truth)
    assert got.scale_gauge == (f"metric: link 'link1' is {metres!r} m long, from its joint point to the "
                               "joint point of 'link2'")


def test_link_length_of_a_leaf_is_the_extent_of_its_points():
    truth = _truth()
    own = truth.points[truth.point_links == 3]
    metres = max(float(np.linalg.norm(p - q)) for p in own for q in own)
    got = apply_metric_scale(_unknown_units(truth), link_length=("link3", metres))
    _assert_metric(got, truth)
    assert "the points of link 'link3' span" in got.scale_gauge
    assert "largest distance between two of its points" in got.scale_gauge


def test_leaf_extent_of_many_points_uses_the_hull():
    truth = simulate_scene(SceneConfig(n_links=2, points_per_link=(5, 900), n_frames=3, noise_px=0.0), seed=1).truth
    own = truth.points[truth.point_links == 1]
    d = own[:, None] - own[None]
    metres = float(np.sqrt((d * d).sum(-1).max()))
    got = apply_metric_scale(_unknown_units(truth),
                             link_length=("link1", metres))
    np.testing.assert_allclose(got.points, truth.points, rtol=1e-9)


def test_reference_depth():
    truth = simulate_paper(seed=2, n_frames=5).truth
    metres = float(np.median(truth.points[:, 2]))
    got = apply_metric_scale(_unknown_units(truth),
                             reference_depth=metres)
    np.testing.assert_allclose(got.points, truth.points, rtol=1e-9)
    np.testing.assert_allclose(got.joint_point, truth.joint_point, rtol=1e-9)
    np.testing.assert_allclose(got.base_translation, truth.base_translation, rtol=1e-9, atol=1e-12)
    assert got.scale_gauge == f"metric: the median depth of the points at the reference frame is {metres!r} m"


def test_scaled_result_round_trips_through_result_json(tmp_path):
    truth = _truth()
    got = apply_metric_scale(_unknown_units(truth), reference_depth=2.5)
    write_result(tmp_path / "r.json", got)
    back = read_result(tmp_path / "r.json")
    assert back.scale_gauge == got.scale_gauge
    np.testing.assert_array_equal(back.points, got.points)
    assert back.diagnostics["metric_scale_factor"] == got.diagnostics["metric_scale_factor"]


@pytest.mark.parametrize("kwargs, match", [
    ({}, "exactly one metric fact.*got none"),
    ({"reference_depth": 1.0, "link_length": ("link1", 1.0)}, "got link_length and reference_depth"),
    ({"reference_depth": -1.0}, "positive number of metres"),
    ({"reference_depth": float("nan")}, "positive number of metres"),
    ({"reference_depth": "2"}, "number of metres"),
    ({"reference_depth": True}, "number of metres"),
    ({"track_distance": ("3", "999", 1.0)}, "track '999' has no reconstructed 3D point"),
    ({"track_distance": ("3", 3, 1.0)}, "names track '3' twice"),
    ({"track_distance": ("3", 1.0)}, r"needs \(track_a, track_b, metres\)"),
    ({"link_length": ("nope", 1.0)}, "link 'nope' is not a link of the result"),
    ({"link_length": ("base", 1.0)}, "is the base"),
    ({"link_length": "link1"}, r"needs \(link name, metres\)"),
])
def test_bad_facts(kwargs, match):
    with pytest.raises(InputError, match=match) as info:
        apply_metric_scale(_truth(), **kwargs)
    assert info.value.source == "metric scale"


def test_link_lengths_that_cannot_be_measured():
    truth = simulate_scene(SceneConfig(n_links=4, topology=(-1, 0, 1, 1), n_frames=4, noise_px=0.0), seed=2).truth
    with pytest.raises(InputError, match="link 'link1' has 2 child links"):
        apply_metric_scale(truth, link_length=("link1", 1.0))
    axis = truth.joint_axis.copy()
    axis[2] = np.nan
    undetermined = dataclasses.replace(truth, joint_axis=axis)
    chain = simulate_scene(SceneConfig(n_links=3, n_frames=4, noise_px=0.0), seed=2).truth
    axis = chain.joint_axis.copy()
    axis[2] = np.nan
    with pytest.raises(InputError, match="its child 'link2' has an undetermined joint"):
        apply_metric_scale(dataclasses.replace(chain, joint_axis=axis), link_length=("link1", 1.0))
    axis = chain.joint_axis.copy()
    axis[1] = np.nan
    with pytest.raises(InputError, match="has an undetermined joint, so it has no joint point"):
        apply_metric_scale(dataclasses.replace(chain, joint_axis=axis), link_length=("link1", 1.0))
    # A leaf is measured by its points even when its joint is undetermined.
    assert apply_metric_scale(undetermined, link_length=("link2", 1.0), source="--link-length").ok
    with pytest.raises(InputError) as info:
        apply_metric_scale(dataclasses.replace(truth, status="failed", message="x"), reference_depth=1.0,
                           source="--reference-depth")
    assert str(info.value).startswith("--reference-depth: ")
