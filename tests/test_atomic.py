"""Tests of the atomic file writes (fgam._atomic)."""

from __future__ import annotations

import os
import stat

import pytest

from fgam._atomic import atomic_write_bytes, atomic_write_text, atomic_write_with
from fgam.errors import InvalidOutput


def _mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


@pytest.mark.skipif(os.name != "posix", reason="POSIX permissions")
def test_new_files_get_the_umask_permissions_and_replaced_ones_keep_theirs(tmp_path):
    old = os.umask(0o027)
    try:
        path = atomic_write_text(tmp_path / "a.json", "{}")
        assert _mode(path) == 0o640
        os.chmod(path, 0o604)
        atomic_write_bytes(path, b"[]")
        assert _mode(path) == 0o604 and path.read_bytes() == b"[]"
    finally:
        os.umask(old)


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    path = atomic_write_text(tmp_path / "a.txt", "old")

    def fail(p):
        p.write_text("half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        atomic_write_with(path, fail)
    assert path.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt"]


def test_a_directory_in_the_files_place_is_an_invalid_output(tmp_path):
    folder = tmp_path / "out.json"
    folder.mkdir()
    with pytest.raises(InvalidOutput, match="it is a directory, not a file"):
        atomic_write_text(folder, "{}")
    assert list(folder.iterdir()) == [] and list(tmp_path.iterdir()) == [folder]
