"""Skill files: a pre-training as one ``safetensors`` file that outlives its run directory.

A skill file holds what downstream RL needs from a pre-training -- every network's weights (the
EMA target included), the resolved preset, the dataset's sha256, the step and update count and
the last validation figures -- and, when written ``with_optimizer``, everything an exact
continuation needs on another machine: the optimiser states, the random generators and the
metrics accumulator of the pre-training loop.

Format (``safetensors``: a JSON header and raw little-endian tensors; loading runs no code):

* tensors ``model.<state_dict key>``: the model's state dict, names as in ``SkiMoModel``;
* tensors ``train.<n>``: the tensors of the continuation state (``with_optimizer`` only);
* metadata (strings): ``format`` = ``skimo-skills``, ``version``, ``kind`` = ``pretrain``,
  ``preset`` (JSON), ``dataset_sha256``, ``step``, ``updates``, ``seed``, ``validation`` (JSON),
  ``source`` (JSON: the checkpoint and run it was exported from), ``with_optimizer``,
  ``train_layout`` (JSON: the continuation state with each tensor replaced by
  ``{"__tensor__": "train.<n>"}``) and ``tensors_sha256`` (sha256 over every tensor's name,
  dtype, shape and bytes in name order, so flipped bytes are caught on load: safetensors itself
  has no checksum).

:func:`load_skill_file` checks all of this -- and that the tensors are exactly the ones the
file's own preset builds, with the same shapes -- before anything runs, and returns the same
payload as :func:`skimo_cli.engine.checkpoint.load_checkpoint` does for a ``.pt`` pre-training
checkpoint, so every command that takes a pre-training takes a skill file too.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

import torch

from skimo_cli.errors import CheckpointError

FORMAT = "skimo-skills"
VERSION = 1
SUFFIX = ".safetensors"
MODEL_PREFIX = "model."
TRAIN_PREFIX = "train."
_TENSOR = "__tensor__"


def is_skill_file(path: str | os.PathLike[str]) -> bool:
    return Path(path).suffix == SUFFIX


# -- the continuation state as tensors + a JSON layout ------------------------------------------
def _split(obj: Any, tensors: dict[str, torch.Tensor]) -> Any:
    """``obj`` with every tensor moved into ``tensors`` (named ``train.<n>``), JSON-able rest."""
    if isinstance(obj, torch.Tensor):
        name = f"{TRAIN_PREFIX}{len(tensors)}"
        tensors[name] = obj.detach().cpu().contiguous()
        return {_TENSOR: name}
    if isinstance(obj, dict):
        if not all(isinstance(k, (str, int)) for k in obj):
            raise TypeError(f"unsupported dict keys {list(obj)[:3]}")
        # JSON keys are strings: integer keys (optimiser state indices) are kept as such
        return {"__dict__": [[k, _split(v, tensors)] for k, v in obj.items()]}
    if isinstance(obj, (list, tuple)):
        return {"__list__": [_split(v, tensors) for v in obj]}
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    raise TypeError(f"cannot store a {type(obj).__name__} in a skill file")


def _join(layout: Any, tensors: dict[str, torch.Tensor]) -> Any:
    if isinstance(layout, dict):
        if _TENSOR in layout:
            name = layout[_TENSOR]
            if name not in tensors:
                raise KeyError(name)
            return tensors[name]
        if "__dict__" in layout:
            return {k: _join(v, tensors) for k, v in layout["__dict__"]}
        if "__list__" in layout:
            return [_join(v, tensors) for v in layout["__list__"]]
        raise ValueError("unknown layout node")
    return layout


def _digest(tensors: dict[str, torch.Tensor]) -> str:
    h = hashlib.sha256()
    for name in sorted(tensors):
        t = tensors[name].contiguous()
        h.update(f"{name}|{t.dtype}|{tuple(t.shape)}|".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


# -- export ---------------------------------------------------------------------------------------
def export_skill_file(
    ckpt: dict[str, Any],
    out: str | os.PathLike[str],
    *,
    with_optimizer: bool = False,
    validation: dict[str, float] | None = None,
    source: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Write the pre-training payload ``ckpt`` (from ``load_checkpoint``) to ``out`` atomically.

    Returns a summary (path, bytes, tensors, step, updates, sha256 of the file).
    """
    from safetensors.torch import save

    from skimo_cli.fsutil import atomic_write_bytes, sha256_file

    if ckpt.get("kind") != "pretrain":
        raise CheckpointError(
            f"{ckpt.get('path')}: a '{ckpt.get('kind')}' checkpoint; skill files are made from "
            "pre-training runs or their checkpoints"
        )
    state = ckpt["state"]
    tensors: dict[str, torch.Tensor] = {
        MODEL_PREFIX + k: v.detach().cpu().contiguous() for k, v in state["model"].items()
    }
    layout = None
    if with_optimizer:
        train_tensors: dict[str, torch.Tensor] = {}
        layout = _split(
            {
                "optimizers": state["optimizers"],
                "rng": ckpt.get("rng"),
                "accum": ckpt.get("accum"),
            },
            train_tensors,
        )
        tensors.update(train_tensors)
    meta = {
        "format": FORMAT,
        "version": str(VERSION),
        "kind": "pretrain",
        "preset": json.dumps(ckpt["preset"], sort_keys=True),
        "dataset_sha256": str(ckpt.get("dataset_sha256") or ""),
        "step": str(int(ckpt["step"])),
        "updates": str(int(state.get("num_updates", 0))),
        "seed": str(ckpt.get("seed", ckpt["preset"].get("seed", 0))),
        "validation": json.dumps(validation or {}, sort_keys=True),
        "source": json.dumps(source or {}, sort_keys=True),
        "with_optimizer": "true" if with_optimizer else "false",
        "train_layout": json.dumps(layout),
        "tensors_sha256": _digest(tensors),
    }
    out = Path(out).expanduser()
    atomic_write_bytes(out, save(tensors, metadata=meta))
    return {
        "path": str(out),
        "bytes": out.stat().st_size,
        "sha256": sha256_file(out),
        "tensors": len(tensors),
        "step": int(ckpt["step"]),
        "updates": int(state.get("num_updates", 0)),
        "with_optimizer": with_optimizer,
    }


