"""The command line: round trips, exit codes 0/1/2 and their messages (formats spec), help texts.

One paper scene (seed 1) is simulated once per module through ``artsfm simulate``; bad inputs are
made by editing copies of its files in each test's tmp_path.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from artsfm import io
from artsfm.cli import main
from artsfm.estimate.paper import MIN_TRACKS_PER_LINK
from artsfm.observations import Observations

SEED = 1
N_FRAMES = 10  # simulate_paper's default
LINKS = (("base", None), ("link1", "base"), ("link2", "link1"))
FIGURES = ("structure.png", "angles.png", "residuals.png")
SENTINEL = b'{"an existing result": "must be left byte-identical"}\n'
ARTSFM = Path(sys.executable).with_name("artsfm")


def _runner() -> CliRunner:
    # click >= 8.2 keeps stderr apart by default and has no mix_stderr; older click needs it.
    try:
        return CliRunner(mix_stderr=False)
    except TypeError:
        return CliRunner()


def run(*args):
    result = _runner().invoke(main, [str(a) for a in args], catch_exceptions=False)
    return result


def stderr_lines(result) -> list[str]:
    return [line for line in result.stderr.splitlines() if line.strip()]


# ---------------------------------------------------------------------------------------------
# Fixtures


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    """``artsfm simulate DIR --seed 1``: the paper's protocol."""
    directory = tmp_path_factory.mktemp("scene")
    result = run("simulate", directory, "--seed", SEED)
    assert result.exit_code == 0, result.stderr
    for name in ("observations.csv", "camera.json", "model.json", "truth.json"):
        assert (directory / name).is_file(), name
    return directory


@pytest.fixture(scope="module")
def reconstructed(scene, tmp_path_factory):
    """``artsfm reconstruct`` of the scene with its model and a report folder."""
    out = tmp_path_factory.mktemp("reconstructed")
    output, figures = out / "R.json", out / "fig"
    result = run("reconstruct", scene / "observations.csv", "--camera", scene / "camera.json",
                 "--model", scene / "model.json", "--output", output, "--report", figures)
    return result, output, figures


@pytest.fixture
def files(scene, tmp_path):
    """Copies of the scene's files in tmp_path, to be edited by a test."""
    for name in ("observations.csv", "camera.json", "model.json", "truth.json"):
        shutil.copy(scene / name, tmp_path / name)
    return tmp_path


def csv_lines(path: Path) -> list[str]:
    return path.read_text(encoding="utf-8").splitlines()


def write_lines(path: Path, lines: list[str]) -> None:
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")


def rows(path: Path) -> list[dict]:
    """The data rows of an observations.csv as dicts, with their physical line numbers."""
    lines = csv_lines(path)
    header = lines[0].split(",")
    return [dict(zip(header, line.split(",")), line=i + 1) for i, line in enumerate(lines) if i > 0]


# ---------------------------------------------------------------------------------------------
# 1. Round trips


def test_simulate_writes_a_readable_scene(scene):
    obs = io.read_observations(scene / "observations.csv")
    assert list(obs.frames) == list(range(N_FRAMES))
    assert set(obs.link_names) == {name for name, _ in LINKS}
    tree = io.read_model(scene / "model.json")
    assert [(n, tree.parent_name(i) if i else None) for i, n in enumerate(tree.names)] == list(LINKS)
    io.read_camera(scene / "camera.json")
    truth = io.read_result(scene / "truth.json")
    assert list(truth.frames) == list(range(N_FRAMES))


def test_simulate_is_reproducible(scene, tmp_path):
    assert run("simulate", tmp_path, "--seed", SEED).exit_code == 0
    for name in ("observations.csv", "camera.json", "model.json", "truth.json"):
        assert (tmp_path / name).read_bytes() == (scene / name).read_bytes(), name


def test_reconstruct_writes_the_result_and_figures(reconstructed, scene):
    result, output, figures = reconstructed
    assert result.exit_code == 0, result.stderr
    assert output.is_file()
    res = io.read_result(output)
    assert res.ok
    assert [(n, res.tree.parent_name(i) if i else None) for i, n in enumerate(res.tree.names)] == list(LINKS)
    # The seed-1 paper scene is solved in every frame, the reference frame 0 first.
    assert res.reference_frame == 0
    assert list(res.frames) == list(range(N_FRAMES))
    assert np.allclose(res.base_rotation[0], np.eye(3)) and np.allclose(res.base_translation[0], 0)
    assert np.all(np.isfinite(res.joint_axis[1:])) and np.allclose(np.linalg.norm(res.joint_axis[1:], axis=1), 1)
    assert np.allclose(res.angles[0], 0)
    assert res.diagnostics["method"] == "ba"  # the default
    assert res.diagnostics["topology"] == "from the model"
    obs = io.read_observations(scene / "observations.csv")
    assert set(res.point_tracks) <= set(obs.track_ids) and len(res.point_tracks) > 0
    for track, link in zip(res.point_tracks, res.point_links):
        assert obs.track_links[obs.track_ids.index(track)] == res.tree.names[link]
    for name in FIGURES:
        path = figures / name
        assert path.is_file(), name
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
    assert str(output) in result.stderr  # the summary says where the result went


