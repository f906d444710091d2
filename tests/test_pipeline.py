"""pipeline: input checks (InputError and its message), method validation, estimation failure,
and the topology found from the data."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from artsfm.errors import InputError
from artsfm.estimate.init import LinkMotions
from artsfm.estimate.paper import MIN_TRACKS_PER_LINK
from artsfm.estimate.topology import MIN_FRAMES, infer_tree
from artsfm.model import KinematicTree
from artsfm.observations import Observations
from artsfm.pipeline import METHODS, check_inputs, reconstruct, topology_from_data
from artsfm.simulate import SceneConfig, simulate_paper, simulate_scene

SOURCE = "obs.csv"


@pytest.fixture(scope="module")
def paper():
    return simulate_paper(1)


def subset(obs: Observations, keep_rows) -> Observations:
    """The observations of the rows ``keep_rows`` (bool mask), tracks renumbered, unused tracks dropped."""
    keep_rows = np.asarray(keep_rows, bool)
    used = np.unique(obs.track[keep_rows])
    new_index = -np.ones(len(obs.track_ids), np.int64)
    new_index[used] = np.arange(len(used))
    return Observations(
        frame=obs.frame[keep_rows], track=new_index[obs.track[keep_rows]], uv=obs.uv[keep_rows],
        track_ids=tuple(obs.track_ids[i] for i in used), track_links=tuple(obs.track_links[i] for i in used),
    )


def relabel(obs: Observations, mapping: dict) -> Observations:
    """The same observations with the track labels replaced through ``mapping`` (track id -> label)."""
    links = tuple(mapping.get(t, l) for t, l in zip(obs.track_ids, obs.track_links))
    return Observations(obs.frame, obs.track, obs.uv, obs.track_ids, links)


def edges(tree: KinematicTree) -> set[frozenset]:
    return {frozenset((tree.names[i], tree.parent_name(i))) for i in tree.joints}


# ---------------------------------------------------------------------------------------------
# check_inputs


def test_check_inputs_accepts_the_paper_scene(paper):
    assert check_inputs(paper.observations, paper.tree, None, SOURCE) is None
    assert check_inputs(paper.observations, None, 4, SOURCE) is None


def test_one_frame_is_refused(paper):
    obs = subset(paper.observations, paper.observations.frame == 0)
    with pytest.raises(InputError) as e:
        check_inputs(obs, paper.tree, None, SOURCE)
    assert e.value.source == SOURCE
    assert "1 frame(s) observed" in e.value.what and "at least 2" in e.value.what
    assert str(e.value).startswith(f"{SOURCE}: ")


def test_unobserved_reference_frame_is_refused(paper):
    obs = subset(paper.observations, paper.observations.frame != 4)
    with pytest.raises(InputError) as e:
        check_inputs(obs, paper.tree, 4, SOURCE)
    assert (e.value.source, e.value.where) == (SOURCE, "--reference-frame")
    assert "frame 4 is not observed" in e.value.what and "from 0 to 9" in e.value.what
    with pytest.raises(InputError, match="frame -1 is not observed"):
        check_inputs(paper.observations, paper.tree, -1, SOURCE)


def test_one_link_is_refused(paper):
    obs = relabel(paper.observations, {t: "base" for t in paper.observations.track_ids})
    with pytest.raises(InputError) as e:
        check_inputs(obs, None, None, SOURCE)
    assert e.value.where == "link"
    assert "1 link(s)" in e.value.what and "at least 2" in e.value.what


def test_model_free_topology_needs_enough_frames(paper):
    obs = subset(paper.observations, paper.observations.frame < MIN_FRAMES - 1)
    check_inputs(obs, paper.tree, None, SOURCE)  # with a model two frames are enough
    with pytest.raises(InputError) as e:
        check_inputs(obs, None, None, SOURCE)
    assert f"needs {MIN_FRAMES} frames" in e.value.what and f"{MIN_FRAMES - 1} observed" in e.value.what
    assert "model file" in e.value.what


@pytest.mark.parametrize("method", ["paper", "opencv"])
@pytest.mark.parametrize("kept", [0, 1, MIN_TRACKS_PER_LINK - 1])
def test_link_with_too_few_tracks_is_refused_by_the_per_link_methods(paper, kept, method):
    obs = paper.observations
    on_link2 = [i for i, l in enumerate(obs.track_links) if l == "link2"]
    drop = np.isin(obs.track, on_link2[kept:])
    with pytest.raises(InputError) as e:
        check_inputs(subset(obs, ~drop), paper.tree, None, SOURCE, method)
    assert (e.value.source, e.value.where) == (SOURCE, "link 'link2'")
    assert e.value.what == f"has {kept} tracks; needs at least {MIN_TRACKS_PER_LINK}"


@pytest.mark.parametrize("method", [None, "ba"])
@pytest.mark.parametrize("kept", [1, MIN_TRACKS_PER_LINK - 1])
def test_bundle_adjustment_takes_a_link_with_one_track(paper, kept, method):
    obs = paper.observations
    on_link2 = [i for i, l in enumerate(obs.track_links) if l == "link2"]
    drop = np.isin(obs.track, on_link2[kept:])
    check_inputs(subset(obs, ~drop), paper.tree, None, SOURCE, method)


def test_bundle_adjustment_refuses_a_link_without_tracks(paper):
    obs = paper.observations
    on_link2 = [i for i, l in enumerate(obs.track_links) if l == "link2"]
    with pytest.raises(InputError) as e:
        check_inputs(subset(obs, ~np.isin(obs.track, on_link2)), paper.tree, None, SOURCE, "ba")
    assert (e.value.where, e.value.what) == ("link 'link2'", "has 0 tracks; needs at least 1")


def test_bundle_adjustment_needs_five_tracks_on_the_base(paper):
    obs = paper.observations
    on_base = [i for i, l in enumerate(obs.track_links) if l == "base"]
    drop = np.isin(obs.track, on_base[MIN_TRACKS_PER_LINK - 1:])
    with pytest.raises(InputError) as e:
        check_inputs(subset(obs, ~drop), paper.tree, None, SOURCE, "ba")
    assert e.value.where == "link 'base'"
    assert e.value.what == (f"has {MIN_TRACKS_PER_LINK - 1} tracks; the base needs at least {MIN_TRACKS_PER_LINK} "
                            "(its own motion starts the initialization)")


def test_bundle_adjustment_counts_the_observations_of_a_sparse_link(paper):
    # one track on link2 seen in the reference frame and 2 others: 6 coordinates for 4 + 2 + 3 unknowns
    obs = paper.observations
    track = next(i for i, l in enumerate(obs.track_links) if l == "link2")
    others = [i for i, l in enumerate(obs.track_links) if l == "link2" and i != track]
    drop = np.isin(obs.track, others) | ((obs.track == track) & (obs.frame > 2))
    with pytest.raises(InputError) as e:
        check_inputs(subset(obs, ~drop), paper.tree, None, SOURCE, "ba")
    assert e.value.where == "link 'link2'"
    assert e.value.what == ("has 1 track(s) seen in the reference frame, observed 3 times in 3 frames: 6 coordinates "
                            "for 9 unknowns (joint 4, angles 2, points 3); needs more frames or tracks")


def test_sparse_link_not_seen_in_the_reference_frame_is_refused(paper):
    obs = paper.observations
    track = next(i for i, l in enumerate(obs.track_links) if l == "link2")
    others = [i for i, l in enumerate(obs.track_links) if l == "link2" and i != track]
    drop = np.isin(obs.track, others) | ((obs.track == track) & (obs.frame == 0))
    with pytest.raises(InputError, match="link2.*none seen in the reference frame 0; needs at least 1 there"):
        check_inputs(subset(obs, ~drop), paper.tree, None, SOURCE, "ba")


def test_without_a_model_every_link_needs_its_own_motion(paper):
    obs = paper.observations
    on_link2 = [i for i, l in enumerate(obs.track_links) if l == "link2"]
    drop = np.isin(obs.track, on_link2[3:])
    with pytest.raises(InputError) as e:
        check_inputs(subset(obs, ~drop), None, None, SOURCE, "ba")
    assert e.value.what.startswith(f"has 3 tracks; needs at least {MIN_TRACKS_PER_LINK} (the topology is found")


def test_link_with_exactly_enough_tracks_is_accepted(paper):
    obs = paper.observations
    on_link2 = [i for i, l in enumerate(obs.track_links) if l == "link2"]
    drop = np.isin(obs.track, on_link2[MIN_TRACKS_PER_LINK:])
    check_inputs(subset(obs, ~drop), paper.tree, None, SOURCE, "paper")


def test_unlabelled_tracks_do_not_count_for_a_link(paper):
    obs = paper.observations
    on_link2 = [t for t, l in zip(obs.track_ids, obs.track_links) if l == "link2"]
    obs = relabel(obs, {t: None for t in on_link2[2:]})
    with pytest.raises(InputError, match=f"has 2 tracks; needs at least {MIN_TRACKS_PER_LINK}"):
        check_inputs(obs, paper.tree, None, SOURCE, "paper")


def test_reconstruct_refuses_the_paper_method_on_a_sparse_link(paper):
    obs = paper.observations
    on_link2 = [i for i, l in enumerate(obs.track_links) if l == "link2"]
    sparse = subset(obs, ~np.isin(obs.track, on_link2[2:]))
    with pytest.raises(InputError, match=f"has 2 tracks; needs at least {MIN_TRACKS_PER_LINK}"):
        reconstruct(sparse, paper.camera, paper.tree, method="paper", source=SOURCE)


def test_model_link_without_tracks_is_refused(paper):
    tree = KinematicTree.from_parent_names([("base", None), ("link1", "base"), ("link2", "link1"),
                                            ("hand", "link2")])
    with pytest.raises(InputError) as e:
        check_inputs(paper.observations, tree, None, SOURCE)
    assert e.value.where == "link 'hand'" and e.value.what.startswith("has 0 tracks")


# ---------------------------------------------------------------------------------------------
# reconstruct: validation before any work, and failure as a status


def test_unknown_method_is_refused(paper):
    with pytest.raises(InputError) as e:
        reconstruct(paper.observations, paper.camera, paper.tree, method="no-such-method")
    assert e.value.source == "--method"
    assert "unknown method 'no-such-method'" in e.value.what
    assert {"paper", "opencv"} <= set(METHODS)
    for method in METHODS:
        assert method in e.value.what


@pytest.mark.parametrize("method", ["paper", "opencv"])
def test_the_thorough_search_is_refused_for_other_methods(paper, method):
    with pytest.raises(InputError) as e:
        reconstruct(paper.observations, paper.camera, paper.tree, method=method, thorough=True)
    assert e.value.source == "--thorough"
    assert e.value.what == f"applies to --method ba only, not to '{method}'"


@pytest.mark.parametrize("thorough", [False, True])
def test_the_thorough_search_reaches_the_bundle_adjustment(paper, monkeypatch, thorough):
    import artsfm.pipeline as pipeline

    seen = []
    monkeypatch.setattr(pipeline, "reconstruct_ba",
                        lambda *args: seen.append(args[4]) or replace(paper.truth, diagnostics={}))
    assert reconstruct(paper.observations, paper.camera, paper.tree, thorough=thorough).diagnostics == {
        "topology": "from the model"}
    assert [options.top_down for options in seen] == [thorough]


def test_method_is_checked_before_the_inputs(paper):
    obs = subset(paper.observations, paper.observations.frame == 0)
    with pytest.raises(InputError, match="unknown method"):
        reconstruct(obs, paper.camera, paper.tree, method="Paper")


def test_reconstruct_runs_the_input_checks(paper):
    with pytest.raises(InputError) as e:
        reconstruct(paper.observations, paper.camera, paper.tree, method="opencv", reference_frame=42,
                    source="scene/observations.csv")
    assert (e.value.source, e.value.where) == ("scene/observations.csv", "--reference-frame")


def test_unobserved_structure_frame_is_refused(paper):
    with pytest.raises(InputError) as e:
        reconstruct(paper.observations, paper.camera, paper.tree, structure_frame=12, source=SOURCE)
    assert (e.value.source, e.value.where) == (SOURCE, "--structure-frame")
    assert "frame 12 is not observed" in e.value.what


def frozen(obs: Observations, seed: int = 0) -> Observations:
    """Every frame shows frame 0's pixels plus 0.01 px noise: nothing moves."""
    frames, uv = obs.dense()
    rng = np.random.default_rng(seed)
    still = np.where(np.isfinite(uv), uv[0][None] + rng.normal(scale=0.01, size=uv.shape), np.nan)
    return Observations.from_dense(frames, still, obs.track_ids, obs.track_links)


