"""One writer per directory: a lock file naming the process that holds it.

``skimo ablate`` holds ``OUT/.sweep.lock`` while it drives a sweep; ``skimo pretrain``, ``train``
and ``eval`` hold ``<run>/.run.lock`` (``eval``: in its output directory) while they write.
The lock is a file created with ``O_CREAT | O_EXCL`` holding ``{"pid", "host", "command"}``;
a second process finds it and stops with one line naming the holder. A lock left by a process
that died (``kill -9``, a crash) on this host is taken over; one from another host is not (its
process cannot be checked from here): the message says which file to delete.
"""

from __future__ import annotations

import json
import os
import socket
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from skimo_cli.errors import UsageError

RUN_LOCK = ".run.lock"


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` exists on this host (``pid <= 0`` counts as alive: unknown)."""
    if pid <= 0:
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _holder(path: Path) -> dict[str, Any] | None:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return None
    except (OSError, json.JSONDecodeError):
        return {}  # being written by its holder at this instant: in use
    return data if isinstance(data, dict) else {}


@contextmanager
def dir_lock(directory: Path, command: str, *, name: str = RUN_LOCK) -> Iterator[Path]:
    """Hold ``directory/name`` for ``command`` (``"skimo ablate"``...) until the block ends.

    UsageError (exit 2) if a live process holds it: ``<dir> is in use by another <command>
    (pid P on HOST); wait for it, or delete <lock> if that process is gone``.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / name
    me = {"pid": os.getpid(), "host": socket.gethostname(), "command": command}
    for _ in range(3):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            holder = _holder(path)
            if holder is None:
                continue  # released between our open and our read
            pid = int(holder.get("pid", -1)) if str(holder.get("pid", "")).isdigit() else -1
            if holder.get("host") == me["host"] and not pid_alive(pid):
                if _holder(path) == holder:  # still the dead one's (not a fresh taker's)
                    path.unlink(missing_ok=True)
                continue
            raise UsageError(
                f"{directory} is in use by another {holder.get('command') or command} (pid "
                f"{holder.get('pid')} on {holder.get('host')}); wait for it, or delete {path} "
                "if that process is gone"
            ) from None
        with os.fdopen(fd, "w") as f:
            json.dump(me, f)
        break
    else:  # pragma: no cover - three takeovers lost in a row to other processes
        raise UsageError(f"{directory} is in use by another process; try again ({path})")
    try:
        yield path
    finally:
        if _holder(path) == me:  # never remove a lock someone else took over
            path.unlink(missing_ok=True)
