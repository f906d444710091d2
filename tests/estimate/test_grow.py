"""Growing a solution over the tracks and frames its start left out."""

from dataclasses import replace

import numpy as np

from artsfm.estimate.grow import with_new_tracks
from artsfm.simulate import SceneConfig, simulate_scene


def _without_tracks(result, drop):
    keep = np.array([t not in drop for t in result.point_tracks])
    return replace(result, point_tracks=tuple(np.array(result.point_tracks)[keep]),
                   point_links=result.point_links[keep], points=result.points[keep])


def test_tracks_two_solved_frames_see_are_triangulated_on_their_link():
    sc = simulate_scene(SceneConfig(n_links=3, noise_px=0.5, n_frames=8), 2)
    truth = sc.truth
    drop = set(truth.point_tracks[::5])
    grown, added, unexplained = with_new_tracks(_without_tracks(truth, drop), sc.observations, sc.camera, sc.tree,
                                                0.5)
    assert added == len(drop) and unexplained == ()
    index = {t: k for k, t in enumerate(truth.point_tracks)}
    for k, t in enumerate(grown.point_tracks):
        assert grown.point_links[k] == truth.point_links[index[t]]
    new = [k for k, t in enumerate(grown.point_tracks) if t in drop]
    err = grown.points[new] - truth.points[[index[grown.point_tracks[k]] for k in new]]
    # 0.5 px over 8 views at depth 5 and f = 800: millimetres, well below 1% of the depth
    assert np.abs(err).max() < 0.05


def test_excluded_tracks_one_frame_tracks_and_outliers_are_not_added():
    sc = simulate_scene(SceneConfig(n_links=3, noise_px=0.5, n_frames=8), 2)
    truth = sc.truth
    drop = list(truth.point_tracks[:6])
    obs = sc.observations
    uv = obs.uv.copy()
    track_index = {t: k for k, t in enumerate(obs.track_ids)}
    # track 2: seen by one solved frame only; track 3: every observation hundreds of px off
    only_one = (obs.track == track_index[drop[2]]) & (obs.frame != 0)
    gross = obs.track == track_index[drop[3]]
    uv[gross] += np.random.default_rng(0).uniform(-300.0, 300.0, size=(int(gross.sum()), 2))
    obs = replace(obs, uv=uv)
    obs = replace(obs, frame=obs.frame[~only_one], track=obs.track[~only_one], uv=obs.uv[~only_one])
    grown, added, unexplained = with_new_tracks(_without_tracks(truth, set(drop)), obs, sc.camera, sc.tree, 0.5,
                                                exclude={drop[0]})
    assert set(grown.point_tracks) - set(truth.point_tracks[6:]) == {drop[1], drop[4], drop[5]}
    assert added == 3
    assert unexplained == (drop[3],)  # the one-frame track is not judged: one view fits any link
    # nothing to add: the result unchanged
    again, none, _ = with_new_tracks(grown, obs, sc.camera, sc.tree, 0.5, exclude={drop[0]})
    assert none == 0 and again is grown


def test_a_wrongly_labelled_track_is_added_on_the_link_it_fits():
    sc = simulate_scene(SceneConfig(n_links=3, noise_px=0.5, n_frames=8), 2)
    truth = sc.truth
    obs = sc.observations
    track = truth.point_tracks[0]  # a base track, labelled with the last link
    assert truth.point_links[0] == 0
    links = list(obs.track_links)
    links[obs.track_ids.index(track)] = sc.tree.names[2]
    grown, added, unexplained = with_new_tracks(_without_tracks(truth, {track}), replace(obs, track_links=tuple(links)),
                                                sc.camera, sc.tree, 0.5)
    assert added == 1 and unexplained == ()
    assert grown.point_tracks[-1] == track and grown.point_links[-1] == 0
    assert np.abs(grown.points[-1] - truth.points[0]).max() < 0.05


def test_tracks_that_end_mid_sequence_are_followed_to_its_end():
    """Each track over a run of half the frames: the start holds only the frames near the
    reference that its tracks reach (seed 2: 10 of 20); growing adds the rest. (By default such
    a sequence is solved on a window first, :mod:`artsfm.estimate.windows`; the growth from a
    start on every frame is what is tested here.)"""
    from artsfm.estimate.bundle import BundleOptions, reconstruct_ba
    from artsfm.evaluate import evaluate

    sc = simulate_scene(SceneConfig(n_links=3, points_per_link=24, track_lifetime=0.5), 2)
    result = reconstruct_ba(sc.observations, sc.camera, sc.tree, options=BundleOptions(windows=False))
    assert result.ok, result.message
    assert result.diagnostics["growth_rounds"] >= 1
    assert not evaluate(result, sc.truth).missing_frames
    assert len(result.point_tracks) >= 0.9 * len(sc.observations.track_ids)


def test_tracks_without_parallax_can_be_placed_in_front_of_the_camera():
    # a fixed camera watching a static base: each base track's rays coincide, so its point is
    # anywhere along them; its linear triangulation lands behind the camera about half the time
    from artsfm.estimate.grow import points_on_links

    sc = simulate_scene(SceneConfig(n_links=3, noise_px=1.0, static_base=True), 170)
    truth, obs = sc.truth, sc.observations
    base = [k for k, t in enumerate(obs.track_ids) if obs.track_links[k] == sc.tree.names[0]]
    kept = [t for t in truth.point_tracks if t not in {obs.track_ids[k] for k in base}]
    without_base = _without_tracks(truth, set(truth.point_tracks) - set(kept))
    points, inside = points_on_links(without_base, obs, sc.camera, sc.tree, np.array(base), 1.0, again_in_front=True)
    seen = np.bincount(obs.track, minlength=len(obs.track_ids))[base]
    # in front in every frame and within 3 sigmas in nearly all: inside counts them (0 if behind)
    assert (inside[0] >= 0.9 * seen).all()
    _, once = points_on_links(without_base, obs, sc.camera, sc.tree, np.array(base), 1.0)
    assert (once[0] == 0).any()  # triangulated once, some are behind the camera
    cam_from_base = truth.link_poses()[:, 0]
    depth = np.einsum("fj,pj->fp", cam_from_base[:, 2, :3], points[0]) + cam_from_base[:, None, 2, 3]
    assert (depth > 0).all()
