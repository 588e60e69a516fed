"""Exceptions raised by fgam.

Every error the package raises on purpose derives from :class:`FgamError`, so a
caller can catch one type; each subclass is also a :class:`ValueError`, for code that
expects the builtin. What the operating system refuses (a full disk, a denied permission)
stays the :class:`OSError` Python raises.
"""

from __future__ import annotations

__all__ = [
    "FgamError",
    "InvalidArgument",
    "InvalidImage",
    "InvalidModel",
    "InvalidOutput",
    "DatasetError",
]


class FgamError(Exception):
    """Base class of every error fgam raises on purpose."""


class InvalidArgument(FgamError, ValueError):
    """An argument outside what a function accepts (a value out of range, an unknown name)."""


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

    def __reduce__(self) -> tuple[type, tuple[list[str]]]:
        # Rebuilt from the problems, not from the message: a process pool unpickles it.
        return (type(self), (self.problems,))
