"""The command line's exports, metric scale, tracks.npz / COLMAP inputs, `export` and `validate`.

One paper scene (seed 1) is simulated per module and reconstructed once with every export flag
and a metric scale fact; the other tests reuse that run where they can (the paper method takes
1-2 s per reconstruction).
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from artsfm import io
from artsfm.cli import main
from artsfm.inspect import summarize
from artsfm.observations import Observations
from artsfm.simulate import simulate_paper, write_scene

yourdfpy = pytest.importorskip("yourdfpy")

SEED = 1
N_FRAMES = 10
LINKS = ("base", "link1", "link2")
TRACK_A, TRACK_B, METRES = "0", "20", 0.25  # a base track and a link1 track, 0.25 m apart
BVH_FPS = 25
SENTINEL = b'{"an existing result": "must be left byte-identical"}\n'
EXPORTS = {"--urdf": "arm.urdf", "--angles-csv": "angles.csv", "--ply": "points.ply", "--bvh": "motion.bvh"}


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


def stderr_lines(result) -> list[str]:
    return [line for line in result.stderr.splitlines() if line.strip()]


def export_args(directory: Path) -> list:
    return [x for flag, name in EXPORTS.items() for x in (flag, directory / name)]


# ---------------------------------------------------------------------------------------------
# Fixtures


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    directory = tmp_path_factory.mktemp("scene")
    write_scene(simulate_paper(SEED), directory)
    return directory


@pytest.fixture(scope="module")
def exported(scene, tmp_path_factory):
    """``artsfm reconstruct --method paper`` with every export flag and a metric track distance."""
    out = tmp_path_factory.mktemp("exported")
    result = run("reconstruct", scene / "observations.csv", "--camera", scene / "camera.json",
                 "--model", scene / "model.json", "--method", "paper", "-o", out / "result.json",
                 "--scale-track-distance", TRACK_A, TRACK_B, METRES, "--bvh-fps", BVH_FPS, *export_args(out))
    return result, out


def reconstruct_args(scene: Path, output: Path, *extra) -> list:
    return ["reconstruct", scene / "observations.csv", "--camera", scene / "camera.json",
            "--model", scene / "model.json", "-o", output, "-q", *extra]


# ---------------------------------------------------------------------------------------------
# Parsing the exports back


def check_urdf(path: Path) -> None:
    urdf = yourdfpy.URDF.load(str(path), load_meshes=False, build_scene_graph=True)
    assert set(urdf.link_map) == set(LINKS)
    assert urdf.base_link == "base"
    joints = {name: joint for name, joint in urdf.joint_map.items()}
    assert set(joints) == {"link1_joint", "link2_joint"}
    for joint in joints.values():
        assert joint.type == "revolute"
        assert np.isclose(np.linalg.norm(joint.axis), 1.0)


def check_angles_csv(path: Path, n_frames: int) -> list[list[str]]:
    lines = path.read_text(encoding="utf-8").splitlines()
    assert lines[0] == "frame,joint,angle_deg,std_deg"
    rows = [line.split(",") for line in lines[1:]]
    assert len(rows) == n_frames * 2  # one row per frame and determined joint
    assert {r[1] for r in rows} == {"link1", "link2"}
    assert all(float(r[2]) == 0.0 for r in rows if r[0] == "0")  # 0 at the reference frame
    return rows


def check_ply(path: Path, n_points: int) -> list[str]:
    lines = path.read_text(encoding="utf-8").splitlines()
    end = lines.index("end_header")
    header = lines[:end + 1]
    assert header[:2] == ["ply", "format ascii 1.0"]
    assert f"element vertex {n_points}" in header
    props = [line.split()[1:] for line in header if line.startswith("property")]
    assert props == [["double", "x"], ["double", "y"], ["double", "z"], ["uchar", "red"], ["uchar", "green"],
                     ["uchar", "blue"], ["int", "link"]]
    body = lines[end + 1:]
    assert len(body) == n_points and all(len(line.split()) == 7 for line in body)
    return header


def check_bvh(path: Path, fps: float) -> None:
    lines = path.read_text(encoding="utf-8").splitlines()
    assert lines[0] == "HIERARCHY"
    assert lines[1] == "ROOT base"
    assert any(re.fullmatch(r"\s*JOINT link1", line) for line in lines)
    assert any(re.fullmatch(r"\s*JOINT link2", line) for line in lines)
    assert "CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation" in lines[4]
    motion = lines.index("MOTION")
    n = int(lines[motion + 1].removeprefix("Frames: "))
    assert n == N_FRAMES
    assert math.isclose(float(lines[motion + 2].removeprefix("Frame Time: ")), 1.0 / fps, rel_tol=1e-6)
    data = lines[motion + 3:]
    assert len(data) == n and all(len(line.split()) == 6 + 3 * 2 for line in data)


# ---------------------------------------------------------------------------------------------
# reconstruct with exports and a metric scale


def test_reconstruct_writes_every_export_in_metres(exported):
    result, out = exported
    assert result.exit_code == 0, result.stderr
    res = io.read_result(out / "result.json")
    assert res.ok and list(res.frames) == list(range(N_FRAMES))
    # The metric fact holds and scale_gauge says which it is.
    assert "metric" in res.scale_gauge and f"tracks {TRACK_A} and {TRACK_B}" in res.scale_gauge
    assert f"{METRES} m" in res.scale_gauge
    index = {t: i for i, t in enumerate(res.point_tracks)}
    assert np.isclose(np.linalg.norm(res.points[index[TRACK_A]] - res.points[index[TRACK_B]]), METRES)
    assert res.diagnostics["metric_scale_factor"] > 0
    check_urdf(out / EXPORTS["--urdf"])
    assert res.scale_gauge in (out / EXPORTS["--urdf"]).read_text(encoding="utf-8")
    check_angles_csv(out / EXPORTS["--angles-csv"], len(res.frames))
    header = check_ply(out / EXPORTS["--ply"], len(res.points))
    assert f"comment scale: {res.scale_gauge}" in header
    check_bvh(out / EXPORTS["--bvh"], BVH_FPS)
    assert "metric" in result.stderr  # the summary says how the scale was fixed


def test_export_of_a_written_result_matches(exported, tmp_path):
    _, out = exported
    result = run("export", out / "result.json", "--bvh-fps", BVH_FPS, *export_args(tmp_path))
    assert result.exit_code == 0, result.stderr
    for name in EXPORTS.values():
        assert (tmp_path / name).read_bytes() == (out / name).read_bytes(), name


def test_export_with_a_scale_and_output(exported, tmp_path):
    _, out = exported
    before = io.read_result(out / "result.json")
    result = run("export", out / "result.json", "--scale-depth", 2.0, "--ply", tmp_path / "p.ply",
                 "-o", tmp_path / "scaled.json")
    assert result.exit_code == 0, result.stderr
    after = io.read_result(tmp_path / "scaled.json")
    assert "median depth" in after.scale_gauge and "2.0 m" in after.scale_gauge
    assert np.isclose(np.median(after.points[:, 2]), 2.0)
    factor = np.median(after.points[:, 2]) / np.median(before.points[:, 2])
    assert np.allclose(after.points, before.points * factor)
    assert np.allclose(after.joint_axis[1:], before.joint_axis[1:])
    assert np.allclose(after.angles, before.angles)
    check_ply(tmp_path / "p.ply", len(after.points))


def test_export_bad_input_exits_2_and_writes_nothing(exported, tmp_path):
    _, out = exported
    existing = tmp_path / "arm.urdf"
    existing.write_bytes(SENTINEL)
    cases = [
        ([], "nothing to do"),
        (["--scale-track-distance", TRACK_A, "no-such-track", 1.0], "no-such-track"),
        (["--scale-link-length", "elbow", 1.0], "elbow"),
        (["--scale-depth", 1.0, "--scale-link-length", "link1", 1.0], "one metric fact"),
        (["--scale-depth", -1.0], "--scale-depth"),
        (["--bvh", tmp_path / "m.bvh", "--bvh-fps", 0], "--bvh-fps"),
        (["--ply", out / "result.json"], "result read"),
        (["--ply", tmp_path], "is a directory"),
    ]
    for extra, words in cases:
        args = ["export", out / "result.json", *extra]
        if "--scale" in str(extra[:1]):
            args += ["--urdf", existing, "--ply", tmp_path / "p.ply"]
        result = run(*args)
        assert result.exit_code == 2, (extra, result.stderr)
        lines = stderr_lines(result)
        assert len(lines) == 1 and lines[0].startswith("artsfm: error: ") and words in lines[0], (extra, lines)
        assert existing.read_bytes() == SENTINEL
        assert not (tmp_path / "p.ply").exists() and not (tmp_path / "m.bvh").exists()
    bad = tmp_path / "bad.json"
    bad.write_text('{"format": "artsfm.result/1", "links": 3}', encoding="utf-8")
    result = run("export", bad, "--urdf", tmp_path / "x.urdf")
    assert result.exit_code == 2 and len(stderr_lines(result)) == 1 and str(bad) in result.stderr
    assert not (tmp_path / "x.urdf").exists()


def test_unknown_track_in_the_scale_fact_exits_2(scene, tmp_path):
    output = tmp_path / "R.json"
    output.write_bytes(SENTINEL)
    result = run(*reconstruct_args(scene, output, "--scale-track-distance", TRACK_A, "999", METRES,
                                   "--ply", tmp_path / "p.ply"))
    assert result.exit_code == 2, result.stderr
    lines = stderr_lines(result)
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("artsfm: error: --scale-track-distance") and "'999'" in lines[0]
    assert output.read_bytes() == SENTINEL
    assert not (tmp_path / "p.ply").exists()


def test_scale_fact_that_the_result_cannot_measure_exits_2(scene, tmp_path):
    """The base has no joint point: known only after the reconstruction, before anything is written."""
    output = tmp_path / "R.json"
    result = run(*reconstruct_args(scene, output, "--scale-link-length", "base", 0.5, *export_args(tmp_path)))
    assert result.exit_code == 2, result.stderr
    lines = stderr_lines(result)
    assert len(lines) == 1, result.stderr
    assert "--scale-link-length" in lines[0] and "base" in lines[0]
    assert not output.exists()
    for name in EXPORTS.values():
        assert not (tmp_path / name).exists(), name


@pytest.mark.parametrize("extra, words", [
    (["--scale-track-distance", "0", "1", "abc"], "--scale-track-distance"),
    (["--scale-depth", 1.0, "--scale-track-distance", "0", "1", 1.0], "one metric fact"),
    (["--scale-link-length", "link1", 0], "positive"),
    (["--link-names", "a,b,c"], "--link-names"),
    (["--colmap-camera-id", 1], "--colmap-camera-id"),
    (["--bvh-fps", -5, "--bvh", "x.bvh"], "--bvh-fps"),
])
def test_bad_flags_exit_2_with_one_line_before_reconstructing(scene, tmp_path, extra, words):
    output = tmp_path / "R.json"
    result = run(*reconstruct_args(scene, output, *extra))
    assert result.exit_code == 2, result.stderr
    lines = stderr_lines(result)
    assert len(lines) == 1 and lines[0].startswith("artsfm: error: ") and words in lines[0], lines
    assert not output.exists()


def test_export_onto_an_input_file_is_refused(scene, tmp_path):
    result = run(*reconstruct_args(scene, tmp_path / "R.json", "--urdf", scene / "model.json"))
    assert result.exit_code == 2 and "model file" in result.stderr and len(stderr_lines(result)) == 1
    assert io.read_model(scene / "model.json").names == LINKS


# ---------------------------------------------------------------------------------------------
# Other inputs: tracks.npz and COLMAP cameras.txt


def test_tracks_npz_input_gives_the_same_result(scene, exported, tmp_path):
    obs = io.read_observations(scene / "observations.csv")
    io.write_tracks_npz(tmp_path / "tracks.npz", obs)
    output = tmp_path / "R.json"
    result = run("reconstruct", tmp_path / "tracks.npz", "--camera", scene / "camera.json",
                 "--model", scene / "model.json", "--method", "paper", "-o", output, "-q")
    assert result.exit_code == 0, result.stderr
    res, ref = io.read_result(output), io.read_result(exported[1] / "result.json")
    assert res.point_tracks == ref.point_tracks
    assert np.allclose(res.joint_axis[1:], ref.joint_axis[1:], atol=1e-9)
    assert np.allclose(res.angles, ref.angles, atol=1e-9)


def test_colmap_cameras_txt_input(scene, exported, tmp_path):
    cam = io.read_camera(scene / "camera.json")
    cameras = tmp_path / "cameras.txt"
    # COLMAP's principal point is measured from the top-left image corner: cx_colmap = cx_opencv + 0.5.
    cameras.write_text("# Camera list with one line of data per camera:\n"
                       "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n"
                       "3 SIMPLE_PINHOLE 640 480 500 320 240\n"
                       f"7 PINHOLE {cam.width} {cam.height} {cam.fx!r} {cam.fy!r} {cam.cx + 0.5!r} {cam.cy + 0.5!r}\n",
                       encoding="utf-8")
    read = io.read_colmap_camera(cameras, 7)
    assert (read.cx, read.cy) == (cam.cx, cam.cy)
    output = tmp_path / "R.json"
    result = run("reconstruct", scene / "observations.csv", "--camera", cameras, "--colmap-camera-id", 7,
                 "--model", scene / "model.json", "--method", "paper", "-o", output, "-q")
    assert result.exit_code == 0, result.stderr
    res, ref = io.read_result(output), io.read_result(exported[1] / "result.json")
    assert np.allclose(res.joint_axis[1:], ref.joint_axis[1:], atol=1e-9)
    # Two cameras and no id: one line that names the file.
    result = run("reconstruct", scene / "observations.csv", "--camera", cameras, "-o", tmp_path / "S.json", "-q")
    assert result.exit_code == 2 and len(stderr_lines(result)) == 1 and str(cameras) in result.stderr
    assert not (tmp_path / "S.json").exists()


# ---------------------------------------------------------------------------------------------
# validate and summarize


def integer_label_npz(scene: Path, path: Path) -> None:
    obs = io.read_observations(scene / "observations.csv")
    io.write_tracks_npz(path, obs)
    arrays = dict(np.load(path))
    arrays["labels"] = np.array([LINKS.index(str(label)) for label in arrays["labels"]], dtype=np.int64)
    np.savez(path, **arrays)


def test_validate_prints_the_summary(scene):
    result = run("validate", scene / "observations.csv", "--camera", scene / "camera.json",
                 "--model", scene / "model.json")
    assert result.exit_code == 0, result.stderr
    text = result.stdout
    assert re.search(r"frames\s*│\s*10 \(first 0, last 9, reference 0\)", text), text
    for link in LINKS:
        assert re.search(rf"{link}\s*│\s*15\s*│\s*8 / 8 / 15", text), text
    assert re.search(r"observations per frame\s*│\s*24 / 24 / 45", text), text
    assert "visibility" in text and "53% / 53% / 100%" in text
    assert "enough for every method" in text
    assert result.stderr.strip() == ""


def test_validate_npz_with_integer_labels_and_colmap(scene, tmp_path):
    integer_label_npz(scene, tmp_path / "t.npz")
    cam = io.read_camera(scene / "camera.json")
    (tmp_path / "cameras.txt").write_text(
        f"1 PINHOLE {cam.width} {cam.height} {cam.fx!r} {cam.fy!r} {cam.cx + 0.5!r} {cam.cy + 0.5!r}\n")
    result = run("validate", tmp_path / "t.npz", "--camera", tmp_path / "cameras.txt",
                 "--link-names", ",".join(LINKS), "--model", scene / "model.json")
    assert result.exit_code == 0, result.stderr
    assert all(link in result.stdout for link in LINKS)
    # Without --link-names the labels are '0', '1', '2', which the model does not have.
    result = run("validate", tmp_path / "t.npz", "--camera", tmp_path / "cameras.txt", "--model", scene / "model.json")
    assert result.exit_code == 2 and len(stderr_lines(result)) == 1 and "link '0'" in result.stderr


def test_validate_accepts_sparse_links_with_a_model_for_ba_only(tmp_path):
    """3 tracks on the non-base links: ba initializes them through their joints, paper and
    opencv cannot; without a model the topology needs every link's own motion."""
    from artsfm.simulate import SceneConfig, simulate_scene

    write_scene(simulate_scene(SceneConfig(n_links=3, points_per_link=(12, 3, 3), n_frames=8), 0), tmp_path)
    args = ("validate", tmp_path / "observations.csv", "--camera", tmp_path / "camera.json")
    result = run(*args, "--model", tmp_path / "model.json")
    assert result.exit_code == 0, result.stderr
    summary = summarize(io.read_observations(tmp_path / "observations.csv"), io.read_model(tmp_path / "model.json"))
    assert summary["ok"] and [i["methods"] for i in summary["too_few"]] == ["paper, opencv"]
    result = run(*args)
    assert result.exit_code == 2 and len(stderr_lines(result)) == 1
    assert "link 'link1': has 3 tracks; needs at least 5" in result.stderr


