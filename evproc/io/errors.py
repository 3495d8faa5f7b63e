"""Errors of the I/O subpackage (all are `InputError`s: exit code 3)."""

from __future__ import annotations

from evproc.errors import InputError


class LogFormatError(InputError):
    """The file is not a log evproc can open (unknown format, corrupt container, bad metadata)."""


class DecodeError(InputError):
    """A message's bytes do not match its declared type (truncated, corrupt, unknown layout)."""
