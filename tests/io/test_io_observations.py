"""observations.csv: round trips, files from other tools, and every error message."""

from __future__ import annotations

import time

import numpy as np
import pytest

from artsfm.errors import InputError
from artsfm.io import check_observations_against_model, read_observations, write_observations
from artsfm.model import KinematicTree
from artsfm.observations import Observations


def random_observations(rng, frames=6, tracks=9, missing=0.3) -> Observations:
    """Observations with gaps, awkward track ids (leading zeros, comma, quote) and unknown links."""
    uv = rng.uniform(-50.0, 1500.0, (frames, tracks, 2))
    uv[rng.random((frames, tracks)) < missing] = np.nan
    ids = ["007", "7", "a,b", 'q"x', "élan"] + [str(100 + i) for i in range(tracks - 5)]
    links = [None, "base", "upper arm", "base", None] + [rng.choice(["base", "fore,arm"]) for _ in range(tracks - 5)]
    frame_numbers = np.sort(rng.choice(1000, frames, replace=False))
    return Observations.from_dense(frame_numbers, uv, ids, [None if l is None else str(l) for l in links])


def assert_same(a: Observations, b: Observations):
    np.testing.assert_array_equal(a.frame, b.frame)
    np.testing.assert_array_equal(a.uv, b.uv)
    assert [a.track_ids[t] for t in a.track] == [b.track_ids[t] for t in b.track]
    assert dict(zip(a.track_ids, a.track_links)) == dict(zip(b.track_ids, b.track_links))


def message(excinfo) -> str:
    return str(excinfo.value)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_round_trip_is_exact(tmp_path, seed):
    obs = random_observations(np.random.default_rng(seed))
    path = tmp_path / "observations.csv"
    write_observations(path, obs)
    assert_same(read_observations(path), obs)


def test_third_party_file(write_file):
    text = (
        "# exported by some tracker\r\n"
        "\r\n"
        "quality,v,track,frame,u\r\n"
        "# frames are not contiguous\r\n"
        "0.9,288.07,007,10,412.31\r\n"
        "0.8,301.44,7,10,530.90\r\n"
        "0.7,287.66,007,13,415.02\r\n"
        "\r\n"
        "# the end\r\n"
    )
    obs = read_observations(write_file("obs.csv", text))
    assert obs.track_ids == ("007", "7")
    assert obs.track_links == (None, None)
    np.testing.assert_array_equal(obs.frame, [10, 10, 13])
    np.testing.assert_array_equal(obs.track, [0, 1, 0])
    np.testing.assert_array_equal(obs.uv, [[412.31, 288.07], [530.90, 301.44], [415.02, 287.66]])
    assert obs.uv.dtype == np.float64 and obs.frame.dtype == np.int64


def test_spaces_quotes_and_bom_are_tolerated(write_file):
    text = '\ufeff frame , track , link , u , v \n0, "t 1" , base , 1.5 , 2.5\n1,t2,,3,4\n'
    obs = read_observations(write_file("obs.csv", text))
    assert obs.track_ids == ("t 1", "t2")
    assert obs.track_links == ("base", None)
    np.testing.assert_array_equal(obs.uv, [[1.5, 2.5], [3.0, 4.0]])


def test_an_empty_link_on_some_rows_is_unknown_not_a_conflict(write_file):
    text = "frame,track,link,u,v\n0,5,,1,1\n1,5,upper,2,2\n2,5,,3,3\n"
    assert read_observations(write_file("obs.csv", text)).track_links == ("upper",)


def test_read_one_hundred_thousand_rows_quickly(tmp_path):
    rng = np.random.default_rng(3)
    obs = Observations.from_dense(np.arange(200), rng.uniform(0, 1000, (200, 500, 2)),
                                  [str(i) for i in range(500)], ["base"] * 500)
    path = tmp_path / "big.csv"
    write_observations(path, obs)
    start = time.perf_counter()
    read = read_observations(path)
    assert time.perf_counter() - start < 3.0  # ~0.2 s here; 1e6 rows take ~2 s
    assert_same(read, obs)


# --- errors ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "header, missing, guess",
    [("frme,track,u,v", "frame", "frme"), ("frame,track,U,v", "u", "U"), ("frame,track_id,u,v", "track", "track_id")],
)
def test_missing_column_suggests_a_close_name(write_file, header, missing, guess):
    path = write_file("obs.csv", f"# comment\n{header}\n0,1,2,3\n")
    with pytest.raises(InputError) as e:
        read_observations(path)
    assert message(e).startswith(f"{path}: line 2: missing required column '{missing}' (did you mean '{guess}'?)")


def test_missing_columns_without_a_close_name(write_file):
    path = write_file("obs.csv", "frame,track,x,y\n0,1,2,3\n")
    with pytest.raises(InputError) as e:
        read_observations(path)
    assert "missing required columns 'u', 'v';" in message(e)
    assert "did you mean" not in message(e)
    assert "needs frame, track, u, v" in message(e)


