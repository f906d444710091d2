"""Atomic writes: the file appears whole or not at all, and a failed write changes nothing."""

from __future__ import annotations

import numpy as np
import pytest

from artsfm.io import atomic_open, write_observations, write_text_atomic
from artsfm.observations import Observations


def test_replaces_the_file_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "out.json"
    path.write_text("old")
    write_text_atomic(path, "new\n")
    assert path.read_text() == "new\n"
    assert [p.name for p in tmp_path.iterdir()] == ["out.json"]


def test_failure_leaves_the_old_file_untouched(tmp_path):
    path = tmp_path / "out.json"
    path.write_text("old")
    with pytest.raises(KeyboardInterrupt):
        with atomic_open(path) as f:
            f.write("half of the new")
            raise KeyboardInterrupt
    assert path.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["out.json"]


def test_failing_writer_leaves_the_old_file_untouched(tmp_path):
    path = tmp_path / "observations.csv"
    path.write_text("old")
    bad = Observations(np.zeros(2, dtype=np.int64), np.array([0, 5]), np.zeros((2, 2)), ("a",), (None,))
    with pytest.raises(IndexError):
        write_observations(path, bad)
    assert path.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["observations.csv"]


def test_permissions_are_those_of_a_plain_open(tmp_path):
    plain = tmp_path / "plain"
    plain.write_text("")
    write_text_atomic(tmp_path / "atomic", "")
    assert (tmp_path / "atomic").stat().st_mode == plain.stat().st_mode


def test_newlines_are_written_as_given(tmp_path):
    write_text_atomic(tmp_path / "out", "a\nb\r\n")
    assert (tmp_path / "out").read_bytes() == b"a\nb\r\n"


def test_bytes_replace_the_file_whole_or_not_at_all(tmp_path):
    from artsfm.io.atomic import write_bytes_atomic

    path = tmp_path / "figure.png"
    write_bytes_atomic(path, b"old")
    write_bytes_atomic(path, b"\x89PNG new")
    assert path.read_bytes() == b"\x89PNG new"
    with pytest.raises(TypeError):
        write_bytes_atomic(path, "not bytes")
    assert path.read_bytes() == b"\x89PNG new"
    assert [p.name for p in tmp_path.iterdir()] == ["figure.png"]
