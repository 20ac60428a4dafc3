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
