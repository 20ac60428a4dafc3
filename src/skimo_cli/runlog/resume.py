"""What ``--resume`` may change, and the check that refuses everything else.

A resumed run continues exactly: its preset is the run's own (``config.yaml``). Options given
with ``--resume`` are never dropped silently: the fields below only decide how long the loop
runs and when it evaluates, logs or checkpoints -- not what it learns -- and are applied (and
written to ``config.yaml`` and the manifest's ``resumes`` entry); a change to any other field is
refused with one line naming it.
"""

from __future__ import annotations

from typing import Any

from skimo_cli.errors import CheckpointError

# Per command: the dotted preset fields a resume may change (docs/pretrain.md, docs/train.md).
RESUMABLE: dict[str, tuple[str, ...]] = {
    "pretrain": (
        "pretrain.steps",
        "pretrain.log_every",
        "pretrain.val_every",
        "pretrain.checkpoint_every",
        "pretrain.checkpoint_minutes",
    ),
    "train": (
        "rl.total_steps",
        "rl.eval_every",
        "rl.eval_episodes",
        "rl.checkpoint_every",
        "rl.checkpoint_minutes",
        "rl.log_rotate_steps",
    ),
}
# The field --steps sets, per command.
STEPS_FIELD = {"pretrain": "pretrain.steps", "train": "rl.total_steps"}
# Bookkeeping that never makes two presets differ: the overlay names that produced the values.
_NOT_COMPARED = ("overlays",)


def _flat(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in d.items():
        path = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(_flat(value, path + "."))
        else:
            out[path] = value
    return out


def changes(old: dict[str, Any], new: dict[str, Any]) -> dict[str, tuple[Any, Any]]:
    """``{dotted.field: (old, new)}`` for every leaf that differs between two preset dicts."""
    a, b = _flat(old), _flat(new)
    return {k: (a.get(k), b.get(k)) for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)}


def same_but_resumable(a: Any, b: Any, kind: str) -> bool:
    """Whether presets ``a`` and ``b`` agree on every field a resume of ``kind`` may not change."""
    free = set(RESUMABLE[kind]) | set(_NOT_COMPARED)
    diff = changes(a.model_dump(mode="json"), b.model_dump(mode="json"))
    return all(k in free or k.split(".")[0] in free for k in diff)


def resume_preset(
    run_preset: Any,
    kind: str,
    *,
    run: Any,
    presets: list[str] | None = None,
    sets: list[str] | None = None,
    steps: int | None = None,
) -> tuple[Any, dict[str, tuple[Any, Any]]]:
    """The preset a resume of ``kind`` runs with, and what it changes: ``(preset, changes)``.

    ``sets`` and ``steps`` (which sets :data:`STEPS_FIELD`) apply on top of the run's own
    preset. ``presets`` (base then overlays, with the same ``sets``) are a check: resolved as for
    a fresh run (the seed the run's), they must agree with the run's preset outside
    :data:`RESUMABLE`; their values of resumable fields are not taken (only what is set
    explicitly is). CheckpointError (exit 6) naming every field that may not change;
    PresetError for an unknown field or an invalid value.
    """
    from skimo_cli.presets import load_preset, preset_from_dict
    from skimo_cli.presets.loader import apply_sets

    base = run_preset.model_dump(mode="json")
    extra = list(sets or [])
    if steps is not None:
        extra.append(f"{STEPS_FIELD[kind]}={steps}")
    if not presets and not extra:
        return run_preset, {}
    source = f"--set on resume of {run}"  # unknown fields and bad values: PresetError first
    new = preset_from_dict(apply_sets(base, extra), source=source)
    diff = _compared(changes(base, new.model_dump(mode="json")))
    mismatch = dict(diff)
    if presets:  # the seed is the run's unless asked (--seeds K runs share one preset)
        asked = load_preset(presets[0], presets[1:], [f"seed={run_preset.seed}", *extra])
        mismatch.update(_compared(changes(base, asked.model_dump(mode="json"))))
    # what the run is first (its name, its environment), then the rest alphabetically
    refused = sorted(
        (k for k in mismatch if k not in RESUMABLE[kind]),
        key=lambda k: (k != "name", not k.startswith("env."), k),
    )
    if refused:
        shown = "; ".join(f"{k}: {mismatch[k][0]!r} -> {mismatch[k][1]!r}" for k in refused[:5])
        raise CheckpointError(
            f"preset mismatch on resume of {run}: {shown}"
            f"{f' (and {len(refused) - 5} more)' if len(refused) > 5 else ''} "
            f"cannot change on resume (only {', '.join(RESUMABLE[kind])} can); drop "
            f"{'--preset/--set' if presets else 'the --set'} to use the run's own, or start a new run"
        )
    return (new, diff) if diff else (run_preset, {})


def _compared(diff: dict[str, tuple[Any, Any]]) -> dict[str, tuple[Any, Any]]:
    return {k: v for k, v in diff.items() if k.split(".")[0] not in _NOT_COMPARED}
