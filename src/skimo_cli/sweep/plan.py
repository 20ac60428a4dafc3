"""Parse, validate and plan a sweep; recognise its cells on disk; write ``sweep.json``.

A sweep varies one preset field (``--param KEY --values V1,V2``) or picks named variants of
Table 1 (``--variant no-cem,...``), and trains every (value, seed) pair as one *cell*:

```
OUT/
  sweep.json                    the plan and the state of every cell (written by the driver)
  pretrain/<label>/             runs_dir of one pre-training (api.pretrain creates <preset>/<time>-pretrain)
  cells/<label>/seed<k>/        runs_dir of one train cell (api.train creates <preset>/<time>-train-seed<k>)
  report/                       skimo report
```

``<label>`` is ``<full.dotted.key>=<canonical value>`` (``rl.use_cem=true``) for ``--param``
sweeps, the variant name for ``--variant`` sweeps, and ``shared`` for the one pre-training that
values which do not change pre-training share.

Every cell's preset is built by the normal loader (``--set key=value`` after the user's
``--set`` list), so every schema and cross-field check applies, before anything runs. A cell is
*finished* when its directory holds a run whose ``summary.json`` says finished and whose
``config.yaml`` -- read through today's schema, so a run made before a field was added still
matches -- equals the cell's resolved preset (seed included); an unfinished matching run is
resumed; a run with any other preset makes the sweep refuse before it starts.
"""

from __future__ import annotations

import datetime as _dt
import difflib
import json
import os
import re
import socket
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, get_args, get_origin

from skimo_cli.errors import CheckpointError, PresetError, UsageError

SWEEP_FILE = "sweep.json"
CELL_FILE = "cell.json"
LOCK_FILE = ".sweep.lock"
FORMAT = "skimo-sweep"
VERSION = 1
SHARED = "shared"
EXTERNAL = "external"
NONE = "none"  # the pre-training "id" of a flat method's cells (TD-MPC): nothing pre-trained
# A run that no process of this sweep holds but whose files changed this recently may still be
# written by a process started by hand (`skimo train ... --runs-dir OUT/cells/...`): never resume it.
LIVE_WINDOW_S = 300.0

# Short names for --param (documented in docs/ablate.md); anything else is a full dotted path.
ALIASES: dict[str, str] = {
    "H": "model.skill_horizon",
    "N": "rl.planning_horizon",
    "skill_dim": "model.skill_dim",
    "joint_training": "pretrain.joint_training",
    "use_cem": "rl.use_cem",
    "freeze_model": "rl.freeze_model",
}

# The ablations of Table 1 / Fig. 5 and appendix A as preset overrides (algorithm.md §10).
# A variant whose keys change what pre-training learns gets its own pre-training.
VARIANTS: dict[str, tuple[str, list[str]]] = {
    "skimo": ("SkiMo, unmodified (the baseline of every ablation)", []),
    "no-joint-training": (
        "SkiMo w/o joint training: skills enter the dynamics detached, three optimisers "
        "(algorithm.md §2.4, §10); its own pre-training",
        ["pretrain.joint_training=false"],
    ),
    "no-cem": (
        "SkiMo w/o CEM: act with the task policy instead of planning (algorithm.md §10)",
        ["rl.use_cem=false"],
    ),
    "frozen-model": (
        "No model fine-tuning: E and D frozen during downstream RL (appendix A)",
        ["rl.freeze_model=true"],
    ),
    "sac": (
        "SkiMo+SAC: model-free prior-regularised SAC in skill space from the same pre-training "
        "(README: use_cem=false n_skill=1 prior_reg_critic=true sac=true; algorithm.md §10)",
        ["rl.sac=true", "rl.use_cem=false", "rl.prior_reg_critic=true", "rl.planning_horizon=1"],
    ),
    "single-step-dynamics": (
        "SkiMo w/ single-step dynamics: a one-step skill-conditioned model rolled H times per "
        "skill (algorithm.md §10); its own pre-training",
        ["model.dynamics=single_step"],
    ),
}

