"""Atomic file writes: write to a temporary name in the same folder, fsync, then rename.

A crash or Ctrl-C in the middle of a write therefore never leaves a half-written file under
the final name; at worst a ``.tmp-*`` file that the next write ignores.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike[str], mode: str = "wb") -> Iterator[IO[Any]]:
    """Open a temporary file beside ``path``; on success rename it over ``path``."""
    if mode not in ("wb", "w"):
        raise ValueError(f"atomic_open supports 'wb' and 'w', not {mode!r}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".tmp-{path.name}.", dir=path.parent)
    except OSError as e:  # name the file the caller asked for, not the temporary one
        raise named_os_error(e, path, replace=True) from e
    try:
        with os.fdopen(fd, mode, encoding="utf-8" if mode == "w" else None) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.chmod(
            tmp, 0o666 & ~current_umask()
        )  # mkstemp creates 0600; give the file normal permissions
        os.replace(tmp, path)
    except BaseException as e:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if isinstance(e, OSError) and e.filename is None:
            raise named_os_error(e, path) from e
        raise


def named_os_error(e: OSError, path: str | os.PathLike[str], *, replace: bool = False) -> OSError:
    """``e`` with ``path`` as its file name (a failed ``write`` names none); else ``e`` itself.

    ``replace`` also replaces a name the system gave (a temporary file's).
    """
    if e.errno is None or (e.filename is not None and not replace):
        return e
    try:
        return type(e)(e.errno, e.strerror, str(path))
    except TypeError:  # a subclass with another constructor
        return OSError(e.errno, e.strerror, str(path))


def current_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> None:
    with atomic_open(path, "wb") as f:
        f.write(data)


def atomic_write_text(path: str | os.PathLike[str], text: str) -> None:
    with atomic_open(path, "w") as f:
        f.write(text)


def atomic_write_json(path: str | os.PathLike[str], obj: Any) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=False) + "\n")


def sha256_file(path: str | os.PathLike[str], chunk: int = 1 << 20) -> str:
    """Hex sha256 of a file, read in 1 MiB chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            block = f.read(chunk)
            if not block:
                break
            h.update(block)
    return h.hexdigest()