# -- load -----------------------------------------------------------------------------------------
def read_metadata(path: str | os.PathLike[str]) -> dict[str, str]:
    """The header metadata of a skill file (no tensors read); CheckpointError if it is not one."""
    file = Path(path)
    meta = _open(file)[1]
    return meta


def _open(file: Path) -> tuple[list[str], dict[str, str]]:
    from safetensors import safe_open

    if not file.is_file():
        raise CheckpointError(
            f"{file} does not exist (give a skill file made by `skimo pretrain export`)"
        )
    try:
        with safe_open(str(file), framework="pt") as f:
            names = list(f.keys())
            meta = f.metadata() or {}
    except Exception as e:  # noqa: BLE001 - any header failure means "not a safetensors file"
        text = str(e).strip().splitlines()[0][:160] if str(e).strip() else type(e).__name__
        raise CheckpointError(
            f"{file}: not a readable safetensors skill file ({text}); make one with "
            "`skimo pretrain export RUN --out FILE`"
        ) from None
    if meta.get("format") != FORMAT:
        raise CheckpointError(
            f"{file}: a safetensors file, but not a skimo skill file (metadata format "
            f"{meta.get('format')!r}, want {FORMAT!r}); make one with `skimo pretrain export`"
        )
    try:
        version = int(meta.get("version", "-1"))
    except ValueError:
        version = -1
    if version < 1 or version > VERSION:
        raise CheckpointError(
            f"{file}: skill file version {meta.get('version')!r} is not one this skimo reads "
            f"(1..{VERSION}); update skimo or re-export it"
        )
    return names, meta


