"""Overlays on the video frames (--report DIR --images IMGDIR): file names, drawing, files, page, CLI.

The scene is the paper's protocol, noise-free, with its truth standing in for a result: then
every reprojection is exactly the observed pixel and the positions drawn can be checked.
"""

from __future__ import annotations

import dataclasses
import json
from html.parser import HTMLParser
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from artsfm import io
from artsfm.camera import Camera
from artsfm.cli import main
from artsfm.errors import InputError
from artsfm.geometry import se3
from artsfm.report_html import write_html_report
from artsfm import report_overlay
from artsfm.report_overlay import (
    GIF_MAX_SIDE,
    check_frame_images,
    draw_overlay,
    find_frame_images,
    link_colours_bgr,
    overlay_marks,
    write_overlays,
)
from artsfm.simulate import simulate_paper, write_scene


@pytest.fixture(scope="module")
def scene():
    return simulate_paper(0, structure_noise_px=0, motion_noise_px=0)


def write_frames(directory: Path, frames, camera: Camera, name="frame_{:06d}.png", value=0) -> Path:
    directory.mkdir(parents=True, exist_ok=True)
    for f in frames:
        cv2.imwrite(str(directory / name.format(f)), np.full((camera.height, camera.width, 3), value, np.uint8))
    return directory


def touch(directory: Path, *names) -> Path:
    directory.mkdir(parents=True, exist_ok=True)
    for name in names:
        (directory / name).write_bytes(b"")
    return directory


# --------------------------------------------------------------------------- file names -> frames


@pytest.mark.parametrize("names, frames", [
    (["frame_000000.png", "frame_000001.png", "frame_000012.png"], [0, 1, 12]),
    (["000003.jpg", "000004.jpg"], [3, 4]),
    (["f_9.PNG", "f_10.png", "f_100.png"], [9, 10, 100]),  # padding and suffix case do not matter
    (["cam2_frame_0007.jpeg", "cam2_frame_0008.jpeg"], [7, 8]),  # the last number is the frame
])
def test_the_number_in_the_file_name_is_the_frame(tmp_path, names, frames):
    touch(tmp_path, *names, "notes.txt", "tracks.npz", ".frame_000099.png")  # ignored
    (tmp_path / "frame_000050.png.d").mkdir()
    images = find_frame_images(tmp_path)
    assert list(images) == frames
    assert [p.name for p in images.values()] == sorted(names, key=lambda n: frames[names.index(n)])


@pytest.mark.parametrize("names, expected", [
    ([], "holds no images (.png, .jpg"),
    (["notes.txt"], "holds no images"),
    (["frame_000001.png", "cover.png"], "image 'cover.png' has no frame number in its name"),
    (["frame_1.png", "frame_2.png", "mask_1.png"], "holds images of 2 name patterns (frame_#.png: 2 files, "
                                                   "mask_#.png: 1 file); needs the frames of one video alone, named like frame_000123.png (# is the frame number)"),
    (["frame_1.png", "frame_2.jpg"], "holds images of 2 name patterns"),
    (["frame_1.png", "frame_001.png"], "images 'frame_001.png' and 'frame_1.png' are both frame 1; needs one "
                                       "image per frame"),
])
def test_ambiguous_or_empty_folders_are_refused(tmp_path, names, expected):
    directory = touch(tmp_path / "frames", *names)
    with pytest.raises(InputError) as error:
        find_frame_images(directory)
    assert str(error.value).startswith(f"{directory}: ")
    assert expected in str(error.value)


def test_a_missing_folder_or_a_file_is_refused(tmp_path):
    with pytest.raises(InputError, match="frames: does not exist; needs the folder of the video frames"):
        find_frame_images(tmp_path / "frames")
    (tmp_path / "video.mp4").write_bytes(b"")
    with pytest.raises(InputError, match="video.mp4: is not a folder"):
        find_frame_images(tmp_path / "video.mp4")


