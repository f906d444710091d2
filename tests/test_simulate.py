"""Simulator: determinism, consistency of observations with the truth, noise and corruption counts."""

import numpy as np
import pytest

from artsfm.geometry import se3, so3
from artsfm.simulate import SceneConfig, simulate_paper, simulate_scene, write_scene


def _projections(scene):
    """Noise-free pixels of every truth point in every truth frame, (F, P, 2), and depths (F, P)."""
    truth = scene.truth
    points_cam = se3.apply(truth.link_poses()[:, truth.point_links], truth.points[None])
    return scene.camera.project(points_cam), points_cam[..., 2]


def _rows(scene):
    """Frame row and track index of each observation."""
    obs = scene.observations
    return np.searchsorted(scene.truth.frames, obs.frame), obs.track


def _assert_same_scene(a, b):
    np.testing.assert_array_equal(a.observations.uv, b.observations.uv)
    np.testing.assert_array_equal(a.observations.frame, b.observations.frame)
    assert a.observations.track_links == b.observations.track_links
    for name in ("joint_axis", "joint_point", "angles", "base_rotation", "base_translation", "points"):
        np.testing.assert_array_equal(getattr(a.truth, name), getattr(b.truth, name))


# ---- the paper's protocol -------------------------------------------------------------------


def test_paper_is_deterministic_per_seed():
    _assert_same_scene(simulate_paper(5), simulate_paper(5))
    a, b = simulate_paper(5), simulate_paper(6)
    assert not np.allclose(a.truth.points, b.truth.points)
    assert not np.allclose(a.truth.angles, b.truth.angles)


def test_paper_does_not_touch_the_global_rng():
    np.random.seed(0)
    before = np.random.random()
    np.random.seed(0)
    simulate_paper(1)
    assert np.random.random() == before


def test_paper_structure_and_camera():
    scene = simulate_paper(2)
    truth, cam = scene.truth, scene.camera
    assert truth.tree.names == ("base", "link1", "link2") and truth.tree.parents == (-1, 0, 1)
    assert (cam.width, cam.height, cam.cx, cam.cy) == (720, 720, 359.5, 359.5)
    assert cam.fx == pytest.approx(1 / 0.003) and cam.fy == pytest.approx(1 / 0.003)
    boxes = [(-2.5, -0.8), (-0.8, 0.8), (0.8, 2.5)]
    for link, (lo, hi) in enumerate(boxes):
        p = truth.points[truth.point_links == link]
        assert len(p) == 15
        assert np.all((p[:, :2] >= lo) & (p[:, :2] <= hi))
        assert np.all((p[:, 2] >= 3.0) & (p[:, 2] <= 4.0))
    # the canonical point is the foot of the child centroid on the axis
    for j, near in ((1, [-0.8, -0.8, 3.5]), (2, [0.8, 0.8, 3.5])):
        n, q = truth.joint_axis[j], truth.joint_point[j]
        centroid = truth.points[truth.point_links == j].mean(axis=0)
        assert np.dot(centroid - q, n) == pytest.approx(0.0, abs=1e-12)
        assert np.linalg.norm(n) == pytest.approx(1.0)
        assert np.degrees(np.arccos(abs(n[2]))) <= 60.0 + 1e-9
        # the generating point near ``near`` lies on the same line
        d = np.asarray(near) - q
        assert np.linalg.norm(d - n * np.dot(d, n)) < 0.2
    assert np.all(np.isnan(truth.joint_axis[0]))
    assert truth.reference_frame == 0 and truth.scale_gauge == "simulation units (ground truth)"
    assert truth.diagnostics["method"] == "simulation" and truth.diagnostics["seed"] == 2
    assert truth.diagnostics["outlier_observations"] == 0 and truth.diagnostics["outlier_tracks"] == []


