"""The top-level Python API (docs/api.md): exports, doctests, the worked example script."""

from __future__ import annotations

import doctest
import importlib
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import artsfm

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / "src" / "artsfm"
EXAMPLE = ROOT / "examples" / "reconstruct_simulated_arm.py"

# Modules whose docstrings hold runnable examples; run by doctest.testmod instead of
# --doctest-modules so that collecting them imports nothing else.
DOCTEST_MODULES = ["artsfm", "artsfm.errors", "artsfm.geometry.so3"]


@pytest.mark.parametrize("name", DOCTEST_MODULES)
def test_doctests(name):
    module = importlib.import_module(name)
    failed, attempted = doctest.testmod(module, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE,
                                        report=True)
    assert attempted > 0, f"{name} has no doctest"
    assert failed == 0


def test_api_page_examples():
    failed, attempted = doctest.testfile(str(ROOT / "docs" / "api.md"), module_relative=False, report=True)
    assert attempted > 0 and failed == 0


def test_every_module_with_examples_is_doctested():
    with_examples = set()
    for path in SRC.rglob("*.py"):
        if ">>>" in path.read_text(encoding="utf-8"):
            parts = path.relative_to(SRC.parent).with_suffix("").parts
            with_examples.add(".".join(parts[:-1] if parts[-1] == "__init__" else parts))
    assert with_examples <= set(DOCTEST_MODULES)


def test_exports():
    from artsfm import io, pipeline, result, simulate

    assert artsfm.reconstruct is pipeline.reconstruct
    assert artsfm.Result is result.Result
    assert artsfm.simulate_paper is simulate.simulate_paper
    # the function shadows its submodule as an attribute of the package; the module stays
    # importable as ``from artsfm.evaluate import ...``
    assert artsfm.evaluate is sys.modules["artsfm.evaluate"].evaluate
    for name in ("read_observations", "read_camera", "read_model", "read_result", "write_result"):
        assert getattr(artsfm, name) is getattr(io, name)
    for name in artsfm.__all__:
        assert hasattr(artsfm, name), name
    assert issubclass(artsfm.InputError, ValueError)


def test_import_is_cycle_free_and_light():
    code = ("import sys, artsfm; heavy = 'matplotlib' in sys.modules; "
            "import artsfm.cli, artsfm.report; print(heavy)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "False"
    # a submodule imported first must not trip over a half-initialised package
    done = subprocess.run([sys.executable, "-c", "import artsfm.cli; import artsfm; artsfm.reconstruct"],
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stderr


def test_bad_input_raises_input_error():
    scene = artsfm.simulate_paper(0)
    with pytest.raises(artsfm.InputError, match="unknown method"):
        artsfm.reconstruct(scene.observations, scene.camera, scene.tree, method="nope")
    with pytest.raises(artsfm.InputError, match="reference-frame"):
        artsfm.reconstruct(scene.observations, scene.camera, scene.tree, reference_frame=99)


def test_file_round_trip(tmp_path):
    from artsfm.simulate import write_scene

    scene = artsfm.simulate_paper(1, structure_noise_px=0, motion_noise_px=0)
    paths = write_scene(scene, tmp_path)
    obs = artsfm.read_observations(paths["observations.csv"])
    result = artsfm.reconstruct(obs, artsfm.read_camera(paths["camera.json"]),
                                artsfm.read_model(paths["model.json"]), method="paper")
    assert result.ok, result.message
    artsfm.write_result(tmp_path / "result.json", result)
    back = artsfm.read_result(tmp_path / "result.json")
    assert back.status == "ok"
    np.testing.assert_array_equal(back.frames, result.frames)
    assert artsfm.evaluate(back, artsfm.read_result(paths["truth.json"])).angle_rmse_deg < 1e-3


def test_example_script(tmp_path):
    done = subprocess.run([sys.executable, str(EXAMPLE), str(tmp_path)], capture_output=True, text=True,
                          timeout=120, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert "angle RMSE" in done.stdout
    for name in ("observations.csv", "camera.json", "model.json", "truth.json", "result.json"):
        assert (tmp_path / name).is_file(), name
    result = artsfm.read_result(tmp_path / "result.json")
    assert result.status == "ok" and len(result.tree) == 4