# Methods of Fig. 4 given as preset overlays (presets/<name>.yaml). As a --variant a method is
# the fields its overlay changes on the sweep's presets (method_sets), so its cells are ordinary
# --set cells; one that changes pre-training gets its own pre-training like any variant.
METHOD_VARIANTS: dict[str, str] = {
    "spirl": "SPiRL (Fig. 4): skills and prior pre-trained without the model, then "
    "prior-regularised SAC in skill space (presets/spirl.yaml, algorithm.md §10); its own "
    "pre-training",
    "spirl_tdmpc": "SPiRL+TD-MPC (Fig. 4): frozen SPiRL skills and prior, a TD-MPC model and "
    "policy learned from scratch in skill space (presets/spirl_tdmpc.yaml, algorithm.md §10); "
    "shares SPiRL's pre-training",
    "tdmpc": "TD-MPC (Fig. 4): flat model-based RL on primitive actions, no skills, no prior, no "
    "offline data (presets/tdmpc.yaml, algorithm.md §10); nothing pre-trained",
    "spirl_dreamer": "SPiRL+Dreamer (Fig. 4): frozen SPiRL skills and prior, an RSSM world model "
    "and lambda-return actor-critic over imagined skills (presets/spirl_dreamer.yaml, "
    "algorithm.md §10); shares SPiRL's pre-training",
    "dreamer": "Dreamer (Fig. 4): flat RSSM world model and actor-critic on primitive actions "
    "(presets/dreamer.yaml, algorithm.md §10); nothing pre-trained",
}


def method_sets(base: str, overlays: list[str], sets: list[str], method: str) -> list[str]:
    """The ``--set`` entries that turn ``base + overlays + sets`` into ``method``'s preset."""
    from skimo_cli.presets import load_preset
    from skimo_cli.runlog.resume import changes

    ours = load_preset(base, overlays, sets).model_dump(mode="json")
    theirs = load_preset(base, [*overlays, method], sets).model_dump(mode="json")
    diff = changes(ours, theirs)
    return [f"{k}={json.dumps(new)}" for k, (_old, new) in diff.items() if k != "overlays"]


# Which fields change what pre-training learns (and so need a pre-training per value):
# every model.* field (architecture; the train preset must match the checkpoint there), every
# pretrain.* field except the five that only decide logging and checkpoints, and the env.* fields that pick the
# data or change how pre-training reads it. rl.*, cem.*, eval.* and the other env.* fields
# (gym id, episode length, tasks, reward) act only downstream: their values share one.
PRETRAIN_ENV_FIELDS = frozenset({"kind", "dataset", "obs_dim", "action_dim", "state_normalization"})
PRETRAIN_LOGGING_FIELDS = frozenset(
    {"log_every", "val_every", "checkpoint_every", "checkpoint_minutes", "log_windows"}
)
_NOT_SWEEPABLE = {
    "seed": "seeds are swept with --seeds K (train seeds 0..K-1)",
    "name": "the preset name is not a hyperparameter",
    "description": "not a hyperparameter",
    "overlays": "give overlays with --preset",
}
_SAFE_LABEL = re.compile(r"^[A-Za-z0-9_.+\-]+$")


def needs_own_pretraining(key: str) -> bool:
    """True when the dotted preset field ``key`` changes what pre-training learns."""
    section, _, leaf = key.partition(".")
    if section == "model":
        return True
    if section == "pretrain":
        return leaf not in PRETRAIN_LOGGING_FIELDS
    if section == "env":
        return leaf in PRETRAIN_ENV_FIELDS
    return False


def leaf_fields() -> dict[str, Any]:
    """Every leaf field of the preset schema: dotted path -> pydantic FieldInfo."""
    from pydantic import BaseModel

    from skimo_cli.presets.schema import Preset

    out: dict[str, Any] = {}
    for name, info in Preset.model_fields.items():
        ann = info.annotation
        if isinstance(ann, type) and issubclass(ann, BaseModel):
            for leaf, sub in ann.model_fields.items():
                out[f"{name}.{leaf}"] = sub
        else:
            out[name] = info
    return out


