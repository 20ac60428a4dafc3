"""Comparing presets (torch-free): the fields two presets differ in, and whether a pre-training
made with one can serve a downstream run of the other."""

from __future__ import annotations

from typing import Any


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


def pretrained_mismatch(theirs: dict[str, Any], ours: dict[str, Any]) -> list[str]:
    """What keeps a pre-training with preset dict ``theirs`` from serving ``ours``: the
    environment's dimensions and dataset, and every model field (``theirs`` value first)."""
    problems = [
        f"env.{key}: {theirs.get('env', {}).get(key)!r} != {ours.get('env', {}).get(key)!r}"
        for key in ("obs_dim", "action_dim", "dataset")
        if theirs.get("env", {}).get(key) != ours.get("env", {}).get(key)
    ]
    return problems + diff_presets(theirs.get("model", {}), ours.get("model", {}), "model.")


# What makes a pre-training another method's, beyond the architecture: SkiMo's joint one or
# SPiRL's skills-and-prior-only one (lambda_O = lambda_L = 0, non-joint: presets/spirl.yaml).
METHOD_PRETRAIN_FIELDS = ("joint_training", "recon_coef", "consistency_coef")


def method_mismatch(theirs: dict[str, Any], ours: dict[str, Any]) -> list[str]:
    """The pre-training fields that make ``theirs`` another method's pre-training than the one
    ``ours`` expects (used when a downstream run looks for its pre-training by itself)."""
    a, b = theirs.get("pretrain", {}), ours.get("pretrain", {})
    return [
        f"pretrain.{k}: {a.get(k)!r} != {b.get(k)!r}"
        for k in METHOD_PRETRAIN_FIELDS
        if a.get(k) != b.get(k)
    ]


def preset_label(preset: dict[str, Any]) -> str:
    """``maze + debug``: the base preset and its overlays."""
    return " + ".join([str(preset.get("name"))] + [str(o) for o in preset.get("overlays") or ()])


def preset_flags(preset: dict[str, Any]) -> str:
    """``--preset maze --preset debug``: the options that give ``preset``'s presets again."""
    names = [str(preset.get("name"))] + [str(o) for o in preset.get("overlays") or ()]
    return " ".join(f"--preset {n}" for n in names)


def mismatch_message(
    what: str, theirs: dict[str, Any], ours: dict[str, Any], problems: list[str], shown: int = 5
) -> str:
    """One line: ``what`` was pre-trained with which presets, the differing fields, the fix."""
    fields = "; ".join(problems[:shown]) + (
        f" (+{len(problems) - shown} more)" if len(problems) > shown else ""
    )
    if preset_label(theirs) != preset_label(ours):
        fix = f"give {preset_flags(theirs)} or another pre-training (--pretrained RUN)"
    else:
        fix = (
            "the same presets with other --set values: give the pre-training's --set values "
            "or another pre-training (--pretrained RUN)"
        )
    return f"{what} was pre-trained with {preset_label(theirs)}: {fields}; {fix}"
