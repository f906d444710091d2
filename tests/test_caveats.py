"""Caveats: the doubtful parts of a result's diagnostics in words, and the command line showing them."""

from dataclasses import replace

from artsfm.caveats import MANY_OUTLIERS, caveats
from artsfm.estimate.model_check import FREE_LINKS_P
from artsfm.result import Result
from artsfm.simulate import SceneConfig, simulate_scene


def _result(**diagnostics) -> Result:
    truth = simulate_scene(SceneConfig(n_links=3, n_frames=6), 0).truth
    base = {"method": "ba", "converged": True, "inlier_observations": 900, "outlier_observations": 1,
            "relabelled_tracks": [], "free_links_test": {"statistic": 40.0, "dof": 36, "p_value": 0.3, "reason": None}}
    return replace(truth, diagnostics={**base, **diagnostics})


def test_a_fit_without_doubts_has_none():
    assert caveats(_result()) == []
    untested = {"statistic": None, "dof": None, "p_value": None, "reason": "link 'l2' has 2 tracks with points"}
    assert caveats(_result(free_links_test=untested)) == []


def test_a_failed_free_links_test_comes_first():
    test = {"statistic": 120.0, "dof": 36, "p_value": 0.1 * FREE_LINKS_P, "reason": None}
    lines = caveats(_result(free_links_test=test, converged=False, iterations=250))
    assert len(lines) == 2
    assert lines[0].startswith("the joints do not fit the tracks") and "p = 0.0001" in lines[0] and "36 degrees" in lines[0]
    assert "iteration limit" in lines[1] and "250 iterations" in lines[1]


def test_many_outliers_and_moved_tracks_are_reported():
    n_out = int(2 * MANY_OUTLIERS * 900)
    moved = [{"track": str(k), "from": "base", "to": "l1"} for k in range(7)]
    lines = caveats(_result(outlier_observations=n_out, relabelled_tracks=moved))
    assert lines[0].startswith(f"{n_out} of {900 + n_out} observations")
    assert lines[1].startswith("7 track(s) fit another link") and "0 (base -> l1)" in lines[1]
    assert lines[1].endswith("and 2 more")
    assert caveats(_result(outlier_observations=int(0.5 * MANY_OUTLIERS * 900))) == []


def test_a_competing_fit_is_reported_with_its_cost_and_angles():
    competing = [{"initialization": "closed-form", "cost_above_px2": 2.4, "chi2_above": 2.4,
                  "angle_rms_difference_deg": {"l1": 16.9, "l2": 11.5}},
                 {"initialization": "two-view", "cost_above_px2": 7.0, "chi2_above": 7.0,
                  "angle_rms_difference_deg": {"l1": 3.0, "l2": 0.2}}]
    lines = caveats(_result(competing_fits=competing, converged=False, iterations=250))
    assert len(lines) == 2
    assert lines[0].startswith("another fit the search found explains the tracks almost as well")
    assert "+2.4 noise variances" in lines[0] and "l1 17 deg, l2 12 deg" in lines[0]
    assert "(2 such fits in diagnostics.competing_fits)" in lines[0]
    assert "iteration limit" in lines[1]
    assert "such fits" not in caveats(_result(competing_fits=competing[:1]))[0]
    assert caveats(_result(competing_fits=[])) == []


def test_a_failed_result_has_no_caveats_only_its_message():
    failed = replace(_result(), status="failed", message="no initialization")
    assert caveats(failed) == []


def test_reconstruct_warns_of_the_tracks_it_moved(tmp_path):
    """End to end: two tracks labelled with the wrong link are moved back, and the command says so."""
    from click.testing import CliRunner

    from artsfm.cli import main
    from artsfm.simulate import write_scene

    scene = simulate_scene(SceneConfig(n_links=3, mislabel_fraction=0.05, n_frames=12), 0)
    paths = write_scene(scene, tmp_path)
    try:
        runner = CliRunner(mix_stderr=False)
    except TypeError:  # click >= 8.2 keeps stderr apart without it
        runner = CliRunner()
    out = runner.invoke(main, ["reconstruct", str(paths["observations.csv"]), "--camera", str(paths["camera.json"]),
                               "--model", str(paths["model.json"]), "-o", str(tmp_path / "result.json")],
                        catch_exceptions=False)
    assert out.exit_code == 0, out.stderr
    warnings = [line for line in out.stderr.splitlines() if line.startswith("warning:")]
    assert warnings == ["warning: 2 track(s) fit another link than their label and were moved to it: "
                        "16 (link2 -> link1), 34 (link1 -> link2)"]
