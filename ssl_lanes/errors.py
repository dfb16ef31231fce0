"""The project's own exceptions: every data problem names the file and what is wrong with it."""

from __future__ import annotations

from pathlib import Path


class SSLLanesError(Exception):
    """Base class of all errors the CLI reports as one line and a non-zero exit."""


class DataError(SSLLanesError):
    """A data file (CSV, map XML, JSON, npy, tarball, shard) is missing or malformed."""

    def __init__(self, path: str | Path, problem: str) -> None:
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")

    def __reduce__(self) -> tuple:  # picklable across worker processes
        return (type(self), (self.path, self.problem))


class ConfigError(SSLLanesError):
    """params.yaml or a command-line option is invalid."""
