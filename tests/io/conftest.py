"""Fixtures for the io tests: files written into a temporary directory."""

from __future__ import annotations

import pytest


@pytest.fixture
def write_file(tmp_path):
    """write_file(name, content) -> path of a new file holding ``content`` (str as UTF-8, or bytes)."""

    def write(name: str, content: str | bytes):
        path = tmp_path / name
        path.write_bytes(content.encode("utf-8") if isinstance(content, str) else content)
        return path

    return write
