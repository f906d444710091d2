"""What the benchmark scripts share: statistics of a column, number formatting, the commit, and
replacing one script's section of RESULTS.md."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent


def stat(values, how) -> float:
    """``how`` of the finite values (NaN if there are none)."""
    values = np.asarray(values, dtype=np.float64)
    values = values[np.isfinite(values)]
    return float(how(values)) if len(values) else np.nan


def fmt(x, digits=2) -> str:
    return "n/a" if x is None or not np.isfinite(x) else f"{x:.{digits}f}"


def commit() -> str:
    """Short hash of HEAD, and whether src/ had uncommitted changes."""
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                             cwd=HERE, check=True)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "src"], capture_output=True,
                               text=True, cwd=HERE, check=True).stdout.strip()
        return out.stdout.strip() + (" (with uncommitted changes under src/)" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def write_section(path: Path, heading: str, text: str) -> None:
    """Replace the section of the results file whose heading line starts with ``heading`` (up to
    the next ``## `` heading), or append it; the file is created if needed."""
    old = path.read_text() if path.exists() else "# artsfm benchmark results\n"
    pattern = re.compile(rf"^{re.escape(heading)}[^\n]*\n.*?(?=^## |\Z)", re.S | re.M)
    new = (pattern.sub(lambda _: text, old, count=1) if pattern.search(old)
           else old.rstrip("\n") + "\n\n" + text)
    path.write_text(new)