def resolve_param(key: str) -> str:
    """An alias or dotted path -> the dotted path of a sweepable leaf field (UsageError else)."""
    dotted = ALIASES.get(key, key)
    if dotted in _NOT_SWEEPABLE:
        raise UsageError(f"--param {key}: {_NOT_SWEEPABLE[dotted]}")
    fields = leaf_fields()
    if dotted not in fields:
        leaf = dotted.split(".")[-1]
        close = [p for p in fields if p.split(".")[-1] == leaf] or difflib.get_close_matches(
            dotted, list(fields), n=3
        )
        hint = f"did you mean {' or '.join(close)}? " if close else ""
        aliases = ", ".join(f"{a} = {p}" for a, p in ALIASES.items())
        raise UsageError(
            f"--param {key}: not a preset field ({hint}full paths are listed in docs/presets.md; "
            f"aliases: {aliases})"
        )
    ann = fields[dotted].annotation
    if get_origin(ann) in (tuple, list) or any(
        get_origin(a) in (tuple, list) for a in get_args(ann)
    ):
        raise UsageError(
            f"--param {dotted}: a list field cannot be swept (values are split at ',')"
        )
    return dotted


def canonical(value: Any) -> str:
    """The value as the label writes it: true/false, 3, 0.001, null, a plain string."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return repr(value)
    return str(value)


def _lookup(preset: Any, dotted: str) -> Any:
    obj = preset
    for part in dotted.split("."):
        obj = getattr(obj, part)
    return obj


def _set_key(expr: str) -> str:
    return expr.split("=", 1)[0].strip()


# ----------------------------------------------------------------------------- the plan
@dataclass
class SweepSpec:
    """What the user asked for (the ``skimo ablate`` options)."""

    presets: list[str]
    sets: list[str] = field(default_factory=list)
    param: str | None = None
    values: list[str] | None = None
    variants: list[str] | None = None
    seeds: int = 1
    steps: int | None = None
    pretrain_steps: int | None = None
    pretrained: str | None = None
    out: str | None = None
    runs_dir: str | None = None
    data_dir: str | None = None


@dataclass
class Group:
    """One value (or variant) of the sweep: its label and the --set entries it adds."""

    label: str
    sets: list[str]
    value: str | None = None
    variant: str | None = None
    description: str = ""
    own_pretraining: bool = False
    pretraining: str = ""  # id of the pre-training cell, or "external"


@dataclass
class PretrainCell:
    id: str  # "pretrain/<label>"
    label: str
    runs_dir: str  # relative to OUT
    sets: list[str]
    steps: int | None  # --steps of api.pretrain (None: the preset's pretrain.steps)
    expect: dict[str, Any]  # the resolved preset
    used_by: list[str] = field(default_factory=list)

    kind = "pretrain"
    seed = None

    @property
    def total(self) -> int:
        return int(self.expect["pretrain"]["steps"])


@dataclass
class TrainCell:
    id: str  # "<label>/seed<k>"
    label: str
    seed: int
    runs_dir: str  # relative to OUT
    sets: list[str]  # --set list of api.train (user sets + the group's)
    steps: int | None  # --steps of api.train (None: the preset's rl.total_steps)
    expect: dict[str, Any]  # the resolved preset, seed included
    pretraining: str  # a PretrainCell id, or "external"

    kind = "train"

    @property
    def total(self) -> int:
        return int(self.expect["rl"]["total_steps"])


@dataclass
class Plan:
    out: Path
    spec: dict[str, Any]  # normalised request, compared to an existing sweep.json's
    preset_name: str
    param: str | None
    groups: list[Group]
    pretrainings: list[PretrainCell]
    cells: list[TrainCell]
    external: dict[str, str] | None = None  # {"given", "checkpoint", "run"} of --pretrained

    def all_cells(self) -> list[PretrainCell | TrainCell]:
        return [*self.pretrainings, *self.cells]


def _validate_group(
    base: str, overlays: list[str], sets: list[str], what: str, problems: list[str]
) -> Any:
    from skimo_cli.presets import load_preset

    try:
        return load_preset(base, overlays, sets)
    except PresetError as e:
        problems.extend(f"{what}: {line}" for line in (e.problems or [e.message]))
        return None


def build_plan(spec: SweepSpec, *, now: _dt.datetime | None = None) -> Plan:
    """Validate everything and decide every cell (writes nothing; cells on disk: inspect_plan)."""
    from skimo_cli.presets import load_preset, preset_to_dict

    if not spec.presets:
        raise UsageError(
            "skimo ablate needs a base preset: --preset maze|kitchen|misaligned_kitchen|calvin "
            "(then overlays: --preset debug ...)"
        )
    if (spec.param is None) == (spec.variants is None):
        raise UsageError("give either --param KEY --values V1,V2,... or --variant NAME[,NAME...]")
    if spec.param is not None and not spec.values:
        raise UsageError(f"--param {spec.param} needs --values V1,V2,...")
    if spec.variants is not None and spec.values:
        raise UsageError("--values goes with --param, not with --variant")
    for name, v in (("--seeds", spec.seeds), ("--steps", spec.steps)):
        if v is not None and v <= 0:
            raise UsageError(f"{name} must be positive (got {v})")
    if spec.pretrain_steps is not None and spec.pretrain_steps <= 0:
        raise UsageError(f"--pretrain-steps must be positive (got {spec.pretrain_steps})")
    if spec.pretrained is not None and spec.pretrain_steps is not None:
        raise UsageError("--pretrain-steps and --pretrained are exclusive (nothing is pre-trained)")
    base, overlays = spec.presets[0], list(spec.presets[1:])
    base_preset = load_preset(base, overlays, spec.sets)  # the user's --set list, validated once
    problems: list[str] = []
    groups: list[Group] = []
    key: str | None = None
    if spec.param is not None:
        key = resolve_param(spec.param)
        clash = [s for s in spec.sets if _set_key(s) == key]
        if clash:
            raise UsageError(f"--set {clash[0]} sets the swept field {key}; drop it")
        raws = [v.strip() for v in (spec.values or [])]
        if any(not v for v in raws):
            raise UsageError(f"--values: empty value in {','.join(spec.values or [])!r}")
        for raw in raws:
            preset = _validate_group(
                base,
                overlays,
                [*spec.sets, f"{key}={raw}"],
                f"--param {key} value {raw!r}",
                problems,
            )
            if preset is None:
                continue
            value = canonical(_lookup(preset, key))
            if not _SAFE_LABEL.match(value):
                problems.append(
                    f"--param {key} value {raw!r}: {value!r} cannot name a directory "
                    "(letters, digits, '_', '.', '+', '-' only)"
                )
                continue
            label = f"{key}={value}"
            if any(g.label == label for g in groups):
                problems.append(f"--param {key} value {raw!r}: the same value as another ({label})")
                continue
            groups.append(
                Group(
                    label,
                    [f"{key}={value}"],
                    value=value,
                    own_pretraining=needs_own_pretraining(key),
                )
            )
    else:
        names = [n.strip() for n in (spec.variants or [])]
        for name in names:
            if name not in VARIANTS and name not in METHOD_VARIANTS:
                known = ", ".join([*VARIANTS, *METHOD_VARIANTS])
                raise UsageError(f"--variant {name}: unknown (choose from: {known})")
            if names.count(name) > 1:
                raise UsageError(f"--variant {name}: given twice")
        for name in names:
            if name in METHOD_VARIANTS:
                description = METHOD_VARIANTS[name]
                try:
                    vsets = method_sets(base, overlays, spec.sets, name)
                except PresetError as e:
                    problems.extend(f"--variant {name}: {ln}" for ln in (e.problems or [e.message]))
                    continue
            else:
                description, vsets = VARIANTS[name]
            preset = _validate_group(
                base, overlays, [*spec.sets, *vsets], f"--variant {name}", problems
            )
            if preset is None:
                continue
            changes = any(needs_own_pretraining(_set_key(s)) for s in vsets)
            groups.append(
                Group(
                    name,
                    list(vsets),
                    variant=name,
                    description=description,
                    own_pretraining=changes,
                )
            )
    if problems:
        raise PresetError(
            f"the sweep is rejected: {len(problems)} problem(s)\n" + "\n".join(problems), problems
        )

    # -- pre-trainings: one per value that changes pre-training, one shared by the others
    own = [g for g in groups if g.own_pretraining]
    if own and spec.pretrained is not None:
        what = key if key is not None else ", ".join(g.label for g in own)
        raise UsageError(
            f"--pretrained supplies one shared pre-training, but {what} changes what pre-training "
            "learns: the sweep pre-trains each of those values itself (same budget for all); "
            "drop --pretrained"
        )
    pretrain_extra = [f"pretrain.steps={spec.pretrain_steps}"] if spec.pretrain_steps else []
    pretrainings: list[PretrainCell] = []
    external: dict[str, str] | None = None

    def _pretrain_cell(label: str, sets: list[str]) -> PretrainCell:
        preset = load_preset(base, overlays, [*sets, *pretrain_extra])
        return PretrainCell(
            id=f"pretrain/{label}", label=label, runs_dir=f"pretrain/{label}", sets=sets,
            steps=spec.pretrain_steps, expect=preset_to_dict(preset),
        )  # fmt: skip

    by_content: dict[str, PretrainCell] = {}  # groups whose pre-trainings are the same share one
    for g in groups:
        if load_preset(base, overlays, [*spec.sets, *g.sets]).model.low_level == "primitive":
            g.own_pretraining, g.pretraining = False, NONE  # a flat method: nothing to pre-train
            continue
        if g.own_pretraining:
            cell = _pretrain_cell(g.label, [*spec.sets, *g.sets])
            key = _pretraining_key(cell.expect)
            if key in by_content:
                g.pretraining = by_content[key].id
                continue
            by_content[key] = cell
            pretrainings.append(cell)
            g.pretraining = cell.id
    shared = [g for g in groups if not g.own_pretraining and g.pretraining != NONE]
    if shared:
        if spec.pretrained is not None:
            external = _external_pretrained(
                spec.pretrained, base, overlays, [*spec.sets, *shared[0].sets]
            )
            for g in shared:
                g.pretraining = EXTERNAL
        else:
            cell = _pretrain_cell(SHARED, list(spec.sets))
            pretrainings.insert(0, cell)
            for g in shared:
                g.pretraining = cell.id

    # -- train cells: one per (value, seed)
    steps_extra = [f"rl.total_steps={spec.steps}"] if spec.steps else []
    cells: list[TrainCell] = []
    for g in groups:
        for k in range(spec.seeds):
            sets = [*spec.sets, *g.sets]
            preset = load_preset(base, overlays, [*sets, *steps_extra, f"seed={k}"])
            cells.append(
                TrainCell(
                    id=f"{g.label}/seed{k}", label=g.label, seed=k,
                    runs_dir=f"cells/{g.label}/seed{k}", sets=sets, steps=spec.steps,
                    expect=preset_to_dict(preset), pretraining=g.pretraining,
                )
            )  # fmt: skip
    for p in pretrainings:
        p.used_by = [g.label for g in groups if g.pretraining == p.id]
    if pretrainings:
        _check_datasets(pretrainings, spec.data_dir)

    normalised = {
        "presets": list(spec.presets),
        "sets": list(spec.sets),
        "param": key,
        "param_given": spec.param,
        "values": [g.value for g in groups] if key is not None else None,
        "variants": [g.variant for g in groups] if key is None else None,
        "seeds": spec.seeds,
        "steps": spec.steps,
        "pretrain_steps": spec.pretrain_steps,
        "pretrained": spec.pretrained,
    }
    out = _resolve_out(spec, base_preset.name, key, normalised, now)
    return Plan(
        out=out, spec=normalised, preset_name=base_preset.name, param=key, groups=groups,
        pretrainings=pretrainings, cells=cells, external=external,
    )  # fmt: skip


def _pretraining_key(expect: dict[str, Any]) -> str:
    """What a pre-training learns from (env, model, pre-training fields): equal keys, equal runs."""
    return json.dumps(
        {k: expect.get(k) for k in ("env", "model", "pretrain", "seed")}, sort_keys=True
    )


def _external_pretrained(
    given: str, base: str, overlays: list[str], sets: list[str]
) -> dict[str, str]:
    """Check ``--pretrained`` fits the cells (architecture, env dims, dataset) before anything runs."""
    from skimo_cli.jobs import load_pretrained
    from skimo_cli.presets import load_preset

    ckpt = load_pretrained(Path(given).expanduser(), load_preset(base, overlays, sets))
    path = Path(ckpt["path"]).resolve()
    run = path.parent.parent if path.parent.name == "checkpoints" else path.parent
    return {"given": given, "checkpoint": str(path), "run": str(run)}


def _check_datasets(pretrainings: list[PretrainCell], data_dir: str | None) -> None:
    from skimo_cli.data.formats import resolve_dataset_path

    for name in sorted({p.expect["env"]["dataset"] for p in pretrainings}):
        resolve_dataset_path(name, data_dir)  # DataError with the command that makes it


def _resolve_out(
    spec: SweepSpec, preset_name: str, key: str | None, normalised: dict[str, Any], now: Any
) -> Path:
    """--out, else the newest <runs>/ablate/<preset>-<param>-* of the same plan, else a new name."""
    from skimo_cli.paths import runs_root

    if spec.out is not None:
        return Path(spec.out).expanduser()
    root = runs_root(spec.runs_dir) / "ablate"
    slug = key if key is not None else "variants"
    for candidate in sorted(root.glob(f"{preset_name}-{slug}-*"), reverse=True):
        existing = read_sweep(candidate)
        if existing is not None and existing.get("spec") == normalised:
            return candidate
    now = now or _dt.datetime.now(_dt.timezone.utc)
    return root / f"{preset_name}-{slug}-{now.strftime('%Y%m%d-%H%M%S')}"


# ----------------------------------------------------------------------------- cells on disk
@dataclass
class CellState:
    status: str  # "new" | "done" | "resume" | "live" (another process may be writing it)
    run: str | None = None
    step: int = 0
    note: str = ""


def _run_pattern(cell: PretrainCell | TrainCell) -> re.Pattern[str]:
    suffix = "pretrain" if cell.kind == "pretrain" else f"train-seed{cell.seed}"
    return re.compile(rf"^\d{{8}}-\d{{6}}-{suffix}(-\d+)?$")


def cell_runs(cell_dir: Path, cell: PretrainCell | TrainCell) -> list[Path]:
    """Run directories of this cell's kind under its runs_dir (oldest first)."""
    parent = Path(cell_dir) / str(cell.expect["name"])
    if not parent.is_dir():
        return []
    pat = _run_pattern(cell)
    return sorted(p for p in parent.iterdir() if p.is_dir() and pat.match(p.name))


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return None
    return data if isinstance(data, dict) else None


