"""Pinhole camera with OpenCV distortion: projection and undistortion to normalized coordinates.

Camera frame as in OpenCV: x right, y down, z forward. Pixels: u right, v down, (0, 0) at the
centre of the top-left pixel.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

VALID_DISTORTION_LENGTHS = (0, 4, 5, 8, 12, 14)


@dataclass(frozen=True)
class Camera:
    """Intrinsics of a calibrated camera; ``distortion`` in OpenCV order (k1, k2, p1, p2[, k3, ...])."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, ...] = field(default_factory=tuple)

    def __post_init__(self):
        if not (self.fx > 0 and self.fy > 0):
            raise ValueError(f"fx and fy must be > 0, got fx={self.fx}, fy={self.fy}")
        if len(self.distortion) not in VALID_DISTORTION_LENGTHS:
            raise ValueError(
                f"distortion must have 4, 5, 8, 12 or 14 values, got {len(self.distortion)}"
            )

    @property
    def matrix(self) -> np.ndarray:
        """The 3x3 intrinsic matrix K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def has_distortion(self) -> bool:
        return any(d != 0.0 for d in self.distortion)

    @property
    def pixel_scale(self) -> float:
        """Pixels per unit of normalized image coordinate (geometric mean of fx and fy)."""
        return float(np.sqrt(self.fx * self.fy))

    def project(self, points_cam) -> np.ndarray:
        """Pixel positions of camera-frame points.

        points_cam: (..., 3) -> (..., 2). Points at or behind the camera give NaN.
        """
        p = np.asarray(points_cam, dtype=np.float64)
        z = p[..., 2]
        with np.errstate(invalid="ignore", divide="ignore"):
            xy = np.where((z > 0.0)[..., None], p[..., :2] / z[..., None], np.nan)
        return self.pixels_from_normalized(xy)

    def pixels_from_normalized(self, xy) -> np.ndarray:
        """Apply distortion and intrinsics to normalized coordinates. xy: (..., 2) -> (..., 2)."""
        xy = np.asarray(xy, dtype=np.float64)
        if self.has_distortion:
            flat = xy.reshape(-1, 2)
            ok = np.all(np.isfinite(flat), axis=1)
            out = np.full_like(flat, np.nan)
            if np.any(ok):
                pts = np.concatenate([flat[ok], np.ones((ok.sum(), 1))], axis=1)
                uv, _ = cv2.projectPoints(
                    pts.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), self.matrix,
                    np.asarray(self.distortion, dtype=np.float64),
                )
                out[ok] = uv.reshape(-1, 2)
            return out.reshape(xy.shape)
        return np.stack([self.fx * xy[..., 0] + self.cx, self.fy * xy[..., 1] + self.cy], axis=-1)

    def pixels_from_normalized_jacobian(self, xy) -> np.ndarray:
        """(n, 2, 2) Jacobian of the pixel position by the normalized coordinates at xy (n, 2):
        the whitening of normalized residuals into pixels (central differences through the
        distortion model, whose derivative OpenCV gives only by the 3D point)."""
        xy = np.asarray(xy, dtype=np.float64)
        if not self.has_distortion:
            return np.broadcast_to(np.diag([self.fx, self.fy]), (len(xy), 2, 2)).copy()
        h = 1e-6
        cols = []
        for k in range(2):
            step = np.zeros(2)
            step[k] = h
            cols.append((self.pixels_from_normalized(xy + step) - self.pixels_from_normalized(xy - step)) / (2 * h))
        return np.stack(cols, axis=-1)

    def normalized_from_pixels(self, uv) -> np.ndarray:
        """Undistorted normalized coordinates (x/z, y/z) of pixel positions. uv: (..., 2) -> (..., 2)."""
        uv = np.asarray(uv, dtype=np.float64)
        if not self.has_distortion:
            return np.stack([(uv[..., 0] - self.cx) / self.fx, (uv[..., 1] - self.cy) / self.fy], axis=-1)
        flat = uv.reshape(-1, 2)
        ok = np.all(np.isfinite(flat), axis=1)
        out = np.full_like(flat, np.nan)
        if np.any(ok):
            criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
            # OpenCV 4 has the iterated form as undistortPointsIter; OpenCV 5 dropped it and takes
            # the criteria in undistortPoints itself
            undistort = getattr(cv2, "undistortPointsIter", cv2.undistortPoints)
            und = undistort(
                flat[ok].reshape(-1, 1, 2), self.matrix, np.asarray(self.distortion, dtype=np.float64),
                R=None, P=None, criteria=criteria,
            )
            out[ok] = und.reshape(-1, 2)
        return out.reshape(uv.shape)

    def rays_from_pixels(self, uv) -> np.ndarray:
        """Homogeneous normalized rays (x/z, y/z, 1) of pixel positions. uv: (..., 2) -> (..., 3)."""
        xy = self.normalized_from_pixels(uv)
        return np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], axis=-1)