def test_images_are_checked_against_the_camera_and_the_frames(scene, tmp_path):
    camera, frames = scene.camera, scene.observations.frames
    images = find_frame_images(write_frames(tmp_path / "ok", frames, camera))
    check_frame_images(images, camera, frames, tmp_path / "ok")

    shifted = find_frame_images(write_frames(tmp_path / "shifted", frames + 100, camera))
    with pytest.raises(InputError) as error:
        check_frame_images(shifted, camera, frames, tmp_path / "shifted")
    assert str(error.value) == (f"{tmp_path / 'shifted'}: none of its 10 images (frames 100 to 109) is a frame of "
                                "the observations (frames 0 to 9); needs the frames numbered as in the tracks")

    small = dataclasses.replace(camera, width=camera.width // 2, height=camera.height // 2)
    wrong_size = find_frame_images(write_frames(tmp_path / "small", frames, small))
    with pytest.raises(InputError, match=r"frame_000000.png: is 360x360 pixels; the camera is 720x720"):
        check_frame_images(wrong_size, camera, frames, tmp_path / "small")

    broken = touch(tmp_path / "broken", "frame_000000.png")
    with pytest.raises(InputError, match="frame_000000.png: cannot be read as an image"):
        check_frame_images(find_frame_images(broken), camera, frames, broken)


# --------------------------------------------------------------------------- what is drawn where


def test_marks_are_the_projections_of_the_result(scene):
    truth, camera, obs = scene.truth, scene.camera, scene.observations
    marks = overlay_marks(truth, obs, camera)
    assert sorted(marks) == truth.frames.tolist()
    poses = truth.link_poses()
    for k, f in enumerate(truth.frames):
        m = marks[int(f)]
        rows = obs.frame == f
        np.testing.assert_allclose(m.observed, obs.uv[rows])
        # noise-free: the reprojection is the observation
        np.testing.assert_allclose(m.predicted, m.observed, atol=1e-6)
        assert not m.outlier.any()
        for i in truth.tree.joints:
            # The joint point moves with both links of the joint.
            for link in (i, truth.tree.parents[i]):
                expected = camera.project(se3.apply(poses[k, link], truth.joint_point[i]))
                np.testing.assert_allclose(m.nodes[i], expected, atol=1e-6)
            assert np.all(np.isfinite(m.axes[i]))


def test_marks_go_through_the_distortion(scene):
    camera = dataclasses.replace(scene.camera, distortion=(-0.2, 0.05, 0.001, -0.002, 0.0))
    truth, obs = scene.truth, scene.observations
    marks = overlay_marks(truth, obs, camera)
    poses = truth.link_poses()
    m = marks[3]
    track = obs.track[obs.frame == 3][0]
    p = truth.point_tracks.index(obs.track_ids[track])
    expected = camera.project(se3.apply(poses[truth.frame_index(3), truth.point_links[p]], truth.points[p]))
    np.testing.assert_allclose(m.predicted[0], expected, atol=1e-9)
    assert np.linalg.norm(expected - scene.camera.project(
        se3.apply(poses[truth.frame_index(3), truth.point_links[p]], truth.points[p]))) > 0.5


def _isolated_prediction(m, camera, min_gap):
    """Index of a reprojection away from the others and from the legend (top left)."""
    for k, p in enumerate(m.predicted):
        others = np.delete(m.predicted, k, axis=0)
        clear = np.min(np.linalg.norm(others - p, axis=1)) > min_gap
        if clear and p[0] > camera.width / 2 and 0 < p[1] < camera.height - 1:
            return k
    raise AssertionError("no isolated point")


def test_a_reprojected_point_is_drawn_at_its_projection(scene):
    truth, camera = scene.truth, scene.camera
    m = overlay_marks(truth, scene.observations, camera)[5]
    k = _isolated_prediction(m, camera, min_gap=20)
    # Move the observation away, so that the cross alone is at the projection.
    observed = m.observed.copy()
    observed[k] += (0.0, 12.0)
    m = dataclasses.replace(m, observed=observed)
    image = draw_overlay(np.zeros((camera.height, camera.width, 3), np.uint8), m, truth.tree.names)
    colour = link_colours_bgr(len(truth.tree))[m.link[k]]
    # The cross's arms are the row and the column of the window with the most pixels of its colour.
    u, v = np.round(m.predicted[k]).astype(int)
    window = np.all(image[v - 8:v + 9, u - 8:u + 9] == colour, axis=2)
    row, col = v - 8 + np.argmax(window.sum(axis=1)), u - 8 + np.argmax(window.sum(axis=0))
    assert window.sum(axis=1).max() >= 9 and window.sum(axis=0).max() >= 9
    # cv2 rounds the 1/16 px coordinate half up: the centre pixel is within half a pixel (+1/16).
    assert np.all(np.abs(np.array([col, row]) - m.predicted[k]) <= 0.5 + 1 / 16)
    assert tuple(image[row, col]) == colour
    # the observed dot, in the same colour, 12 px below
    uo, vo = np.round(observed[k]).astype(int)
    assert np.abs(image[vo, uo].astype(int) - colour).max() <= 2


def test_outliers_are_ringed(scene):
    truth, camera, obs = scene.truth, scene.camera, scene.observations
    uv = obs.uv.copy()
    # one observation right of the legend (top left), moved 40 px
    moved = np.flatnonzero((obs.frame == 5) & (obs.uv[:, 0] > camera.width / 2))[0]
    uv[moved] += (40.0, 0.0)
    marks = overlay_marks(truth, dataclasses.replace(obs, uv=uv), camera)[5]
    k = int(np.flatnonzero(np.flatnonzero(obs.frame == 5) == moved)[0])
    assert marks.outlier[k] and marks.outlier.sum() == 1
    image = draw_overlay(np.zeros((camera.height, camera.width, 3), np.uint8), marks, truth.tree.names)
    radius = 2 * report_overlay._Style.for_image(camera.width, camera.height).radius + 1
    angle = np.linspace(0, 2 * np.pi, 32, endpoint=False)
    ring = np.round(marks.observed[k] + radius * np.stack([np.cos(angle), np.sin(angle)], 1)).astype(int)
    white = np.all(image[ring[:, 1], ring[:, 0]] > 150, axis=1)
    assert white.mean() > 0.6


def test_outlier_tracks_of_the_diagnostics_are_ringed(scene):
    truth = dataclasses.replace(scene.truth, diagnostics={"outlier_tracks": [scene.observations.track_ids[0]]})
    marks = overlay_marks(truth, scene.observations, scene.camera)
    for f, m in marks.items():
        rows = scene.observations.frame == f
        np.testing.assert_array_equal(m.outlier, scene.observations.track[rows] == 0)


# --------------------------------------------------------------------------- files


def test_write_overlays_writes_pngs_video_and_gif(scene, tmp_path):
    truth, camera, obs = scene.truth, scene.camera, scene.observations
    frames = [f for f in truth.frames.tolist() if f != 4]
    images = find_frame_images(write_frames(tmp_path / "frames", frames, camera, value=90))
    (tmp_path / "frames" / "frame_000007.png").write_bytes(b"not a png")
    calls = []
    out = write_overlays(truth, obs, camera, images, tmp_path / "report" / "overlays",
                         progress=lambda stage, fraction: calls.append((stage, fraction)))
    drawn = [f for f in frames if f != 7]
    assert list(out.pngs) == drawn
    assert out.without_image == (4,)
    assert [f for f, _ in out.unreadable] == [7] and "cannot be read" in out.unreadable[0][1]
    for f, path in out.pngs.items():
        assert path.name == f"frame_{f:06d}.png"
        assert cv2.imread(str(path)).shape == (camera.height, camera.width, 3)
    assert out.video is not None and out.video_error is None
    video = cv2.VideoCapture(str(out.video))
    n = 0
    while video.read()[0]:
        n += 1
    assert n == len(drawn)
    assert video.get(cv2.CAP_PROP_FRAME_WIDTH) == camera.width
    from PIL import Image

    with Image.open(out.gif) as gif:
        assert gif.n_frames == len(drawn) == len(out.gif_frames)
        assert max(gif.size) == GIF_MAX_SIDE
    assert not [p for p in out.directory.iterdir() if p.name.startswith(".")]  # no temporary files
    fractions = [f for s, f in calls if s == "overlays"]
    assert fractions[0] == 0.0 and fractions[-1] == 1.0 and fractions == sorted(fractions)
    assert calls[-1] == ("animation", 1.0)


def test_without_the_mp4_codec_the_gif_is_the_animation(scene, tmp_path, monkeypatch):
    monkeypatch.setattr(report_overlay, "VIDEO_FOURCC", "XXXX")
    images = find_frame_images(write_frames(tmp_path / "frames", [0, 1, 2], scene.camera))
    out = write_overlays(scene.truth, scene.observations, scene.camera, images, tmp_path / "overlays")
    assert out.video is None and "cannot write 'XXXX'" in out.video_error
    assert out.animations == [out.gif] and out.gif.is_file()
    assert sorted(p.name for p in out.directory.iterdir()) == [
        "frame_000000.png", "frame_000001.png", "frame_000002.png", "overlays.gif"]


def test_a_long_sequence_has_a_sampled_gif_and_odd_sizes_are_padded(scene, tmp_path, monkeypatch):
    monkeypatch.setattr(report_overlay, "GIF_MAX_FRAMES", 4)
    camera = dataclasses.replace(scene.camera, width=181, height=181, fx=333.3 / 4, fy=333.3 / 4,
                                 cx=90.0, cy=90.0)
    images = find_frame_images(write_frames(tmp_path / "frames", range(10), camera))
    out = write_overlays(scene.truth, scene.observations, camera, images, tmp_path / "overlays", fps=5)
    assert out.gif_frames == (0, 3, 6, 9)
    video = cv2.VideoCapture(str(out.video))
    assert (video.get(cv2.CAP_PROP_FRAME_WIDTH), video.get(cv2.CAP_PROP_FRAME_HEIGHT)) == (182, 182)


class _Tags(HTMLParser):
    def __init__(self):
        super().__init__()
        self.stack, self.errors, self.src, self.href = [], [], [], []

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        self.src += [attrs["src"]] if tag == "img" else []
        self.href += [attrs["href"]] if tag == "a" else []
        if tag not in ("meta", "img", "br"):
            self.stack.append(tag)

    def handle_endtag(self, tag):
        if not self.stack or self.stack.pop() != tag:
            self.errors.append(tag)


def test_the_page_shows_overlay_frames_and_the_animation(scene, tmp_path):
    truth, camera, obs = scene.truth, scene.camera, scene.observations
    images = find_frame_images(write_frames(tmp_path / "frames", range(9), camera))
    report = tmp_path / "report"
    overlays = write_overlays(truth, obs, camera, images, report / "overlays")
    calls = []
    page = write_html_report(truth, obs, camera, report, overlays=overlays,
                             progress=lambda stage, fraction: calls.append((stage, fraction)))
    text = page.read_text(encoding="utf-8")
    assert "<h2>Overlays on the video frames</h2>" in text
    assert "9 solved frames drawn on their images. 1 solved frames without an image skipped (9)." in text
    tags = _Tags()
    tags.feed(text)
    assert not tags.errors and not tags.stack
    assert sum(s.startswith("data:image/gif;base64,") for s in tags.src) == 1
    assert sum(s.startswith("data:image/jpeg;base64,") for s in tags.src) == 4
    assert tags.href == ["overlays/overlays.mp4", "overlays/"]
    assert [c for c in calls if c[0] == "page"] == [("page", None), ("page", 1.0)]
    assert [f for s, f in calls if s == "figures"] == [0.0, 1 / 3, 2 / 3, 1.0]


# --------------------------------------------------------------------------- command line


def _runner() -> CliRunner:
    try:
        return CliRunner(mix_stderr=False)
    except TypeError:
        return CliRunner()


@pytest.fixture(scope="module")
def scene_files(scene, tmp_path_factory):
    directory = tmp_path_factory.mktemp("scene")
    write_scene(scene, directory)
    write_frames(directory / "frames", scene.observations.frames[:-1], scene.camera, value=128)
    return directory


def _reconstruct(scene_files, tmp_path, *extra):
    args = ["reconstruct", scene_files / "observations.csv", "--camera", scene_files / "camera.json",
            "--model", scene_files / "model.json", "-o", tmp_path / "R.json", "--method", "opencv", *extra]
    return _runner().invoke(main, [str(a) for a in args], catch_exceptions=False)


def test_cli_draws_the_overlays_into_the_report(scene_files, tmp_path):
    done = _reconstruct(scene_files, tmp_path, "--report", tmp_path / "report", "--images", scene_files / "frames")
    assert done.exit_code == 0, done.stderr
    overlays = tmp_path / "report" / "overlays"
    assert len(list(overlays.glob("frame_*.png"))) == 9
    assert (overlays / "overlays.mp4").is_file() and (overlays / "overlays.gif").is_file()
    assert "Overlays on the video frames" in (tmp_path / "report" / "index.html").read_text(encoding="utf-8")
    assert "overlays: 9 frames drawn" in done.stderr and "1 without an image" in done.stderr
    assert json.loads((tmp_path / "R.json").read_text())["format"] == "artsfm.result/1"


def test_cli_quiet_prints_nothing(scene_files, tmp_path):
    done = _reconstruct(scene_files, tmp_path, "--report", tmp_path / "report", "--images", scene_files / "frames",
                        "-q")
    assert done.exit_code == 0, done.stderr
    assert done.stderr == "" and done.stdout == ""


@pytest.mark.parametrize("case, expected", [
    ("no report", "--images: draws the overlays into the --report folder; give --report DIR too"),
    ("missing", "does not exist; needs the folder of the video frames"),
    ("shifted", "none of its 10 images (frames 100 to 109) is a frame of the observations (frames 0 to 9)"),
])
def test_cli_bad_images_exit_2_before_anything_is_written(scene, scene_files, tmp_path, case, expected):
    frames = tmp_path / "frames"
    if case == "shifted":
        write_frames(frames, range(100, 110), scene.camera)
    report = [] if case == "no report" else ["--report", tmp_path / "report"]
    done = _reconstruct(scene_files, tmp_path, *report, "--images", frames)
    assert done.exit_code == 2
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("artsfm: error: ") and expected in lines[0], done.stderr
    assert not (tmp_path / "R.json").exists() and not (tmp_path / "report").exists()


def test_demo_shows_overlays_on_synthetic_frames(tmp_path):
    done = _runner().invoke(main, ["demo", "--output", str(tmp_path / "demo")], catch_exceptions=False)
    assert done.exit_code == 0, done.stderr
    frames = find_frame_images(tmp_path / "demo" / "frames")
    assert list(frames) == list(range(10))
    overlays = tmp_path / "demo" / "figures" / "overlays"
    assert len(list(overlays.glob("frame_*.png"))) == 10 and (overlays / "overlays.gif").is_file()
    assert "Overlays on the video frames" in (tmp_path / "demo" / "figures" / "index.html").read_text("utf-8")
    assert "overlays: 10 frames drawn" in done.stderr
    # ba is shown (the default) and, with --compare (the default), all three methods side by side
    assert io.read_result(tmp_path / "demo" / "result.json").diagnostics["method"] == "ba"
    table = done.stdout[done.stdout.index("All methods on the same tracks"):]
    assert all(f"│ {name} " in table for name in ("paper", "ba", "opencv"))


def test_marker_frames_are_dots_at_the_positions(tmp_path):
    camera = Camera(width=64, height=48, fx=50.0, fy=50.0, cx=31.5, cy=23.5)
    paths = report_overlay.render_marker_frames([0, 0, 3], [[10.0, 10.0], [40.0, 30.0], [20.0, 5.0]], camera,
                                                tmp_path / "frames")
    assert list(paths) == [0, 3] and paths == find_frame_images(tmp_path / "frames")
    image = cv2.imread(str(paths[0]))
    assert image.shape == (48, 64, 3)
    assert image[10, 10, 0] < 100 and image[30, 40, 0] < 100 and image[5, 20, 0] > 140
