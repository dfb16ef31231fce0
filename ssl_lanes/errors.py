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


class MapError(DataError):
    """A map file (vector-map XML, table JSON, bbox npy) is missing, malformed or inconsistent.

    Not a per-sequence problem: every sequence of the city depends on it, so `on_error: skip`
    does not skip it.
    """


class OutputError(DataError):
    """An output cannot be written where it was asked for: a folder stands at a file output's
    path, or a file where one of its parent folders must be."""


class ConfigError(SSLLanesError):
    """params.yaml or a command-line option is invalid."""


class OutputBusy(SSLLanesError):
    """Another live process holds the exclusive lock of an output this command would write."""

    def __init__(self, path: str | Path, holder: str) -> None:
        self.path = str(path)
        self.holder = holder
        super().__init__(f"{self.path}: being written by another process ({holder}); "
                         "wait for it to finish or stop it")

    def __reduce__(self) -> tuple:
        return (type(self), (self.path, self.holder))
