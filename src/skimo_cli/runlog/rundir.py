"""Self-describing run directories.

Every command that trains or evaluates creates ``<runs_root>/<preset>/<UTC time>-<command>/``
and, before any work starts, writes

* ``manifest.json`` -- command line, command, preset name and overlays, seed, device, package
  versions, git revision (when run inside a git checkout), host, start time;
* ``config.yaml`` -- the fully resolved preset, enough to rebuild it with
  ``skimo presets validate config.yaml``.

Both are written atomically (temporary name, then rename). ``create_run_dir`` never reuses an
existing directory: two runs started within the same second get ``-2``, ``-3``... suffixes.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import platform
import socket
import subprocess
import sys
from importlib import metadata
from pathlib import Path
from typing import Any

import yaml

from skimo_cli import __version__
from skimo_cli.fsutil import atomic_write_json, atomic_write_text

MANIFEST = "manifest.json"
CONFIG = "config.yaml"

_PACKAGES = (
    "torch",
    "numpy",
    "gymnasium",
    "gymnasium-robotics",
    "mujoco",
    "mcap",
    "pydantic",
    "typer",
)


def package_versions() -> dict[str, str | None]:
    out: dict[str, str | None] = {"skimo": __version__, "python": platform.python_version()}
    for name in _PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def git_revision(path: Path | None = None) -> dict[str, Any] | None:
    """``{"commit": sha, "dirty": bool}`` of the checkout containing ``path`` (default: cwd)."""
    cwd = str(path or Path.cwd())
    try:
        sha = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=cwd, capture_output=True, text=True, timeout=5
        )
        if sha.returncode != 0:
            return None
        status = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=cwd,
            capture_output=True,
            text=True,
            timeout=5,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return {"commit": sha.stdout.strip(), "dirty": bool(status.stdout.strip())}


def _unique_dir(parent: Path, stem: str) -> Path:
    parent.mkdir(parents=True, exist_ok=True)
    for i in range(1, 10_000):
        cand = parent / (stem if i == 1 else f"{stem}-{i}")
        try:
            cand.mkdir()
            return cand
        except FileExistsError:
            continue
    raise RuntimeError(f"could not create a unique run directory under {parent}")


def create_run_dir(
    runs_root: Path,
    preset: Any,
    command: str,
    *,
    seed: int,
    device: str,
    argv: list[str] | None = None,
    extra: dict[str, Any] | None = None,
    now: _dt.datetime | None = None,
) -> Path:
    """Create a new run directory and write ``manifest.json`` and ``config.yaml`` into it.

    ``preset`` is a resolved :class:`~skimo_cli.presets.schema.Preset`.
    """
    now = now or _dt.datetime.now(_dt.timezone.utc)
    stem = f"{now.strftime('%Y%m%d-%H%M%S')}-{command}"
    run = _unique_dir(Path(runs_root) / preset.name, stem)
    config = preset.model_dump(mode="json")
    manifest = {
        "command": command,
        "argv": list(sys.argv if argv is None else argv),
        "preset": preset.name,
        "overlays": list(preset.overlays),
        "seed": seed,
        "device": device,
        "started_at": now.isoformat(timespec="seconds"),
        "versions": package_versions(),
        "git": git_revision(),
        "host": {
            "hostname": socket.gethostname(),
            "platform": platform.platform(),
            "cpus": os.cpu_count(),
            "native_kernels": _native_status(),
            "threads": _thread_settings(),
        },
        **(extra or {}),
    }
    atomic_write_text(run / CONFIG, yaml.safe_dump(config, sort_keys=False))
    atomic_write_json(run / MANIFEST, manifest)
    return run


def _thread_settings() -> dict[str, Any]:
    """torch's intra-op thread count and the OpenMP settings this process runs under."""
    import torch

    return {
        "torch_threads": torch.get_num_threads(),
        "OMP_WAIT_POLICY": os.environ.get("OMP_WAIT_POLICY"),
        "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS"),
    }


def _native_status() -> str:
    """Whether this run's element-wise kernels are the native ones (engine/native.py)."""
    from skimo_cli.engine import native  # torch: imported only when a run is created

    return native.status()


def read_manifest(run: Path) -> dict[str, Any]:
    return json.loads((Path(run) / MANIFEST).read_text(encoding="utf-8"))
