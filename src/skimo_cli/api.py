"""The one door from the CLI into the engine: plain functions returning plain data.

Heavy modules (numpy, torch, gymnasium, mujoco) are imported inside the functions so that
``skimo --help`` stays fast and torch-free. Every function raises :class:`SkimoError`
subclasses on bad input; the CLI renders them.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from skimo_cli.errors import DataError, UsageError
from skimo_cli.paths import data_root

Progress = Callable[[int, int | None], None]

DATASETS = ("maze", "kitchen", "calvin")
SOURCES = ("official", "generate")


# ----------------------------------------------------------------------------- presets
def presets_list() -> dict[str, Any]:
    from skimo_cli.presets import available_presets

    return available_presets()


def presets_show(name: str, overlays: list[str], sets: list[str]) -> dict[str, Any]:
    from skimo_cli.presets import load_preset, preset_to_dict

    return preset_to_dict(load_preset(name, overlays, sets))


def presets_validate(path: str) -> dict[str, Any]:
    from skimo_cli.presets import preset_to_dict, validate_preset_file

    return preset_to_dict(validate_preset_file(path))


# ----------------------------------------------------------------------------- data
def _dataset_summary(ds: Any, path: Path) -> dict[str, Any]:
    import numpy as np

    from skimo_cli.data.formats import length_summary

    lengths = ds.lengths
    counts, edges = np.histogram(lengths, bins=10)
    m = ds.manifest
    out: dict[str, Any] = {
        "name": path.name,
        "path": str(path),
        "env": m.get("env"),
        "source": m.get("source"),
        "num_trajectories": ds.num_trajectories,
        "num_steps": ds.num_steps,
        "obs_dim": ds.obs_dim,
        "action_dim": ds.action_dim,
        "lengths": length_summary(lengths),
        "length_histogram": {
            "edges": [round(float(e), 1) for e in edges],
            "counts": [int(c) for c in counts],
        },
        "trajectories_ge_101_steps": float((lengths >= 101).mean()),
        "data_sha256": m.get("data_sha256"),
        "format_version": m.get("format_version"),
        "created_at": m.get("created_at"),
    }
    if "generator" in m:
        out["generator"] = m["generator"]
    if m.get("env") == "maze" and ds.obs_dim == 4:
        from skimo_cli.data.maze_coverage import maze_cell_coverage

        out["maze_coverage"] = maze_cell_coverage(ds)
    return out


def data_info(dataset: str, data_dir: str | None = None) -> dict[str, Any]:
    from skimo_cli.data.formats import load_dataset, resolve_dataset_path

    path = resolve_dataset_path(dataset, data_dir)
    return _dataset_summary(load_dataset(path), path)


def data_fetch(
    env: str,
    *,
    source: str | None = None,
    from_file: str | None = None,
    episodes: int = 3046,
    seed: int = 0,
    jobs: int = 1,
    data_dir: str | None = None,
    force: bool = False,
    progress: Progress | None = None,
    on_stage: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Create the dataset ``env`` under the data root from the chosen source.

    Source resolution: ``--from FILE`` imports a local copy of the official file; ``--source``
    picks ``official`` (download) or ``generate`` (Maze only for now); with neither, an already
    downloaded official file is converted if present, else Maze data is generated.
    """
    from skimo_cli.data.formats import cleanup_stale_temporaries, save_dataset

    if env not in DATASETS:
        raise UsageError(f"unknown dataset '{env}' (choose one of: {', '.join(DATASETS)})")
    if source is not None and source not in SOURCES:
        raise UsageError(f"--source '{source}' is not one of: {', '.join(SOURCES)}")
    if from_file is not None and source is not None:
        raise UsageError("--from FILE and --source are exclusive: --from imports a local file")
    if episodes <= 0:
        raise UsageError(f"--episodes must be positive (got {episodes})")
    if jobs <= 0:
        raise UsageError(f"--jobs must be positive (got {jobs})")
    root = data_root(data_dir)
    target = root / env
    stage = on_stage or (lambda _msg: None)
    if target.exists() and not force:
        from skimo_cli.data.formats import load_dataset

        summary = _dataset_summary(load_dataset(target), target)
        summary["status"] = "exists"
        return summary
    cleanup_stale_temporaries(root)

    from skimo_cli.data import official

    download_copy = root / "downloads" / f"{env}.gz"
    if from_file is not None:
        stage(f"importing {from_file}")
        ds = official.import_official_file(env, Path(from_file))
        how = "file"
    elif source == "official" or (source is None and download_copy.is_file()):
        stage(f"downloading the official {env} data")
        ds = official.fetch_official(env, root, force=force, progress=progress, timeout=15.0)
        how = "official"
    elif env == "maze":
        stage(f"generating {episodes} Maze trajectories (seed {seed}, {jobs} job(s))")
        from skimo_cli.data.generate_maze import generate_maze_dataset

        ds = generate_maze_dataset(episodes=episodes, seed=seed, jobs=jobs, progress=progress)
        how = "generate"
    else:
        raise DataError(
            f"no local generator for '{env}' data yet: use --source official (needs network) "
            f"or --from FILE with a copy of the official {env}.gz"
        )
    ds.manifest.setdefault("env", env)
    save_dataset(ds, target, overwrite=True)
    from skimo_cli.data.formats import load_dataset

    summary = _dataset_summary(load_dataset(target), target)
    summary["status"] = "created"
    summary["how"] = how
    return summary