def _last_step(run: Path) -> int:
    path = run / "metrics.jsonl"
    try:
        with open(path, "rb") as f:
            f.seek(max(0, path.stat().st_size - 4096))
            lines = f.read().decode("utf-8", "replace").splitlines()
    except OSError:
        return 0
    for line in reversed(lines):
        try:
            return int(json.loads(line).get("step", 0))
        except (json.JSONDecodeError, ValueError, AttributeError):
            continue
    return 0


def _pid_alive(pid: int) -> bool:
    from skimo_cli.runlog.lock import pid_alive

    return pid_alive(pid)


def _newest_mtime(run: Path) -> float:
    times = []
    for rel in ("metrics.jsonl", "summary.json", "checkpoints/latest", "config.yaml"):
        try:
            times.append((run / rel).stat().st_mtime)
        except OSError:
            continue
    logs = run / "logs"
    if logs.is_dir():
        times.extend(p.stat().st_mtime for p in logs.iterdir() if p.is_file())
    return max(times, default=0.0)


def _live_reason(cell_dir: Path, run: Path) -> str | None:
    """Why ``run`` may still be written by another process (None: it is not)."""
    status = _read_json(Path(cell_dir) / CELL_FILE)
    if status is not None and status.get("status") == "running":
        if status.get("host") == socket.gethostname():
            if _pid_alive(int(status.get("pid", -1))):
                return f"its cell process (pid {status.get('pid')}) is still running"
            return None  # a sweep process that died: safe to resume
    elif status is not None:
        return None  # the sweep recorded how the cell ended
    newest = _newest_mtime(run)
    try:
        if (run / "summary.json").stat().st_mtime >= newest:
            return None  # a loop writes summary.json last, as it ends: nothing came after it
    except OSError:
        pass
    age = time.time() - newest
    if age < LIVE_WINDOW_S:
        return (
            f"its files changed {age:.0f} s ago and no sweep holds it (started by hand?); wait "
            f"until it ends, or if it was killed, re-run in {LIVE_WINDOW_S - age:.0f} s"
        )
    return None


