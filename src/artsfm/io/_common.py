"""What the readers share: decoding a file, and checking parsed JSON/YAML values by key path.

Every check raises :class:`~artsfm.errors.InputError` naming the file, the key path (for example
``frames[3].base.rotation``) and what is wrong, so that a user can find and fix the value.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError


def read_text(path) -> str:
    """The text of a UTF-8 file (a leading byte-order mark is dropped).

    Raises InputError if the file is missing, unreadable or not UTF-8 (naming the line).
    """
    source = str(path)
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        raise InputError(source, None, "file not found") from None
    except IsADirectoryError:
        raise InputError(source, None, "is a directory; needs a file") from None
    except OSError as e:
        raise InputError(source, None, f"cannot read the file: {e.strerror or e}") from None
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        line = data.count(b"\n", 0, e.start) + 1
        raise InputError(
            source, f"line {line}",
            f"not valid UTF-8 (byte 0x{data[e.start]:02x} at offset {e.start}); "
            "needs the file saved as UTF-8",
        ) from None


def parse_json(text: str, source: str) -> object:
    """The JSON document in ``text``; InputError with line and column if it is not JSON."""
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise InputError(source, f"line {e.lineno} column {e.colno}", f"not valid JSON: {e.msg}") from None
    except RecursionError:
        raise InputError(source, None, "not valid JSON: nested too deeply") from None
    except ValueError as e:  # e.g. an integer literal with more digits than Python converts
        raise InputError(source, None, f"not valid JSON: {e}") from None


def json_text(doc: dict) -> str:
    """``doc`` as strict JSON, one top-level key per line and one line per object of a list.

    Floats are written with repr's shortest round-trip digits, so reading gives the same float64.
    """
    lines = []
    for key, value in doc.items():
        if isinstance(value, list) and any(isinstance(v, dict) for v in value):
            items = ",\n".join("    " + _compact(v) for v in value)
            text = f"[\n{items}\n  ]"
        else:
            text = _compact(value)
        lines.append(f"  {_compact(key)}: {text}")
    return "{\n" + ",\n".join(lines) + "\n}\n"


def _compact(value) -> str:
    return json.dumps(value, ensure_ascii=False, allow_nan=False, separators=(", ", ": "))


def describe(value) -> str:
    """How a parsed value reads in a message: "the string 'abc'", "null", "a list of 2 items"."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f"the string {value!r}"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, dict):
        return "an object"
    if isinstance(value, list):
        return f"a list of {len(value)} item{'s' if len(value) != 1 else ''}"
    return f"a {type(value).__name__}"


_MISSING = object()


@dataclass(frozen=True)
class Value:
    """A parsed JSON/YAML value, with the file and the key path it was found at.

    data: the parsed value; source: the file name; path: key path, "" for the whole document.
    """

    data: object
    source: str
    path: str = ""

    def error(self, what: str) -> InputError:
        return InputError(self.source, self.path or None, what)

    # --- structure -------------------------------------------------------------------------

    def child(self, key) -> "Value":
        if isinstance(key, int):
            path = f"{self.path}[{key}]"
        else:
            path = f"{self.path}.{key}" if self.path else str(key)
        return Value(self.data[key], self.source, path)

    def mapping(self) -> dict:
        if not isinstance(self.data, dict):
            subject = "must be" if self.path else "the top level must be"
            raise self.error(f"{subject} an object (key: value pairs); got {describe(self.data)}")
        return self.data

    def has(self, key: str) -> bool:
        """True if this object has ``key`` with a value other than null."""
        return self.mapping().get(key) is not None

    def __getitem__(self, key: str) -> "Value":
        """The value of a required key."""
        if key not in self.mapping():
            raise self.error(f"missing key '{key}'")
        return self.child(key)

    def get(self, key: str) -> "Value | None":
        """The value of an optional key; None if absent or null."""
        return self.child(key) if self.has(key) else None

    def items(self) -> list["Value"]:
        """The elements of a list."""
        if not isinstance(self.data, list):
            raise self.error(f"must be a list; got {describe(self.data)}")
        return [self.child(i) for i in range(len(self.data))]

    # --- scalars ---------------------------------------------------------------------------

    def string(self) -> str:
        if not isinstance(self.data, str):
            raise self.error(f"must be a string; got {describe(self.data)}")
        return self.data

    def integer(self, minimum: int | None = None) -> int:
        """An integer (JSON/YAML integer literal, not a float or a boolean), at least ``minimum``."""
        if isinstance(self.data, bool) or not isinstance(self.data, int):
            raise self.error(f"must be an integer; got {describe(self.data)}")
        if minimum is not None and self.data < minimum:
            need = "a positive integer" if minimum == 1 else f"an integer >= {minimum}"
            raise self.error(f"must be {need}; got {self.data}")
        return self.data

    def number(self) -> float:
        """A finite real number as float64."""
        if isinstance(self.data, bool) or not isinstance(self.data, (int, float)):
            raise self.error(f"must be a number; got {describe(self.data)}")
        try:
            x = float(self.data)
        except OverflowError:
            x = math.inf
        if not math.isfinite(x):
            raise self.error(f"must be a finite number; got {self.data}")
        return x

    def number_or_nan(self) -> float:
        """A finite number, or NaN for null."""
        return math.nan if self.data is None else self.number()

    def vector(self, n: int) -> np.ndarray:
        """A list of ``n`` finite numbers, (n,) float64."""
        items = self.items()
        if len(items) != n:
            raise self.error(f"must be a list of {n} numbers; got {describe(self.data)}")
        return np.array([v.number() for v in items], dtype=np.float64)

    def matrix(self, rows: int, cols: int) -> np.ndarray:
        """A list of ``rows`` lists of ``cols`` finite numbers, (rows, cols) float64."""
        items = self.items()
        if len(items) != rows or not all(isinstance(r.data, list) and len(r.data) == cols for r in items):
            raise self.error(f"must be a {rows}x{cols} matrix (a list of {rows} lists of {cols} numbers)")
        return np.stack([r.vector(cols) for r in items])