@pytest.mark.parametrize("seed", range(8))
def test_paper_motion(seed):
    truth = simulate_paper(seed, n_frames=12).truth
    np.testing.assert_array_equal(truth.frames, np.arange(12))
    np.testing.assert_allclose(truth.base_rotation[0], np.eye(3), atol=1e-15)
    np.testing.assert_allclose(truth.base_translation[0], 0.0, atol=1e-15)
    np.testing.assert_array_equal(truth.angles[0], 0.0)
    np.testing.assert_array_equal(truth.angles[:, 0], 0.0)
    magnitudes = np.degrees(np.abs(truth.angles[1:, 1:]))
    assert np.all((magnitudes >= 20.0 - 1e-9) & (magnitudes <= 45.0 + 1e-9))
    base_angle = np.degrees(np.linalg.norm(so3.log(truth.base_rotation[1:]), axis=-1))
    assert np.all((base_angle >= 5.0 - 1e-9) & (base_angle <= 15.0 + 1e-9))
    # smooth: no joint jumps by more than w * 12.5 deg < 10 deg between motion frames
    assert np.max(np.abs(np.diff(np.degrees(truth.angles[1:, 1:]), axis=0))) < 10.0


@pytest.mark.parametrize("seed", range(4))
def test_paper_points_stay_in_front_and_in_the_image(seed):
    scene = simulate_paper(seed)
    uv, depth = _projections(scene)
    assert np.all(depth > 0.5)
    assert np.all((uv >= -0.5) & (uv <= 719.5))


def test_paper_track_counts_per_frame():
    scene = simulate_paper(3, n_frames=7, structure_points=12, motion_points=5)
    obs = scene.observations
    assert len(obs.track_ids) == 36
    for f in range(7):
        tracks = obs.track[obs.frame == f]
        if f < 2:
            assert len(tracks) == 36
        else:
            assert len(tracks) == 15
            for link in ("base", "link1", "link2"):
                on_link = [t for t in tracks if obs.track_links[t] == link]
                np.testing.assert_array_equal(on_link, obs.tracks_on(link)[:5])


def test_paper_noise_free_observations_are_the_projections():
    scene = simulate_paper(4, structure_noise_px=0.0, motion_noise_px=0.0)
    uv, _ = _projections(scene)
    rows, tracks = _rows(scene)
    np.testing.assert_allclose(scene.observations.uv, uv[rows, tracks], atol=1e-9)
    np.testing.assert_allclose(scene.uv_clean, uv[rows, tracks], atol=1e-9)


def test_paper_noise_is_uniform_at_the_requested_level():
    scene = simulate_paper(7, n_frames=40)
    rows, tracks = _rows(scene)
    uv, _ = _projections(scene)
    np.testing.assert_allclose(scene.uv_clean, uv[rows, tracks], atol=1e-9)
    residual = scene.observations.uv - scene.uv_clean
    for frames, a in ((rows < 2, 1.5), (rows >= 2, 2.5)):
        r = residual[frames].ravel()
        assert np.max(np.abs(r)) <= a
        assert np.max(np.abs(r)) > 0.95 * a
        assert np.std(r) == pytest.approx(a / np.sqrt(3.0), rel=0.15)
        assert abs(np.mean(r)) < 0.2 * a


def test_paper_argument_checks():
    with pytest.raises(ValueError, match="n_frames"):
        simulate_paper(0, n_frames=1)
    with pytest.raises(ValueError, match="motion_points"):
        simulate_paper(0, structure_points=5, motion_points=6)


# ---- general scenes -------------------------------------------------------------------------


def test_scene_is_deterministic_per_seed():
    config = SceneConfig(n_links=4, topology="tree", outlier_fraction=0.1, mislabel_fraction=0.1,
                         missing_fraction=0.2)
    _assert_same_scene(simulate_scene(config, 11), simulate_scene(config, 11))
    a, b = simulate_scene(config, 11), simulate_scene(config, 12)
    assert not np.allclose(a.truth.points, b.truth.points)


