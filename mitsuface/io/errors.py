"""One error type for bad input files: it names the file, what was expected and what was found."""
from __future__ import annotations

from pathlib import Path

__all__ = ["InputFileError"]


class InputFileError(ValueError):
    """A file could not be used.

    The message always names the file, what was expected and what was found.
    """

    def __init__(self, path, expected: str, found: str) -> None:
        self.path = Path(path)
        self.expected = expected
        self.found = found
        super().__init__(f"{self.path}: expected {expected}, found {found}")
