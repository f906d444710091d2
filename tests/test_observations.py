"""The observations container (observations.py)."""

import numpy as np

from artsfm.simulate import SceneConfig, simulate_scene


def test_a_subset_keeps_its_rows_and_every_track():
    obs = simulate_scene(SceneConfig(n_links=3, n_frames=6), 0).observations
    keep = np.random.default_rng(0).random(len(obs.frame)) < 0.5
    part = obs.subset(keep)
    np.testing.assert_array_equal(part.frame, obs.frame[keep])
    np.testing.assert_array_equal(part.track, obs.track[keep])
    np.testing.assert_array_equal(part.uv, obs.uv[keep])
    assert part.track_ids == obs.track_ids and part.track_links == obs.track_links
