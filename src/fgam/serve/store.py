"""The kept-image store: images of alarmed requests on disk, under a cap on disk use.

Files are named by the SHA-256 of their bytes (``<sha256>.<ext>``), so the same image sent
twice is kept once and a name can be checked without touching the disk. When the files
together pass the cap, the oldest are deleted first.
"""

from __future__ import annotations

import os
import re
import threading
from pathlib import Path

from fgam._atomic import atomic_write_bytes
from fgam.errors import InvalidArgument

__all__ = ["ImageStore", "kept_file"]

_NAME = re.compile(r"^[0-9a-f]{64}\.(bmp|png|tif|jpg)$")


def kept_file(folder: str | os.PathLike, name: str | None) -> Path | None:
    """The file of kept image `name` in `folder`, or None when it is not a kept-image name or
    is no longer there (deleted under the cap)."""
    if not isinstance(name, str) or not _NAME.match(name):
        return None
    p = Path(folder) / name
    return p if p.is_file() else None


class ImageStore:
    """Kept images under `folder`, at most `cap_bytes` of them (oldest deleted first).

    Parameters
    ----------
    folder : path
        Created if missing. Files already there (from an earlier run) count against the cap.
    cap_bytes : int
        Most bytes of images to hold; must be > 0.
    """

    def __init__(self, folder: str | os.PathLike, cap_bytes: int):
        if cap_bytes <= 0:
            raise InvalidArgument(f"the kept-image cap must be > 0 bytes, got {cap_bytes}")
        self.folder = Path(folder)
        if self.folder.exists() and not self.folder.is_dir():
            raise FileExistsError(f"the kept-image folder {str(folder)!r} is a file")
        self.folder.mkdir(parents=True, exist_ok=True)
        self.cap_bytes = int(cap_bytes)
        self._lock = threading.Lock()
        entries = []
        for p in self.folder.iterdir():
            if _NAME.match(p.name):
                st = p.stat()
                entries.append((st.st_mtime_ns, p.name, st.st_size))
        entries.sort()
        # Oldest first; insertion order of the dict is the deletion order.
        self._files: dict[str, int] = {name: size for _, name, size in entries}
        self._total = sum(self._files.values())
        with self._lock:
            self._evict()

    @property
    def total_bytes(self) -> int:
        """Bytes of images held now."""
        return self._total

    def put(self, sha256: str, ext: str, data: bytes) -> str | None:
        """Keep `data` (its SHA-256 and file extension given); returns the file name.

        None when the image alone is larger than the cap (it is then not kept).
        """
        name = f"{sha256}.{ext}"
        if not _NAME.match(name):
            raise InvalidArgument(f"not a kept-image name: {name!r}")
        if len(data) > self.cap_bytes:
            return None
        with self._lock:
            if name in self._files:
                if (self.folder / name).is_file():
                    return name
                # deleted behind the store's back (a folder cleared after a review)
                self._total -= self._files.pop(name)
            atomic_write_bytes(self.folder / name, data)
            self._files[name] = len(data)
            self._total += len(data)
            self._evict(keep=name)
        return name

    def path(self, name: str) -> Path | None:
        """The file of a kept image, or None when `name` is not one that is still held."""
        return kept_file(self.folder, name)

    def _evict(self, keep: str | None = None) -> None:
        while self._total > self.cap_bytes and self._files:
            name = next(iter(self._files))
            if name == keep:
                break
            size = self._files.pop(name)
            self._total -= size
            (self.folder / name).unlink(missing_ok=True)