def test_evaluate_prints_the_axis_errors(reconstructed, scene):
    _, output, _ = reconstructed
    result = run("evaluate", output, scene / "truth.json")
    assert result.exit_code == 0, result.stderr
    text = result.stdout
    for link in ("link1", "link2"):
        match = re.search(rf"joint {link}\s*│\s*axis error\s*│\s*([0-9.eE+-]+)\s*│\s*deg", text)
        assert match, text
        assert 0.0 <= float(match.group(1)) < 45.0, text
    assert "angle RMSE" in text


def test_reconstruct_opencv_method(scene, tmp_path):
    output = tmp_path / "R.json"
    result = run("reconstruct", scene / "observations.csv", "--camera", scene / "camera.json",
                 "--model", scene / "model.json", "-o", output, "--method", "opencv", "-q")
    assert result.exit_code == 0, result.stderr
    assert result.stderr.strip() == ""  # --quiet
    res = io.read_result(output)
    assert [n for n in res.tree.names] == [n for n, _ in LINKS]
    assert res.diagnostics["method"] != "paper"
    assert 0 in list(res.frames) and len(res.frames) >= 2
    assert run("evaluate", output, scene / "truth.json").exit_code == 0


def test_reconstruct_without_model_finds_a_topology(scene, tmp_path):
    output = tmp_path / "R.json"
    result = run("reconstruct", scene / "observations.csv", "--camera", scene / "camera.json", "-o", output, "-q")
    assert result.exit_code == 0, result.stderr
    res = io.read_result(output)
    assert res.diagnostics["topology"] == "from the data"
    assert sorted(res.tree.names) == sorted(n for n, _ in LINKS)
    assert len(res.tree.joints) == 2  # a tree over the three labelled links
    assert len(res.frames) >= 2


def test_reconstruct_with_reference_frame(scene, tmp_path):
    output = tmp_path / "R.json"
    result = run("reconstruct", scene / "observations.csv", "--camera", scene / "camera.json",
                 "--model", scene / "model.json", "-o", output, "--method", "opencv", "--reference-frame", 3, "-q")
    assert result.exit_code == 0, result.stderr
    res = io.read_result(output)
    assert res.reference_frame == 3
    k = list(res.frames).index(3)
    assert np.allclose(res.base_rotation[k], np.eye(3)) and np.allclose(res.base_translation[k], 0)


