"""Exceptions of evproc. The CLI maps each class to an exit code.

- `EvprocError` (exit 1): base; anything evproc raises on purpose.
- `UsageError` (exit 2): options that contradict each other or name something that does not exist.
- `InputError` (exit 3): a missing, unreadable, corrupt or unsupported log, or a required stream
  missing from it. The message names the path and the problem in one line.
- `OutputError` (exit 3): an output that cannot be written, or exists and `--force` was not given.
"""

from __future__ import annotations

from pathlib import Path


class EvprocError(Exception):
    """Base class of every error evproc raises on purpose."""

    exit_code = 1

    def __init__(self, message: str, path: str | Path | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.path = None if path is None else str(path)

    def __str__(self) -> str:
        return f"{self.path}: {self.message}" if self.path else self.message


class UsageError(EvprocError):
    """Invalid combination of options or parameters."""

    exit_code = 2


class InputError(EvprocError):
    """A log that cannot be used: missing, unreadable, corrupt, unsupported, or lacking a stream."""

    exit_code = 3


class StreamMissingError(InputError):
    """A stream the command needs is not in the log."""


class OutputError(EvprocError):
    """An output path that cannot be written or must not be overwritten."""

    exit_code = 3
