"""Typed errors with a closed set of exit codes.

Every error the product raises on bad input is a :class:`SkimoError`; the CLI prints its
message as one line on stderr and exits with its ``exit_code``. Nothing else in the code base
decides exit codes.
"""

from __future__ import annotations


class SkimoError(Exception):
    """Base class: a user-facing problem with a one-line message."""

    exit_code = 1

    def __init__(self, message: str) -> None:
        super().__init__(message)
        self.message = message


class PresetError(SkimoError):
    """A preset, overlay or ``--set`` override is invalid (one line per problem)."""

    exit_code = 2

    def __init__(self, message: str, problems: list[str] | None = None) -> None:
        super().__init__(message)
        self.problems = problems or []


class UsageError(SkimoError):
    """A command-line value is wrong (unknown name, conflicting options...)."""

    exit_code = 2


class DataError(SkimoError):
    """A dataset is missing, corrupt, truncated, of the wrong shape or unsafe to load."""

    exit_code = 3


class DownloadError(SkimoError):
    """A download failed (network unreachable, bad response, checksum mismatch)."""

    exit_code = 4


class EnvironmentSetupError(SkimoError):
    """A system dependency is missing (OpenGL for rendering, an optional simulator...)."""

    exit_code = 5


class CheckpointError(SkimoError):
    """A checkpoint or run directory is missing, unreadable or does not match the preset."""

    exit_code = 6
