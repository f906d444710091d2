"""The closed-form starts of the bundle adjustment (artsfm.estimate.initialize)."""

import numpy as np

from artsfm.estimate.bundle import reconstruct_ba
from artsfm.estimate.crb import cramer_rao
from artsfm.estimate.initialize import MirrorStarts
from artsfm.evaluate import evaluate
from artsfm.simulate import SceneConfig, simulate_scene

# 40% of the observations missing: each link's rigid reconstruction alone is degrees off in
# every frame (seed 13: 2-3 deg on the base, 4-9 deg on the children with either image)
MISSING40 = SceneConfig(n_links=3, noise_px=1.0, missing_fraction=0.4)


def _angle_rmse_deg(result, scene) -> float:
    ev = evaluate(result, scene.truth)
    errors = []
    for j in scene.tree.joints:
        joint = ev.joint(scene.tree.names[j])
        sign = -1.0 if joint.flipped else 1.0
        errors.append(sign * result.angles[1:, j] - scene.truth.angles[1:, j])
    return float(np.degrees(np.sqrt(np.mean(np.concatenate(errors) ** 2))))


def test_top_down_starts_take_every_image_of_the_base():
    scene = simulate_scene(MISSING40, seed=13)
    starts = MirrorStarts(scene.observations, scene.camera, scene.tree)
    # one image of the base has no rigid adjustment (its cost is inf) but its rotations
    assert np.isinf(starts.candidates.cost[:, 0]).sum() == 1
    top_down = starts.top_down_starts()
    labels = {r.diagnostics["method"].split("top-down")[0] for r in top_down if r.ok}
    assert labels == {"closed-form, rigid links (base image 1, ", "closed-form, rigid links (base image 2, "}
    # every link but the base was fitted through its joint
    assert all(r.diagnostics["joint_fits"] == ["link1", "link2"] for r in top_down if r.ok)


def test_a_top_down_start_finds_the_basin_the_links_own_motions_miss():
    # without the top-down starts this seed ended 8.6x the bound away, joint 1's axis 14 deg off
    scene = simulate_scene(MISSING40, seed=13)
    result = reconstruct_ba(scene.observations, scene.camera, scene.tree)
    assert result.ok, result.message
    assert "top-down" in result.diagnostics["initialization"]
    bound = cramer_rao(scene.truth, scene.observations, scene.camera, scene.tree, 1.0)
    assert _angle_rmse_deg(result, scene) < 1.5 * bound.angle_rmse_deg  # 0.85x the bound
