"""Load a preset: base file, overlays stacked in order, ``--set a.b=v`` overrides, one validation.

* A base preset is a YAML file with an ``env`` section (``presets/maze.yaml``...).
* An overlay is a YAML file with ``overlay: true``: a partial preset deep-merged onto the base.
  Its optional ``per_preset: {NAME: {...}}`` section is merged only onto the base named NAME
  (the official code's differences are per environment). Its ``description`` is not merged.
  Its optional ``applies_to: [NAME, ...]`` limits it to those base presets (``maze_near``: Maze
  only); stacking it on another base is an error.
* Names resolve to the shipped presets (``skimo presets list``); anything with a path separator
  or a ``.yaml`` suffix is a file.
* ``--set a.b=v`` parses ``v`` as YAML (numbers such as ``1e-3`` are floats) and applies last.

Validation happens once, after every layer is merged, and reports one line per problem:
``<field path>: <rule> (got <value>)``.
"""

from __future__ import annotations

import copy
import os
from importlib import resources
from pathlib import Path
from typing import Any

import yaml
from pydantic import ValidationError

from skimo_cli.errors import PresetError
from skimo_cli.presets.schema import Preset


def presets_dir() -> Path:
    """The shipped presets: ``skimo_cli/_presets`` in a wheel, ``<repo>/presets`` in a checkout."""
    packaged = resources.files("skimo_cli").joinpath("_presets")
    if packaged.is_dir():
        return Path(str(packaged))
    repo = Path(__file__).resolve().parents[3] / "presets"
    if repo.is_dir():
        return repo
    raise PresetError(
        f"shipped presets not found (looked in {packaged} and {repo}); reinstall skimo"
    )


def available_presets() -> dict[str, list[dict[str, str]]]:
    """``{"presets": [...], "overlays": [...]}``, each entry ``{name, description, path}``."""
    out: dict[str, list[dict[str, str]]] = {"presets": [], "overlays": []}
    for path in sorted(presets_dir().glob("*.yaml")):
        data = _read_yaml(path)
        kind = "overlays" if data.get("overlay") else "presets"
        out[kind].append(
            {"name": path.stem, "description": str(data.get("description", "")), "path": str(path)}
        )
    return out


def _resolve(name_or_path: str) -> Path:
    s = str(name_or_path)
    if os.sep in s or "/" in s or s.endswith((".yaml", ".yml")):
        p = Path(s).expanduser()
        if not p.is_file():
            raise PresetError(f"preset file {p} does not exist")
        return p
    p = presets_dir() / f"{s}.yaml"
    if not p.is_file():
        names = sorted(q.stem for q in presets_dir().glob("*.yaml"))
        raise PresetError(
            f"unknown preset '{s}' (available: {', '.join(names)}; or pass a .yaml path)"
        )
    return p


def _read_yaml(path: Path) -> dict[str, Any]:
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except OSError as e:
        raise PresetError(f"{path}: cannot read ({e.strerror})") from None
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" line {mark.line + 1}" if mark is not None else ""
        raise PresetError(f"{path}:{where} invalid YAML ({getattr(e, 'problem', e)})") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise PresetError(
            f"{path}: a preset must be a mapping of sections, got {type(data).__name__}"
        )
    return data


def _deep_merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _deep_merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def parse_set(expr: str) -> tuple[list[str], Any]:
    """``"rl.batch_size=64"`` -> (["rl", "batch_size"], 64)."""
    if "=" not in expr:
        raise PresetError(f"--set '{expr}': expected KEY=VALUE, e.g. rl.batch_size=64")
    key, raw = expr.split("=", 1)
    parts = [p for p in key.strip().split(".") if p]
    if not parts:
        raise PresetError(f"--set '{expr}': empty key")
    return parts, _parse_value(raw.strip())


def _parse_value(raw: str) -> Any:
    for cast in (int, float):
        try:
            return cast(raw)
        except ValueError:
            pass
    try:
        return yaml.safe_load(raw) if raw else ""
    except yaml.YAMLError:
        return raw


def _apply_set(data: dict[str, Any], parts: list[str], value: Any, expr: str) -> None:
    node = data
    for i, p in enumerate(parts[:-1]):
        child = node.get(p)
        if child is None:
            child = node[p] = {}
        if not isinstance(child, dict):
            raise PresetError(f"--set '{expr}': {'.'.join(parts[: i + 1])} is not a section")
        node = child
    node[parts[-1]] = value


def apply_sets(data: dict[str, Any], sets: list[str] | tuple[str, ...]) -> dict[str, Any]:
    """A copy of the preset dict ``data`` with ``--set`` expressions applied (not validated)."""
    out = copy.deepcopy(data)
    for expr in sets:
        parts, value = parse_set(expr)
        _apply_set(out, parts, value, expr)
    return out


