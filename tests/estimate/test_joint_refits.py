"""Links fitted through their joints, fitted again from an adjusted answer's poses of their
parents (artsfm.estimate.basins.joint_refit_starts, refit_choices; called by bundle.reconstruct_ba)."""

from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest

from artsfm.estimate import basins, bundle, bundle_fit, bundle_search
from artsfm.estimate.basins import distinct_answers, joint_refit_starts, refit_choices
from artsfm.estimate.crb import cramer_rao
from artsfm.estimate.initialize import MirrorStarts
from artsfm.estimate.sparse_links import turn_threshold
from artsfm.evaluate import evaluate
from artsfm.model import KinematicTree
from artsfm.result import rereference
from artsfm.simulate import SceneConfig, simulate_scene

SPARSE3 = SceneConfig(n_links=3, noise_px=1.0, points_per_link=(12, 3, 3))


def _ratio(result, scene) -> float:
    """Joint-angle RMSE over every joint and non-reference frame / the Cramer-Rao bound (a joint
    the result holds rigid counts with angle 0)."""
    ev = evaluate(result, scene.truth)
    errors = []
    for j in scene.tree.joints:
        joint = ev.joint(scene.tree.names[j])
        sign = -1.0 if joint.flipped else 1.0
        angles = np.nan_to_num(result.angles[1:, j]) if joint.status == "ok" else np.zeros(len(result.angles) - 1)
        errors.append(sign * angles - scene.truth.angles[1:, j])
    bound = cramer_rao(scene.truth, scene.observations, scene.camera, scene.tree, 1.0)
    return float(np.degrees(np.sqrt(np.mean(np.concatenate(errors) ** 2)))) / bound.angle_rmse_deg


def _screening(scene):
    """score and screened as the bundle adjustment gives them to refit_choices."""
    obs, camera, tree = scene.observations, scene.camera, scene.tree

    def prepared(inits):
        return [bundle_search._usable_start(init.diagnostics.get("method", "x"), init, obs, camera, tree, [])
                for init in inits]

    def score(inits):
        return [np.inf if p is None else bundle_search._screen([p[1]], bundle.BundleOptions())[0]
                for p in prepared(inits)]

    def screened(inits):
        usable = [p for p in prepared(inits) if p is not None]
        return sorted(zip(bundle_search._screen([p[1] for p in usable], bundle.BundleOptions()), usable), key=lambda c: c[0])

    return score, screened


@pytest.fixture(scope="module")
def wrong_basin():
    """sparse3 seed 17 adjusted with joint 2 held rigid (as a start whose sparse link's fit
    from its parent's unadjusted poses did not beat the link held rigid gives it): joint 1 near
    the truth, joint 2 not turning where it turns 40 deg, at a robust cost above the truth's;
    and the truth's answer."""
    scene = simulate_scene(SPARSE3, seed=17)
    starts = MirrorStarts(scene.observations, scene.camera, scene.tree)
    truth = replace(rereference(scene.truth, 0), diagnostics={"per_link_noise_px": starts.noise})
    held = replace(truth, angles=np.where(np.arange(3) == 2, 0.0, truth.angles),
                   joint_axis=np.where((np.arange(3) == 2)[:, None], np.nan, truth.joint_axis),
                   joint_point=np.where((np.arange(3) == 2)[:, None], np.nan, truth.joint_point),
                   joint_reason=(None, None, "held rigid to its parent"))
    wrong, wrong_cost = bundle.adjust(held, scene.observations, scene.camera, scene.tree)
    right, right_cost = bundle.adjust(truth, scene.observations, scene.camera, scene.tree)
    return scene, starts, wrong, wrong_cost, right, right_cost


def test_the_case_is_a_wrong_basin(wrong_basin):
    scene, _, wrong, wrong_cost, right, right_cost = wrong_basin
    assert wrong.ok and right.ok
    assert wrong.joint_reason[2] is not None and right.joint_reason[2] is None  # held rigid, turning 40 deg
    assert _ratio(wrong, scene) > 2.5 and _ratio(right, scene) < 2.0  # (3.1: the rigid joint turns 40 deg)
    assert wrong_cost > 1.1 * right_cost


def test_a_refit_from_the_wrong_basin_reaches_the_truths(wrong_basin):
    scene, starts, wrong, wrong_cost, _, right_cost = wrong_basin
    refits = joint_refit_starts(starts, [("wrong", wrong)])
    # one subtree per sparse link: link1 (with link2 below it) and link2 alone
    labels = {r.diagnostics["method"].split(" (")[0] for r in refits}
    assert labels == {"joint refit of link1", "joint refit of link2"}
    # outside the refitted subtree the refits with the parents held keep the answer: link2's
    # keep joint 1 (the other mode adjusts it with link2)
    for r in refits:
        if r.diagnostics["method"].startswith("joint refit of link2") and "parents fixed" in r.diagnostics["method"]:
            np.testing.assert_allclose(r.joint_axis[1], wrong.joint_axis[1])
    score, screened = _screening(scene)
    chosen = refit_choices(starts, [("wrong", wrong, wrong_cost)], score, screened, 2)
    assert chosen, "no refit screened below the answer"
    result, cost, _ = bundle_fit._adjust(chosen[0][1][1], scene.observations, bundle.BundleOptions())
    # (377 against the truth's 354 and the answer's 456: the angles are the truth's, within 1.6x
    # the bound; what is left is elsewhere, e.g. the outliers the robust rounds chose)
    assert cost < 0.9 * wrong_cost and cost < 1.1 * right_cost
    assert _ratio(result, scene) < 2.0