def _same_run(recorded: str, expected: Path) -> bool:
    """Does the checkpoint/run path ``recorded`` (maybe relative) belong to run ``expected``?"""
    p = Path(recorded)
    run = p.parent.parent if p.parent.name == "checkpoints" else (p if p.is_dir() else p.parent)
    if run.exists() and expected.exists():
        return os.path.samefile(run, expected)
    return run.name == expected.name


def inspect_cell(
    cell_dir: Path,
    cell: PretrainCell | TrainCell,
    *,
    check_live: bool = True,
    cell_id: str = "",
    pretrained_run: Path | None = None,
) -> CellState:
    """State of one cell from its directory; UsageError if it holds a run of another preset.

    ``pretrained_run``: for a train cell, the pre-training run its runs must have started from.
    """
    import yaml

    from skimo_cli.engine.checkpoint import diff_presets
    from skimo_cli.presets import preset_from_dict, preset_to_dict

    cid = cell_id or cell.id
    expected = preset_from_dict(cell.expect, source=f"cell {cid}")
    runs: list[tuple[Path, dict[str, Any] | None]] = []
    for run in cell_runs(cell_dir, cell):
        cfg = run / "config.yaml"
        if not cfg.is_file():
            continue  # a directory created in the instant before its config: never trained
        try:
            theirs = preset_from_dict(
                yaml.safe_load(cfg.read_text(encoding="utf-8")), source=str(cfg)
            )
        except (PresetError, yaml.YAMLError, OSError) as e:
            first = (getattr(e, "problems", None) or [str(e)])[0]
            raise UsageError(
                f"cell {cid}: {cfg} is not a valid preset for this skimo ({first}); "
                "give another --out for this sweep"
            ) from None
        if theirs != expected:
            diffs = diff_presets(preset_to_dict(theirs), preset_to_dict(expected))
            shown = "; ".join(diffs[:4]) + (" ..." if len(diffs) > 4 else "")
            raise UsageError(
                f"cell {cid}: {run} was made with another preset (run != sweep: {shown}); "
                "give another --out for this sweep"
            )
        if pretrained_run is not None:
            manifest = _read_json(run / "manifest.json") or {}
            recorded = manifest.get("pretrained")
            if recorded and not _same_run(str(recorded), pretrained_run):
                raise UsageError(
                    f"cell {cid}: {run} was trained from the pre-training {recorded}, but the "
                    f"sweep uses {pretrained_run}; give another --out for this sweep"
                )
        runs.append((run, _read_json(run / "summary.json")))
    if not runs:
        return CellState("new")
    finished = [r for r, s in runs if s is not None and s.get("finished")]
    if finished:
        return CellState("done", str(finished[-1]), _last_step(finished[-1]))
    if check_live:
        for run, _ in runs:
            reason = _live_reason(cell_dir, run)
            if reason is not None:
                return CellState("live", str(run), _last_step(run), note=reason)
    resumable = [r for r, _ in runs if (r / "checkpoints" / "latest").is_file()]
    if resumable:
        return CellState("resume", str(resumable[-1]), _last_step(resumable[-1]))
    return CellState(
        "new",
        note=f"{runs[-1][0].name} stopped before its first checkpoint; a fresh run starts beside it",
    )