def format_validation_error(err: ValidationError, source: str = "preset") -> list[str]:
    """One line per problem: ``<source>: <dotted.path>: <rule> (got <value>)``."""
    lines = []
    for e in err.errors(include_url=False):
        loc = ".".join(str(x) for x in e["loc"]) or "<root>"
        msg = e["msg"]
        if msg.startswith("Value error, "):
            msg = msg[len("Value error, ") :]
        got = e.get("input")
        if e["type"] == "missing":
            lines.append(f"{source}: {loc}: field required")
        elif e["type"] == "extra_forbidden":
            lines.append(f"{source}: {loc}: unknown field (got {got!r}); check the spelling")
        elif isinstance(got, dict):
            lines.append(f"{source}: {loc}: {msg}")
        else:
            lines.append(f"{source}: {loc}: {msg} (got {got!r})")
    return lines


def preset_from_dict(data: dict[str, Any], source: str = "preset") -> Preset:
    """Validate a merged dict into a frozen :class:`Preset` (PresetError lists every problem)."""
    try:
        return Preset.model_validate(data)
    except ValidationError as err:
        problems = format_validation_error(err, source)
        raise PresetError(
            f"{source}: {len(problems)} problem(s)\n" + "\n".join(problems), problems
        ) from None


def preset_to_dict(preset: Preset) -> dict[str, Any]:
    """JSON-compatible dict that :func:`preset_from_dict` turns back into the same preset."""
    return preset.model_dump(mode="json")


def merged_dict(
    name: str, overlays: list[str] | tuple[str, ...] = (), sets: list[str] | tuple[str, ...] = ()
) -> dict[str, Any]:
    """The merged (not yet validated) dict of a base preset, overlays and ``--set`` overrides."""
    base_path = _resolve(name)
    data = _read_yaml(base_path)
    if data.get("overlay"):
        raise PresetError(
            f"'{name}' is an overlay; give a base preset first, e.g. --preset maze --preset {name}"
        )
    data.pop("per_preset", None)
    data.setdefault("name", base_path.stem)
    return apply_overlays(data, overlays, sets)


def apply_overlays(
    data: dict[str, Any],
    overlays: list[str] | tuple[str, ...] = (),
    sets: list[str] | tuple[str, ...] = (),
) -> dict[str, Any]:
    """``overlays`` (names or files) then ``--set`` overrides on a preset dict ``data`` (a base
    preset file's content, or a resolved preset such as a run's ``config.yaml``)."""
    base_name = str(data.get("name"))
    applied: list[str] = list(data.get("overlays", []) or [])
    for ov in overlays:
        ov_path = _resolve(ov)
        ov_data = _read_yaml(ov_path)
        if not ov_data.get("overlay") and "env" in ov_data:
            raise PresetError(
                f"'{ov}' is a base preset, not an overlay; give only one base preset "
                "(overlays have 'overlay: true')"
            )
        ov_data = dict(ov_data)
        ov_data.pop("overlay", None)
        ov_data.pop("description", None)
        per = ov_data.pop("per_preset", None) or {}
        only = ov_data.pop("applies_to", None)
        if only is not None and base_name not in only:
            raise PresetError(
                f"overlay '{ov_path.stem}' applies to preset(s) {', '.join(map(str, only))} only, "
                f"not '{base_name}'; drop it or use one of those base presets"
            )
        if not isinstance(per, dict):
            raise PresetError(f"{ov_path}: per_preset must map preset names to sections")
        data = _deep_merge(data, ov_data)
        if base_name in per:
            data = _deep_merge(data, per[base_name] or {})
        applied.append(ov_path.stem)
    data = apply_sets(data, sets)
    data["overlays"] = applied
    return data


def load_preset(
    name: str, overlays: list[str] | tuple[str, ...] = (), sets: list[str] | tuple[str, ...] = ()
) -> Preset:
    """Resolve and validate a preset. ``name`` is a shipped preset name or a YAML path."""
    source = name if not name.endswith((".yaml", ".yml")) else str(Path(name).name)
    return preset_from_dict(merged_dict(name, overlays, sets), source=source)


def validate_preset_file(path: str) -> Preset:
    """Validate one YAML file: a base preset as is, an overlay on each shipped base preset."""
    p = Path(path).expanduser()
    if not p.is_file():
        raise PresetError(f"preset file {p} does not exist")
    data = _read_yaml(p)
    if not data.get("overlay"):
        data.pop("per_preset", None)
        return preset_from_dict(data, source=p.name)
    problems: list[str] = []
    last: Preset | None = None
    only = data.get("applies_to")
    for entry in available_presets()["presets"]:
        if only is not None and entry["name"] not in only:
            continue
        try:
            last = load_preset(entry["name"], [str(p)])
        except PresetError as e:
            problems.extend(f"{line} [on {entry['name']}]" for line in (e.problems or [e.message]))
    if problems:
        raise PresetError(f"{p.name}: {len(problems)} problem(s)\n" + "\n".join(problems), problems)
    assert last is not None
    return last