def test_repeated_column(write_file):
    path = write_file("obs.csv", "frame,track,u,v,u\n0,1,2,3,4\n")
    with pytest.raises(InputError, match=r"line 1: column 'u' appears 2 times in the header"):
        read_observations(path)


@pytest.mark.parametrize(
    "row, what",
    [
        ("1.5,1,2,3", "frame '1.5' is not an integer; needs an integer >= 0"),
        ("x,1,2,3", "frame 'x' is not an integer"),
        ("-2,1,2,3", "frame -2 is negative; needs an integer >= 0"),
        ("9223372036854775808,1,2,3", "frame 9223372036854775808 is too large; needs an integer below 2**63"),
        ("0,1,abc,3", "column 'u' is not a number: 'abc'; needs a pixel coordinate"),
        ("0,1,,3", "column 'u' is not a number: ''"),
        ("0,1,nan,3", "column 'u' is 'nan'; needs a finite pixel coordinate"),
        ("0,1,2,-inf", "column 'v' is '-inf'; needs a finite pixel coordinate"),
        ("0,1,2,1e999", "column 'v' is '1e999'; needs a finite pixel coordinate"),
        ("0,,2,3", "the track field is empty; needs a track id"),
        ("0,1,2", "has 3 fields; needs 4, one per column of the header (line 2)"),
        ("0,1,2,3,4", "has 5 fields; needs 4"),
        ('0,"1,2,3', "a quoted field is not closed on this line"),
    ],
)
def test_bad_row(write_file, row, what):
    path = write_file("obs.csv", f"# header next\nframe,track,u,v\n0,9,1,1\n# bad row next\n{row}\n")
    with pytest.raises(InputError) as e:
        read_observations(path)
    assert message(e).startswith(f"{path}: line 5: {what}")


def test_duplicate_frame_and_track_names_both_lines(write_file):
    text = "frame,track,u,v\n0,1,1,1\n0,01,2,2\n# again\n0,1,3,3\n"
    path = write_file("obs.csv", text)
    with pytest.raises(InputError) as e:
        read_observations(path)
    assert message(e) == (
        f"{path}: line 5: frame 0, track '1' is observed again (first on line 2); "
        "needs at most one row per frame and track"
    )


def test_track_with_two_links_names_track_links_and_lines(write_file):
    path = write_file("obs.csv", "frame,track,link,u,v\n0,17,upper,1,1\n1,17,,1,1\n2,17,fore,1,1\n")
    with pytest.raises(InputError) as e:
        read_observations(path)
    assert message(e) == (
        f"{path}: line 4: track '17' is labelled link 'fore' here but link 'upper' on line 2; "
        "a track lies on one link"
    )


@pytest.mark.parametrize("text", ["", "\n\n", "# only a comment\n"])
def test_empty_file(write_file, text):
    path = write_file("obs.csv", text)
    with pytest.raises(InputError) as e:
        read_observations(path)
    assert message(e) == f"{path}: the file is empty; needs a header row 'frame,track,u,v' and data rows"


def test_header_without_rows(write_file):
    path = write_file("obs.csv", "# c\nframe,track,u,v\n# nothing else\n")
    with pytest.raises(InputError) as e:
        read_observations(path)
    assert message(e) == f"{path}: no data rows after the header (line 2); needs one row per observation"


def test_undecodable_utf8_names_the_line(write_file):
    path = write_file("obs.csv", b"frame,track,link,u,v\n0,1,base,1,1\n1,1,b\xe4se,1,1\n")
    with pytest.raises(InputError) as e:
        read_observations(path)
    assert message(e).startswith(f"{path}: line 3: not valid UTF-8 (byte 0xe4")
    assert "needs the file saved as UTF-8" in message(e)


def test_missing_file(tmp_path):
    path = tmp_path / "nope.csv"
    with pytest.raises(InputError) as e:
        read_observations(path)
    assert message(e) == f"{path}: file not found"


# --- observations against a model -------------------------------------------------------------


def test_labels_checked_against_model():
    tree = KinematicTree.chain(["base", "upper", "fore"])
    obs = Observations(np.zeros(3, dtype=np.int64), np.arange(3), np.zeros((3, 2)), ("a", "b", "c"),
                       ("base", None, "fore"))
    assert check_observations_against_model(obs, tree, "obs.csv", "model.json") == ["b"]
    bad = Observations(obs.frame, obs.track, obs.uv, obs.track_ids, ("base", None, "hand"))
    with pytest.raises(InputError) as e:
        check_observations_against_model(bad, tree, "obs.csv", "model.json")
    assert message(e) == "obs.csv: track 'c': link 'hand' is not a link of the model model.json; its links are base, upper, fore"
