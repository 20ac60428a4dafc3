"""Checkpoints: atomic save, strict load with readable mismatch errors, a ``latest`` pointer.

A checkpoint is one ``torch.save`` file of plain containers (tensors, numbers, strings, lists,
dicts), loadable with ``weights_only=True``: it never unpickles arbitrary objects. It holds

* ``format`` / ``version`` -- what the file is;
* ``kind`` -- ``"pretrain"`` or ``"train"``;
* ``step`` -- progress counter of the loop that wrote it;
* ``preset`` -- the resolved preset as a dict (``preset_to_dict``);
* ``dataset_sha256`` -- which data it was trained on (pre-training);
* ``state`` -- model / optimiser / learner state dicts;
* ``rng`` -- every random state (torch generators as byte tensors, NumPy bit-generator states).

Files live in ``<run>/checkpoints/step_<N>.pt``; ``<run>/checkpoints/latest`` is a one-line text
file naming the newest complete one. Both are written to a temporary name and renamed, so a
crash at any moment leaves the previous checkpoint and pointer intact.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import Any

import torch

from skimo_cli.errors import CheckpointError
from skimo_cli.fsutil import atomic_write_text

FORMAT = "skimo-checkpoint"
VERSION = 1
LATEST = "latest"


def checkpoint_dir(run: Path) -> Path:
    return Path(run) / "checkpoints"


def save_checkpoint(run: Path, payload: dict[str, Any], *, name: str | None = None) -> Path:
    """Write ``payload`` to ``<run>/checkpoints/<name>`` atomically and move ``latest`` to it."""
    step = int(payload["step"])
    directory = checkpoint_dir(run)
    directory.mkdir(parents=True, exist_ok=True)
    name = name or f"step_{step:09d}.pt"
    final = directory / name
    data = {"format": FORMAT, "version": VERSION, **payload}
    fd, tmp = tempfile.mkstemp(prefix=f".tmp-{name}.", dir=directory)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(data, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, final)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    atomic_write_text(directory / LATEST, name + "\n")
    return final


def resolve_checkpoint(path: Path) -> Path:
    """A checkpoint file, a run directory or its ``checkpoints/`` folder -> the newest file."""
    path = Path(path).expanduser()
    if path.is_file():
        return path
    if not path.exists():
        raise CheckpointError(
            f"{path} does not exist (give a run directory or a checkpoint .pt file)"
        )
    for directory in (checkpoint_dir(path), path):
        pointer = directory / LATEST
        if pointer.is_file():
            target = directory / pointer.read_text(encoding="utf-8").strip()
            if not target.is_file():
                raise CheckpointError(f"{pointer} names {target.name}, which is missing")
            return target
    raise CheckpointError(f"{path} has no checkpoints yet (no {checkpoint_dir(path) / LATEST})")


def load_checkpoint(
    path: Path, *, kind: str | None = None, map_location: str = "cpu"
) -> dict[str, Any]:
    """Load and sanity-check a checkpoint; ``kind`` ("pretrain"/"train") must match if given."""
    file = resolve_checkpoint(path)
    try:
        data = torch.load(file, map_location=map_location, weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unpickling failure means an unreadable file
        raise CheckpointError(f"{file}: unreadable checkpoint ({type(e).__name__}: {e})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise CheckpointError(f"{file}: not a skimo checkpoint")
    if int(data.get("version", -1)) > VERSION:
        raise CheckpointError(
            f"{file}: checkpoint version {data.get('version')} is newer than this skimo"
        )
    if kind is not None and data.get("kind") != kind:
        raise CheckpointError(
            f"{file}: a '{data.get('kind')}' checkpoint, but a '{kind}' checkpoint is needed"
        )
    data["path"] = str(file)
    return data


def diff_presets(a: dict[str, Any], b: dict[str, Any], prefix: str = "") -> list[str]:
    """Dotted paths whose values differ between two preset dicts (for mismatch messages)."""
    out: list[str] = []
    for key in sorted(set(a) | set(b)):
        va, vb = a.get(key), b.get(key)
        path = f"{prefix}{key}"
        if isinstance(va, dict) and isinstance(vb, dict):
            out.extend(diff_presets(va, vb, path + "."))
        elif va != vb:
            out.append(f"{path}: {va!r} != {vb!r}")
    return out


def load_for_resume(run: Path, kind: str, preset: Any, learner: Any) -> dict[str, Any]:
    """Load the newest ``kind`` checkpoint of ``run`` into ``learner`` for an exact resume.

    The checkpoint's preset must equal the run's (both validated through today's schema, so a
    run started before a field was added still resumes). Returns the checkpoint payload.
    """
    from skimo_cli.presets import preset_from_dict

    ckpt = load_checkpoint(run, kind=kind)
    if preset_from_dict(ckpt["preset"], source=ckpt["path"]) != preset:
        raise CheckpointError(
            f"{ckpt['path']}: the checkpoint's preset differs from the run's config.yaml"
        )
    try:
        learner.load_state_dict(ckpt["state"])
    except (RuntimeError, ValueError, KeyError) as e:
        raise CheckpointError(f"{ckpt['path']}: does not match this model ({e})") from None
    return ckpt