def load_skill_file(
    path: str | os.PathLike[str], *, map_location: str = "cpu", need_optimizer: bool = False
) -> dict[str, Any]:
    """Read and check a skill file; returns a ``load_checkpoint``-style pre-training payload.

    Refused with one CheckpointError line (exit 6), before anything runs: a file that is not
    safetensors (e.g. a pickle renamed), not a skimo skill file, altered bytes, a preset that no
    longer validates, tensors missing, extra or of the wrong shape for that preset, or (with
    ``need_optimizer``) a weights-only file.
    """
    from safetensors.torch import load_file

    from skimo_cli.engine.world_model import build_model
    from skimo_cli.presets import preset_from_dict, preset_to_dict

    file = Path(path).expanduser()
    _names, meta = _open(file)
    try:
        tensors = load_file(str(file), device="cpu")
    except Exception as e:  # noqa: BLE001
        raise CheckpointError(
            f"{file}: unreadable tensors ({type(e).__name__}); re-export it"
        ) from None
    if _digest(tensors) != meta.get("tensors_sha256"):
        raise CheckpointError(
            f"{file}: its tensors do not match the checksum in its header (altered or corrupt "
            "bytes); re-export it from the run, or fetch the file again"
        )
    try:
        raw_preset = json.loads(meta["preset"])
        step = int(meta["step"])
        updates = int(meta["updates"])
        layout = json.loads(meta.get("train_layout") or "null")
        validation = json.loads(meta.get("validation") or "{}")
        source = json.loads(meta.get("source") or "{}")
    except (KeyError, ValueError) as e:
        raise CheckpointError(
            f"{file}: skill file header is incomplete ({e}); re-export it"
        ) from None
    preset = preset_from_dict(raw_preset, source=f"{file} (its preset)")
    model_state = {
        k[len(MODEL_PREFIX) :]: v for k, v in tensors.items() if k.startswith(MODEL_PREFIX)
    }
    others = sorted(k for k in tensors if not k.startswith((MODEL_PREFIX, TRAIN_PREFIX)))
    expected = build_model(preset).state_dict()
    missing = sorted(set(expected) - set(model_state))
    extra = sorted(set(model_state) - set(expected)) + others
    shapes = [
        f"{k} {tuple(model_state[k].shape)} != {tuple(v.shape)}"
        for k, v in expected.items()
        if k in model_state and tuple(model_state[k].shape) != tuple(v.shape)
    ]
    problems = (
        [f"missing tensors {_few(missing)}"] * bool(missing)
        + [f"unexpected tensors {_few(extra)}"] * bool(extra)
        + [f"wrong shapes {_few(shapes)}"] * bool(shapes)
    )
    if problems:
        raise CheckpointError(
            f"{file}: does not fit its own preset ({preset.name}): {'; '.join(problems)}; "
            "re-export it from the run that made it"
        )
    payload: dict[str, Any] = {
        "format": FORMAT,
        "version": int(meta["version"]),
        "kind": "pretrain",
        "step": step,
        "seed": int(meta.get("seed", preset.seed)),
        "preset": preset_to_dict(preset),
        "dataset_sha256": meta.get("dataset_sha256", ""),
        "state": {"model": model_state, "num_updates": updates},
        "validation": validation,
        "source": source,
        "with_optimizer": meta.get("with_optimizer") == "true",
        "path": str(file),
        "skill_file": True,
    }
    if layout is not None:
        try:
            rest = _join(layout, tensors)
        except (KeyError, ValueError, TypeError) as e:
            raise CheckpointError(
                f"{file}: its continuation state is incomplete ({e}); re-export it"
            ) from None
        payload["state"]["optimizers"] = rest["optimizers"]
        payload["rng"] = rest["rng"]
        payload["accum"] = rest["accum"]
    elif need_optimizer:
        raise CheckpointError(
            f"{file}: holds weights only; to continue a pre-training from a skill file export it "
            "with `skimo pretrain export RUN --with-optimizer`"
        )
    if map_location != "cpu":
        payload["state"]["model"] = {k: v.to(map_location) for k, v in model_state.items()}
    return payload


def _few(items: list[str], shown: int = 3) -> str:
    more = f" (+{len(items) - shown} more)" if len(items) > shown else ""
    return ", ".join(items[:shown]) + more
