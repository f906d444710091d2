"""observations.csv: one row per observation of a track in a frame (formats spec, version 1).

Header row with the required columns ``frame,track,u,v`` and the optional ``link``, in any order;
other columns are ignored. Lines starting with ``#`` and blank lines are skipped anywhere. Spaces
around a field are ignored. Line numbers in errors are physical lines of the file, from 1.
"""

from __future__ import annotations

import csv
import difflib
import io
import math
from array import array
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..observations import Observations
from ._common import read_text
from .atomic import atomic_open

REQUIRED_COLUMNS = ("frame", "track", "u", "v")
KNOWN_COLUMNS = ("frame", "track", "link", "u", "v")
_INT64_MAX = 2**63 - 1


@dataclass(frozen=True)
class _Columns:
    """Where each known column sits in a row; ``link`` is None when the file has no link column."""

    count: int
    frame: int
    track: int
    u: int
    v: int
    link: int | None
    header_line: int


def read_observations(path) -> Observations:
    """Read an observations.csv file.

    Returns Observations with rows in file order and tracks numbered in order of first appearance.
    A track whose link field is empty on some rows and named on others lies on the named link.
    Raises InputError naming the file, the line and the problem.
    """
    source = str(path)
    records = _records(read_text(path), source)
    first = next(records, None)
    if first is None:
        raise InputError(source, None, "the file is empty; needs a header row 'frame,track,u,v' and data rows")
    columns = _columns(*first, source)
    return _parse_rows(records, columns, source)


def write_observations(path, obs: Observations) -> None:
    """Write ``obs`` as observations.csv (columns frame,track,link,u,v; empty link = unknown).

    Floats are written with their shortest round-trip digits, so reading gives the same values.
    Track ids and link names should not start or end with spaces: the reader strips them.
    """
    # Track id and link are quoted once per track rather than once per row: writing 1e6 rows
    # through csv.writer takes seconds.
    track_cells = [
        _csv_line([track, "" if link is None else link]) for track, link in zip(obs.track_ids, obs.track_links)
    ]
    with atomic_open(path) as f:
        f.write(_csv_line(KNOWN_COLUMNS) + "\n")
        f.writelines(
            f"{frame},{track_cells[track]},{u!r},{v!r}\n"
            for frame, track, (u, v) in zip(obs.frame.tolist(), obs.track.tolist(), obs.uv.tolist())
        )


def _csv_line(fields) -> str:
    """Fields joined by commas, quoted where CSV needs it (a comma, a quote, a line break)."""
    text = io.StringIO()
    csv.writer(text, lineterminator="").writerow(fields)
    return text.getvalue()


def _records(text: str, source: str):
    """Yield (physical line number, fields) of every line that is not a comment or blank."""
    lines = text.replace("\r\n", "\n").replace("\r", "\n").split("\n")
    for number, line in enumerate(lines, start=1):
        if not line or line[0] == "#" or line.isspace():
            continue
        yield number, (_quoted_fields(line, number, source) if '"' in line else line.split(","))


def _quoted_fields(line: str, number: int, source: str) -> list[str]:
    # Comments and blank lines are recognized line by line, so a quoted field cannot hold a newline.
    if line.count('"') % 2:
        raise InputError(
            source, f"line {number}",
            "a quoted field is not closed on this line; needs the closing '\"' (fields cannot span lines)",
        )
    try:
        return next(csv.reader([line], skipinitialspace=True))
    except csv.Error as e:  # e.g. a field longer than the csv module's limit
        raise InputError(source, f"line {number}", f"cannot split the line into fields: {e}") from None


def _columns(line: int, header: list[str], source: str) -> _Columns:
    names = [h.strip() for h in header]
    for name in KNOWN_COLUMNS:
        if names.count(name) > 1:
            raise InputError(
                source, f"line {line}", f"column '{name}' appears {names.count(name)} times in the header"
            )
    missing = [c for c in REQUIRED_COLUMNS if c not in names]
    if missing:
        raise InputError(source, f"line {line}", _missing_columns_message(missing, names))
    at = {name: names.index(name) for name in KNOWN_COLUMNS if name in names}
    return _Columns(len(names), at["frame"], at["track"], at["u"], at["v"], at.get("link"), line)


def _missing_columns_message(missing: list[str], names: list[str]) -> str:
    unknown = [n for n in names if n not in KNOWN_COLUMNS]
    phrases = []
    for column in missing:
        guess = _close_name(column, unknown)
        phrases.append(f"'{column}'" + (f" (did you mean '{guess}'?)" if guess else ""))
    plural = "s" if len(missing) > 1 else ""
    return (
        f"missing required column{plural} {', '.join(phrases)}; the header has "
        f"{', '.join(repr(n) for n in names)}; needs frame, track, u, v (and optionally link)"
    )


