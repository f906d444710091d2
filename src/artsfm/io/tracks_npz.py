"""Point tracks from dense point trackers (CoTracker, TAPIR, ...) in their array form, as .npz.

Keys (others are ignored):

- ``tracks``: (frames, points, 2) pixel positions ``(u, v)``, OpenCV convention (integer values at
  pixel centres; CoTracker and TAPIR use it). CoTracker's batch axis is accepted: (1, frames,
  points, 2).
- ``visibility``: (frames, points) bool, True where the point is visible; (1, frames, points) with
  the batch axis. Integer 0/1 arrays are accepted too. Positions of invisible points are ignored
  (trackers keep predicting them); visible positions must be finite.
- ``labels`` (optional): (points,) link name of each point, strings or integers. Integers are
  looked up in ``link_names`` if given, else become their decimal text; -1 and the empty string
  mean unknown.
- ``frames`` (optional): (frames,) distinct integer frame indices >= 0; default 0, 1, 2, ...

Track ids are the point index as text ("0", "1", ...). Points that are never visible are left
out (as in observations.csv, a track without observations does not exist).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..observations import Observations

_INT64_MAX = 2**63 - 1


def read_tracks_npz(path, *, link_names: Sequence[str] | Mapping | None = None) -> Observations:
    """Read point tracks from a .npz file (see the module docstring for the keys).

    link_names: names of integer labels — a sequence (label i is ``link_names[i]``) or a mapping
        from label (int or str) to name; a label it does not cover is an error.

    Returns Observations with rows frame by frame (in the order of the file's frames), points in
    index order, and tracks in point order. Raises InputError naming the file, the key (and the
    index of a bad value) and the problem.
    """
    source = str(path)
    arrays = _load(path, source)
    if "tracks" not in arrays:
        found = ", ".join(sorted(arrays)) or "none"
        raise InputError(source, None, f"missing key 'tracks' (frames, points, 2); the file has the keys {found}")
    if "visibility" not in arrays:
        raise InputError(source, None, "missing key 'visibility' (frames, points) bool")
    tracks = arrays["tracks"]
    batched = tracks.ndim == 4
    if batched:
        if tracks.shape[0] != 1:
            raise InputError(source, "tracks", f"has shape {tracks.shape}; a batch axis (CoTracker's "
                             "(batch, frames, points, 2)) must hold one video, so batch size 1")
        tracks = tracks[0]
    if tracks.ndim != 3 or tracks.shape[2] != 2:
        raise InputError(source, "tracks", f"has shape {tracks.shape}; needs (frames, points, 2) "
                         "or (1, frames, points, 2)")
    if not (np.issubdtype(tracks.dtype, np.floating) or np.issubdtype(tracks.dtype, np.integer)):
        raise InputError(source, "tracks", f"has dtype {tracks.dtype}; needs real numbers (pixels)")
    n_frames, n_points = tracks.shape[:2]
    visible = _visibility(arrays["visibility"], (n_frames, n_points), batched, source)
    frames = _frames(arrays.get("frames"), n_frames, source)
    labels = _labels(arrays.get("labels"), n_points, link_names, source)

    uv = tracks.astype(np.float64)
    bad = visible & ~np.all(np.isfinite(uv), axis=-1)
    if np.any(bad):
        f, p = (int(x) for x in np.argwhere(bad)[0])
        at = f"[0, {f}, {p}]" if batched else f"[{f}, {p}]"
        value = tracks[f, p]
        raise InputError(
            source, f"tracks{at}",
            f"frame {frames[f]}, point {p} is marked visible but its position is {value.tolist()}; "
            f"visible positions must be finite ({int(bad.sum())} such entries)",
        )
    if not np.any(visible):
        raise InputError(source, "visibility", f"no point is visible in any of the {n_frames} frames; "
                                               "needs observations")
    seen = np.nonzero(visible.any(axis=0))[0]
    track_of_point = np.full(n_points, -1, dtype=np.int64)
    track_of_point[seen] = np.arange(len(seen))
    fi, pi = np.nonzero(visible)
    return Observations(
        frame=frames[fi],
        track=track_of_point[pi],
        uv=uv[fi, pi],
        track_ids=tuple(str(int(p)) for p in seen),
        track_links=tuple(labels[p] for p in seen),
    )


def write_tracks_npz(path, obs: Observations, *, labels: bool = True) -> None:
    """Write ``obs`` as tracks.npz (``tracks``, ``visibility``, ``frames`` and, with ``labels``,
    string ``labels``; '' for unknown), the inverse of :func:`read_tracks_npz` up to track ids,
    which become the point index. Atomic: written to a temporary file that is then renamed.
    """
    import os
    import secrets

    frames, uv = obs.dense()
    visible = np.all(np.isfinite(uv), axis=-1)
    doc = {"tracks": np.where(visible[..., None], uv, 0.0), "visibility": visible,
           "frames": frames.astype(np.int64)}
    if labels:
        doc["labels"] = np.array(["" if l is None else l for l in obs.track_links], dtype=str)
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(6)}.tmp")
    try:
        with open(tmp, "xb") as f:
            np.savez(f, **doc)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _load(path, source: str) -> dict[str, np.ndarray]:
    """Every array of the .npz file by key; InputError for anything that is not a readable .npz."""
    p = Path(path)
    if p.is_dir():
        raise InputError(source, None, "is a directory; needs a .npz file")
    if not p.exists():
        raise InputError(source, None, "file not found")
    try:
        data = np.load(p, allow_pickle=False)
    except Exception as e:  # OSError, ValueError (pickle, bad header), EOFError, BadZipFile, ...
        raise InputError(source, None, f"not a readable .npz file (numpy.savez): {_reason(e)}") from None
    if not isinstance(data, np.lib.npyio.NpzFile):
        raise InputError(source, None, "is a single .npy array; needs a .npz archive with the keys "
                                       "'tracks' and 'visibility' (numpy.savez)")
    out = {}
    with data:
        for key in data.files:
            try:
                out[key] = np.asarray(data[key])
            except ValueError as e:
                if "allow_pickle" in str(e) or "Object arrays" in str(e):
                    raise InputError(source, key, "is stored as Python objects (pickle), which is not "
                                     "read for safety; save it as a numeric or fixed-width string "
                                     "array, e.g. np.array(labels, dtype=str)") from None
                raise InputError(source, key, f"cannot be read: {_reason(e)}") from None
            except Exception as e:  # corrupt member: zlib.error, EOFError, BadZipFile, MemoryError ...
                raise InputError(source, key, f"cannot be read: {_reason(e)}") from None
    return out


def _reason(e: BaseException) -> str:
    text = " ".join(str(e).split())
    return (text[:200] + "...") if len(text) > 200 else (text or type(e).__name__)


def _visibility(vis: np.ndarray, shape: tuple[int, int], batched: bool, source: str) -> np.ndarray:
    if vis.ndim == 3 and vis.shape[0] == 1:
        vis = vis[0]
    if vis.shape != shape:
        want = f"({shape[0]}, {shape[1]})" + (f" or (1, {shape[0]}, {shape[1]})" if batched else "")
        raise InputError(source, "visibility", f"has shape {vis.shape}; needs {want}, one flag per "
                                               "frame and point of 'tracks'")
    if vis.dtype == np.bool_:
        return vis.copy()
    if np.issubdtype(vis.dtype, np.integer):
        if np.all((vis == 0) | (vis == 1)):
            return vis.astype(bool)
        raise InputError(source, "visibility", "holds integers other than 0 and 1; needs bool (True = visible)")
    hint = " (threshold it, e.g. visibility > 0.5)" if np.issubdtype(vis.dtype, np.floating) else ""
    raise InputError(source, "visibility", f"has dtype {vis.dtype}; needs bool{hint}")


def _frames(frames: np.ndarray | None, n_frames: int, source: str) -> np.ndarray:
    if frames is None:
        return np.arange(n_frames, dtype=np.int64)
    if frames.shape != (n_frames,):
        raise InputError(source, "frames", f"has shape {frames.shape}; needs ({n_frames},), one index per "
                                           "frame of 'tracks'")
    if not np.issubdtype(frames.dtype, np.integer):
        raise InputError(source, "frames", f"has dtype {frames.dtype}; needs integers")
    if n_frames and np.issubdtype(frames.dtype, np.unsignedinteger) and int(frames.max()) > _INT64_MAX:
        raise InputError(source, "frames", "holds an index that is too large; needs integers below 2**63")
    out = frames.astype(np.int64)
    if np.any(out < 0):
        k = int(np.argmax(out < 0))
        raise InputError(source, f"frames[{k}]", f"is {out[k]}; frame indices must be >= 0")
    unique, counts = np.unique(out, return_counts=True)
    if np.any(counts > 1):
        f = int(unique[np.argmax(counts > 1)])
        where = np.nonzero(out == f)[0][:2].tolist()
        raise InputError(source, "frames", f"frame {f} appears twice (at {where[0]} and {where[1]}); "
                                           "frame indices must be distinct")
    return out


def _labels(labels: np.ndarray | None, n_points: int, link_names, source: str) -> list[str | None]:
    if labels is None:
        return [None] * n_points
    if labels.shape != (n_points,):
        raise InputError(source, "labels", f"has shape {labels.shape}; needs ({n_points},), one per point")
    names = _name_table(link_names)
    kind = labels.dtype.kind
    if kind in "US":
        out: list[str | None] = []
        for k, value in enumerate(labels.tolist()):
            if isinstance(value, bytes):
                try:
                    value = value.decode("utf-8")
                except UnicodeDecodeError:
                    raise InputError(source, f"labels[{k}]", "is not valid UTF-8 text") from None
            value = value.strip()
            if not value:
                out.append(None)
            elif names is None:
                out.append(value)
            else:
                out.append(_lookup(names, value, k, source))
        return out
    if kind in "iu":
        out = []
        for k, value in enumerate(labels.tolist()):
            if value == -1:
                out.append(None)
            elif value < 0:
                raise InputError(source, f"labels[{k}]", f"is {value}; integer labels must be >= 0 (-1 = unknown)")
            elif names is None:
                out.append(str(value))
            else:
                out.append(_lookup(names, value, k, source))
        return out
    raise InputError(source, "labels", f"has dtype {labels.dtype}; needs link names (strings) or "
                                       "integer labels")


def _name_table(link_names) -> dict | None:
    if link_names is None:
        return None
    if isinstance(link_names, Mapping):
        table = {}
        for key, name in link_names.items():
            table[key if isinstance(key, str) else int(key)] = str(name)
        return table
    if isinstance(link_names, str):
        raise TypeError("link_names must be a sequence of names or a mapping, not one string")
    return {i: str(name) for i, name in enumerate(link_names)}


def _lookup(names: dict, value, k: int, source: str) -> str:
    """The name of a label; integers and their decimal text are the same label."""
    name = names.get(value)
    if name is None and isinstance(value, int):
        name = names.get(str(value))
    if name is None and isinstance(value, str) and value.isascii() and value.lstrip("-").isdigit():
        name = names.get(int(value))
    if name is None:
        raise InputError(source, f"labels[{k}]", f"label {value!r} has no name in link_names "
                                                 f"(which names {sorted(map(str, names))})")
    return name