@pytest.mark.parametrize("method", METHODS)
def test_motionless_scene_fails_with_a_message(paper, method):
    result = reconstruct(frozen(paper.observations), paper.camera, paper.tree, method=method)
    assert result.status == "failed" and not result.ok
    assert isinstance(result.message, str) and len(result.message) > 10
    assert "\n" not in result.message  # the CLI prints it as one line


def rigid(scene, seed: int) -> Observations:
    """The scene's tracks with every link moving with the base (joints at 0), +-1.5 px noise."""
    from artsfm.geometry import se3

    truth = scene.truth
    assert truth.point_tracks == scene.observations.track_ids
    frames, uv = scene.observations.dense()
    base_pose = truth.link_poses()[:, np.zeros(len(truth.point_links), int)]
    rng = np.random.default_rng(seed)
    uv_rigid = scene.camera.project(se3.apply(base_pose, truth.points[None]))
    uv_rigid = uv_rigid + rng.uniform(-1.5, 1.5, size=uv_rigid.shape)
    return Observations.from_dense(frames, np.where(np.isfinite(uv), uv_rigid, np.nan),
                                   scene.observations.track_ids, scene.observations.track_links)


@pytest.mark.parametrize("seed", [0, 2])
def test_joints_that_never_move_fail_the_paper_method(paper, seed):
    """The base moves, the joints stay at 0: no structure frame gives a consistent solution."""
    result = reconstruct(rigid(paper, seed), paper.camera, paper.tree, method="paper")
    assert result.status == "failed"
    assert "structure" in result.message


