"""What a user should doubt in a result: the checks its diagnostics hold, in words.

A result can be the best the estimator found and still be wrong: the joints may hold the links
where their tracks disagree (a wrong minimum, or a tree, joint type or labels that do not fit
the object), the adjustment may have stopped before its minimum, or much of the data may have
been left out. The numbers are in ``result.diagnostics``; :func:`caveats` says which of them call
the result into question, for the command line and the report to show.
"""

from __future__ import annotations

from .estimate.model_check import FREE_LINKS_P
from .result import Result

# More than this fraction of the observations rejected as outliers is worth a look at the tracks.
MANY_OUTLIERS = 0.10


def caveats(result: Result) -> list[str]:
    """Sentences, most serious first, on what in ``result`` is doubtful (empty: nothing is)."""
    if not result.ok:
        return []
    d = result.diagnostics
    out = []
    test = d.get("free_links_test") or {}
    if test.get("p_value") is not None and test["p_value"] < FREE_LINKS_P:
        out.append(f"the joints do not fit the tracks as well as free links do (free-links test p = "
                   f"{test['p_value']:.2g}, {test['dof']} degrees of freedom): the fit may be in a wrong "
                   "minimum, or the model (tree, revolute joints) or the track labels may not fit the object")
    competing = d.get("competing_fits") or []
    if competing:
        fit = competing[0]
        joints = ", ".join(f"{name} {deg:.0f} deg" for name, deg in fit["angle_rms_difference_deg"].items())
        more = f" ({len(competing)} such fits in diagnostics.competing_fits)" if len(competing) > 1 else ""
        out.append(f"another fit the search found explains the tracks almost as well (its cost "
                   f"{fit['chi2_above']:+.1f} noise variances from this one's) with other joint angles (RMS "
                   f"differences: {joints}){more}: the tracks hardly decide between them, and the standard "
                   "deviations describe this fit's basin only")
    if d.get("converged") is False:
        out.append(f"the adjustment stopped at its iteration limit before its minimum ({d.get('iterations')} "
                   "iterations in all); the estimates and their standard deviations are approximate")
    inliers, outliers = d.get("inlier_observations"), d.get("outlier_observations", 0)
    if inliers and outliers > MANY_OUTLIERS * (inliers + outliers):
        out.append(f"{outliers} of {inliers + outliers} observations ({100.0 * outliers / (inliers + outliers):.0f}%) "
                   "were rejected as outliers: check the tracker on the frames of diagnostics.outlier_observation_ids")
    moved = d.get("relabelled_tracks") or []
    if moved:
        listed = ", ".join(f"{m['track']} ({m['from']} -> {m['to']})" for m in moved[:5])
        more = f" and {len(moved) - 5} more" if len(moved) > 5 else ""
        out.append(f"{len(moved)} track(s) fit another link than their label and were moved to it: {listed}{more}")
    return out
