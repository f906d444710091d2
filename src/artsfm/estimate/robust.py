"""Robust loss, noise scale and outlier decisions for reprojection residuals in pixels."""

from __future__ import annotations

import numpy as np

# 99.9% quantile of the chi distribution with 2 degrees of freedom, sqrt(13.82): with clean
# Gaussian noise one observation in a thousand is wrongly rejected
CHI_2DOF_999 = 3.717
# Median of the length of a 2D Gaussian residual, in units of its per-coordinate sigma (Rayleigh).
RAYLEIGH_MEDIAN = float(np.sqrt(2.0 * np.log(2.0)))
# Below this (pixels) a noise estimate is rounding, not noise
MIN_SCALE_PX = 1e-3
# Cauchy scale for 95% efficiency at the Gaussian
CAUCHY_C = 2.3849


def noise_scale(residuals) -> float:
    """Robust per-coordinate standard deviation of (n, 2) residuals (median absolute deviation)."""
    r = np.asarray(residuals, dtype=np.float64).ravel()
    r = r[np.isfinite(r)]
    return float(1.4826 * np.median(np.abs(r))) if r.size else float("nan")


def cauchy(squared_norm, scale):
    """Cauchy loss rho(s) = c^2 log(1 + s / c^2) of squared residual norms and its weight rho'(s).

    squared_norm: (n,) |e|^2; scale: per-coordinate noise sigma -> rho (n,), weight (n,)
    """
    c2 = (CAUCHY_C * max(scale, MIN_SCALE_PX)) ** 2
    return c2 * np.log1p(squared_norm / c2), 1.0 / (1.0 + squared_norm / c2)


def outlier_observations(residuals, scale) -> np.ndarray:
    """(n,) bool: residual length beyond the 99.9% quantile of Gaussian noise of ``scale``."""
    return np.linalg.norm(residuals, axis=-1) > CHI_2DOF_999 * max(scale, MIN_SCALE_PX)


def outlier_tracks(track, outliers, n_tracks: int, fraction: float = 0.5) -> np.ndarray:
    """(n_tracks,) bool: tracks with more than ``fraction`` of their observations outliers."""
    seen = np.bincount(track, minlength=n_tracks)
    bad = np.bincount(track, weights=outliers.astype(float), minlength=n_tracks)
    return (seen > 0) & (bad > fraction * seen)


# E[r^2 | r < c sigma] / (2 sigma^2) for the length r of 2-D Gaussian residuals, c = CHI_2DOF_999:
# the bias of a noise estimate from the residuals within the outlier test
_TRUNCATED_SECOND_MOMENT = (1.0 - np.exp(-0.5 * CHI_2DOF_999**2) * (1.0 + 0.5 * CHI_2DOF_999**2)) / (
    1.0 - np.exp(-0.5 * CHI_2DOF_999**2))


def inlier_scale(residuals, iterations: int = 10) -> float:
    """Per-coordinate noise sigma of (n, 2) residuals of which some are gross outliers.

    The median absolute deviation of all coordinates grows with the outliers (by ~15% at 10%
    of them) and an outlier test at that scale keeps bad observations; here the first value,
    from the median residual length (Rayleigh: sigma sqrt(2 ln 2)), is refined to the RMS of
    the lengths within the outlier test, corrected for the truncation, until it settles.
    """
    norm = np.linalg.norm(np.asarray(residuals, dtype=np.float64), axis=-1).ravel()
    norm = norm[np.isfinite(norm)]
    if not norm.size:
        return float("nan")
    sigma = max(float(np.median(norm)) / RAYLEIGH_MEDIAN, MIN_SCALE_PX)
    for _ in range(iterations):
        inside = norm[norm <= CHI_2DOF_999 * sigma]
        if not inside.size:
            break
        new = max(float(np.sqrt(np.mean(inside**2) / (2.0 * _TRUNCATED_SECOND_MOMENT))), MIN_SCALE_PX)
        if abs(new - sigma) < 1e-6 * sigma:
            sigma = new
            break
        sigma = new
    return sigma
