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

Loading verifies the file first: ``torch.save`` writes a zip archive whose members carry a
CRC-32 each, and :func:`verify_checkpoint_file` checks every member against it, so a flipped or
overwritten byte anywhere in a tensor or the pickle is refused with the file and member named
(``torch.load`` itself never reads the CRCs).
"""

from __future__ import annotations

import contextlib
import os
import pickle
import tempfile
import zipfile
import zlib
from pathlib import Path
from typing import Any

import torch

from skimo_cli.errors import CheckpointError
from skimo_cli.fsutil import atomic_write_text, current_umask, named_os_error
from skimo_cli.presets.compare import diff_presets  # noqa: F401  (re-exported)

FORMAT = "skimo-checkpoint"
VERSION = 1
LATEST = "latest"


def checkpoint_dir(run: Path) -> Path:
    return Path(run) / "checkpoints"


def save_checkpoint(
    run: Path, payload: dict[str, Any], *, name: str | None = None, replaces: Path | None = None
) -> Path:
    """Write ``payload`` to ``<run>/checkpoints/<name>`` atomically and move ``latest`` to it.

    ``replaces``: an earlier checkpoint of the run to remove once this one and the pointer are in
    place (the loops' wall-clock checkpoints keep only the newest of their own).
    """
    step = int(payload["step"])
    directory = checkpoint_dir(run)
    directory.mkdir(parents=True, exist_ok=True)
    name = name or f"step_{step:09d}.pt"
    final = directory / name
    data = {"format": FORMAT, "version": VERSION, **payload}
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".tmp-{name}.", dir=directory)
    except OSError as e:  # name the checkpoint, not its temporary file
        raise named_os_error(e, final, replace=True) from e
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(data, f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(
            tmp, 0o666 & ~current_umask()
        )  # mkstemp makes 0600; a checkpoint is an ordinary file
        os.replace(tmp, final)
    except BaseException as e:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if isinstance(e, OSError) and e.filename is None:  # a failed write names no file
            raise named_os_error(e, final) from e
        raise
    atomic_write_text(directory / LATEST, name + "\n")
    if replaces is not None and Path(replaces) != final:
        with contextlib.suppress(FileNotFoundError):
            Path(replaces).unlink()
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
    from skimo_cli.engine.skillfile import is_skill_file, load_skill_file

    if is_skill_file(file):  # a pre-training exported with `skimo pretrain export`
        if kind is not None and kind != "pretrain":
            raise CheckpointError(
                f"{file}: a skill file holds a pre-training, but a '{kind}' checkpoint is needed"
            )
        return load_skill_file(file, map_location=map_location)
    verify_checkpoint_file(file)
    try:
        data = torch.load(file, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError:
        # torch's text advises retrying with weights_only=False (running arbitrary code): never
        # pass that on. A file that passed its CRC check and still fails here was written so.
        raise CheckpointError(
            f"{file}: refused, its pickle is corrupt or holds more than tensors and plain "
            f"containers (not written by skimo, or modified); {_remedy(file)}"
        ) from None
    except Exception as e:  # noqa: BLE001 - any loading failure means an unreadable file
        raise CheckpointError(
            f"{file}: unreadable checkpoint ({_reason(e)}); {_remedy(file)}"
        ) from None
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


def verify_checkpoint_file(file: Path) -> None:
    """Refuse ``file`` unless it is a complete zip archive whose every member matches its CRC."""
    try:
        with zipfile.ZipFile(file) as zf:
            for info in zf.infolist():
                try:
                    with zf.open(info) as member:
                        while member.read(1 << 20):  # reading to the end checks the CRC-32
                            pass
                except zipfile.BadZipFile as e:
                    if "CRC" in str(e):
                        raise CheckpointError(
                            f"{file}: corrupt checkpoint, member {info.filename} fails its CRC "
                            f"check (flipped or overwritten bytes); {_remedy(file)}"
                        ) from None
                    raise
    except CheckpointError:
        raise
    except (zipfile.BadZipFile, zlib.error, EOFError, ValueError, NotImplementedError) as e:
        raise CheckpointError(
            f"{file}: unreadable checkpoint, corrupt or truncated (not a complete zip archive: "
            f"{_reason(e)}); {_remedy(file)}"
        ) from None
    except OSError as e:
        raise CheckpointError(
            f"{file}: unreadable checkpoint ({e.strerror or _reason(e)}); check its permissions"
        ) from None


def _reason(e: BaseException) -> str:
    """First line of an exception's text, never torch's advice about ``weights_only``."""
    text = str(e).strip().splitlines()[0] if str(e).strip() else ""
    if "weights_only" in text or not text:
        return type(e).__name__
    return f"{type(e).__name__}: {text[:200]}"


def _remedy(file: Path) -> str:
    """What to do about a bad checkpoint: an earlier one of the same run, if there is one."""
    earlier = sorted(p for p in file.parent.glob("step_*.pt") if p.name < file.name)
    if earlier:
        return (
            f"give the previous one, {earlier[-1]}, instead (name it in "
            f"{file.parent / LATEST} to resume from it) or re-create this one"
        )
    return "re-create it by running the command that wrote it again"


def load_for_resume(run: Path, kind: str, preset: Any, learner: Any) -> dict[str, Any]:
    """Load the newest ``kind`` checkpoint of ``run`` into ``learner`` for an exact resume.

    The checkpoint's preset must equal the run's (both validated through today's schema, so a
    run started before a field was added still resumes) except in the fields a resume may
    change (``runlog.resume.RESUMABLE``). Returns the checkpoint payload.
    """
    from skimo_cli.presets import preset_from_dict
    from skimo_cli.runlog.resume import same_but_resumable

    ckpt = load_checkpoint(run, kind=kind)
    theirs = preset_from_dict(ckpt["preset"], source=ckpt["path"])
    if not same_but_resumable(theirs, preset, kind):
        raise CheckpointError(
            f"{ckpt['path']}: the checkpoint's preset differs from the run's config.yaml"
        )
    try:
        learner.load_state_dict(ckpt["state"])
    except (RuntimeError, ValueError, KeyError) as e:
        raise CheckpointError(f"{ckpt['path']}: does not match this model ({e})") from None
    return ckpt
