"""Reports over seeds and values: learning curves, final table, Maze replay-buffer coverage.

Input: a sweep directory (``sweep.json`` and/or ``cells/<label>/seed<k>/``), one train run
directory, or any directory holding train runs (several seeds, several settings). Runs are
grouped by sweep label, else by the preset fields that differ between them (seed excepted).

Output (``<target>/report/`` unless told otherwise):

* ``curves.png`` -- the style of the paper's Figs. 6-8: x = env steps, y = success rate (Maze)
  or completed subtasks (Kitchen, CALVIN); per group the mean over seeds with a ±1 std band
  (algorithm.md §7: "Shading is ±1 std across seeds"). Left: the training-episode score
  smoothed like the paper (EMA with weight 0.99, started from the mean of the first 10 values
  as the official plot script does; algorithm.md §5/§7). Right, when the runs evaluated
  periodically: the evaluation score.
* ``curves.csv`` -- the numbers behind the picture (group, series, step, mean, std, n).
* ``final.csv`` / ``final.md`` -- per group: seeds, runs finished, env steps reached, mean ± std
  of the final smoothed training score and of the final evaluation score.
* ``windows.csv`` / ``windows.md`` -- per group and 25k-step window: each seed's mean training
  score there, mean ± std over seeds, episodes, evaluations (unsmoothed; the studies' tables).
* ``coverage.png`` (Maze) -- appendix B.1 / Fig. 9: every state of the training episodes in
  the replay buffer of the run's latest checkpoint (one per skill, i.e. every H env steps),
  early episodes light and recent ones dark, over the maze walls; one panel per group (its
  lowest seed). The checkpoint holds the whole buffer in one file, so this is one read per
  panel instead of decoding every MCAP message.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import textwrap
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from skimo_cli.errors import CheckpointError

EMA_WEIGHT = 0.99  # algorithm.md §5: the paper's curves are EMA(0.99)-smoothed
EMA_INIT = 10  # official plot script: the EMA starts at the mean of the first 10 values
GRID_POINTS = 200


@dataclass
class RunData:
    path: Path
    preset: dict[str, Any]
    seed: int
    episodes: list[tuple[int, float]]  # (env step at the episode end, score)
    evals: list[tuple[int, float]]
    summary: dict[str, Any] | None
    # the pre-training the run started from: (its content's sha256 or path, its path), or None
    pretrained: tuple[str, str] | None = None

    @property
    def last_step(self) -> int:
        steps = [s for s, _ in self.episodes] + [s for s, _ in self.evals]
        return max(steps, default=0)

    @property
    def finished(self) -> bool:
        return bool(self.summary and self.summary.get("finished"))


@dataclass
class GroupData:
    label: str
    runs: list[RunData] = field(default_factory=list)


def ema(values: list[float], weight: float = EMA_WEIGHT, init: int = EMA_INIT) -> list[float]:
    """s_i = w s_{i-1} + (1 - w) x_i with s_0 = mean of the first ``init`` values."""
    if not values:
        return []
    last = sum(values[:init]) / len(values[:init])
    out = []
    for x in values:
        last = weight * last + (1.0 - weight) * x
        out.append(last)
    return out


# ----------------------------------------------------------------------------- finding runs
def _is_train_run(path: Path) -> bool:
    if not (path / "config.yaml").is_file() or not (path / "manifest.json").is_file():
        return False
    try:
        manifest = json.loads((path / "manifest.json").read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return False
    return str(manifest.get("command", "")).startswith("train")


def _train_runs_below(root: Path) -> list[Path]:
    """Every training run under ``root``, following symbolic links to folders (a comparison
    folder of links to runs elsewhere is the usual way to group them), each real folder once."""
    if _is_train_run(root):
        return [root]
    found: list[Path] = []
    seen: set[str] = set()
    for folder, subdirs, files in os.walk(root, followlinks=True):
        real = os.path.realpath(folder)
        if real in seen:  # a link back up the tree, or two links to one run
            subdirs[:] = []
            continue
        seen.add(real)
        if "manifest.json" in files and _is_train_run(Path(folder)):
            found.append(Path(folder))
            subdirs[:] = [d for d in subdirs if d not in ("checkpoints", "logs", "eval")]
    return sorted(found)


def load_run(path: Path) -> RunData:
    import yaml

    from skimo_cli.runlog.metrics import read_metrics

    preset = yaml.safe_load((path / "config.yaml").read_text(encoding="utf-8")) or {}
    summary = None
    if (path / "summary.json").is_file():
        try:
            summary = json.loads((path / "summary.json").read_text(encoding="utf-8"))
        except json.JSONDecodeError:
            summary = None
    episodes, evals = [], []
    for rec in read_metrics(path):
        if rec.get("phase") == "episode" and isinstance(rec.get("score"), (int, float)):
            episodes.append((int(rec["step"]), float(rec["score"])))
        elif rec.get("phase") == "eval" and isinstance(rec.get("eval/score"), (int, float)):
            evals.append((int(rec["step"]), float(rec["eval/score"])))
    pretrained = None
    try:
        manifest = json.loads((path / "manifest.json").read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        manifest = {}
    ck = manifest.get("pretrained_checkpoint")
    if isinstance(ck, dict) and ck.get("path"):
        pretrained = (str(ck.get("sha256") or ck["path"]), str(ck["path"]))
    elif isinstance(manifest.get("pretrained"), str):
        pretrained = (manifest["pretrained"], manifest["pretrained"])
    return RunData(path, preset, int(preset.get("seed", 0)), episodes, evals, summary, pretrained)


def _best_run(runs: list[Path]) -> Path:
    """The run a cell stands for: its finished one, else the newest."""
    finished = []
    for r in runs:
        try:
            if json.loads((r / "summary.json").read_text(encoding="utf-8")).get("finished"):
                finished.append(r)
        except (OSError, json.JSONDecodeError):
            continue
    return (finished or runs)[-1]


def _flatten(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = json.dumps(v) if isinstance(v, list) else v
    return out


def _format(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return f"{v:g}"
    if isinstance(v, str) and v.startswith("["):  # a list, flattened to JSON: [18, 18]
        try:
            items = json.loads(v)
        except ValueError:
            return v
        if isinstance(items, list):
            return "[" + ", ".join(_format(x) for x in items) + "]"
    return "null" if v is None else str(v)


def _same(a: Any, b: Any) -> bool:
    return json.dumps(a, sort_keys=True, default=str) == json.dumps(b, sort_keys=True, default=str)


def _complete(preset: dict[str, Any]) -> dict[str, Any]:
    """A run's preset with the fields added to the schema since it was written at their
    defaults (what the run was made with), so they do not read as differences between runs;
    the preset as it is when it no longer validates."""
    from skimo_cli.errors import SkimoError
    from skimo_cli.presets import preset_from_dict

    try:
        return preset_from_dict(preset).model_dump(mode="json")
    except (SkimoError, ValueError, TypeError):
        return preset


def _resolved(preset: dict[str, Any]) -> dict[str, Any] | None:
    """The flat preset a run's base preset and overlays give without any --set (None when they
    no longer resolve, e.g. an overlay renamed since)."""
    from skimo_cli.errors import SkimoError
    from skimo_cli.presets import load_preset

    try:
        got = load_preset(str(preset.get("name")), list(preset.get("overlays") or []), [])
    except (SkimoError, OSError, ValueError):
        return None
    return _flatten(got.model_dump(mode="json"))


def _short_names(keys: list[str]) -> dict[str, str]:
    """Each dotted field by its shortest dotted suffix that no other key in ``keys`` shares."""
    out = {}
    for k in keys:
        parts = k.split(".")
        for n in range(1, len(parts) + 1):
            cand = ".".join(parts[-n:])
            if not any(o != k and (o == cand or o.endswith("." + cand)) for o in keys):
                out[k] = cand
                break
        else:
            out[k] = k
    return out


# Fields that decide when a run logs, evaluates or checkpoints, not what it learns: never in a
# label (two runs that differ only there are the same setting).
CADENCE_FIELDS = frozenset(
    {f"rl.{k}" for k in ("eval_every", "eval_episodes", "checkpoint_every", "checkpoint_minutes",
                         "log_rotate_steps", "plan_log_every", "log_env_steps")}
    | {f"pretrain.{k}" for k in ("log_every", "val_every", "checkpoint_every",
                                 "checkpoint_minutes", "log_windows")}
    | {"eval.episodes", "eval.render_size", "eval.video_fps", "description"}
)  # fmt: skip


def _pretrained_names(paths: list[str]) -> list[str]:
    """Each pre-training path by its shortest trailing part no other path shares, without the
    checkpoint suffix and the run's ``checkpoints`` folder ("step_000004000",
    "20261223-pretrain/step_000004000"; kept where dropping it would make two paths alike)."""
    full = [Path(p).with_suffix("").parts for p in paths]
    short = [q[:-2] + q[-1:] if len(q) > 1 and q[-2] == "checkpoints" else q for q in full]
    parts = short if len(set(short)) == len(set(full)) else full
    out = []
    for mine in parts:
        for n in range(1, len(mine) + 1):
            tail = mine[-n:]
            if all(o[-n:] != tail or o == mine for o in parts):
                out.append("/".join(tail))
                break
        else:
            out.append("/".join(mine))
    return out


def group_labels(
    presets: list[dict[str, Any]], pretrained: list[tuple[str, str] | None] | None = None
) -> list[str]:
    """One label per run naming only what differs between the runs (seed aside).

    When the runs were made with different base presets or overlays, those name them
    ("kitchen", "maze_near + paper_literal"; a base or overlays every run shares are left
    out), and a differing field is added to a run's label only where its value is not the one
    the run's own presets give (a --set, or a default changed since the run). Otherwise a
    differing field names the runs whose value is not the one most settings share ("use_cem=
    false" beside the default runs, which then go by their preset's name); where values tie
    (two settings, one field each way) the preset's own value counts as the shared one, and
    where neither is the preset's the field names every run. Two settings that differ in a
    field cannot both hold its common value, so no two settings share a label. A single
    differing field goes by its full name ("rl.planning_horizon=2", as ablate's cells),
    several by their shortest unambiguous dotted suffixes ("goal=[18, 18], alpha=0.1").

    ``pretrained`` (one per run: (identity, path) of the pre-training it started from, or
    None): runs from different pre-trainings are different settings, named
    ``pretrained=<shortest distinguishing tail of its path>``.
    """
    flats = [_flatten(_complete(p)) for p in presets]
    if pretrained is not None and len({p[0] if p else None for p in pretrained}) > 1:
        ids = list(dict.fromkeys(p for p in pretrained if p))
        names = dict(zip((i for i, _ in ids), _pretrained_names([q for _, q in ids]), strict=True))
        for f, p in zip(flats, pretrained, strict=True):
            f["pretrained"] = names[p[0]] if p else "none"
    keys = sorted({k for f in flats for k in f})
    varying = [
        k
        for k in keys
        if k not in ("seed", "overlays", "name")
        and k not in CADENCE_FIELDS
        and len({json.dumps(f.get(k), sort_keys=True, default=str) for f in flats}) > 1
    ]
    bases = [str(p.get("name", "runs")) for p in presets]
    overlays = [list(p.get("overlays") or []) for p in presets]
    shared = set.intersection(*(set(o) for o in overlays)) if overlays else set()
    named = [
        [b, *(o for o in ov if o not in shared)] for b, ov in zip(bases, overlays, strict=True)
    ]
    by_preset = len({tuple(n) for n in named}) > 1
    resolved = [_resolved(p) for p in presets] if by_preset else [None] * len(presets)
    # one field: its full name, as `skimo ablate --param` labels its cells; several: short ones
    short = {k: k for k in varying} if len(varying) == 1 else _short_names(varying)
    drop_base = len(set(bases)) == 1

    def key(v: Any) -> str:
        return json.dumps(v, sort_keys=True, default=str)

    settings = list(dict.fromkeys(tuple(key(f.get(k)) for k in varying) for f in flats))
    # the preset's own value of each field when every run's presets give the same one
    defaults: dict[str, str] = {}
    own_preset = _resolved(presets[0]) if varying and not by_preset else None
    if own_preset is not None:
        defaults = {k: key(own_preset[k]) for k in varying if k in own_preset}
    common: dict[str, str | None] = {}  # the value most settings share; a tie: the default's
    for i, k in enumerate(varying):
        counts: dict[str, int] = {}
        for st in settings:
            counts[st[i]] = counts.get(st[i], 0) + 1
        top = max(counts.values())
        best = [v for v, c in counts.items() if c == top]
        common[k] = (
            best[0] if len(best) == 1 else (defaults.get(k) if defaults.get(k) in best else None)
        )

    labels = []
    for n, flat, own in zip(named, flats, resolved, strict=True):
        head = (" + ".join(n[1:] if drop_base else n) or n[0]) if by_preset else ""
        uncommon = [k for k in varying if common[k] is None or key(flat.get(k)) != common[k]]
        if own is not None:  # other presets: the fields those presets do not explain
            # (the pre-training is no preset field: named where it is not the common one)
            shown = [
                k
                for k in varying
                if (k in uncommon if k == "pretrained" else not _same(flat.get(k), own.get(k)))
            ]
        else:  # a setting differs from another where one of them is not the common value
            shown = uncommon
        fields = ", ".join(f"{short[k]}={_format(flat.get(k))}" for k in shown)
        labels.append(", ".join(x for x in (head, fields) if x) or n[0])
    return labels


def group_runs(runs: list[RunData]) -> list[GroupData]:
    """Group runs by what differs between them (seed aside): :func:`group_labels`."""
    groups: dict[str, GroupData] = {}
    labels = group_labels([r.preset for r in runs], [r.pretrained for r in runs])
    for run, label in zip(runs, labels, strict=True):
        groups.setdefault(label, GroupData(label)).runs.append(run)
    for g in groups.values():
        g.runs.sort(key=lambda r: r.seed)
    return list(groups.values())


def collect(target: Path) -> tuple[list[GroupData], dict[str, Any]]:
    """The groups of runs under ``target`` and a description (kind, title, preset)."""
    from skimo_cli.sweep.plan import read_sweep

    target = Path(target).expanduser()
    if not target.is_dir():
        raise CheckpointError(f"{target} is not a directory (give a sweep or run directory)")
    sweep = read_sweep(target)
    cells_dir = target / "cells"
    if sweep is not None or cells_dir.is_dir():
        labels: list[str] = []
        if sweep is not None:
            labels = list(dict.fromkeys(c["label"] for c in sweep.get("cells", [])))
        if not labels:
            labels = (
                sorted(p.name for p in cells_dir.iterdir() if p.is_dir())
                if cells_dir.is_dir()
                else []
            )
        groups = []
        for label in labels:
            g = GroupData(label)
            for seed_dir in sorted((cells_dir / label).glob("seed*")):
                runs = _train_runs_below(seed_dir)
                if runs:
                    g.runs.append(load_run(_best_run(runs)))
            g.runs.sort(key=lambda r: r.seed)
            if g.runs:
                groups.append(g)
        if sweep is not None:
            title = f"{sweep.get('preset', '')}: {sweep.get('param') or 'variants'}"
        else:  # a hand-made directory in the sweep layout
            title = labels[0].split("=")[0] if labels and "=" in labels[0] else "sweep"
        info: dict[str, Any] = {"kind": "sweep", "title": title}
    else:
        loaded = [load_run(p) for p in _train_runs_below(target)]
        groups = group_runs(loaded) if loaded else []
        info = {"kind": "runs", "title": str(loaded[0].preset.get("name", "")) if loaded else ""}
    if not groups:
        raise CheckpointError(
            f"no train runs under {target} (a run directory holds config.yaml, manifest.json "
            "and metrics.jsonl; `skimo train` or `skimo ablate` make them)"
        )
    info["preset"] = groups[0].runs[0].preset
    return groups, info


# ----------------------------------------------------------------------------- numbers
def _step_values(points: list[tuple[int, float]], grid: list[float], last: int) -> list[float]:
    """Value of the last point at or before each grid step (NaN before the first, after ``last``)."""
    out, i, cur = [], 0, math.nan
    for g in grid:
        while i < len(points) and points[i][0] <= g:
            cur = points[i][1]
            i += 1
        out.append(cur if g <= last else math.nan)
    return out


def _mean_std(xs: list[float]) -> tuple[float, float, int]:
    vals = [x for x in xs if not math.isnan(x)]
    if not vals:
        return math.nan, math.nan, 0
    m = sum(vals) / len(vals)
    return m, math.sqrt(sum((x - m) ** 2 for x in vals) / len(vals)), len(vals)


def curves(group: GroupData, series: str) -> list[tuple[float, float, float, int]]:
    """(step, mean, std, n) over the group's seeds on a common grid of env steps.

    A finished run's last value holds to the group's last step: seeds of the same budget end
    a few hundred steps apart (at an episode end), and the tail must not become the mean of
    whichever seed ran longest. An unfinished run stops at its last step (n drops there).
    """
    per_run = []
    for r in group.runs:
        if series == "train":
            pts = list(
                zip([s for s, _ in r.episodes], ema([v for _, v in r.episodes]), strict=True)
            )
        else:
            pts = list(r.evals)
        if pts:
            per_run.append((pts, r.last_step, r.finished))
    if not per_run:
        return []
    top = max(last for _, last, _ in per_run)
    ends = [(pts, top if done else last) for pts, last, done in per_run]
    first = min(p[0][0] for p, _ in ends)
    n = GRID_POINTS
    grid = sorted(
        {first + (top - first) * i / (n - 1) for i in range(n)} if top > first else {float(top)}
    )
    cols = [_step_values(p, grid, last) for p, last in ends]
    out = []
    for j, g in enumerate(grid):
        m, s, k = _mean_std([c[j] for c in cols])
        if k:
            out.append((g, m, s, k))
    return out


WINDOW = 25_000  # env steps per window of windows.md (the studies' tables in docs/results.md)


def window_rows(groups: list[GroupData], width: int = WINDOW) -> list[dict[str, Any]]:
    """Per group and window of ``width`` env steps: the training-episode score of each seed
    in that window (mean over its episodes; episodes counted at their last step), the mean and
    std over the seeds that have episodes there, the episodes, and the evaluations that ended
    in the window (mean over seeds' mean). Unsmoothed, unlike the curves."""
    import numpy as np

    out = []
    for g in groups:
        last = max((r.last_step for r in g.runs), default=0)
        for w in range(0, last // width + 1):
            lo, hi = w * width, (w + 1) * width
            per_seed, episodes, evals = [], 0, []
            for r in g.runs:
                scores = [v for step, v in r.episodes if lo <= step < hi]
                if scores:
                    per_seed.append(float(np.mean(scores)))
                    episodes += len(scores)
                ev = [v for step, v in r.evals if lo <= step < hi]
                if ev:
                    evals.append(float(np.mean(ev)))
            if not per_seed and not evals:
                continue
            out.append({
                "group": g.label, "from": lo, "to": hi, "seeds": len(per_seed),
                "episodes": episodes,
                "train_mean": float(np.mean(per_seed)) if per_seed else float("nan"),
                "train_std": float(np.std(per_seed)) if per_seed else float("nan"),
                "per_seed": " / ".join(f"{x:.2f}" for x in per_seed),
                "eval_mean": float(np.mean(evals)) if evals else float("nan"),
            })  # fmt: skip
    return out


def _window_markdown(rows: list[dict[str, Any]], metric: str, title: str) -> str:
    lines = [
        f"# {title}: per {WINDOW // 1000}k-step window" if title else "# per window",
        "",
        f"Training-episode {metric} per window (mean of each seed's episodes there, then mean ± "
        "std over seeds; per seed in seed order), episodes in the window, and the mean of the "
        "periodic evaluations that ended in it. Not smoothed.",
        "",
        "| group | window | train | per seed | episodes | eval |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        tr = "-" if math.isnan(r["train_mean"]) else f"{r['train_mean']:.2f} ± {r['train_std']:.2f}"
        ev = "-" if math.isnan(r["eval_mean"]) else f"{r['eval_mean']:.2f}"
        lines.append(f"| {r['group']} | {r['from'] // 1000}–{r['to'] // 1000}k | {tr} | "
                     f"{r['per_seed'] or '-'} | {r['episodes']} | {ev} |")  # fmt: skip
    return "\n".join(lines) + "\n"


def final_rows(groups: list[GroupData]) -> list[dict[str, Any]]:
    rows = []
    for g in groups:
        smoothed = [ema([v for _, v in r.episodes])[-1] for r in g.runs if r.episodes]
        evals = [r.evals[-1][1] for r in g.runs if r.evals]
        steps = [r.last_step for r in g.runs]
        sm, ss, _ = _mean_std(smoothed)
        em, es, en = _mean_std(evals)
        rows.append(
            {
                "group": g.label,
                "seeds": len(g.runs),
                "finished": sum(r.finished for r in g.runs),
                "steps_min": min(steps),
                "steps_max": max(steps),
                "score_ema_mean": sm,
                "score_ema_std": ss,
                "eval_mean": em,
                "eval_std": es,
                "eval_seeds": en,
            }
        )
    return rows


# ----------------------------------------------------------------------------- files
def _csv_text(rows: list[dict[str, Any]], columns: list[str]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=columns, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow(
            {k: ("" if isinstance(r[k], float) and math.isnan(r[k]) else r[k]) for k in columns}
        )
    return buf.getvalue()


def _pm(m: float, s: float, digits: int = 3) -> str:
    return "-" if math.isnan(m) else f"{m:.{digits}f} ± {s:.{digits}f}"


def _markdown(rows: list[dict[str, Any]], metric: str, title: str) -> str:
    lines = [
        f"# {title}".rstrip(),
        "",
        f"Final {metric}: the training-episode score smoothed like the paper (EMA 0.99) at the "
        "last episode, and the last periodic evaluation; mean ± std over seeds.",
        "",
        f"| group | seeds | finished | env steps | final {metric} (EMA 0.99) | final eval {metric} |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        steps = (
            f"{r['steps_min']:,}"
            if r["steps_min"] == r["steps_max"]
            else f"{r['steps_min']:,}–{r['steps_max']:,}"
        )
        lines.append(
            f"| {r['group']} | {r['seeds']} | {r['finished']}/{r['seeds']} | {steps} | "
            f"{_pm(r['score_ema_mean'], r['score_ema_std'])} | {_pm(r['eval_mean'], r['eval_std'])} |"
        )
    return "\n".join(lines) + "\n"


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, path: Path, top: float = 1.0, *, laid_out: bool = False) -> None:
    from skimo_cli.fsutil import atomic_write_bytes

    buf = io.BytesIO()
    if not laid_out:
        fig.tight_layout(rect=(0, 0, 1, top))  # leave room for a suptitle
    fig.savefig(buf, format="png")
    _plt().close(fig)
    atomic_write_bytes(path, buf.getvalue())


def _x_scale(top: float) -> tuple[float, str]:
    if top >= 1e6:
        return 1e6, "Environment steps (1M)"
    if top >= 1e3:
        return 1e3, "Environment steps (1K)"
    return 1.0, "Environment steps"


def curves_png(
    path: Path, data: dict[str, dict[str, list]], order: list[str], metric: str, title: str
) -> None:
    fig, top = curves_figure(data, order, metric, title)
    _save(fig, path, top=top, laid_out=True)


LEGEND_WRAP = 38  # characters per legend line


def curves_figure(
    data: dict[str, dict[str, list]], order: list[str], metric: str, title: str
) -> tuple[Any, float]:
    """The curves figure, laid out: one legend for all panels below them, inside the figure,
    labels wrapped (a group label can name several fields). Returns (figure, top margin)."""
    plt = _plt()
    has_eval = any(data[g]["eval"] for g in order)
    panels = [("train", "training episodes (EMA 0.99)")] + (
        [("eval", "periodic evaluation")] if has_eval else []
    )
    fig, axes = plt.subplots(1, len(panels), figsize=(5.5 * len(panels), 4), dpi=120, squeeze=False)
    top = max((pt[0] for g in order for s in ("train", "eval") for pt in data[g][s]), default=1.0)
    scale, xlabel = _x_scale(top)
    for ax, (series, panel_title) in zip(axes[0], panels, strict=True):
        for i, g in enumerate(order):
            pts = data[g][series]
            if not pts:
                continue
            xs = [p[0] / scale for p in pts]
            m = [p[1] for p in pts]
            s = [p[2] for p in pts]
            color = f"C{i % 10}"
            label = (
                textwrap.fill(g, LEGEND_WRAP) if series == "train" or not data[g]["train"] else None
            )
            ax.plot(xs, m, "-" if series == "train" else "--", color=color, lw=2, label=label)
            ax.fill_between(xs, [a - b for a, b in zip(m, s, strict=True)],
                            [a + b for a, b in zip(m, s, strict=True)], color=color, alpha=0.15)  # fmt: skip
        ax.grid(visible=True, which="major", color="lightgray", linestyle="--")
        ax.set_xlabel(xlabel, fontsize=11)
        ylabel = {"success": "Average success", "return": "Average return"}.get(
            metric, "Average subtasks"
        )
        ax.set_ylabel(ylabel, fontsize=11)
        if metric == "success":
            ax.set_ylim(-0.02, 1.02)
        ax.set_title(panel_title, fontsize=10)
    handles, labels = [], []
    for ax in axes[0]:
        for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
            if lab not in labels:
                handles.append(h)
                labels.append(lab)
    ncol = max(1, min(len(labels), len(panels) * 2))
    rows = math.ceil(len(labels) / ncol)
    lines = sum(
        max(lab.count("\n") + 1 for lab in labels[r * ncol : (r + 1) * ncol]) for r in range(rows)
    )
    legend_h = (0.35 + 0.17 * lines) if labels else 0.0  # inches: 8-pt lines and padding
    fig.set_size_inches(fig.get_figwidth(), fig.get_figheight() + legend_h)
    bottom = legend_h / fig.get_figheight()
    if labels:
        fig.legend(handles, labels, loc="lower center", ncol=ncol, fontsize=8, frameon=False,
                   bbox_to_anchor=(0.5, 0.0))  # fmt: skip
    if title:
        fig.suptitle(title, fontsize=11)
    top = 1.0 - 0.35 / fig.get_figheight() if title else 1.0
    fig.tight_layout(rect=(0, bottom, 1, top))
    return fig, top


def _task_positions(preset: dict[str, Any]) -> tuple[Any, Any]:
    """(goal, start centre) of a run's Maze preset dict (older runs: the paper's)."""
    from skimo_cli.envs.maze import GOAL_POS, START_POS

    env = preset.get("env", {})
    return tuple(env.get("goal") or GOAL_POS), tuple(env.get("start") or START_POS)


def _replay_positions(run: Path) -> tuple[list[Any], int, int, Any, Any] | None:
    """Per-episode [T+1, 2] positions in the latest checkpoint's replay buffer (None: none)."""
    from skimo_cli.engine.checkpoint import load_checkpoint

    try:
        ckpt = load_checkpoint(run, kind="train")
    except CheckpointError:
        return None
    replay = ckpt.get("replay") or {}
    obs, lengths = replay.get("obs"), list(replay.get("lengths") or [])
    if obs is None or not lengths:
        return None
    pos = obs[:, :2].numpy()
    out, o = [], 0
    for k in lengths:
        out.append(pos[o : o + k + 1])
        o += k + 1
    big_h = int(ckpt["preset"]["model"]["skill_horizon"])
    return (out, int(ckpt.get("step", 0)), big_h, *_task_positions(ckpt["preset"]))


def coverage_png(path: Path, groups: list[GroupData]) -> bool:
    """Appendix B.1: visited states, early light -> recent dark, over the walls (Maze only)."""
    panels = []
    for g in groups:
        got = _replay_positions(g.runs[0].path)
        if got is not None:
            episodes, step, big_h, goal, start = got
            title = f"{g.label}\nseed {g.runs[0].seed}: {len(episodes)} episodes, {step:,} steps (a state every {big_h})"  # fmt: skip
            panels.append((title, episodes, goal, start))
    if not panels:
        return False
    maze_coverage_png(
        path,
        panels,
        "replay buffer: early episodes light, recent dark (goal: red circle, start: green)",
    )
    return True


def maze_coverage_png(
    path: Path, panels: list[tuple[str, list[Any], Any, Any]], title: str
) -> None:
    """Panels of (title, per-episode [T, 2] positions, goal, start) over the maze walls."""
    import numpy as np

    from skimo_cli.data.maze_coverage import maze_walls
    from skimo_cli.envs.maze import SUCCESS_RADIUS

    plt = _plt()
    walls = maze_walls()
    h, w = walls.shape
    cols = min(3, len(panels))
    rows = math.ceil(len(panels) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 4.4 * rows), dpi=120, squeeze=False)
    cmap = plt.cm.Blues
    for ax in axes.flat[len(panels) :]:
        ax.axis("off")
    for ax, (panel_title, episodes, goal, start) in zip(axes.flat, panels, strict=False):
        # wall cell (i, j) spans qpos [i - 0.7, i + 0.3] x [j - 0.7, j + 0.3]; horizontal = y
        ax.imshow(
            walls, cmap="Greys", origin="upper", extent=(-0.7, w - 0.7, h - 0.7, -0.7), alpha=0.7
        )
        n = len(episodes)
        pts = np.concatenate(episodes)
        shade = np.concatenate([np.full(len(e), (i + 1) / n) for i, e in enumerate(episodes)])
        ax.scatter(pts[:, 1], pts[:, 0], c=cmap(0.15 + 0.85 * shade), s=1.5, linewidths=0)
        ax.add_patch(
            plt.Circle((goal[1], goal[0]), SUCCESS_RADIUS, color="red", fill=False, lw=1.5)
        )
        ax.plot(start[1], start[0], "g^", ms=6)
        ax.set_xlim(-0.7, w - 0.7)
        ax.set_ylim(h - 0.7, -0.7)
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title(panel_title, fontsize=8)
    # wrapped to the figure's width (one panel is ~55 characters wide at this size)
    lines = textwrap.wrap(title, width=55 * cols)
    fig.suptitle("\n".join(lines), fontsize=9)
    _save(fig, path, top=1.0 - 0.045 * len(lines) / rows)


def _clean(v: Any) -> Any:
    return None if isinstance(v, float) and math.isnan(v) else v


def write_report(
    target: Path | None = None, out: Path | None = None, *, runs: list[Path] | None = None
) -> dict[str, Any]:
    """Write the report files for ``target`` (or exactly the run directories ``runs``).

    ``out`` defaults to ``<target>/report``; with ``runs`` it must be given.
    """
    from skimo_cli.envs.factory import env_spec
    from skimo_cli.fsutil import atomic_write_text
    from skimo_cli.presets import preset_from_dict

    if runs is not None:
        if out is None:
            raise ValueError("write_report(runs=...) needs out")
        loaded = [load_run(Path(r)) for r in runs]
        if not loaded:
            raise CheckpointError("no train runs to report on")
        groups = group_runs(loaded)
        info: dict[str, Any] = {
            "kind": "runs",
            "title": str(loaded[0].preset.get("name", "")),
            "preset": loaded[0].preset,
        }
    else:
        if target is None:
            raise ValueError("write_report needs a target or runs")
        groups, info = collect(Path(target))
    out = Path(out).expanduser() if out is not None else Path(target).expanduser() / "report"  # type: ignore[arg-type]
    out.mkdir(parents=True, exist_ok=True)
    preset = preset_from_dict(info["preset"], source="report")
    metric = env_spec(preset).score_name
    order = [g.label for g in groups]
    data = {g.label: {"train": curves(g, "train"), "eval": curves(g, "eval")} for g in groups}
    title = info["title"]
    curves_png(out / "curves.png", data, order, metric, title)
    curve_rows = [
        {"group": g, "series": s, "step": round(p[0], 3), "mean": p[1], "std": p[2], "n": p[3]}
        for g in order
        for s in ("train", "eval")
        for p in data[g][s]
    ]
    atomic_write_text(
        out / "curves.csv", _csv_text(curve_rows, ["group", "series", "step", "mean", "std", "n"])
    )
    rows = final_rows(groups)
    columns = list(rows[0])
    atomic_write_text(out / "final.csv", _csv_text(rows, columns))
    atomic_write_text(out / "final.md", _markdown(rows, metric, title))
    windows = window_rows(groups)
    atomic_write_text(
        out / "windows.csv", _csv_text(windows, list(windows[0]) if windows else ["group"])
    )
    atomic_write_text(out / "windows.md", _window_markdown(windows, metric, title))
    files = {
        "curves_png": str(out / "curves.png"),
        "curves_csv": str(out / "curves.csv"),
        "final_csv": str(out / "final.csv"),
        "final_md": str(out / "final.md"),
        "windows_csv": str(out / "windows.csv"),
        "windows_md": str(out / "windows.md"),
    }
    if preset.env.kind == "maze" and coverage_png(out / "coverage.png", groups):
        files["coverage_png"] = str(out / "coverage.png")
    return {
        "target": str(target) if target is not None else None,
        "out": str(out),
        "metric": metric,
        "groups": [{"label": g.label, "runs": [str(r.path) for r in g.runs]} for g in groups],
        "rows": [{k: _clean(v) for k, v in r.items()} for r in rows],
        "files": files,
    }
