"""Levenberg-Marquardt on a function that returns its residuals and Jacobian together."""

from __future__ import annotations

from typing import Callable

import numpy as np
from scipy.optimize import OptimizeResult, least_squares


def levenberg_marquardt(residuals_and_jacobian: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
                        x0, max_nfev: int) -> OptimizeResult:
    """scipy's MINPACK Levenberg-Marquardt, evaluating residuals and Jacobian in one call.

    MINPACK asks for the Jacobian at the point whose residuals it just computed, so the last
    evaluation is kept rather than computed twice.
    """
    last: dict = {}

    def evaluate(x):
        if last.get("x") is None or not np.array_equal(last["x"], x):
            last["x"] = np.array(x, copy=True)
            last["r"], last["j"] = residuals_and_jacobian(x)
        return last

    return least_squares(lambda x: evaluate(x)["r"], np.asarray(x0, dtype=np.float64),
                         jac=lambda x: evaluate(x)["j"], method="lm", max_nfev=max_nfev, x_scale="jac")