@pytest.mark.parametrize("distortion", [(), (-0.15, 0.04, 0.001, -0.001, 0.0)])
def test_scene_noise_free_observations_are_the_projections(distortion):
    scene = simulate_scene(SceneConfig(n_links=4, noise_px=0.0, distortion=distortion), 3)
    uv, _ = _projections(scene)
    rows, tracks = _rows(scene)
    np.testing.assert_allclose(scene.observations.uv, uv[rows, tracks], atol=1e-6)


def test_scene_truth_conventions():
    config = SceneConfig(n_links=3, points_per_link=(5, 7, 9), n_frames=6)
    truth = simulate_scene(config, 0).truth
    assert truth.tree.names == ("base", "link1", "link2")
    assert np.bincount(truth.point_links).tolist() == [5, 7, 9]
    assert truth.angles.shape == (6, 3) and truth.base_rotation.shape == (6, 3, 3)
    np.testing.assert_allclose(truth.base_rotation[0], np.eye(3), atol=1e-15)
    np.testing.assert_allclose(truth.base_translation[0], 0.0, atol=1e-15)
    np.testing.assert_array_equal(truth.angles[0], 0.0)
    assert np.abs(truth.angles).max() <= np.radians(40.0) + 1e-12
    assert np.degrees(np.linalg.norm(so3.log(truth.base_rotation), axis=-1)).max() <= 15.0 + 1e-9
    centroid = truth.points.mean(axis=0)
    np.testing.assert_allclose(centroid, [0.0, 0.0, 5.0], atol=1e-12)
    for j in truth.tree.joints:
        child = truth.points[truth.point_links == j].mean(axis=0)
        assert np.dot(child - truth.joint_point[j], truth.joint_axis[j]) == pytest.approx(0.0, abs=1e-12)


def test_scene_topologies():
    chain = simulate_scene(SceneConfig(n_links=4), 0).tree
    assert chain.parents == (-1, 0, 1, 2)
    explicit = simulate_scene(SceneConfig(n_links=4, topology=(-1, 0, 0, 1)), 0).tree
    assert explicit.parents == (-1, 0, 0, 1)
    parents = {simulate_scene(SceneConfig(n_links=6, topology="tree", n_frames=3), s).tree.parents
               for s in range(10)}
    assert len(parents) > 1
    for p in parents:
        assert p[0] == -1 and all(0 <= p[i] < i for i in range(1, 6))
    with pytest.raises(ValueError, match="parents"):
        simulate_scene(SceneConfig(n_links=3, topology=(-1, 2, 0)), 0)
    with pytest.raises(ValueError, match="n_links"):
        simulate_scene(SceneConfig(n_links=3, topology=(-1, 0)), 0)
    with pytest.raises(ValueError, match="topology"):
        simulate_scene(SceneConfig(topology="star"), 0)


def test_scene_static_base():
    truth = simulate_scene(SceneConfig(static_base=True), 1).truth
    np.testing.assert_allclose(truth.base_rotation, np.broadcast_to(np.eye(3), truth.base_rotation.shape))
    np.testing.assert_array_equal(truth.base_translation, 0.0)
    assert np.abs(truth.angles).max() > 0.1


def test_scene_gaussian_noise_level():
    scene = simulate_scene(SceneConfig(noise_px=2.0, n_frames=30, points_per_link=20), 5)
    residual = (scene.observations.uv - scene.uv_clean).ravel()
    assert len(residual) > 3000
    assert np.std(residual) == pytest.approx(2.0, rel=0.06)
    assert abs(np.mean(residual)) < 0.15


def test_scene_drops_what_the_camera_cannot_see():
    config = SceneConfig(n_links=4, width=640, height=480, fx=700.0, depth=3.5, link_length=1.0,
                         joint_amplitude_deg=80.0, noise_px=0.0, n_frames=30)
    scene = simulate_scene(config, 2)
    uv, depth = _projections(scene)
    visible = (depth > 0) & (uv[..., 0] >= -0.5) & (uv[..., 0] <= 639.5) \
        & (uv[..., 1] >= -0.5) & (uv[..., 1] <= 479.5)
    assert not visible.all(), "the scene should move some points out of view"
    assert visible[0].all()
    rows, tracks = _rows(scene)
    expected = np.zeros_like(visible)
    expected[rows, tracks] = True
    np.testing.assert_array_equal(expected, visible)


