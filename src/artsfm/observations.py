"""Point tracks seen by one camera: which track is where in which frame, and on which link."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Observations:
    """One row per observation, tracks referred to by index into ``track_ids``.

    frame: (n,) int64 frame index of each observation
    track: (n,) int64 index into ``track_ids``
    uv: (n, 2) float64 pixel position (OpenCV convention)
    track_ids: identifier string of each track
    track_links: link name of each track, or None where unknown
    """

    frame: np.ndarray
    track: np.ndarray
    uv: np.ndarray
    track_ids: tuple[str, ...]
    track_links: tuple[str | None, ...]

    @property
    def frames(self) -> np.ndarray:
        """Sorted distinct frame indices, (F,)."""
        return np.unique(self.frame)

    @property
    def link_names(self) -> tuple[str, ...]:
        """Distinct link labels in order of first appearance."""
        return tuple(dict.fromkeys(l for l in self.track_links if l is not None))

    def tracks_on(self, link: str) -> np.ndarray:
        """Indices of the tracks labelled with ``link``, (k,)."""
        return np.array([i for i, l in enumerate(self.track_links) if l == link], dtype=np.int64)

    def subset(self, keep) -> "Observations":
        """The observation rows ``keep`` (n,) bool (or indices); every track kept (those without
        rows are not seen)."""
        return Observations(self.frame[keep], self.track[keep], self.uv[keep], self.track_ids, self.track_links)

    def dense(self) -> tuple[np.ndarray, np.ndarray]:
        """Frames (F,) and pixel positions (F, P, 2) with NaN where a track is not observed."""
        frames = self.frames
        uv = np.full((len(frames), len(self.track_ids), 2), np.nan)
        uv[np.searchsorted(frames, self.frame), self.track] = self.uv
        return frames, uv

    @classmethod
    def from_dense(cls, frames, uv, track_ids, track_links) -> "Observations":
        """Inverse of :meth:`dense`: frames (F,), uv (F, P, 2) with NaN for missing."""
        uv = np.asarray(uv, dtype=np.float64)
        fi, ti = np.nonzero(np.all(np.isfinite(uv), axis=-1))
        return cls(
            frame=np.asarray(frames, dtype=np.int64)[fi],
            track=ti.astype(np.int64),
            uv=uv[fi, ti],
            track_ids=tuple(track_ids),
            track_links=tuple(track_links),
        )