def refuse_live(states: dict[str, CellState]) -> None:
    """UsageError naming the first cell whose run another process may still be writing."""
    for cid, st in states.items():
        if st.status == "live":
            raise UsageError(f"cell {cid}: {st.run} may still be running: {st.note}")


def inspect_plan(plan: Plan, *, check_live: bool = True) -> dict[str, CellState]:
    """The state of every cell, or UsageError naming the first cell that does not fit."""
    states: dict[str, CellState] = {}
    for p in plan.pretrainings:
        states[p.id] = inspect_cell(plan.out / p.runs_dir, p, check_live=check_live)
    for c in plan.cells:
        pre: Path | None
        if c.pretraining == EXTERNAL:
            pre = Path(plan.external["run"]) if plan.external else None
        elif c.pretraining == NONE:
            pre = None
        else:
            st = states[c.pretraining]
            pre = Path(st.run) if st.status == "done" and st.run else None
        states[c.id] = inspect_cell(
            plan.out / c.runs_dir, c, check_live=check_live, pretrained_run=pre
        )
    return states


# ----------------------------------------------------------------------------- sweep.json
def read_sweep(out: Path) -> dict[str, Any] | None:
    return _read_json(Path(out) / SWEEP_FILE)


def sweep_document(
    plan: Plan, states: dict[str, dict[str, Any]], *, argv: list[str] | None = None,
    created_at: str | None = None,
) -> dict[str, Any]:  # fmt: skip
    """The content of sweep.json: the request, the plan and each cell's last known state."""
    now = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")

    def _cell(c: PretrainCell | TrainCell) -> dict[str, Any]:
        d = {k: v for k, v in asdict(c).items() if k != "expect"}
        d["kind"] = c.kind
        d["total_steps"] = c.total
        d.update(states.get(c.id, {}))
        return d

    return {
        "format": FORMAT,
        "version": VERSION,
        "created_at": created_at or now,
        "updated_at": now,
        "argv": list(argv or []),
        "spec": plan.spec,
        "preset": plan.preset_name,
        "param": plan.param,
        "groups": [asdict(g) for g in plan.groups],
        "pretrained": plan.external,
        "pretrainings": [_cell(p) for p in plan.pretrainings],
        "cells": [_cell(c) for c in plan.cells],
    }


def write_sweep(
    plan: Plan, states: dict[str, dict[str, Any]], *, argv: list[str] | None = None
) -> Path:
    from skimo_cli.fsutil import atomic_write_json

    old = read_sweep(plan.out)
    created = old.get("created_at") if old else None
    path = plan.out / SWEEP_FILE
    atomic_write_json(path, sweep_document(plan, states, argv=argv, created_at=created))
    return path


@contextmanager
def sweep_lock(out: Path) -> Iterator[None]:
    """One driver per OUT at a time (a stale lock of a dead process on this host is taken over)."""
    from skimo_cli.runlog.lock import dir_lock

    with dir_lock(out, "skimo ablate", name=LOCK_FILE):
        yield


def find_cell_run(cell_dir: Path, cell: PretrainCell | TrainCell) -> Path:
    """The finished run of a cell (CheckpointError if it has none)."""
    state = inspect_cell(cell_dir, cell, check_live=False)
    if state.status != "done" or state.run is None:
        raise CheckpointError(f"{cell.id} has no finished run under {cell_dir}")
    return Path(state.run)