@pytest.mark.xfail(strict=True, reason=(
    "estimate/paper.py: for a rigid object (joints never move) seeds 1 and 3 give status 'ok' with "
    "determined joint axes and angles up to 11 deg (truth 0) at 4.6 and 9.5 px RMSE; the spec wants "
    "such joints null with a reason, or a failure"))
@pytest.mark.parametrize("seed", [1, 3])
def test_joints_that_never_move_are_not_reported_as_determined(paper, seed):
    result = reconstruct(rigid(paper, seed), paper.camera, paper.tree, method="paper")
    assert result.status == "failed" or all(result.joint_reason[i] is not None for i in paper.tree.joints)


def test_reconstruct_reports_where_the_topology_came_from(paper):
    with_model = reconstruct(paper.observations, paper.camera, paper.tree, method="opencv")
    assert with_model.ok and with_model.diagnostics["topology"] == "from the model"
    assert with_model.tree.names == paper.tree.names
    without = reconstruct(paper.observations, paper.camera, None, method="opencv")
    assert without.ok and without.diagnostics["topology"] == "from the data"
    assert sorted(without.tree.names) == sorted(paper.tree.names)


# ---------------------------------------------------------------------------------------------
# topology from the data


def true_motions(scene) -> LinkMotions:
    """Each link's exact motion from frame 0 (the truth's reference frame) to every frame."""
    poses = scene.truth.link_poses()  # (F, L, 4, 4), identity at frame 0
    n_frames, n_links = poses.shape[:2]
    t = poses[..., :3, 3]
    norm = np.linalg.norm(t, axis=-1, keepdims=True)
    return LinkMotions(
        rotation=poses[..., :3, :3], translation=np.divide(t, norm, out=np.zeros_like(t), where=norm > 0),
        ok=np.ones((n_frames, n_links), bool), common=np.full((n_frames, n_links), 10),
        reason=np.full((n_frames, n_links), "", dtype=object), noise=np.zeros((n_frames, n_links)),
    )


