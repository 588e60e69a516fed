"""Exceptions raised by fgam.

Every error the package raises on purpose derives from :class:`FgamError`, so a
caller can catch one type; each subclass is also a :class:`ValueError` (or
:class:`OSError` where a file is involved) for code that expects the builtins.
"""

from __future__ import annotations

__all__ = ["FgamError", "InvalidImage", "InvalidModel", "InvalidOutput", "DatasetError"]


class FgamError(Exception):
    """Base class of every error fgam raises on purpose."""


class InvalidImage(FgamError, ValueError):
    """An image that fgam cannot read or does not accept (type, dtype, shape, file)."""


class InvalidModel(FgamError, ValueError):
    """A model directory that is missing a file, is corrupt or has an unknown format."""


class InvalidOutput(FgamError, ValueError):
    """An output path fgam cannot write: an unknown image extension, a folder in a file's way."""


class DatasetError(FgamError, ValueError):
    """A COCO keypoints dataset with problems.

    Parameters
    ----------
    problems : list of str
        Every problem found, each naming the image and annotation concerned.
    """

    def __init__(self, problems: list[str]):
        self.problems = list(problems)
        head = f"{len(self.problems)} problem(s) in the dataset"
        super().__init__(head + ":\n" + "\n".join(f"  - {p}" for p in self.problems))
