"""Atomic file writes: a reader sees the old file or the new one, never half of one."""

from __future__ import annotations

import os
import stat
import tempfile
from collections.abc import Callable
from pathlib import Path

from fgam.errors import InvalidOutput

__all__ = ["atomic_write_bytes", "atomic_write_text", "atomic_write_with", "check_writable"]


def _umask() -> int:
    """The process umask, read without changing it where the system allows."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)  # elsewhere: read it by setting it, then put it back
    os.umask(mask)
    return mask


def check_writable(path: str | os.PathLike, directory: bool = False) -> Path:
    """Check, before any work, that `path` can be written (a file, or a `directory` of them).

    The nearest existing folder on the way to `path` must be a writable directory (the
    missing ones are created on writing, as :func:`atomic_write_with` does).

    Raises
    ------
    InvalidOutput
        `path` is a directory where a file is wanted or a file where a directory is, a file
        stands where a folder is needed, or the folder is not writable.
    """
    path = Path(path)
    if path.exists() and path.is_dir() != directory:
        kind = "a file" if path.is_dir() else "a directory"
        raise InvalidOutput(f"{str(path)!r} exists and is not {kind}")
    folder = path if directory else path.parent
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    if not folder.is_dir():
        raise InvalidOutput(f"cannot write {str(path)!r}: {str(folder)!r} is not a directory")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise InvalidOutput(f"cannot write {str(path)!r}: {str(folder)!r} is not writable")
    return path


def atomic_write_with(path: str | os.PathLike, write: Callable[[Path], None]) -> Path:
    """Call ``write(tmp_path)`` on a temporary file beside `path`, then rename it over `path`.

    The temporary file keeps the suffix of `path`, so writers that choose a format by
    extension (``cv2.imwrite``, ``matplotlib``) work. The file gets the permissions of the
    file it replaces, or those of a newly created file (``0o666`` less the umask). On any
    error the temporary file is removed and `path` is left as it was.

    Raises
    ------
    InvalidOutput
        `path` is a directory.
    """
    path = Path(path)
    if path.is_dir():
        raise InvalidOutput(f"cannot write {str(path)!r}: it is a directory, not a file")
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        mode = stat.S_IMODE(path.stat().st_mode)
    except OSError:
        mode = 0o666 & ~_umask()
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        write(tmp_path)
        os.chmod(tmp_path, mode)
        os.replace(tmp_path, path)
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise
    return path


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write `data` to `path` atomically."""
    return atomic_write_with(path, lambda p: p.write_bytes(data))


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write `text` (UTF-8) to `path` atomically."""
    return atomic_write_with(path, lambda p: p.write_text(text, encoding="utf-8"))