@pytest.mark.parametrize("topology", ["chain", "tree"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_infer_tree_from_exact_motions(topology, seed):
    """The spanning tree of the axis spread is right when the per-link motions are exact."""
    scene = simulate_scene(SceneConfig(n_links=5, topology=topology, points_per_link=6, n_frames=12), seed)
    names = list(scene.tree.names)
    tree, spread = infer_tree(true_motions(scene), names, np.full(len(names), 6))
    assert edges(tree) == edges(scene.tree)
    assert tree.names[0] == "base"
    for i in scene.tree.joints:
        assert spread[i, scene.tree.parents[i]] < 1e-9


def test_infer_tree_roots_at_the_link_with_most_tracks():
    scene = simulate_scene(SceneConfig(n_links=3, points_per_link=6, n_frames=12), 0)
    tree, _ = infer_tree(true_motions(scene), list(scene.tree.names), [6, 6, 9])
    assert tree.names[0] == "link2"
    assert edges(tree) == edges(scene.tree)


NOISE_LIGHT_SEEDS = (0, 1, 2, 3, 4, 5)


@pytest.mark.xfail(strict=True, reason=(
    "the per-link 5-point rotations (estimate/init.per_link_motions -> two_view.relative_motion) are "
    "off by 3-40 deg at 0.3 px on the simulator's thin links (0.9 x 0.3 x 0.3 at depth 5), so the axis "
    "spread of estimate/topology picks a wrong tree for about half the seeds (11/20 right with 30 "
    "points per link; a Sampson polish does not help: 7/20)"))
def test_topology_from_data_recovers_a_noise_light_chain():
    for seed in NOISE_LIGHT_SEEDS:
        scene = simulate_scene(SceneConfig(n_links=3, topology="chain", noise_px=0.3, points_per_link=30), seed)
        tree = topology_from_data(scene.observations, scene.camera, None)
        assert sorted(tree.names) == sorted(scene.tree.names)
        assert edges(tree) == edges(scene.tree), f"seed {seed}: {edges(tree)} != {edges(scene.tree)}"


@pytest.mark.parametrize("seed", [3, 11])
def test_topology_from_data_recovers_a_noise_free_chain(seed):
    scene = simulate_scene(SceneConfig(n_links=3, topology="chain", noise_px=0.0, points_per_link=30), seed)
    assert edges(topology_from_data(scene.observations, scene.camera, None)) == edges(scene.tree)


def test_topology_from_data_gives_a_tree_over_the_labelled_links(paper):
    tree = topology_from_data(paper.observations, paper.camera, None)
    assert sorted(tree.names) == sorted(paper.observations.link_names)
    assert len(tree.joints) == len(tree.names) - 1
    assert tree.names[0] in paper.observations.link_names
