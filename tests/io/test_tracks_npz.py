"""Dense tracker arrays (.npz): round trip against Observations, options, clear errors, fuzzing."""

from __future__ import annotations

import io
import os
import zipfile

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from artsfm.errors import InputError
from artsfm.io.tracks_npz import read_tracks_npz, write_tracks_npz
from artsfm.observations import Observations
from artsfm.simulate import SceneConfig, simulate_scene

_EXAMPLES = os.environ.get("FUZZ_EXAMPLES")
FUZZ = settings(max_examples=int(_EXAMPLES or 150), derandomize=_EXAMPLES is None, database=None, deadline=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


def _save(path, **arrays):
    np.savez(path, **arrays)
    return path


def _rows(obs: Observations):
    """Observations as a set of (frame, track id, link, u, v)."""
    return {(int(f), obs.track_ids[t], obs.track_links[t], float(u), float(v))
            for f, t, (u, v) in zip(obs.frame, obs.track, obs.uv)}


def test_round_trip_of_a_simulated_scene(tmp_path):
    scene = simulate_scene(SceneConfig(n_links=3, n_frames=8, missing_fraction=0.3), seed=4)
    obs = scene.observations
    write_tracks_npz(tmp_path / "t.npz", obs)
    back = read_tracks_npz(tmp_path / "t.npz")
    assert _rows(back) == _rows(obs)
    assert back.track_ids == obs.track_ids  # the simulator's ids are the point index
    assert back.frame.dtype == np.int64 and back.track.dtype == np.int64 and back.uv.dtype == np.float64
    # Frame by frame, points in index order.
    assert np.all(np.diff(back.frame) >= 0)


def test_tracker_layout_invisible_is_missing(tmp_path):
    rng = np.random.default_rng(0)
    tracks = rng.uniform(0, 500, size=(4, 3, 2)).astype(np.float32)
    visibility = np.array([[1, 1, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], dtype=bool)
    tracks[~visibility] = np.nan  # what a tracker predicts for hidden points does not matter
    path = _save(tmp_path / "t.npz", tracks=tracks, visibility=visibility, extra=np.zeros(3))
    obs = read_tracks_npz(path)
    assert obs.track_ids == ("0", "1")  # point 2 is never visible: not a track
    assert obs.track_links == (None, None)
    np.testing.assert_array_equal(obs.frame, [0, 0, 1, 2, 2, 3])
    np.testing.assert_array_equal(obs.track, [0, 1, 0, 0, 1, 1])
    np.testing.assert_array_equal(obs.uv, tracks[visibility].astype(np.float64))


def test_cotracker_batch_axis_labels_and_frames(tmp_path):
    tracks = np.arange(2 * 3 * 2, dtype=np.float64).reshape(1, 2, 3, 2)
    visibility = np.ones((1, 2, 3), dtype=bool)
    path = _save(tmp_path / "t.npz", tracks=tracks, visibility=visibility,
                 labels=np.array(["base", "", "arm"]), frames=np.array([10, 12], dtype=np.uint16))
    obs = read_tracks_npz(path)
    assert obs.track_links == ("base", None, "arm")
    np.testing.assert_array_equal(obs.frames, [10, 12])
    np.testing.assert_array_equal(obs.uv, tracks[0].reshape(-1, 2))


def test_integer_labels_and_link_names(tmp_path):
    tracks = np.zeros((2, 4, 2))
    base = dict(tracks=tracks, visibility=np.ones((2, 4), dtype=np.uint8), labels=np.array([0, 1, -1, 1]))
    path = _save(tmp_path / "t.npz", **base)
    assert read_tracks_npz(path).track_links == ("0", "1", None, "1")
    assert read_tracks_npz(path, link_names=["base", "arm"]).track_links == ("base", "arm", None, "arm")
    assert read_tracks_npz(path, link_names={0: "b", "1": "a"}).track_links == ("b", "a", None, "a")
    with pytest.raises(InputError, match=r"labels\[1\].*label 1 has no name in link_names"):
        read_tracks_npz(path, link_names=["base"])
    path = _save(tmp_path / "s.npz", tracks=tracks, visibility=np.ones((2, 4), bool),
                 labels=np.array([b"x", b"y", b"", b"1"]))
    assert read_tracks_npz(path).track_links == ("x", "y", None, "1")
    assert read_tracks_npz(path, link_names={"x": "X", "y": "Y", 1: "one"}).track_links == ("X", "Y", None, "one")


def test_visible_nan_names_the_array_and_index(tmp_path):
    tracks = np.zeros((3, 4, 2))
    tracks[2, 1, 0] = np.nan
    path = _save(tmp_path / "t.npz", tracks=tracks, visibility=np.ones((3, 4), bool))
    with pytest.raises(InputError, match=r"tracks\[2, 1\]: frame 2, point 1 is marked visible but its "
                                         r"position is \[nan, 0.0\]") as info:
        read_tracks_npz(path)
    assert info.value.source == str(path) and info.value.where == "tracks[2, 1]"
    path = _save(tmp_path / "b.npz", tracks=tracks[None], visibility=np.ones((1, 3, 4), bool),
                 frames=np.array([5, 6, 7]))
    with pytest.raises(InputError, match=r"tracks\[0, 2, 1\]: frame 7, point 1"):
        read_tracks_npz(path)


GOOD = dict(tracks=np.zeros((2, 3, 2)), visibility=np.ones((2, 3), bool))


@pytest.mark.parametrize("change, where, match", [
    ({"tracks": np.zeros((2, 3))}, "tracks", r"shape \(2, 3\); needs \(frames, points, 2\)"),
    ({"tracks": np.zeros((2, 3, 2, 3, 1))}, "tracks", "needs"),
    ({"tracks": np.zeros((2, 2, 3, 2))}, "tracks", "batch size 1"),
    ({"tracks": np.zeros((2, 3, 2), dtype=complex)}, "tracks", "dtype complex128"),
    ({"tracks": np.full((2, 3, 2), "a")}, "tracks", "dtype <U1"),
    ({"visibility": np.ones((3, 2), bool)}, "visibility", r"shape \(3, 2\); needs \(2, 3\)"),
    ({"visibility": np.full((2, 3), 0.9)}, "visibility", "threshold it"),
    ({"visibility": np.full((2, 3), 2)}, "visibility", "other than 0 and 1"),
    ({"visibility": np.zeros((2, 3), bool)}, "visibility", "no point is visible"),
    ({"labels": np.array(["a", "b"])}, "labels", r"shape \(2,\); needs \(3,\)"),
    ({"labels": np.array([0.5, 1.0, 2.0])}, "labels", "dtype float64"),
    ({"labels": np.array([0, -2, 1])}, "labels[1]", "must be >= 0"),
    ({"frames": np.array([0, 1, 2])}, "frames", r"needs \(2,\)"),
    ({"frames": np.array([0.0, 1.0])}, "frames", "needs integers"),
    ({"frames": np.array([3, 3])}, "frames", "frame 3 appears twice"),
    ({"frames": np.array([0, -1])}, "frames[1]", "must be >= 0"),
    ({"frames": np.array([0, 2**64 - 1], dtype=np.uint64)}, "frames", "too large"),
])
def test_bad_arrays_name_the_key(tmp_path, change, where, match):
    path = _save(tmp_path / "t.npz", **{**GOOD, **change})
    with pytest.raises(InputError, match=match) as info:
        read_tracks_npz(path)
    assert info.value.where == where


def test_bad_files(tmp_path):
    with pytest.raises(InputError, match="file not found"):
        read_tracks_npz(tmp_path / "missing.npz")
    with pytest.raises(InputError, match="is a directory"):
        read_tracks_npz(tmp_path)
    (tmp_path / "text.npz").write_text("frame,track,u,v\n")
    with pytest.raises(InputError, match="not a readable .npz file"):
        read_tracks_npz(tmp_path / "text.npz")
    np.save(tmp_path / "one.npy", np.zeros((2, 3, 2)))
    with pytest.raises(InputError, match="single .npy array"):
        read_tracks_npz(tmp_path / "one.npy")
    path = _save(tmp_path / "k.npz", pred_tracks=GOOD["tracks"])
    with pytest.raises(InputError, match="missing key 'tracks'.*pred_tracks"):
        read_tracks_npz(path)
    path = _save(tmp_path / "v.npz", tracks=GOOD["tracks"])
    with pytest.raises(InputError, match="missing key 'visibility'"):
        read_tracks_npz(path)
    path = _save(tmp_path / "o.npz", **GOOD, labels=np.array(["a", 1, None], dtype=object))
    with pytest.raises(InputError, match="stored as Python objects") as info:
        read_tracks_npz(path)
    assert info.value.where == "labels"
    with zipfile.ZipFile(tmp_path / "z.npz", "w") as z:
        z.writestr("tracks.npy", b"\x93NUMPY garbage")
    with pytest.raises(InputError, match="cannot be read") as info:
        read_tracks_npz(tmp_path / "z.npz")
    assert info.value.where == "tracks"


def test_write_is_atomic(tmp_path, monkeypatch):
    obs = read_tracks_npz(_save(tmp_path / "t.npz", **GOOD))
    target = tmp_path / "out.npz"
    target.write_bytes(b"old")

    def boom(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez", boom)
    with pytest.raises(OSError, match="disk full"):
        write_tracks_npz(target, obs)
    assert target.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.npz", "t.npz"]


# --- fuzzing -----------------------------------------------------------------------------------------

_dtypes = st.sampled_from([np.float64, np.float32, np.float16, np.int64, np.int8, np.uint8, np.uint64,
                           np.bool_, np.complex64, "U3", "S2"])
_shapes = hnp.array_shapes(min_dims=0, max_dims=4, min_side=0, max_side=4)
_arrays = st.builds(lambda dt, shape: (dt, shape), _dtypes, _shapes).flatmap(
    lambda d: hnp.arrays(d[0], d[1]))
_valid_tracks = st.tuples(st.integers(1, 4), st.integers(1, 4), st.booleans()).flatmap(
    lambda s: st.fixed_dictionaries({
        "tracks": hnp.arrays(np.float64, ((1,) if s[2] else ()) + (s[0], s[1], 2),
                             elements=st.floats(-1e3, 1e3) | st.just(float("nan"))),
        "visibility": hnp.arrays(np.bool_, ((1,) if s[2] else ()) + (s[0], s[1])),
    }, optional={
        "labels": hnp.arrays(st.sampled_from([np.int64, "U4", np.float32]), (s[1],)),
        "frames": hnp.arrays(st.sampled_from([np.int64, np.uint8, np.int8]), (s[0],)),
    }))
_random_docs = st.dictionaries(st.sampled_from(["tracks", "visibility", "labels", "frames", "other"]), _arrays)


@FUZZ
@given(doc=_valid_tracks | _random_docs, link_names=st.none() | st.just(["a", "b"]))
def test_fuzz_arrays(tmp_path, doc, link_names):
    buffer = io.BytesIO()
    np.savez(buffer, **doc)
    path = tmp_path / "fuzz.npz"
    path.write_bytes(buffer.getvalue())
    try:
        obs = read_tracks_npz(path, link_names=link_names)
    except InputError:
        return
    assert len(obs.frame) == len(obs.track) == len(obs.uv) > 0
    assert np.all(np.isfinite(obs.uv))
    assert len(obs.track_ids) == len(obs.track_links) == len(set(obs.track_ids))


@FUZZ
@given(data=st.binary(max_size=300), cut=st.integers(0, 2000), flip=st.integers(0, 2000))
def test_fuzz_bytes(tmp_path, data, cut, flip):
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **GOOD, labels=np.array(["a", "b", "c"]))
    valid = bytearray(buffer.getvalue())
    candidates = [bytes(data), bytes(valid[:cut % len(valid)]) + bytes(data)]
    flipped = valid.copy()
    flipped[flip % len(valid)] ^= 0xFF
    candidates.append(bytes(flipped))
    for k, content in enumerate(candidates):
        path = tmp_path / f"fuzz{k}.npz"
        path.write_bytes(content)
        try:
            read_tracks_npz(path)
        except InputError:
            pass