# ----------------------------------------------------------------------------- pretrain
def _resolve_preset(presets: list[str], sets: list[str]) -> Any:
    from skimo_cli.presets import load_preset

    if not presets:
        raise UsageError("give a preset: --preset maze (then overlays: --preset debug ...)")
    return load_preset(presets[0], presets[1:], sets)


def pretrain(
    *,
    presets: list[str],
    sets: list[str],
    steps: int | None = None,
    seed: int | None = None,
    device: str = "auto",
    data_dir: str | None = None,
    runs_dir: str | None = None,
    resume: str | None = None,
    argv: list[str] | None = None,
    hooks: Any = None,
    on_start: Callable[[Path, Any], None] | None = None,
) -> dict[str, Any]:
    """Pre-train skills, skill prior and skill dynamics (Algorithm 1) into a run directory.

    Fresh: ``presets[0]`` is the base preset, the rest overlays; ``--seed``/``--steps`` become
    ``seed``/``pretrain.steps`` of the resolved preset. ``resume``: continue the run in that
    directory exactly; presets given alongside must resolve to the run's own preset.
    """
    import shutil

    import yaml

    from skimo_cli.data.formats import load_dataset
    from skimo_cli.engine.checkpoint import diff_presets
    from skimo_cli.engine.device import resolve_device
    from skimo_cli.engine.loops.pretrain import PretrainRun
    from skimo_cli.errors import CheckpointError
    from skimo_cli.paths import runs_root
    from skimo_cli.presets import preset_from_dict, preset_to_dict
    from skimo_cli.runlog.rundir import CONFIG, create_run_dir, read_manifest

    if steps is not None and steps <= 0:
        raise UsageError(f"--steps must be positive (got {steps})")
    if seed is not None and seed < 0:
        raise UsageError(f"--seed must be >= 0 (got {seed})")
    dev = resolve_device(device)
    if resume is not None:
        run = Path(resume).expanduser()
        if not (run / CONFIG).is_file():
            raise CheckpointError(
                f"{run} is not a run directory (no {CONFIG}); give the folder `skimo pretrain` created"
            )
        preset = preset_from_dict(
            yaml.safe_load((run / CONFIG).read_text(encoding="utf-8")), source=str(run / CONFIG)
        )
        if presets or sets:
            asked = _resolve_preset(presets, sets) if presets else None
            if asked is not None:
                diffs = [
                    d
                    for d in diff_presets(preset_to_dict(asked), preset_to_dict(preset))
                    if not d.startswith(("pretrain.steps", "overlays"))
                ]
                if diffs:
                    raise CheckpointError(
                        f"preset mismatch on resume of {run}: "
                        + "; ".join(diffs[:5])
                        + (" ..." if len(diffs) > 5 else "")
                        + " (drop --preset/--set to use the run's own)"
                    )
        if seed is not None and seed != preset.seed:
            raise CheckpointError(
                f"--seed {seed} differs from the run's seed {preset.seed}; drop --seed to resume"
            )
        manifest = read_manifest(run)
        total = steps or preset.pretrain.steps
        ds = load_dataset(preset.env.dataset, data_dir)
        job = PretrainRun(preset, ds, run, device=dev, seed=preset.seed, resume=True)
        from skimo_cli.fsutil import atomic_write_json

        manifest.setdefault("resumes", []).append(
            {"at_step": job.step, "argv": argv or [], "total_steps": total}
        )
        atomic_write_json(run / "manifest.json", manifest)
    else:
        extra_sets = list(sets)
        if seed is not None:
            extra_sets.append(f"seed={seed}")
        if steps is not None:
            extra_sets.append(f"pretrain.steps={steps}")
        preset = _resolve_preset(presets, extra_sets)
        total = preset.pretrain.steps
        ds = load_dataset(preset.env.dataset, data_dir)  # fail before creating anything
        from skimo_cli.engine.loops.pretrain import check_dataset

        check_dataset(preset, ds)
        run = create_run_dir(
            runs_root(runs_dir), preset, "pretrain", seed=preset.seed, device=str(dev), argv=argv,
            extra={"dataset": {"name": preset.env.dataset, "sha256": ds.manifest.get("data_sha256")}},
        )  # fmt: skip
        try:
            job = PretrainRun(preset, ds, run, device=dev, seed=preset.seed)
        except BaseException:
            shutil.rmtree(run, ignore_errors=True)  # nothing was trained: leave nothing behind
            raise
    if on_start is not None:
        on_start(run, job)
    summary = job.run_until(total, hooks)
    summary["run"] = str(run)
    summary["preset"] = preset.name
    summary["device"] = str(dev)
    summary["mcap"] = sorted(str(p) for p in (run / "logs").glob("*.mcap"))
    png = run / "plots" / "real_vs_imagined.png"
    summary["plot"] = str(png) if png.exists() else None
    return summary