def test_end_to_end_in_processes(tmp_path):
    """The installed console script, in real processes (simulate, reconstruct, evaluate)."""
    assert ARTSFM.exists()
    scene = tmp_path / "scene"
    done = subprocess.run([ARTSFM, "simulate", scene, "--seed", "2"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    output = tmp_path / "R.json"
    done = subprocess.run([ARTSFM, "reconstruct", scene / "observations.csv", "--camera", scene / "camera.json",
                           "--model", scene / "model.json", "--output", output, "--quiet"],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stderr == "" and done.stdout == ""  # --quiet
    assert io.read_result(output).tree.names == ("base", "link1", "link2")
    done = subprocess.run([ARTSFM, "evaluate", output, scene / "truth.json"], capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 0, done.stderr
    assert "axis error" in done.stdout


def test_bad_input_in_a_process_gives_one_line(files):
    """In a real process too (rich consoles, spinners): status 2 and exactly one line on stderr."""
    (files / "camera.json").write_text('{"width": 720, "height": 720, "fx": -1, "fy": 333, "cx": 359.5, '
                                       '"cy": 359.5}', encoding="utf-8")
    output = files / "R.json"
    done = subprocess.run([ARTSFM, "reconstruct", files / "observations.csv", "--camera", files / "camera.json",
                           "--model", files / "model.json", "--output", output],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 2
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, done.stderr
    assert str(files / "camera.json") in lines[0] and "fx" in lines[0] and "> 0" in lines[0]
    assert not output.exists()


# ---------------------------------------------------------------------------------------------
# 2. Bad input: exit status 2, one line naming the file, the line or key, and the problem


def _edit_field(d: Path, column: str, value: str, line: int = 3):
    """Set ``column`` on physical line ``line`` of observations.csv to ``value``."""
    path = d / "observations.csv"
    lines = csv_lines(path)
    header = lines[0].split(",")
    fields = lines[line - 1].split(",")
    fields[header.index(column)] = value
    lines[line - 1] = ",".join(fields)
    write_lines(path, lines)


def case_misspelled_column(d):
    path = d / "observations.csv"
    lines = csv_lines(path)
    assert lines[0] == "frame,track,link,u,v"
    lines[0] = "frme,track,link,u,v"
    write_lines(path, lines)
    return {}, [f"{path}: line 1:", "missing required column 'frame'", "'frme'"]


def case_missing_column(d):
    path = d / "observations.csv"
    write_lines(path, [",".join(line.split(",")[:4]) for line in csv_lines(path)])  # drops v
    return {}, [f"{path}: line 1:", "missing required column 'v'"]


def case_non_numeric_u(d):
    _edit_field(d, "u", "abc", line=7)
    return {}, [f"{d / 'observations.csv'}: line 7:", "column 'u'", "'abc'", "not a number"]


def case_nan_u(d):
    _edit_field(d, "u", "nan", line=5)
    return {}, [f"{d / 'observations.csv'}: line 5:", "column 'u'", "'nan'", "finite"]


def case_inf_v(d):
    _edit_field(d, "v", "inf", line=12)
    return {}, [f"{d / 'observations.csv'}: line 12:", "column 'v'", "'inf'", "finite"]


def case_minus_inf_v(d):
    _edit_field(d, "v", "-Infinity", line=4)
    return {}, [f"{d / 'observations.csv'}: line 4:", "column 'v'", "finite"]


def case_duplicate_observation(d):
    path = d / "observations.csv"
    lines = csv_lines(path)
    frame, track = lines[2].split(",")[:2]
    lines.append(lines[2])
    write_lines(path, lines)
    return {}, [f"{path}: line {len(lines)}:", f"frame {frame}, track '{track}'", "first on line 3",
                "at most one row per frame and track"]


def case_track_on_two_links(d):
    path = d / "observations.csv"
    r = rows(path)
    first = r[0]
    later = next(x for x in r[1:] if x["track"] == first["track"])
    other = next(n for n, _ in LINKS if n != first["link"])
    _edit_field(d, "link", other, line=later["line"])
    return {}, [f"{path}: line {later['line']}:", f"track '{first['track']}'", f"link '{other}'",
                f"link '{first['link']}'", f"line {first['line']}", "one link"]


def case_link_not_in_model(d):
    path = d / "observations.csv"
    write_lines(path, [line.replace(",link2,", ",elbow,") for line in csv_lines(path)])
    track = next(x["track"] for x in rows(path) if x["link"] == "elbow")
    return {}, [f"{path}: track '{track}':", "'elbow'", str(d / "model.json")]


def case_model_with_two_roots(d):
    path = d / "model.json"
    path.write_text(json.dumps({"links": [{"name": "base"}, {"name": "link1"},
                                          {"name": "link2", "parent": "link1"}]}), encoding="utf-8")
    return {}, [f"{path}: links:", "exactly one link must have no parent", "found 2", "'link1'"]


def case_model_with_a_cycle(d):
    path = d / "model.json"
    path.write_text(json.dumps({"links": [{"name": "base"}, {"name": "link1", "parent": "link2"},
                                          {"name": "link2", "parent": "link1"}]}), encoding="utf-8")
    return {}, [f"{path}: links[1].parent:", "cycle", "link1", "link2"]


def case_model_without_links(d):
    path = d / "model.json"
    path.write_text('{"link": []}', encoding="utf-8")
    return {}, [f"{path}:", "missing key 'links'"]


def _camera(d, **change):
    path = d / "camera.json"
    doc = json.loads(path.read_text(encoding="utf-8"))
    doc.update(change)
    path.write_text(json.dumps(doc), encoding="utf-8")
    return path


def case_zero_fx(d):
    path = _camera(d, fx=0.0)
    return {}, [f"{path}: fx:", "must be > 0", "0.0"]


def case_negative_fx(d):
    path = _camera(d, fx=-333.0)
    return {}, [f"{path}: fx:", "must be > 0", "-333"]


def case_one_frame(d):
    path = d / "observations.csv"
    lines = csv_lines(path)
    write_lines(path, [lines[0]] + [line for line in lines[1:] if line.split(",")[0] == "0"])
    return {}, [f"{path}:", "1 frame(s)", "at least 2"]


def case_two_frames_without_model(d):
    path = d / "observations.csv"
    lines = csv_lines(path)
    write_lines(path, [lines[0]] + [line for line in lines[1:] if line.split(",")[0] in ("0", "1")])
    return {"model": None}, [f"{path}:", "3 frames", "2 observed", "model file"]


def _keep_three_tracks(path, link):
    """observations.csv with only the first 3 tracks of ``link``."""
    keep = {x["track"] for x in rows(path) if x["link"] == link}
    keep = set(sorted(keep, key=int)[:3])
    write_lines(path, [line for line in csv_lines(path)
                       if line.split(",")[2] != link or line.split(",")[1] in keep])


def case_link_with_too_few_tracks(d):
    path = d / "observations.csv"
    _keep_three_tracks(path, "link2")
    return {"extra": ["--method", "paper"]}, [f"{path}: link 'link2':", "has 3 tracks",
                                              f"needs at least {MIN_TRACKS_PER_LINK}"]


def case_base_with_too_few_tracks(d):
    path = d / "observations.csv"
    _keep_three_tracks(path, "base")
    return {}, [f"{path}: link 'base':", "has 3 tracks", f"the base needs at least {MIN_TRACKS_PER_LINK}"]


def case_camera_missing(d):
    path = d / "camera.json"
    path.unlink()
    return {}, [f"{path}:", "not found"]


def case_camera_garbage_bytes(d):
    path = d / "camera.json"
    path.write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR\xff\xfe\x80")
    return {}, [f"{path}: line", "not valid UTF-8"]


def case_camera_garbage_text(d):
    path = d / "camera.json"
    path.write_text('{"width": 720, "fx": 333,,}', encoding="utf-8")
    return {}, [f"{path}: line 1 column", "not valid JSON"]


def case_camera_not_a_mapping(d):
    path = d / "camera.json"
    path.write_text("just some words\n", encoding="utf-8")
    return {}, [f"{path}:", "must be an object"]


def case_camera_is_a_directory(d):
    path = d / "camera.json"
    path.unlink()
    path.mkdir()
    return {}, [f"{path}:", "directory"]


def case_observations_is_a_directory(d):
    path = d / "observations.csv"
    path.unlink()
    path.mkdir()
    return {}, [f"{path}:", "directory"]


def case_unknown_reference_frame(d):
    return {"extra": ["--reference-frame", "99"]}, [
        f"{d / 'observations.csv'}: --reference-frame:", "frame 99", "not observed", "0 to 9"]


BAD_INPUTS = [
    case_misspelled_column, case_missing_column, case_non_numeric_u, case_nan_u, case_inf_v,
    case_minus_inf_v, case_duplicate_observation, case_track_on_two_links, case_link_not_in_model,
    case_model_with_two_roots, case_model_with_a_cycle, case_model_without_links, case_zero_fx,
    case_negative_fx, case_one_frame, case_two_frames_without_model, case_link_with_too_few_tracks,
    case_base_with_too_few_tracks,
    case_camera_missing, case_camera_garbage_bytes, case_camera_garbage_text, case_camera_not_a_mapping,
    case_camera_is_a_directory, case_observations_is_a_directory, case_unknown_reference_frame,
]


@pytest.mark.parametrize("existing", [False, True], ids=["no-output", "existing-output"])
@pytest.mark.parametrize("make", BAD_INPUTS, ids=lambda f: f.__name__.removeprefix("case_"))
def test_bad_input_exits_2_with_one_line(files, make, existing):
    options, expected = make(files)
    output = files / "out" / "R.json"
    output.parent.mkdir()
    if existing:
        output.write_bytes(SENTINEL)
    report = files / "figures"
    model = options.get("model", files / "model.json")
    args = ["reconstruct", files / "observations.csv", "--camera", files / "camera.json", "--output", output,
            "--report", report, *options.get("extra", [])]
    if model is not None:
        args += ["--model", model]
    result = run(*args)
    assert result.exit_code == 2, (result.exit_code, result.stderr)
    lines = stderr_lines(result)
    assert len(lines) == 1, result.stderr
    line = lines[0]
    assert line.startswith("artsfm: error: "), line
    for text in expected:
        assert text in line, (text, line)
    if existing:
        assert output.read_bytes() == SENTINEL
    else:
        assert not output.exists()
    assert sorted(p.name for p in output.parent.iterdir()) == (["R.json"] if existing else [])
    assert not report.exists()
    assert result.stdout == ""


def test_thorough_with_another_method_than_ba_exits_2(scene, tmp_path):
    output = tmp_path / "R.json"
    result = run("reconstruct", scene / "observations.csv", "--camera", scene / "camera.json",
                 "--model", scene / "model.json", "-o", output, "--method", "opencv", "--thorough")
    assert result.exit_code == 2, result.stderr
    assert stderr_lines(result) == ["artsfm: error: --thorough: applies to --method ba only, not to 'opencv'"]
    assert not output.exists()


def test_output_that_is_a_directory_exits_2(scene, tmp_path):
    output = tmp_path / "R.json"
    output.mkdir()
    result = run("reconstruct", scene / "observations.csv", "--camera", scene / "camera.json",
                 "--model", scene / "model.json", "-o", output, "--method", "opencv")
    assert result.exit_code == 2, result.stderr
    lines = stderr_lines(result)
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith(f"artsfm: error: {output}: --output:") and "directory" in lines[0]
    assert list(output.iterdir()) == []


def test_output_in_a_new_folder_is_written(scene, tmp_path):
    output = tmp_path / "new" / "folder" / "R.json"
    result = run("reconstruct", scene / "observations.csv", "--camera", scene / "camera.json",
                 "--model", scene / "model.json", "-o", output, "--method", "opencv", "-q")
    assert result.exit_code == 0, result.stderr
    assert io.read_result(output).ok


def test_evaluate_bad_input_exits_2(reconstructed, tmp_path):
    _, output, _ = reconstructed
    truth = tmp_path / "truth.json"
    truth.write_text('{"format": "artsfm.result/1"}', encoding="utf-8")
    result = run("evaluate", output, truth)
    assert result.exit_code == 2
    lines = stderr_lines(result)
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith(f"artsfm: error: {truth}:")
    assert "missing key" in lines[0]


# ---------------------------------------------------------------------------------------------
# 3. Estimation failure: exit status 1, no result file


def _frozen_observations(scene: Path, path: Path) -> None:
    """The scene's tracks with every frame showing frame 0's pixels (plus 0.01 px noise): nothing moves."""
    obs = io.read_observations(scene / "observations.csv")
    frames, uv = obs.dense()
    rng = np.random.default_rng(7)
    still = np.where(np.isfinite(uv), uv[0][None] + rng.normal(scale=0.01, size=uv.shape), np.nan)
    io.write_observations(path, Observations.from_dense(frames, still, obs.track_ids, obs.track_links))


@pytest.mark.parametrize("method", ["paper", "opencv"])
def test_estimation_failure_exits_1(scene, tmp_path, method):
    _frozen_observations(scene, tmp_path / "observations.csv")
    output, report = tmp_path / "R.json", tmp_path / "figures"
    result = run("reconstruct", tmp_path / "observations.csv", "--camera", scene / "camera.json",
                 "--model", scene / "model.json", "-o", output, "--report", report, "--method", method)
    assert result.exit_code == 1, (result.exit_code, result.stderr)
    lines = stderr_lines(result)
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("artsfm: estimation failed: ")
    assert len(lines[0]) > len("artsfm: estimation failed: ") + 10  # says why
    assert not output.exists()
    assert not report.exists()


# ---------------------------------------------------------------------------------------------
# 5. Help


COMMANDS = ["simulate", "reconstruct", "evaluate", "demo"]


@pytest.mark.parametrize("flag", ["--help", "-h"])
def test_main_help_shows_examples(flag):
    result = run(flag)
    assert result.exit_code == 0
    text = result.stdout
    assert "Example" in text
    for command in COMMANDS:
        assert command in text
    assert re.search(r"^\s+artsfm reconstruct \S+", text, re.M), text


@pytest.mark.parametrize("command", COMMANDS)
def test_command_help_shows_an_example(command):
    result = run(command, "--help")
    assert result.exit_code == 0, result.stderr
    text = result.stdout
    assert "Example" in text
    example = text[text.index("Example"):]
    assert re.search(rf"^\s+artsfm {command}\b", example, re.M), text


def test_version():
    result = run("--version")
    assert result.exit_code == 0
    assert re.search(r"\d+\.\d+", result.stdout)


def test_commands_run_on_one_blas_thread_unless_the_environment_sets_a_count(monkeypatch):
    from threadpoolctl import threadpool_info, threadpool_limits

    from artsfm.cli import one_blas_thread

    def counts():
        return {pool["num_threads"] for pool in threadpool_info() if pool["user_api"] == "blas"}

    for name in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        monkeypatch.delenv(name, raising=False)
    with threadpool_limits(2, user_api="blas"):  # the test process's own limits come back after
        monkeypatch.setenv("OPENBLAS_NUM_THREADS", "2")
        one_blas_thread()
        assert counts() == {2}
        monkeypatch.delenv("OPENBLAS_NUM_THREADS")
        one_blas_thread()
        assert counts() == {1}
