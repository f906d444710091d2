"""Progress: the library's ``progress(stage, fraction)`` callbacks and the CLI's bar on stderr."""

from __future__ import annotations

import io as stdio
import os
import select
import subprocess
import sys
from pathlib import Path

import pytest
from rich.console import Console
from rich.progress import Progress

from artsfm.cli import _StageBar
from artsfm.pipeline import reconstruct
from artsfm.simulate import simulate_paper, write_scene

ARTSFM = Path(sys.executable).with_name("artsfm")


@pytest.fixture(scope="module")
def scene():
    return simulate_paper(4)


def test_reconstruct_reports_its_stages(scene):
    calls = []
    result = reconstruct(scene.observations, scene.camera, scene.tree, method="opencv",
                         progress=lambda stage, fraction: calls.append((stage, fraction)))
    assert result.ok
    assert calls == [("checking inputs", 0.0), ("checking inputs", 1.0),
                     ("estimating (opencv)", None), ("estimating (opencv)", 1.0)]


def test_reconstruct_without_a_model_reports_the_topology_stage(scene):
    calls = []
    reconstruct(scene.observations, scene.camera, None, method="opencv",
                progress=lambda stage, fraction: calls.append((stage, fraction)))
    assert ("topology from the motion", None) in calls and ("topology from the motion", 1.0) in calls
    assert [s for s, _ in calls].index("topology from the motion") < [s for s, _ in calls].index("estimating (opencv)")


def test_stage_bar_keeps_one_task_per_stage_and_finishes_earlier_ones():
    console = Console(file=stdio.StringIO(), force_terminal=True, width=100)
    with Progress(console=console, auto_refresh=False) as bar:
        stages = _StageBar(bar)
        stages("reading inputs", None)
        stages("reading inputs", 1.0)
        stages("estimating (ba)", None)
        tasks = {t.description: t for t in bar.tasks}
        assert tasks["reading inputs"].finished
        assert tasks["estimating (ba)"].total is None  # pulsing: length unknown
        stages("overlays", 0.25)
        stages("overlays", 7.0)  # clamped
        tasks = {t.description: t for t in bar.tasks}
        assert tasks["estimating (ba)"].finished and tasks["overlays"].completed == 1.0
        assert len(bar.tasks) == 3


def _run_on_a_terminal(args, timeout=120.0) -> tuple[int, str]:
    """Run with stderr on a pseudo-terminal; returns the exit status and what reached the terminal."""
    pty = pytest.importorskip("pty")
    master, slave = pty.openpty()
    env = dict(os.environ, TERM="xterm-256color", COLUMNS="100")
    env.pop("NO_COLOR", None)
    process = subprocess.Popen([str(a) for a in args], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                               stderr=slave, env=env)
    os.close(slave)
    out = b""
    try:
        while True:
            ready, _, _ = select.select([master], [], [], 0.2)
            if ready:
                try:
                    chunk = os.read(master, 65536)
                except OSError:  # the child closed the terminal
                    break
                if not chunk:
                    break
                out += chunk
            elif process.poll() is not None:
                break
        process.wait(timeout=timeout)
    finally:
        os.close(master)
    return process.returncode, out.decode("utf-8", "replace")


@pytest.fixture(scope="module")
def scene_dir(scene, tmp_path_factory):
    directory = tmp_path_factory.mktemp("scene")
    write_scene(scene, directory)
    return directory


def _reconstruct_args(scene_dir: Path, output: Path, *extra):
    return [ARTSFM, "reconstruct", scene_dir / "observations.csv", "--camera", scene_dir / "camera.json",
            "--model", scene_dir / "model.json", "-o", output, "--method", "opencv", *extra]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="pseudo-terminal test")
def test_a_terminal_shows_the_progress_bar_and_quiet_hides_it(scene_dir, tmp_path):
    status, text = _run_on_a_terminal(_reconstruct_args(scene_dir, tmp_path / "R.json", "--report", tmp_path / "r"))
    assert status == 0, text
    for stage in ("reading inputs", "estimating (opencv)", "figures", "page"):
        assert stage in text
    assert "report: " in text
    status, text = _run_on_a_terminal(_reconstruct_args(scene_dir, tmp_path / "R.json", "--report", tmp_path / "r",
                                                        "--quiet"))
    assert status == 0 and text == ""


def test_a_pipe_gets_no_progress_bar(scene_dir, tmp_path):
    done = subprocess.run([str(a) for a in _reconstruct_args(scene_dir, tmp_path / "R.json")], capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "reading inputs" not in done.stderr and "\x1b[" not in done.stderr
    assert "frames solved" in done.stderr
