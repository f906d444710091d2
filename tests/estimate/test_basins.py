"""The local search over the links' mirror images (artsfm.estimate.basins)."""

from types import SimpleNamespace

import numpy as np
import pytest

from artsfm.estimate import bundle, bundle_search
from artsfm.estimate.basins import _neighbours, search_mirrors
from artsfm.estimate.initialize import MirrorStarts
from artsfm.geometry import so3
from artsfm.model import KinematicTree
from artsfm.observations import Observations
from artsfm.simulate import SceneConfig, simulate_scene


def _tree():
    # base - a - b, base - c: a branch and a chain below the base
    return KinematicTree(("base", "a", "b", "c"), (-1, 0, 1, 0))


def test_neighbours_flip_one_link_or_one_subtree():
    tree = _tree()
    choice = np.array([0, 0, 0, 0])
    got = {tuple(c) for c in _neighbours(tree, choice, np.ones(4, bool))}
    # single links, then the subtree below joint a (links a, b); those below b and c are single
    assert got == {(1, 0, 0, 0), (0, 1, 0, 0), (0, 0, 1, 0), (0, 0, 0, 1), (0, 1, 1, 0)}
    fixed = np.array([True, False, True, True])  # a may not flip: the subtree below it is b alone
    got = {tuple(c) for c in _neighbours(tree, choice, fixed)}
    assert got == {(1, 0, 0, 0), (0, 0, 1, 0), (0, 0, 0, 1)}


def test_the_search_walks_to_the_lowest_cost_choice():
    tree = _tree()
    hidden = np.array([1, 0, 1, 1])
    starts = SimpleNamespace(
        tree=tree, track_link=np.repeat(np.arange(4), 12),
        candidates=SimpleNamespace(cost=np.ones((2, 4))),
        start=lambda choice, label: [SimpleNamespace(choice=choice.copy(), label=label)])
    def score(results):  # far from the hidden choice costs more, and the search must walk there
        return [float(np.sum(result.choice != hidden)) for result in results]

    seeded = [(np.array([1, 1, 0, 1]), starts.start(np.array([1, 1, 0, 1]), "seed"))]  # a, b wrong
    found = search_mirrors(starts, seeded, score)
    np.testing.assert_array_equal(found[0].choice, hidden)
    # nothing better than the given choices: nothing found
    assert search_mirrors(starts, [(hidden, starts.start(hidden, "seed"))], score) == []


def _true_choice(scene, starts):
    """(L,) the mirror image of each link closest to its true rotations (from the simulation)."""
    g = scene.truth.link_poses()[:, :, :3, :3]
    true = g @ np.swapaxes(g[:1], -1, -2)  # (F, L, 3, 3) from the reference frame (0)
    rel = np.swapaxes(true[None], -1, -2) @ starts.candidates.rotation  # (2, F, L, 3, 3)
    err = np.nanmedian(np.linalg.norm(so3.log(rel[:, 1:]), axis=-1), axis=1)  # (2, L)
    return np.argmin(err, axis=0)


@pytest.fixture(scope="module")
def chain3():
    scene = simulate_scene(SceneConfig(n_links=3, noise_px=1.0), 0)
    return scene, MirrorStarts(scene.observations, scene.camera, scene.tree)


@pytest.mark.parametrize("wrong_link", [1, 2])
def test_the_articulated_cost_undoes_a_wrong_mirror_image(chain3, wrong_link):
    """A 3-link chain at 1 px: seeded with one link's image wrong (as the joints' score can
    choose), the short adjustments of the flipped starts reach the true images' basin."""
    scene, starts = chain3
    obs, camera, tree = scene.observations, scene.camera, scene.tree
    truth = _true_choice(scene, starts)
    wrong = truth.copy()
    wrong[wrong_link] = 1 - wrong[wrong_link]

    def score(inits):
        costs = []
        for init in inits:
            start = bundle_search._usable_start("test", init, obs, camera, tree, [])
            costs += [np.inf] if start is None else bundle_search._screen([start[1]], bundle.BundleOptions())
        return costs

    true_cost = min(score(starts.start(truth, "truth")))
    assert min(score(starts.start(wrong, "seed"))) > 1.2 * true_cost  # the wrong basin
    found = search_mirrors(starts, [(wrong, starts.start(wrong, "seed"))], score)
    assert found, "no flip lowered the cost"
    # (the base's own image hardly matters here: the links' joints fix the base rotations)
    assert found[0].diagnostics["mirror_images"][1:] == list(truth[1:])
    assert score(found[:1])[0] == pytest.approx(true_cost, rel=1e-6)


def test_a_link_out_of_view_leaves_no_frame_of_the_start_unsolved(chain3):
    """The last link of a 3-link chain out of view in frames 8-19: the closed form used to drop
    those frames (as on an 8-link chain, seed 13, whose last link is seen in 6 of 20 frames: the
    adjustment started them from the nearest solved frame and ended 6.5x the bound); now that
    joint's angle there is the nearest frame's, and the other links are solved in every frame."""
    scene, _ = chain3
    obs = scene.observations
    link = scene.tree.link_indices(obs.track_links)[obs.track]
    keep = (link != 2) | (obs.frame < 8)
    obs = Observations(obs.frame[keep], obs.track[keep], obs.uv[keep], obs.track_ids, obs.track_links)
    starts = MirrorStarts(obs, scene.camera, scene.tree)
    assert np.isfinite(starts.candidates.rotation[0, :, 2, 0, 0]).sum() == 8  # the case
    truth = _true_choice(scene, starts)
    start = starts.start(truth, "truth")[0]
    assert len(start.frames) == len(scene.truth.frames)
    g = scene.truth.link_poses()[:, :, :3, :3]
    true = g @ np.swapaxes(g[:1], -1, -2)
    h = start.link_poses()[:, :, :3, :3]
    got = h @ np.swapaxes(h[:1], -1, -2)
    err = np.degrees(np.linalg.norm(so3.log(np.swapaxes(true[:, :2], -1, -2) @ got[:, :2]), axis=-1))  # (F, 2)
    assert np.median(err) < 3.0 and err.max() < 10.0, np.round(err.max(axis=0), 1)


def test_successive_halving_keeps_the_best_screen(chain3):
    """Screens stopped in stages leave the lowest cost exactly that of complete runs, and every
    start they leave early above the ratio times it (so none of them would be adjusted in full)."""
    scene, starts = chain3
    obs, camera, tree = scene.observations, scene.camera, scene.tree
    truth = _true_choice(scene, starts)
    choices = [truth] + [np.where(np.arange(len(tree)) == k, 1 - truth, truth) for k in range(len(tree))]
    prepared = [bundle_search._usable_start("test", r, obs, camera, tree, []) for c in choices for r in starts.start(c, "x")]
    prepared = [p[1] for p in prepared if p is not None]
    complete = bundle_search._screen(prepared, bundle.BundleOptions(screen_stages=()))
    options = bundle.BundleOptions(screen_stages=(2, 5), screen_prune_ratio=1.5)
    staged = bundle_search._screen(prepared, options)
    assert min(staged) == min(complete)
    for full, early in zip(complete, staged):
        assert early >= full * (1 - 1e-12)
        if early != full:  # left early
            assert early > options.screen_prune_ratio * min(complete)
    assert any(early != full for full, early in zip(complete, staged))  # the case
    # without pruning, stopping and continuing changes nothing
    assert bundle_search._screen(prepared, bundle.BundleOptions(screen_stages=(2, 5), screen_prune_ratio=np.inf)) == complete