def test_scene_missing_observations():
    config = SceneConfig(missing_fraction=0.3, n_frames=10, points_per_link=10)
    full = simulate_scene(SceneConfig(n_frames=10, points_per_link=10), 4)
    scene = simulate_scene(config, 4)
    obs = scene.observations
    n_tracks = len(obs.track_ids)
    assert np.sum(obs.frame == 0) == n_tracks
    n_full_outside = np.sum(full.observations.frame != 0)
    dropped = scene.truth.diagnostics["missing_observations"]
    assert dropped == round(0.3 * n_full_outside)
    assert len(obs.frame) == len(full.observations.frame) - dropped
    assert len(set(zip(obs.frame.tolist(), obs.track.tolist()))) == len(obs.frame)


def test_scene_outliers():
    scene = simulate_scene(SceneConfig(outlier_fraction=0.1, noise_px=0.5), 6)
    obs, cam = scene.observations, scene.camera
    n_out = scene.truth.diagnostics["outlier_observations"]
    assert n_out == round(0.1 * len(obs.frame)) == scene.outlier.sum()
    error = np.linalg.norm(obs.uv - scene.uv_clean, axis=1)
    assert np.all(error[~scene.outlier] < 5.0)
    assert np.median(error[scene.outlier]) > 50.0
    assert np.all((obs.uv[:, 0] >= -0.5) & (obs.uv[:, 0] <= cam.width - 0.5))
    assert np.all((obs.uv[:, 1] >= -0.5) & (obs.uv[:, 1] <= cam.height - 0.5))


def test_scene_mislabelled_tracks():
    scene = simulate_scene(SceneConfig(n_links=4, mislabel_fraction=0.25, points_per_link=8), 7)
    obs, truth = scene.observations, scene.truth
    true_links = [truth.tree.names[l] for l in truth.point_links]
    wrong = [obs.track_ids[t] for t in range(len(obs.track_ids)) if obs.track_links[t] != true_links[t]]
    assert len(wrong) == 8
    assert sorted(wrong) == sorted(truth.diagnostics["outlier_tracks"])
    assert set(obs.track_links) <= set(truth.tree.names)
    with pytest.raises(ValueError, match="two links"):
        simulate_scene(SceneConfig(n_links=1, mislabel_fraction=0.1), 0)


def test_scene_fraction_checks():
    with pytest.raises(ValueError, match="outlier_fraction"):
        simulate_scene(SceneConfig(outlier_fraction=1.5), 0)
    with pytest.raises(ValueError, match="at least one point"):
        simulate_scene(SceneConfig(points_per_link=(3, 0, 3)), 0)


def test_scene_that_cannot_fit_is_an_error():
    with pytest.raises(ValueError, match="does not fit"):
        simulate_scene(SceneConfig(n_links=3, depth=0.5, link_length=3.0), 0)


# ---- files ----------------------------------------------------------------------------------


def test_write_scene(tmp_path):
    io = pytest.importorskip("artsfm.io")
    if not all(hasattr(io, f) for f in ("write_observations", "write_camera", "write_model", "write_result")):
        pytest.skip("artsfm.io writers are not available yet")
    scene = simulate_scene(SceneConfig(n_frames=4, mislabel_fraction=0.1, outlier_fraction=0.05), 0)
    paths = write_scene(scene, tmp_path / "scene")
    for name in ("observations.csv", "camera.json", "model.json", "truth.json"):
        assert paths[name] == tmp_path / "scene" / name
        assert paths[name].stat().st_size > 0
    obs = io.read_observations(paths["observations.csv"])
    np.testing.assert_allclose(obs.uv, scene.observations.uv, rtol=1e-12)
    assert obs.track_links == scene.observations.track_links
    assert io.read_camera(paths["camera.json"]) == scene.camera
    assert io.read_model(paths["model.json"]) == scene.tree
    truth = io.read_result(paths["truth.json"])
    np.testing.assert_allclose(truth.joint_point[1:], scene.truth.joint_point[1:], rtol=1e-12)
    assert truth.diagnostics["outlier_tracks"] == scene.truth.diagnostics["outlier_tracks"]