def test_no_refit_of_an_answer_in_the_truths_basin_is_adjusted():
    scene = simulate_scene(SPARSE3, seed=0)
    starts = MirrorStarts(scene.observations, scene.camera, scene.tree)
    truth = replace(rereference(scene.truth, 0), diagnostics={"per_link_noise_px": starts.noise})
    right, cost = bundle.adjust(truth, scene.observations, scene.camera, scene.tree)
    score, screened = _screening(scene)
    # the same answer twice is refitted once
    assert len(distinct_answers([("a", right), ("b", right)], 2)) == 1
    assert refit_choices(starts, [("a", right, cost), ("b", right, cost)], score, screened, 2) == []


def test_distinct_answers_differ_in_some_angle():
    def answer(shift):
        return SimpleNamespace(ok=True, frames=np.arange(4), angles=np.full((4, 3), shift))

    got = distinct_answers([("a", answer(0.0)), ("b", answer(1e-4)), ("c", answer(0.1)), ("d", answer(0.2))], 2)
    assert [name for name, _ in got] == ["a", "c"]


def test_reconstruct_ba_refits_the_sparse_links():
    # seed 17: every start ends in a wrong basin (4.6-29 times the bound); the answer comes
    # from a refit (here the depth reversal of one)
    scene = simulate_scene(SPARSE3, seed=17)
    result = bundle.reconstruct_ba(scene.observations, scene.camera, scene.tree)
    assert result.ok, result.message
    assert "joint refit of" in result.diagnostics["initialization"]
    assert all(reason is None for reason in result.joint_reason)
    assert _ratio(result, scene) < 2.5


def test_a_refit_that_turns_a_joint_held_rigid_must_beat_its_turn_threshold(monkeypatch):
    # the answer to beat holds joint 2 rigid; a refit that turns it has 4 + 19 more numbers to
    # fit the noise with, so it must screen below the answer by the turn threshold
    answer = SimpleNamespace(ok=True, frames=np.arange(20), angles=np.zeros((20, 3)), joint_reason=(None, None, "held"))
    turning = SimpleNamespace(ok=True, joint_reason=(None, None, None))
    rigid = SimpleNamespace(ok=True, joint_reason=(None, None, "held"))
    monkeypatch.setattr(basins, "joint_refit_starts", lambda starts, sources, links: [turning, rigid])
    threshold = turn_threshold(19, 1.0)

    def choose(turning_cost):
        ranked = sorted([(turning_cost, ("turning", SimpleNamespace(init=turning))),
                         (690.0, ("rigid", SimpleNamespace(init=rigid)))], key=lambda c: c[0])
        chosen = refit_choices(SimpleNamespace(noise=1.0), [("answer", answer, 700.0)], lambda inits: [700.0],
                               lambda inits: ranked, 2)
        return [start[0] for _, start in chosen]

    assert choose(700.0 - 0.5 * threshold) == ["rigid"]
    assert choose(700.0 - 2.0 * threshold) == ["turning", "rigid"]


def _starts_seeing(tree, track_link, seen):
    """A stand-in for MirrorStarts with the tracks ``track_link`` (P,) seen where ``seen`` (F, P)."""
    rays = np.where(seen[..., None], 1.0, np.nan) * np.ones(3)
    return SimpleNamespace(tree=tree, track_link=np.asarray(track_link), fit_rays=rays,
                           frames=np.arange(len(seen)))


def test_refitted_links_are_the_sparse_ones_and_the_thin_ones_with_their_parents():
    # base - a - b - c and base - d: a, b, d with 6 tracks, c with 3 (sparse)
    tree = KinematicTree(("base", "a", "b", "c", "d"), (-1, 0, 1, 2, 0))
    track_link = [0] * 6 + [1] * 6 + [2] * 6 + [3] * 3 + [4] * 6
    seen = np.ones((5, len(track_link)), bool)
    assert basins.refitted_links(_starts_seeing(tree, track_link, seen)) == [3]
    seen[2, 12:14] = False  # b seen by 4 of its 6 tracks in frame 2: thin, and its parent a
    assert basins.refitted_links(_starts_seeing(tree, track_link, seen)) == [1, 2, 3]
    assert basins.refitted_links(_starts_seeing(tree, track_link, seen), thin=False) == [3]
    seen[4, 21:27] = False  # d not seen in frame 4: thin; its parent is the base
    assert basins.refitted_links(_starts_seeing(tree, track_link, seen)) == [1, 2, 3, 4]
    seen[2, 12:14] = True
    seen[:, 18:21] = False  # the sparse link never seen stays sparse (its tracks count) and adds no parent
    assert basins.refitted_links(_starts_seeing(tree, track_link, seen)) == [3, 4]


def test_a_thin_link_refitted_with_its_parent_reaches_the_truths_basin():
    # 40% missing, seed 48: link2 seen by 4 of its 12 tracks in one frame, every fit of the
    # links' own 34-40 deg off in joint 2 and accepted by the test (13 times the bound)
    scene = simulate_scene(SceneConfig(n_links=3, noise_px=1.0, missing_fraction=0.4), 48)
    starts = MirrorStarts(scene.observations, scene.camera, scene.tree, None)
    assert basins.refitted_links(starts) == [1, 2]
    result = bundle.reconstruct_ba(scene.observations, scene.camera, scene.tree)
    assert result.diagnostics["initialization"].startswith("joint refit of link1")
    assert _ratio(result, scene) < 2.0