def test_validate_bad_file_exits_2_with_one_line(scene, tmp_path):
    bad = tmp_path / "observations.csv"
    lines = (scene / "observations.csv").read_text(encoding="utf-8").splitlines()
    lines[3] = lines[3].rsplit(",", 1)[0] + ",abc"
    bad.write_text("\n".join(lines) + "\n", encoding="utf-8")
    result = run("validate", bad, "--camera", scene / "camera.json")
    assert result.exit_code == 2
    out = stderr_lines(result)
    assert len(out) == 1 and out[0].startswith(f"artsfm: error: {bad}: line 4: "), out
    result = run("validate", tmp_path / "missing.npz", "--camera", scene / "camera.json")
    assert result.exit_code == 2 and len(stderr_lines(result)) == 1 and "missing.npz" in result.stderr


def _keep_tracks(obs, keep):
    rows = np.isin(obs.track, keep)
    remap = {old: new for new, old in enumerate(keep)}
    return Observations(obs.frame[rows], np.array([remap[t] for t in obs.track[rows]]), obs.uv[rows],
                        tuple(obs.track_ids[i] for i in keep), tuple(obs.track_links[i] for i in keep))


def test_validate_too_few_tracks_prints_the_summary_and_exits_2(scene, tmp_path):
    """4 tracks on link2 are enough for ba (through the joint) but not for paper and opencv;
    4 on the base are too few for every method."""
    obs = io.read_observations(scene / "observations.csv")
    args = ("--camera", scene / "camera.json", "--model", scene / "model.json")
    for link, exit_code in (("link2", 0), ("base", 2)):
        on = [i for i, l in enumerate(obs.track_links) if l == link]
        few = _keep_tracks(obs, [i for i in range(len(obs.track_ids)) if i not in on[4:]])
        assert len(few.tracks_on(link)) == 4
        io.write_observations(tmp_path / "few.csv", few)
        result = run("validate", tmp_path / "few.csv", *args)
        assert result.exit_code == exit_code, result.stderr
        assert "Too few" in result.stdout and "tracks per link" in result.stdout
        if exit_code:
            lines = stderr_lines(result)
            assert len(lines) == 1 and f"link '{link}'" in lines[0] and "4 tracks" in lines[0], lines
        summary = summarize(few, io.read_model(scene / "model.json"))
        item = next(i for i in summary["too_few"] if i["check"] == "tracks per link")
        assert item["fatal"] == bool(exit_code)
        assert item["methods"] == ("all" if exit_code else "paper, opencv")