@pytest.mark.parametrize("lifetime", [0.3, 0.5])
def test_scene_tracks_start_and_end_mid_sequence(lifetime):
    config = SceneConfig(n_frames=30, points_per_link=10, track_lifetime=lifetime)
    scene = simulate_scene(config, 6)
    full = simulate_scene(SceneConfig(n_frames=30, points_per_link=10), 6)
    obs = scene.observations
    seen = np.zeros((30, len(obs.track_ids)), bool)
    seen[obs.frame, obs.track] = True
    length = round(lifetime * 30)
    for p in range(seen.shape[1]):
        frames = np.nonzero(seen[:, p])[0]
        # one contiguous run of at most the lifetime, at least 2 frames, cut only at the ends
        assert 2 <= len(frames) <= length
        np.testing.assert_array_equal(frames, np.arange(frames[0], frames[-1] + 1))
        assert len(frames) == length or frames[0] == 0 or frames[-1] == 29
    starts = np.argmax(seen, axis=0)
    assert len(np.unique(starts)) > 5, "tracks should start at many frames"
    # the object and its motion are those of the scene without the knob
    np.testing.assert_array_equal(scene.truth.angles, full.truth.angles)


def test_scene_joints_hold_still_for_part_of_the_sequence():
    n_frames = 40
    truth = simulate_scene(SceneConfig(n_links=4, n_frames=n_frames, hold_fraction=0.5), 3).truth
    for j in range(1, 4):
        steps = np.abs(np.diff(truth.angles[:, j]))
        still = steps == 0.0
        # one run of 19 zero steps (20 frames at one angle), the rest moving
        assert still.sum() == 19
        first = np.argmax(still)
        assert still[first:first + 19].all()
    assert truth.angles[0, 1:].tolist() == [0.0, 0.0, 0.0]


@pytest.mark.parametrize("knob, value", [("track_lifetime", 0.0), ("track_lifetime", 1.5),
                                         ("hold_fraction", -0.1)])
def test_scene_rejects_bad_fractions(knob, value):
    with pytest.raises(ValueError, match=knob):
        simulate_scene(SceneConfig(**{knob: value}), 0)


def test_scene_still_joints_never_turn_and_have_no_axis():
    config = SceneConfig(n_links=4, noise_px=0.0)
    moving, still = simulate_scene(config, 5), simulate_scene(SceneConfig(n_links=4, noise_px=0.0, still_joints=(2,)), 5)
    assert np.all(still.truth.angles[:, 2] == 0.0)
    assert np.abs(moving.truth.angles[:, 2]).max() > 0.1
    assert np.isnan(still.truth.joint_axis[2]).all() and np.isnan(still.truth.joint_point[2]).all()
    assert still.truth.joint_reason[2] and still.truth.joint_reason[1] is None
    # the other joints, the structure and the base move as without the knob
    np.testing.assert_array_equal(still.truth.angles[:, [1, 3]], moving.truth.angles[:, [1, 3]])
    np.testing.assert_array_equal(still.truth.points, moving.truth.points)
    # the observations are the projections of the still truth
    uv, _ = _projections(still)
    rows, tracks = _rows(still)
    np.testing.assert_allclose(still.observations.uv, uv[rows, tracks], atol=1e-6)


@pytest.mark.parametrize("still", [(0,), (3,), (1.0,)])
def test_scene_rejects_still_joints_that_are_not_joints(still):
    with pytest.raises(ValueError, match=r"still_joints must be links 1\.\.2 \(the base has no joint\)"):
        simulate_scene(SceneConfig(n_links=3, still_joints=still), 0)
