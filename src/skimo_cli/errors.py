"""Typed errors with a closed set of exit codes.

Every error the product raises on bad input is a :class:`SkimoError`; the CLI prints its
message as one line on stderr and exits with its ``exit_code``. Nothing else in the code base
decides exit codes.
"""

from __future__ import annotations

import errno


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


class FileSystemError(SkimoError):
    """The operating system refused a file operation (read-only or full disk, permissions...)."""

    exit_code = 7


# errno -> (what happened, what to do); "{elsewhere}" becomes "write elsewhere (--runs-dir ...)"
_OS_REASONS: dict[int, tuple[str, str]] = {
    errno.ENOSPC: ("no space left on the device", "free some space there or {elsewhere}"),
    errno.EDQUOT: ("disk quota exceeded", "free some space there or {elsewhere}"),
    errno.EFBIG: ("file too large for this file system", "{elsewhere}"),
    errno.EROFS: ("read-only file system", "{elsewhere}"),
    errno.EACCES: ("permission denied", "check its permissions or {elsewhere}"),
    errno.EPERM: ("operation not permitted", "check its permissions or {elsewhere}"),
    errno.ENOENT: ("no such file or directory", "check the path"),
    errno.ENOTDIR: ("a part of the path is not a directory", "check the path"),
    errno.EISDIR: ("is a directory, not a file", "check the path"),
    errno.EEXIST: ("already exists", "remove it or choose another name"),
    errno.ENAMETOOLONG: ("file name too long", "choose a shorter path"),
    errno.EMFILE: ("too many open files", "raise the open-file limit (ulimit -n) and retry"),
    errno.ENFILE: ("too many open files in the system", "close other programs and retry"),
    errno.EIO: ("input/output error", "check the disk (or network file system) and retry"),
    errno.ENOMEM: ("out of memory", "close other programs or use a smaller budget"),
}
_NETWORK_ERRNOS = {
    errno.ECONNREFUSED, errno.ECONNRESET, errno.ECONNABORTED, errno.ETIMEDOUT,
    errno.ENETUNREACH, errno.ENETDOWN, errno.EHOSTUNREACH,
}  # fmt: skip


def from_os_error(
    e: OSError, *, elsewhere: str | None = None, where: str | None = None
) -> SkimoError:
    """The one-line form of an ``OSError``: what happened, to which file, what to do.

    ``elsewhere`` names the option that moves the output (``--runs-dir DIR``); ``where`` is
    the location to name when the OS did not say which file (a write to an open file).
    """
    import socket

    code = e.errno
    name = errno.errorcode.get(code, "") if code is not None else ""
    path = e.filename if e.filename is not None else None
    if path is not None and getattr(e, "filename2", None) is not None:
        path = f"{path} -> {e.filename2}"
    if isinstance(e, socket.gaierror) or code in _NETWORK_ERRNOS:
        target = f" ({path})" if path is not None else ""
        return DownloadError(
            f"network error{target}: {e.strerror or e}{f' ({name})' if name else ''}; "
            "check the connection and retry"
        )
    what, fix = _OS_REASONS.get(code or -1, (e.strerror or str(e) or type(e).__name__, ""))
    move = f"write elsewhere ({elsewhere})" if elsewhere else "write somewhere else"
    fix = fix.format(elsewhere=move) if fix else "check the path and the file system"
    if path is not None:
        subject = str(path)
    elif where is not None:
        subject = f"writing under {where}"
    else:
        subject = "a file operation (the system did not name the file)"
    return FileSystemError(f"{subject}: {what}{f' ({name})' if name else ''}; {fix}")