def test_summarize_counts_and_shortages(scene):
    obs = io.read_observations(scene / "observations.csv")
    tree = io.read_model(scene / "model.json")
    s = summarize(obs, tree, camera=io.read_camera(scene / "camera.json"))
    assert s["frames"] == {"count": 10, "first": 0, "last": 9, "reference": 0, "gaps": 0}
    assert s["tracks"] == {"count": 45, "unlabelled": 0, "observations": 45 * 2 + 24 * 8}
    assert [(l["name"], l["tracks"], l["per_frame"]) for l in s["links"]] == [
        (name, 15, {"min": 8, "median": 8, "max": 15}) for name in LINKS]
    assert s["observations_per_frame"] == {"min": 24, "median": 24, "max": 45}
    assert s["visibility"]["max"] == 1.0 and np.isclose(s["visibility"]["min"], 24 / 45)
    assert s["outside_image"] == 0 and s["too_few"] == [] and s["ok"]

    # Frame 5 without any track of link2 and frame 6 with 3 of them.
    link2 = set(obs.tracks_on("link2").tolist())
    drop = ((obs.frame == 5) & np.isin(obs.track, list(link2))) | \
           ((obs.frame == 6) & np.isin(obs.track, sorted(link2)[:5]))
    cut = Observations(obs.frame[~drop], obs.track[~drop], obs.uv[~drop], obs.track_ids, obs.track_links)
    s = summarize(cut, tree)
    assert s["links"][2]["frames_without"] == [5] and s["links"][2]["per_frame"]["min"] == 0
    checks = {item["check"]: item for item in s["too_few"]}
    assert checks["a link in a frame"]["frames"] == [5] and checks["a link in a frame"]["links"] == ["link2"]
    assert checks["per-link two-view motion"]["frames"] == [5, 6]
    assert "opencv" in checks["per-link two-view motion"]["methods"]
    assert checks["paper's motion step"]["frames"] == [5]
    assert checks["paper's motion step"]["methods"] == "paper"
    assert s["ok"]  # frames are left out, but every method still runs

    s = summarize(cut, None, reference_frame=3)
    assert s["frames"]["reference"] == 3 and [l["name"] for l in s["links"]] == list(LINKS)


# ---------------------------------------------------------------------------------------------
# Help


@pytest.mark.parametrize("command", ["export", "validate"])
def test_new_command_help_shows_an_example(command):
    result = run(command, "--help")
    assert result.exit_code == 0, result.stderr
    example = result.stdout[result.stdout.index("Example"):]
    assert re.search(rf"^\s+artsfm {command} \S+", example, re.M), result.stdout


def test_reconstruct_help_lists_the_new_flags():
    text = run("reconstruct", "--help").stdout
    for flag in ("--link-names", "--colmap-camera-id", "--scale-track-distance", "--scale-link-length",
                 "--scale-depth", "--urdf", "--angles-csv", "--ply", "--bvh", "--bvh-fps"):
        assert flag in text, flag
