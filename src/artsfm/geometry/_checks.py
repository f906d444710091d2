"""Shape checks at the API edge of the geometry functions."""

from __future__ import annotations

import numpy as np


def as_batch(x, trailing: tuple[int, ...], name: str) -> np.ndarray:
    """Return ``x`` as float64 and check that its trailing axes are ``trailing``."""
    arr = x if type(x) is np.ndarray and x.dtype == np.float64 else np.asarray(x, dtype=np.float64)
    if arr.shape[arr.ndim - len(trailing):] != trailing or arr.ndim < len(trailing):
        want = "(..., " + ", ".join(map(str, trailing)) + ")"
        raise ValueError(f"{name} must have shape {want}, got {arr.shape}")
    return arr
