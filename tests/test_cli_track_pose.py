"""``artsfm track-pose``: round trip through files, poses.csv, exit codes 0/1/2 and their messages.

The model is the simulator's truth.json (the result schema), the new frames its observations.csv.
"""

from __future__ import annotations

import csv
import json
import re
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from artsfm import io
from artsfm.cli import main
from artsfm.io.poses_csv import poses_csv_header
from artsfm.simulate import SceneConfig, simulate_scene, write_scene

SENTINEL = "an existing poses file must be left untouched\n"


def run(*args):
    try:
        runner = CliRunner(mix_stderr=False)
    except TypeError:  # click >= 8.2 keeps stderr apart and has no mix_stderr
        runner = CliRunner()
    return runner.invoke(main, [str(a) for a in args], catch_exceptions=False)


def error_line(result) -> str:
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, result.stderr
    return lines[0]


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    directory = tmp_path_factory.mktemp("scene")
    write_scene(simulate_scene(SceneConfig(n_links=3, n_frames=6, noise_px=0.5, points_per_link=10), seed=21),
                directory)
    return directory


def read_rows(path: Path) -> list[dict]:
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def track(scene: Path, output: Path, *extra):
    return run("track-pose", scene / "truth.json", scene / "observations.csv", "--camera", scene / "camera.json",
               "--output", output, *extra)


def test_round_trip_through_files(scene, tmp_path):
    output = tmp_path / "poses.csv"
    result = track(scene, output)
    assert result.exit_code == 0, result.stderr
    assert "6 frames, 0 failed" in result.stderr
    truth = io.read_result(scene / "truth.json")
    rows = read_rows(output)
    assert list(rows[0]) == poses_csv_header(truth.tree.names)
    assert [int(r["frame"]) for r in rows] == list(range(6))
    for k, row in enumerate(rows):
        assert row["status"] == "ok" and row["message"] == ""
        for name in ("link1", "link2"):
            error = float(row[f"{name}_deg"]) - np.degrees(truth.angles[k, truth.tree.index(name)])
            assert abs(error) < 5.0 * float(row[f"{name}_std_deg"]), (k, name)
        rvec = [float(row[f"base_rvec_{c}"]) for c in "xyz"]
        t = [float(row[f"base_t{c}"]) for c in "xyz"]
        assert np.allclose(rvec, _rvec(truth.base_rotation[k]), atol=0.01)
        assert np.allclose(t, truth.base_translation[k], atol=0.05)
        assert int(row["observations"]) == int(row["inliers"]) == 30 and row["outlier_tracks"] == ""
        assert 0.3 < float(row["noise_px"]) < 0.8


def _rvec(rotation) -> np.ndarray:
    from artsfm.geometry import so3

    return so3.log(rotation)


def test_frames_cold_and_a_failed_frame_row(scene, tmp_path):
    # frame 3 keeps only 3 tracks: too few, a row with status failed and the reason
    lines = (scene / "observations.csv").read_text(encoding="utf-8").splitlines()
    kept, seen_in_3 = [lines[0]], 0
    for line in lines[1:]:
        if line.startswith("3,"):
            seen_in_3 += 1
            if seen_in_3 > 3:
                continue
        kept.append(line)
    obs = tmp_path / "obs.csv"
    obs.write_text("\n".join(kept) + "\n", encoding="utf-8")
    output = tmp_path / "poses.csv"
    result = run("track-pose", scene / "truth.json", obs, "--camera", scene / "camera.json", "-o", output,
                 "--frames", "1-3,5", "--cold", "-q")
    assert result.exit_code == 0, result.stderr
    assert result.stderr == ""
    rows = read_rows(output)
    assert [(r["frame"], r["status"]) for r in rows] == [("1", "ok"), ("2", "ok"), ("3", "failed"), ("5", "ok")]
    assert "too few observations: 3 tracks" in rows[2]["message"] and rows[2]["link1_deg"] == ""


def test_every_frame_failed_is_exit_1_and_writes_nothing(scene, tmp_path):
    lines = (scene / "observations.csv").read_text(encoding="utf-8").splitlines()
    obs = tmp_path / "obs.csv"
    obs.write_text("\n".join(lines[:4]) + "\n", encoding="utf-8")  # three tracks of frame 0
    output = tmp_path / "poses.csv"
    output.write_text(SENTINEL, encoding="utf-8")
    result = run("track-pose", scene / "truth.json", obs, "--camera", scene / "camera.json", "-o", output)
    assert result.exit_code == 1
    assert error_line(result).startswith("artsfm: estimation failed: every frame failed (frame 0: too few")
    assert output.read_text(encoding="utf-8") == SENTINEL


@pytest.mark.parametrize("case, expected", [
    ("missing result", r"^artsfm: error: .*nothing\.json: "),
    ("unknown tracks", r"^artsfm: error: .*obs\.csv: none of its tracks has a 3D point in .*truth\.json"),
    ("bad frames", r"^artsfm: error: --frames: 'a-b' is not a frame or a range; needs e\.g\. '0-99,120'$"),
    ("unobserved frame", r"^artsfm: error: --frames: frame 7 has no observations in .*observations\.csv$"),
    ("empty range", r"^artsfm: error: --frames: range '7-9' has no observed frame in .*observations\.csv$"),
    ("output is a directory", r"^artsfm: error: .*: --output: is a directory; needs the name of the poses file$"),
    ("output is the result", r"^artsfm: error: .*truth\.json: --output: is also RESULT; needs a file of its own$"),
    ("result without points", r"^artsfm: error: .*nopoints\.json: points: the result has no 3D points"),
])
def test_bad_input_is_exit_2_with_one_line(scene, tmp_path, case, expected):
    output = tmp_path / "poses.csv"
    output.write_text(SENTINEL, encoding="utf-8")
    result_path, obs, extra = scene / "truth.json", scene / "observations.csv", []
    if case == "missing result":
        result_path = tmp_path / "nothing.json"
    elif case == "unknown tracks":
        obs = tmp_path / "obs.csv"
        obs.write_text("frame,track,u,v\n0,x1,1.0,2.0\n", encoding="utf-8")
    elif case == "bad frames":
        extra = ["--frames", "a-b"]
    elif case == "unobserved frame":
        extra = ["--frames", "0,7,9"]
    elif case == "empty range":
        extra = ["--frames", "0-3,7-9"]
    elif case == "output is a directory":
        output = tmp_path
    elif case == "output is the result":
        output = result_path
    elif case == "result without points":
        doc = json.loads((scene / "truth.json").read_text(encoding="utf-8"))
        del doc["points"]
        result_path = tmp_path / "nopoints.json"
        result_path.write_text(json.dumps(doc), encoding="utf-8")
    result = run("track-pose", result_path, obs, "--camera", scene / "camera.json", "-o", output, *extra)
    assert result.exit_code == 2, result.stderr
    assert re.search(expected, error_line(result)), error_line(result)
    if output.is_file() and output != result_path:
        assert output.read_text(encoding="utf-8") == SENTINEL


def test_help_shows_an_example():
    result = run("track-pose", "--help")
    assert result.exit_code == 0
    example = result.stdout[result.stdout.index("Example"):]
    assert re.search(r"^\s+artsfm track-pose \S+", example, re.M)
    assert "track-pose" in run("--help").stdout
