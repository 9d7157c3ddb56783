"""One error type for bad input: the CLI prints it as one line and exits non-zero."""

from __future__ import annotations

from pathlib import Path


class SidpError(Exception):
    """A problem with user input, named by the file (or store) it concerns.

    ``str(err)`` is the one line the CLI prints: ``<path>: <problem>``.
    """

    def __init__(self, path: str | Path | None, problem: str):
        self.path = None if path is None else str(path)
        self.problem = problem
        super().__init__(problem if self.path is None else f"{self.path}: {problem}")


class StoreError(SidpError):
    """The store is missing, not a store, of an unsupported version, or inconsistent."""


class InputDataError(SidpError):
    """An input file (episode, image, mesh, point cloud) is missing or malformed."""
