"""How well do two frames determine one link's rotation on the paper's protocol?

Compares, per link, the polished OpenCV 5-point rotation (what the paper's structure step starts
from and, over two frames, cannot improve on: the joint adds no constraint) with a gold-standard
two-view bundle adjustment of that link alone (rotation, translation direction and every
point's depth, reprojection error in both frames), started from the 5-point estimate and from
the truth. Prints the rotation errors in degrees.

    python benchmarks/two_view_limit.py --seeds 12
"""

from __future__ import annotations

import argparse

import numpy as np
from scipy.optimize import least_squares

from artsfm.estimate.init import per_link_motions
from artsfm.geometry import so3
from artsfm.simulate import simulate_paper


def gold_standard(rays_a, rays_b, rotation, direction, baseline, depth0):
    """Two-view bundle adjustment of one rigid link: rotation, translation direction, depths."""
    def residual(x):
        rot = so3.exp(x[:3]) @ rotation
        t = direction + x[3:6]
        t = t / np.linalg.norm(t) * baseline
        pts = rays_a * x[6:, None]
        moved = pts @ rot.T + t
        return np.concatenate([(pts[:, :2] / pts[:, 2:] - rays_a[:, :2]).ravel(),
                               (moved[:, :2] / moved[:, 2:] - rays_b[:, :2]).ravel()])

    fit = least_squares(residual, np.concatenate([np.zeros(6), depth0]))
    return so3.exp(fit.x[:3]) @ rotation, fit.cost


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=12)
    args = parser.parse_args(argv)
    rows = []
    for seed in range(args.seeds):
        scene = simulate_paper(seed)
        truth, tree = scene.truth, scene.tree
        frames, uv = scene.observations.dense()
        rays = scene.camera.rays_from_pixels(uv)
        track_link = tree.link_indices(scene.observations.track_links)
        motions = per_link_motions(rays, track_link, len(tree), 0, 3.0 / scene.camera.pixel_scale)
        poses = truth.link_poses()
        for link in range(len(tree)):
            sel = (track_link == link) & np.isfinite(rays[1, :, 0])
            rot_true, t_true = poses[1, link, :3, :3], poses[1, link, :3, 3]
            depth_true = truth.points[[truth.point_tracks.index(t) for t in np.array(scene.observations.track_ids)[sel]], 2]
            five = motions.rotation[1, link]
            gold, cost = gold_standard(rays[0, sel], rays[1, sel], five, motions.translation[1, link],
                                       np.linalg.norm(t_true), np.full(sel.sum(), 3.5))
            gold_t, cost_t = gold_standard(rays[0, sel], rays[1, sel], rot_true, t_true / np.linalg.norm(t_true),
                                           np.linalg.norm(t_true), depth_true)
            err = [np.degrees(np.linalg.norm(so3.log(r.T @ rot_true))) for r in (five, gold, gold_t)]
            rows.append(err + [cost / cost_t])
    rows = np.array(rows)
    print("| estimate | rotation error median (deg) | mean | max |")
    print("|---|---|---|---|")
    for k, name in enumerate(["5-point, polished", "two-view BA from the 5-point", "two-view BA from the truth"]):
        print(f"| {name} | {np.median(rows[:, k]):.2f} | {rows[:, k].mean():.2f} | {rows[:, k].max():.2f} |")
    worse = np.mean(rows[:, 3] < 1.0 - 1e-9)
    print(f"\nIn {100 * worse:.0f}% of the {len(rows)} links the start from the 5-point estimate ends at a lower "
          "reprojection cost than the start from the truth: the data prefer the wrong rotation.")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