def _close_name(column: str, candidates: list[str]) -> str | None:
    """A header name that is probably a misspelling of ``column`` (case, typo), or None."""
    for c in candidates:
        if c.lower() == column:
            return c
    lowered = {c.lower(): c for c in candidates}
    close = difflib.get_close_matches(column, list(lowered), n=1, cutoff=0.6)
    return lowered[close[0]] if close else None


def _parse_rows(records, columns: _Columns, source: str) -> Observations:
    """Read the data rows after the header into Observations; errors name the offending line."""
    frames, tracks, lines = array("q"), array("q"), array("q")
    uv = array("d")
    track_index: dict[str, int] = {}
    track_links: list[str | None] = []
    link_lines: list[int] = []  # where each track's link was first given
    for number, fields in records:
        if len(fields) != columns.count:
            raise InputError(
                source, f"line {number}",
                f"has {len(fields)} fields; needs {columns.count}, one per column of the header "
                f"(line {columns.header_line})",
            )
        frames.append(_frame(fields[columns.frame], number, source))
        uv.append(_pixel(fields[columns.u], "u", number, source))
        uv.append(_pixel(fields[columns.v], "v", number, source))
        track = fields[columns.track].strip()
        if not track:
            raise InputError(source, f"line {number}", "the track field is empty; needs a track id")
        k = track_index.get(track)
        if k is None:
            k = track_index[track] = len(track_index)
            track_links.append(None)
            link_lines.append(0)
        tracks.append(k)
        lines.append(number)
        if columns.link is not None:
            link = fields[columns.link].strip()
            if link and link != track_links[k]:
                if track_links[k] is not None:
                    raise InputError(
                        source, f"line {number}",
                        f"track '{track}' is labelled link '{link}' here but link '{track_links[k]}' "
                        f"on line {link_lines[k]}; a track lies on one link",
                    )
                track_links[k], link_lines[k] = link, number
    if not lines:
        raise InputError(
            source, None,
            f"no data rows after the header (line {columns.header_line}); needs one row per observation",
        )
    obs = Observations(
        frame=np.frombuffer(frames, dtype=np.int64).copy(),
        track=np.frombuffer(tracks, dtype=np.int64).copy(),
        uv=np.frombuffer(uv, dtype=np.float64).reshape(-1, 2).copy(),
        track_ids=tuple(track_index),
        track_links=tuple(track_links),
    )
    _check_unique_pairs(obs, np.frombuffer(lines, dtype=np.int64), source)
    return obs


def _frame(field: str, number: int, source: str) -> int:
    try:
        frame = int(field)
    except ValueError:
        raise InputError(
            source, f"line {number}", f"frame {field.strip()!r} is not an integer; needs an integer >= 0"
        ) from None
    if frame < 0:
        raise InputError(source, f"line {number}", f"frame {frame} is negative; needs an integer >= 0")
    if frame > _INT64_MAX:
        raise InputError(source, f"line {number}", f"frame {frame} is too large; needs an integer below 2**63")
    return frame


def _pixel(field: str, column: str, number: int, source: str) -> float:
    try:
        x = float(field)
    except ValueError:
        raise InputError(
            source, f"line {number}",
            f"column '{column}' is not a number: {field.strip()!r}; needs a pixel coordinate",
        ) from None
    if not math.isfinite(x):
        raise InputError(
            source, f"line {number}", f"column '{column}' is {field.strip()!r}; needs a finite pixel coordinate"
        )
    return x


def _check_unique_pairs(obs: Observations, lines: np.ndarray, source: str) -> None:
    """Raise InputError naming the first repeated (frame, track) pair and both its lines."""
    order = np.lexsort((obs.track, obs.frame))  # stable: equal pairs stay in file order
    f, t = obs.frame[order], obs.track[order]
    repeat = np.nonzero((f[1:] == f[:-1]) & (t[1:] == t[:-1]))[0] + 1
    if len(repeat) == 0:
        return
    sorted_lines = lines[order]
    second = repeat[np.argmin(sorted_lines[repeat])]
    first = second
    while first > 0 and f[first - 1] == f[second] and t[first - 1] == t[second]:
        first -= 1
    raise InputError(
        source, f"line {sorted_lines[second]}",
        f"frame {f[second]}, track '{obs.track_ids[t[second]]}' is observed again (first on line "
        f"{sorted_lines[first]}); needs at most one row per frame and track",
    )
