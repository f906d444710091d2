"""Is an articulated fit as good as the tracks allow? A likelihood-ratio test against free links.

Each link moving rigidly on its own (6 numbers per frame, a scale of its own) contains the
articulated model, so at the maximum-likelihood fit the drop of the squared reprojection
error when the links are freed, divided by the noise variance, is chi-square distributed with
the difference of the parameter counts (Wilks). A fit in a wrong basin leaves much more: the
joints hold the links in poses their tracks do not agree with, and the free links move away.
The relaxation starts from the fit itself, link by link, so it needs no start of its own, and
the noise variance comes from the free links' residuals, which know nothing of the joints.

The test is only defined where every free link is determined alone: a link needs
``MIN_TRACKS`` tracks with points, and a frame is freed for it only where it has
``MIN_FRAME_OBSERVATIONS`` observations (its pose stays the articulated one elsewhere).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.stats import chi2
from scipy.stats import f as f_dist

from .bundle_model import ONE_LINK, Layout, State, residuals
from .bundle_solver import Observed, Problem, levenberg_marquardt

MIN_TRACKS = 4
MIN_FRAME_OBSERVATIONS = 4
ITERATIONS = 20
# A fit whose test has a lower p-value is taken for a wrong basin (:mod:`.bundle`) and reported
# as doubtful (:mod:`artsfm.caveats`).
FREE_LINKS_P = 1e-3
# A fit whose residuals' RMS is below this (px) is exact to the precision of the arithmetic (no
# tracker measures to a millionth of a pixel): the test has no noise to measure it against.
EXACT_NOISE_PX = 1e-6


@dataclass(frozen=True)
class FreeLinksTest:
    """statistic: (RSS articulated - RSS free links) / sigma^2 of the free links; dof: the
    parameters the free links add; p_value: of the statistic under chi-square(dof);
    residual_dof: the residuals less the free links' parameters, the degrees of freedom of
    sigma^2; None everywhere with ``reason`` where the test is not defined."""

    statistic: float | None
    dof: int | None
    p_value: float | None
    reason: str | None = None
    residual_dof: int | None = None

    def as_dict(self) -> dict:
        return {"statistic": self.statistic, "dof": self.dof, "p_value": self.p_value, "reason": self.reason,
                "residual_dof": self.residual_dof}


def free_links_test(state: State, layout: Layout, observed: Observed) -> FreeLinksTest:
    """The test (module docstring) of a converged least-squares fit ``state`` of ``observed``
    (the inliers it was fitted to) under ``layout``."""
    tree = layout.tree
    r = residuals(state, tree, observed.tuple, observed.whiten)
    rss_articulated = float(np.sum(r**2))
    if rss_articulated < EXACT_NOISE_PX**2 * r.size:
        # its sigma would be that of rounding, and the statistic the rounding's (a noise-free
        # 5-link tree: p 0.013 and 1e-35 for two fits exact to 1e-13 px)
        return FreeLinksTest(None, None, None, f"the fit is exact (residual RMS {np.sqrt(rss_articulated / r.size):.2g} px, "
                                               f"below {EXACT_NOISE_PX:g}): there is no noise to test it against")
    n_articulated = layout.n_params
    poses = state.cam_from_ref_link(tree)  # (F, L, 4, 4)
    rss_free, n_free = 0.0, 0
    for link in range(len(tree)):
        mine = observed.link == link
        points = np.zeros(len(layout.free_points), bool)
        points[observed.track[mine]] = True
        points &= layout.free_points
        if points.sum() < MIN_TRACKS:
            return FreeLinksTest(None, None, None, f"link '{tree.names[link]}' has {int(points.sum())} tracks with "
                                                   f"points; a free link needs {MIN_TRACKS}")
        counts = np.bincount(observed.frame[mine], minlength=len(layout.free_frames))
        frames = layout.free_frames & (counts >= MIN_FRAME_OBSERVATIONS)
        one = replace(observed.subset(mine), link=np.zeros(int(mine.sum()), np.int64))
        start = State(poses[:, link, :3, :3], poses[:, link, :3, 3], np.zeros((len(poses), 1)),
                      np.array([[0.0, 0.0, 1.0]]), np.zeros((1, 3)), state.xyz)
        free = Layout(ONE_LINK, frames, np.zeros(1, bool), points)
        depth = float(np.exp(np.mean(np.log(state.xyz[points, 2]))))
        sol = levenberg_marquardt(Problem(free, one, None, depth), start, ITERATIONS)
        r_link = residuals(sol.state, ONE_LINK, one.tuple, one.whiten)
        rss_free += float(np.sum(r_link**2))
        n_free += free.n_params
    n_res = r.size
    dof = n_free - n_articulated
    if dof < 1 or n_res <= n_free:
        return FreeLinksTest(None, None, None, f"{n_res} residuals leave the free links ({n_free} parameters) "
                                               f"no more freedom than the articulated model ({n_articulated})")
    sigma2 = rss_free / (n_res - n_free)
    statistic = max(rss_articulated - rss_free, 0.0) / sigma2
    return FreeLinksTest(float(statistic), int(dof), float(chi2.sf(statistic, dof)), residual_dof=int(n_res - n_free))


def f_p_value(test: dict) -> float:
    """The p-value of a free-links test's statistic (``FreeLinksTest.as_dict``) under F(dof,
    residual dof): the chi-square's, with the variance of the free links' noise estimate
    counted (its residual degrees of freedom); 1 where the test was not made."""
    if test.get("p_value") is None or not test.get("residual_dof"):
        return 1.0
    return float(f_dist.sf(test["statistic"] / test["dof"], test["dof"], test["residual_dof"]))
