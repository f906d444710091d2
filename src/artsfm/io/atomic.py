"""Atomic file writes: a reader never sees a half-written file, and a failed write changes nothing."""

from __future__ import annotations

import os
import secrets
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import IO, TextIO


@contextmanager
def atomic_open(path) -> Iterator[TextIO]:
    """Open a UTF-8 text file for writing that appears at ``path`` only once the block succeeds.

    Newlines are written as given (no translation to the platform's line ending).

    The text goes to a temporary file in the same directory (so that ``os.replace`` is a rename on
    one file system, which is atomic); it is flushed to disk and then renamed over ``path``. If the
    block raises, the temporary file is removed and an existing ``path`` is left untouched.
    """
    with _beside(path, "w", encoding="utf-8", newline="") as f:
        yield f


@contextmanager
def _beside(path, mode: str, **open_args) -> Iterator[IO]:
    """A temporary file next to ``path``, renamed over it once the block succeeds (see above)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(6)}.tmp")
    # os.open with mode 0o666 lets the umask decide the permissions, as for a plain open();
    # tempfile.mkstemp would leave the result readable by its owner only.
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        with os.fdopen(fd, mode, **open_args) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def write_text_atomic(path, text: str) -> None:
    """Write ``text`` to ``path`` as UTF-8 via :func:`atomic_open`."""
    with atomic_open(path) as f:
        f.write(text)


def write_bytes_atomic(path, data: bytes) -> None:
    """Write ``data`` to ``path`` so that it appears whole or not at all (as :func:`atomic_open`)."""
    with _beside(path, "wb") as f:
        f.write(data)
