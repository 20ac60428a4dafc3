"""Where things live on disk: the data root and the runs root."""

from __future__ import annotations

import os
from pathlib import Path

DATA_DIR_ENV = "SKIMO_DATA_DIR"
RUNS_DIR_ENV = "SKIMO_RUNS_DIR"


def default_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/skimo`` (``~/.cache/skimo`` when XDG_CACHE_HOME is unset)."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "skimo"


def data_root(data_dir: str | os.PathLike[str] | None = None) -> Path:
    """Resolve the data root: ``--data-dir``, else ``$SKIMO_DATA_DIR``, else the cache dir."""
    if data_dir is not None:
        return Path(data_dir).expanduser()
    env = os.environ.get(DATA_DIR_ENV)
    if env:
        return Path(env).expanduser()
    return default_cache_dir() / "data"


def runs_root(runs_dir: str | os.PathLike[str] | None = None) -> Path:
    """Resolve the runs root: ``--runs-dir``, else ``$SKIMO_RUNS_DIR``, else ``./runs``."""
    if runs_dir is not None:
        return Path(runs_dir).expanduser()
    env = os.environ.get(RUNS_DIR_ENV)
    if env:
        return Path(env).expanduser()
    return Path.cwd() / "runs"
