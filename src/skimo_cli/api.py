"""The one door from the CLI into the engine: plain functions returning plain data.

Heavy modules (numpy, torch, gymnasium, mujoco) are imported inside the functions so that
``skimo --help`` stays fast and torch-free. Every function raises :class:`SkimoError`
subclasses on bad input; the CLI renders them.
"""

from __future__ import annotations

import errno
from collections.abc import Callable
from pathlib import Path
from typing import Any

from skimo_cli.errors import SkimoError, UsageError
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
    if m.get("env") == "kitchen" and ds.obs_dim == 30:
        from skimo_cli.data.generate_kitchen import kitchen_subtask_summary

        # subtask order and transitions from the states; generator success rates if generated
        out["kitchen_subtasks"] = kitchen_subtask_summary(ds)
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
    episodes: int | None = None,
    seed: int = 0,
    jobs: int = 1,
    data_dir: str | None = None,
    force: bool = False,
    progress: Progress | None = None,
    on_stage: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Create the dataset ``env`` under the data root from the chosen source.

    Source resolution (registry in :mod:`skimo_cli.data.sources`): ``--from PATH`` imports a
    local file or directory with the first importer that recognises it; ``--source`` picks
    ``official`` (download) or ``generate`` (a local generator, ``episodes`` defaulting to the
    generator's size); with neither, an already downloaded official file is converted if
    present, else the data are generated.
    """
    from skimo_cli.data.formats import cleanup_stale_temporaries, save_dataset

    if env not in DATASETS:
        raise UsageError(f"unknown dataset '{env}' (choose one of: {', '.join(DATASETS)})")
    if source is not None and source not in SOURCES:
        raise UsageError(f"--source '{source}' is not one of: {', '.join(SOURCES)}")
    if from_file is not None and source is not None:
        raise UsageError("--from FILE and --source are exclusive: --from imports a local file")
    from skimo_cli.data.sources import GENERATORS

    if source == "generate" and env not in GENERATORS:
        raise UsageError(
            f"--source generate: '{env}' data cannot be generated here (generators: "
            f"{', '.join(GENERATORS)}); use --source official (download) or --from PATH"
        )
    if episodes is not None and episodes <= 0:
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

    from skimo_cli.data import official, sources

    download_copy = root / "downloads" / f"{env}.gz"
    if from_file is not None:
        stage(f"importing {from_file}")
        ds = sources.import_path(env, Path(from_file), progress=progress)
        how = "file"
    elif source == "official" or (source is None and download_copy.is_file()):
        stage(f"downloading the official {env} data")
        ds = official.fetch_official(env, root, force=force, progress=progress, timeout=15.0)
        how = "official"
    else:
        gen = sources.generator(env)
        n = episodes if episodes is not None else gen.default_episodes
        stage(f"generating {n} {env} trajectories (seed {seed}, {jobs} job(s))")
        ds = gen.generate(episodes=n, seed=seed, jobs=jobs, progress=progress)
        how = "generate"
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


def _run_preset(run: Path, seed: int | None) -> Any:
    """The preset a run directory was started with (its ``config.yaml``); ``seed``, if given on
    resume, must be the run's own."""
    import yaml

    from skimo_cli.errors import CheckpointError
    from skimo_cli.presets import preset_from_dict
    from skimo_cli.runlog.rundir import CONFIG

    own = preset_from_dict(
        yaml.safe_load((run / CONFIG).read_text(encoding="utf-8")), source=str(run / CONFIG)
    )
    if seed is not None and seed != own.seed:
        raise CheckpointError(
            f"--seed {seed} differs from the run's seed {own.seed}; drop --seed to resume"
        )
    return own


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
    directory exactly, on the dataset it recorded (``data_dir``: where it is now); ``--steps``
    and ``--set`` of the fields in ``runlog.resume.RESUMABLE`` apply, any other change is
    refused, and presets given alongside must resolve to the run's own preset. The run directory
    is locked while this runs (one writer per run).
    """
    import contextlib
    import shutil

    from skimo_cli.data.formats import load_dataset, resolve_dataset_path
    from skimo_cli.engine.device import check_device_name, resolve_device
    from skimo_cli.errors import CheckpointError
    from skimo_cli.paths import runs_root
    from skimo_cli.runlog.lock import dir_lock
    from skimo_cli.runlog.resume import resume_preset
    from skimo_cli.runlog.rundir import CONFIG, create_run_dir, read_manifest

    if steps is not None and steps <= 0:
        raise UsageError(f"--steps must be positive (got {steps})")
    if seed is not None and seed < 0:
        raise UsageError(f"--seed must be >= 0 (got {seed})")
    check_device_name(device)
    if resume is not None and Path(resume).suffix == ".safetensors":
        return _pretrain_from_skill_file(
            Path(resume).expanduser(), presets=presets, sets=sets, steps=steps, seed=seed,
            device=device, data_dir=data_dir, runs_dir=runs_dir, argv=argv, hooks=hooks,
            on_start=on_start,
        )  # fmt: skip
    if resume is None:  # bad presets and a missing dataset fail before torch loads
        extra_sets = list(sets)
        if seed is not None:
            extra_sets.append(f"seed={seed}")
        if steps is not None:
            extra_sets.append(f"pretrain.steps={steps}")
        preset = _resolve_preset(presets, extra_sets)
        ds_path = _absolute(resolve_dataset_path(preset.env.dataset, data_dir))
    else:
        run = Path(resume).expanduser()
        if not (run / CONFIG).is_file():
            raise CheckpointError(
                f"{run} is not a run directory (no {CONFIG}); give the folder `skimo pretrain` created"
            )
        if runs_dir is not None:
            raise UsageError(
                f"--runs-dir has no effect with --resume (the run stays in {run}); drop it"
            )
    dev = resolve_device(device)
    from skimo_cli.engine.loops.pretrain import PretrainRun

    with contextlib.ExitStack() as stack:
        if resume is not None:
            stack.enter_context(dir_lock(run, "skimo pretrain"))
            own = _run_preset(run, seed)
            preset, changed = resume_preset(
                own, "pretrain", run=run, presets=presets, sets=sets, steps=steps
            )
            manifest = read_manifest(run)
            ds, ds_path = _resume_dataset(run, manifest, preset, data_dir)
            job = PretrainRun(preset, ds, run, device=dev, seed=preset.seed, resume=True)
            _record_resume(run, "pretrain", manifest, preset, changed, job.step, argv, str(dev))
            if manifest.get("dataset", {}).get("path") != str(ds_path):
                manifest.setdefault("dataset", {})["path"] = str(ds_path)  # where it is now
                _write_manifest(run, manifest)
        else:
            ds = load_dataset(ds_path)  # fail before creating anything
            from skimo_cli.engine.loops.pretrain import check_dataset

            check_dataset(preset, ds)
            dataset = {"name": preset.env.dataset, "path": str(ds_path),
                       "sha256": ds.manifest.get("data_sha256")}  # fmt: skip
            run = create_run_dir(
                runs_root(runs_dir), preset, "pretrain", seed=preset.seed, device=str(dev),
                argv=argv, extra={"dataset": dataset},
            )  # fmt: skip
            try:
                stack.enter_context(dir_lock(run, "skimo pretrain"))
                job = PretrainRun(preset, ds, run, device=dev, seed=preset.seed)
            except BaseException:
                shutil.rmtree(run, ignore_errors=True)  # nothing was trained: leave nothing behind
                raise
        if on_start is not None:
            on_start(run, job)
        summary = job.run_until(preset.pretrain.steps, hooks)
    summary["run"] = str(run)
    summary["preset"] = preset.name
    summary["device"] = str(dev)
    summary["mcap"] = sorted(str(p) for p in (run / "logs").glob("*.mcap"))
    png = run / "plots" / "real_vs_imagined.png"
    summary["plot"] = str(png) if png.exists() else None
    if resume is not None:
        summary["resume_changes"] = {k: list(v) for k, v in changed.items()}
    return summary


def _pretrain_from_skill_file(
    file: Path,
    *,
    presets: list[str],
    sets: list[str],
    steps: int | None,
    seed: int | None,
    device: str,
    data_dir: str | None,
    runs_dir: str | None,
    argv: list[str] | None,
    hooks: Any,
    on_start: Callable[[Path, Any], None] | None,
) -> dict[str, Any]:
    """``skimo pretrain --resume FILE.safetensors``: a new run that continues the pre-training a
    skill file with optimiser state holds, counting on from its step, on the same dataset
    (found under ``data_dir`` and checked by sha256). Its losses are those a ``--resume`` of the
    original run would write (same model, optimisers, generators and accumulator)."""
    import contextlib
    import shutil

    from skimo_cli.data.formats import load_dataset, resolve_dataset_path
    from skimo_cli.engine.device import resolve_device
    from skimo_cli.engine.skillfile import load_skill_file
    from skimo_cli.errors import CheckpointError
    from skimo_cli.fsutil import sha256_file
    from skimo_cli.paths import runs_root
    from skimo_cli.presets import preset_from_dict
    from skimo_cli.runlog.lock import dir_lock
    from skimo_cli.runlog.resume import resume_preset
    from skimo_cli.runlog.rundir import create_run_dir

    payload = load_skill_file(file, need_optimizer=True)  # refused in one line before anything
    own = preset_from_dict(payload["preset"], source=str(file))
    if seed is not None and seed != own.seed:
        raise CheckpointError(
            f"--seed {seed} differs from the skill file's seed {own.seed}; drop --seed to continue it"
        )
    preset, changed = resume_preset(
        own, "pretrain", run=file, presets=presets, sets=sets, steps=steps
    )
    ds_path = _absolute(resolve_dataset_path(preset.env.dataset, data_dir))
    ds = load_dataset(ds_path)
    want, got = payload.get("dataset_sha256"), ds.manifest.get("data_sha256")
    if want and got != want:
        raise CheckpointError(
            f"{ds_path}: dataset sha256 {str(got)[:12]}…, but {file.name} was pre-trained on "
            f"{want[:12]}…; pass --data-dir with the data root that holds that dataset "
            f"(`skimo data fetch {preset.env.dataset} --source generate` makes the generated one again)"
        )
    if int(payload["step"]) >= preset.pretrain.steps:
        raise UsageError(
            f"{file.name} is at step {payload['step']:,}, not before pretrain.steps "
            f"{preset.pretrain.steps:,}; give --steps larger than {payload['step']}"
        )
    dev = resolve_device(device)
    from skimo_cli.engine.loops.pretrain import PretrainRun, check_dataset

    check_dataset(preset, ds)
    dataset = {"name": preset.env.dataset, "path": str(ds_path), "sha256": got}
    origin = {"skill_file": str(_absolute(file)), "sha256": sha256_file(file),
              "step": int(payload["step"]), "updates": int(payload["state"]["num_updates"]),
              "source": payload.get("source"),
              "changed": {k: list(v) for k, v in changed.items()}}  # fmt: skip
    run = create_run_dir(
        runs_root(runs_dir), preset, "pretrain", seed=preset.seed, device=str(dev), argv=argv,
        extra={"dataset": dataset, "resumed_from": origin},
    )  # fmt: skip
    with contextlib.ExitStack() as stack:
        try:
            stack.enter_context(dir_lock(run, "skimo pretrain"))
            job = PretrainRun(preset, ds, run, device=dev, seed=preset.seed)
            job.restore_from_skill_file(payload)
        except BaseException:
            shutil.rmtree(run, ignore_errors=True)  # nothing was trained: leave nothing behind
            raise
        if on_start is not None:
            on_start(run, job)
        summary = job.run_until(preset.pretrain.steps, hooks)
    summary.update(run=str(run), preset=preset.name, device=str(dev), resumed_from=str(file))
    summary["mcap"] = sorted(str(p) for p in (run / "logs").glob("*.mcap"))
    png = run / "plots" / "real_vs_imagined.png"
    summary["plot"] = str(png) if png.exists() else None
    summary["resume_changes"] = {k: list(v) for k, v in changed.items()}
    return summary


def _absolute(path: Path) -> Path:
    """``path`` made absolute without resolving symbolic links (what the user named)."""
    import os

    return Path(os.path.abspath(Path(path).expanduser()))


def _write_manifest(run: Path, manifest: dict[str, Any]) -> None:
    from skimo_cli.fsutil import atomic_write_json
    from skimo_cli.runlog.rundir import MANIFEST

    atomic_write_json(run / MANIFEST, manifest)


def _record_resume(
    run: Path,
    kind: str,
    manifest: dict[str, Any],
    preset: Any,
    changed: dict[str, tuple[Any, Any]],
    at_step: int,
    argv: list[str] | None,
    device: str,
) -> None:
    """Append this resume to the manifest's ``resumes``; write ``config.yaml`` if it changed."""
    import datetime as dt
    import sys

    import yaml

    from skimo_cli.fsutil import atomic_write_text
    from skimo_cli.presets import preset_to_dict
    from skimo_cli.runlog.rundir import CONFIG

    if changed:  # the run's own preset from now on (the checkpoints follow at the next one)
        atomic_write_text(run / CONFIG, yaml.safe_dump(preset_to_dict(preset), sort_keys=False))
    total = preset.pretrain.steps if kind == "pretrain" else preset.rl.total_steps
    manifest.setdefault("resumes", []).append(
        {
            "at_step": int(at_step),
            "argv": list(sys.argv if argv is None else argv),
            "total_steps": int(total),
            "changed": {k: list(v) for k, v in changed.items()},
            "device": device,
            "started_at": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
        }
    )
    _write_manifest(run, manifest)


def _resume_dataset(
    run: Path, manifest: dict[str, Any], preset: Any, data_dir: str | None
) -> tuple[Any, Path]:
    """The dataset a pre-training run was started on, found again and checked by its sha256.

    ``data_dir`` (where the data are now): a data root holding the dataset, or the dataset
    folder itself; else the path the run recorded (runs made before it was recorded: the data
    root). DataError if it is gone, CheckpointError if its sha256 is not the recorded one.
    """
    from skimo_cli.data.formats import load_dataset, resolve_dataset_path
    from skimo_cli.errors import CheckpointError, DataError

    rec = manifest.get("dataset") or {}
    name = str(rec.get("name") or preset.env.dataset)
    want = rec.get("sha256")
    sha = f" (sha256 {want[:12]}…)" if want else ""
    fix = "pass --data-dir with the data root (or dataset folder) that holds it now"
    if data_dir is not None:
        d = Path(data_dir).expanduser()
        where = d if (d / "manifest.json").is_file() and (d / "dataset.npz").is_file() else d / name
        if not where.exists():
            raise DataError(f"--data-dir {d}: no dataset '{name}' there{sha}; {fix}")
    elif rec.get("path"):
        where = Path(rec["path"])
        if not where.exists():
            raise DataError(
                f"the dataset {run} was pre-trained on is gone from {where}{sha}; {fix}"
            )
    else:  # a run made before the dataset path was recorded
        where = resolve_dataset_path(name, None)
    ds = load_dataset(where)  # checks its arrays against its own manifest's sha256
    got = ds.manifest.get("data_sha256")
    if want and got and got != want:
        raise CheckpointError(
            f"{where}: dataset sha256 {got[:12]}…, but {run} was pre-trained on {want[:12]}… "
            f"(was it regenerated?); {fix.replace('holds it', 'holds the original')}, "
            "or start a new run"
        )
    return ds, _absolute(where)


def pretrain_import(
    checkpoint: str,
    *,
    presets: list[str],
    sets: list[str],
    runs_dir: str | None = None,
    argv: list[str] | None = None,
) -> dict[str, Any]:
    """Turn an official pre-trained checkpoint into a finished skimo pre-training run.

    The file is read without running code from it (``engine.official_ckpt``), every network
    tensor is mapped onto ours and checked against the preset, and only then is a run directory
    created: ``manifest.json`` (source file, its sha256, step, what was not used),
    ``config.yaml``, ``checkpoints/step_<N>.pt`` in skimo's format (fresh optimiser state) and a
    finished ``summary.json``, so ``skimo train --pretrained RUN`` and ``skimo eval RUN --policy
    prior`` take it like any pre-training run. Nothing is left behind on failure.
    """
    import datetime as _dt
    import shutil

    import numpy as np
    import torch

    from skimo_cli.engine.checkpoint import save_checkpoint
    from skimo_cli.engine.learner import PretrainLearner
    from skimo_cli.engine.loops.pretrain import SUMMARY_FILE
    from skimo_cli.engine.official_ckpt import (
        ORIGIN,
        map_official_state,
        read_official_checkpoint,
    )
    from skimo_cli.engine.replay import rng_state
    from skimo_cli.engine.world_model import build_model
    from skimo_cli.fsutil import atomic_write_json, sha256_file
    from skimo_cli.paths import runs_root
    from skimo_cli.presets import preset_to_dict
    from skimo_cli.runlog.rundir import create_run_dir

    preset = _resolve_preset(presets, sets)
    source = _absolute(Path(checkpoint))
    data = read_official_checkpoint(source)
    model = build_model(preset)
    report = map_official_state(data, model, preset, str(source))
    digest = sha256_file(source)
    learner = PretrainLearner(model, preset, "cpu")
    # the official update counter: its step counts pre-training steps of train_iter updates
    learner.num_updates = report.step * preset.pretrain.minibatches_per_step
    imported = {
        "source": str(source),
        "sha256": digest,
        "origin": ORIGIN,
        "official_step": report.step,
        "tensors": report.mapped,
        "parameters": report.parameters,
        "unused": report.unused,
        "note": "optimiser states and observation normalisers are not imported; "
        "the optimisers start fresh",
    }
    run = create_run_dir(
        runs_root(runs_dir), preset, "pretrain-import", seed=preset.seed, device="cpu",
        argv=argv, extra={"imported": imported},
    )  # fmt: skip
    try:
        rng = np.random.default_rng(np.random.SeedSequence(preset.seed, spawn_key=(1,)))
        gen = torch.Generator(device="cpu").manual_seed(preset.seed + 1)
        ckpt = save_checkpoint(
            run,
            {
                "kind": "pretrain",
                "step": report.step,
                "seed": preset.seed,
                "preset": preset_to_dict(preset),
                "dataset_sha256": "",
                "state": learner.state_dict(),
                "rng": {"numpy": rng_state(rng), "torch": gen.get_state()},
                "accum": {"sums": {}, "count": 0},
                "imported": imported,
            },
        )
        summary = {
            "kind": "pretrain",
            "finished": True,
            "imported": True,
            "stopped_early": False,
            "step": report.step,
            "total_steps": report.step,
            "updates": learner.num_updates,
            "checkpoint": str(ckpt),
            "train": {},
            "val": {},
            "seconds": 0.0,
            "ended_at": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        }
        atomic_write_json(run / SUMMARY_FILE, summary)
    except BaseException:
        shutil.rmtree(run, ignore_errors=True)  # no half-imported run
        raise
    return {**summary, "run": str(run), "preset": preset.name, "overlays": list(preset.overlays),
            "source": str(source), "sha256": digest, "tensors": report.mapped,
            "parameters": report.parameters, "unused": report.unused}  # fmt: skip


# ----------------------------------------------------------------------------- train / eval
def _last_validation(run: Path, step: int) -> dict[str, float]:
    """The newest ``val`` metrics line of ``run`` at or before ``step`` (``{}`` if none)."""
    from skimo_cli.runlog.metrics import read_metrics

    best: dict[str, Any] = {}
    for rec in read_metrics(run):
        if rec.get("phase") == "val" and int(rec.get("step", -1)) <= step:
            best = rec
    return {
        k: float(v) for k, v in best.items() if k not in ("phase",) and isinstance(v, (int, float))
    }


def pretrain_export(
    target: str, *, out: str, with_optimizer: bool = False, force: bool = False
) -> dict[str, Any]:
    """``skimo pretrain export``: a pre-training run, checkpoint or skill file -> a skill file.

    The file holds every network's weights, the resolved preset, the dataset sha256, the step
    and update count and the last validation figures (``engine.skillfile``); with
    ``with_optimizer`` also the optimiser states, random generators and metrics accumulator, so
    ``skimo pretrain --resume FILE`` continues the pre-training elsewhere.
    """
    import json as _json

    from skimo_cli.engine.checkpoint import load_checkpoint
    from skimo_cli.engine.skillfile import SUFFIX, export_skill_file
    from skimo_cli.errors import CheckpointError
    from skimo_cli.fsutil import sha256_file

    dest = Path(out).expanduser()
    if dest.suffix != SUFFIX:
        raise UsageError(f"--out {dest}: a skill file's name ends in {SUFFIX} (e.g. maze{SUFFIX})")
    if dest.exists() and not force:
        raise UsageError(f"--out {dest} exists; pass --force to replace it")
    if not Path(target).expanduser().exists():
        raise CheckpointError(
            f"{Path(target).expanduser()} does not exist (give a pre-training run directory, one "
            "of its checkpoint .pt files or a skill file)"
        )
    ckpt = load_checkpoint(Path(target), kind="pretrain")
    file = Path(ckpt["path"])
    if ckpt.get("skill_file"):
        if with_optimizer and not ckpt.get("with_optimizer"):
            raise CheckpointError(
                f"{file}: holds weights only, so --with-optimizer cannot be given; export the "
                "run it came from instead"
            )
        validation = dict(ckpt.get("validation") or {})
        source = dict(ckpt.get("source") or {})
    else:
        run = file.parent.parent if file.parent.name == "checkpoints" else file.parent
        validation = _last_validation(run, int(ckpt["step"]))
        manifest: dict[str, Any] = {}
        if (run / "manifest.json").is_file():
            try:
                manifest = _json.loads((run / "manifest.json").read_text(encoding="utf-8"))
            except (OSError, ValueError):
                manifest = {}
        source = {
            "run": run.name,
            "checkpoint": file.name,
            "checkpoint_sha256": sha256_file(file),
            "argv": manifest.get("argv"),
            "dataset": manifest.get("dataset"),
            "resumed_from": manifest.get("resumed_from"),
            "host": (manifest.get("host") or {}).get("platform"),
        }
    result = export_skill_file(
        ckpt, dest, with_optimizer=with_optimizer, validation=validation, source=source
    )
    result.update(
        source=str(file), preset=ckpt["preset"].get("name"),
        overlays=list(ckpt["preset"].get("overlays") or []),
        dataset_sha256=ckpt.get("dataset_sha256"), validation=validation,
    )  # fmt: skip
    return result


SHIPPED_INDEX = "index.json"


def shipped_dir() -> Path:
    """The folder of the pre-trained skill files that ship with skimo (``skimo_cli/skills``)."""
    return Path(__file__).resolve().parent / "skills"


def shipped_skills() -> dict[str, Any]:
    """``skimo pretrain shipped``: the skill files the package carries, with how each was made.

    Each entry of ``skills/index.json`` is checked against its file (present, sha256); an entry
    whose file is missing or altered is listed with ``ok: false`` and never used.
    """
    import json as _json

    from skimo_cli.fsutil import sha256_file

    folder = shipped_dir()
    index_file = folder / SHIPPED_INDEX
    entries: list[dict[str, Any]] = []
    if index_file.is_file():
        index = _json.loads(index_file.read_text(encoding="utf-8"))
        for name, entry in index.get("skills", {}).items():
            path = folder / entry["file"]
            ok, why = True, ""
            if not path.is_file():
                ok, why = False, "file missing"
            elif entry.get("sha256") and sha256_file(path) != entry["sha256"]:
                ok, why = False, "sha256 differs from the index"
            entries.append({"name": name, "path": str(path), "ok": ok, "problem": why, **entry})
    return {"folder": str(folder), "skills": entries}


def shipped_skill_for(preset: Any) -> Path | None:
    """The first sound shipped skill file whose recorded preset fits ``preset`` (model fields,
    environment dimensions and dataset, as for any pre-training), else None."""
    from skimo_cli.presets.compare import pretrained_mismatch

    ours = preset.model_dump(mode="json")
    for entry in shipped_skills()["skills"]:
        if not entry["ok"] or entry.get("env") not in (None, preset.env.dataset):
            continue
        theirs = entry.get("preset")
        if isinstance(theirs, dict) and not pretrained_mismatch(
            _as_schema_dict(theirs, entry["path"]), ours
        ):
            return Path(entry["path"])
    return None


def is_shipped(path: Path) -> bool:
    try:
        return Path(path).resolve().parent == shipped_dir()
    except OSError:
        return False


def _as_schema_dict(data: dict[str, Any], source: str) -> dict[str, Any]:
    """A recorded preset through today's schema (a field added since gets its default); the raw
    dict when it no longer validates (the mismatch message then names the fields)."""
    from skimo_cli.presets import preset_from_dict, preset_to_dict

    try:
        return preset_to_dict(preset_from_dict(data, source=source))
    except SkimoError:
        return data


def find_pretrained(preset_name: str, runs_dir: str | None, preset: Any = None) -> Path:
    """The newest *finished* pre-training run of ``preset_name`` under the runs root.

    With ``preset`` (the downstream run's), the newest one whose recorded preset fits it
    (environment dimensions, dataset, every model field); when none fits, the error names each
    run skipped and why.
    """
    import json

    import yaml

    from skimo_cli.errors import CheckpointError
    from skimo_cli.paths import runs_root
    from skimo_cli.presets.compare import preset_flags, preset_label, pretrained_mismatch
    from skimo_cli.runlog.rundir import CONFIG

    root = runs_root(runs_dir) / preset_name
    candidates = []
    for summary in sorted(root.glob("*-pretrain*/summary.json")) if root.is_dir() else []:
        try:
            if json.loads(summary.read_text(encoding="utf-8")).get("finished"):
                candidates.append(summary.parent)
        except (OSError, json.JSONDecodeError):
            continue
    fix = f"run `skimo pretrain --preset {preset_name}` first, or pass --pretrained RUN_DIR"
    if not candidates:
        raise CheckpointError(
            f"no finished pre-training run of preset '{preset_name}' under {root.parent}; {fix}"
        )
    if preset is None:
        return candidates[-1]
    ours = preset.model_dump(mode="json")
    skipped: list[str] = []
    for run in reversed(candidates):
        try:
            raw = yaml.safe_load((run / CONFIG).read_text(encoding="utf-8"))
        except (OSError, yaml.YAMLError) as e:
            skipped.append(f"{run.name} (unreadable {CONFIG}: {type(e).__name__})")
            continue
        if not isinstance(raw, dict):
            skipped.append(f"{run.name} ({CONFIG} is not a preset)")
            continue
        theirs = _as_schema_dict(raw, str(run / CONFIG))
        problems = pretrained_mismatch(theirs, ours)
        if not problems:
            return run
        more = f" (+{len(problems) - 2} more)" if len(problems) > 2 else ""
        skipped.append(f"{run.name} ({preset_label(theirs)}: {'; '.join(problems[:2])}{more})")
    raise CheckpointError(
        f"no finished pre-training run under {root} fits {preset_label(ours)}; skipped "
        + ", ".join(skipped)
        + f"; pre-train with these presets first (`skimo pretrain {preset_flags(ours)}`), or "
        "pass --pretrained RUN_DIR"
    )


def load_pretrained(path: Path, preset: Any) -> dict[str, Any]:
    """Load a pre-training checkpoint and check it fits ``preset`` (architecture, env dims)."""
    from skimo_cli.engine.checkpoint import load_checkpoint
    from skimo_cli.errors import CheckpointError
    from skimo_cli.presets.compare import mismatch_message, pretrained_mismatch

    ckpt = load_checkpoint(path, kind="pretrain")
    theirs = _as_schema_dict(ckpt["preset"], ckpt["path"])
    ours = preset.model_dump(mode="json")
    problems = pretrained_mismatch(theirs, ours)
    if problems:
        raise CheckpointError(mismatch_message(str(ckpt["path"]), theirs, ours, problems))
    return ckpt


def _train_one(
    preset_dict: dict[str, Any],
    pretrained_path: str,
    seed: int,
    *,
    device: str,
    runs_dir: str | None,
    argv: list[str] | None,
    hooks: Any = None,
    on_start: Callable[[Path, Any], None] | None = None,
) -> dict[str, Any]:
    """One downstream run (one seed) in a new run directory.

    The run records the pre-trained checkpoint by absolute path and sha256 and keeps its own
    copy in ``<run>/pretrained/`` (a hard link where the file system allows), so that
    ``--resume`` finds it after either directory moved.
    """
    import contextlib
    import shutil

    from skimo_cli.engine.device import resolve_device
    from skimo_cli.engine.loops.downstream import TrainRun
    from skimo_cli.fsutil import sha256_file
    from skimo_cli.paths import runs_root
    from skimo_cli.presets import preset_from_dict
    from skimo_cli.runlog.lock import dir_lock
    from skimo_cli.runlog.rundir import create_run_dir

    preset = preset_from_dict({**preset_dict, "seed": seed})
    dev = resolve_device(device)
    payload = load_pretrained(_absolute(Path(pretrained_path)), preset)
    source = Path(payload["path"])
    record = {"path": str(source), "sha256": sha256_file(source),
              "copy": f"{PRETRAINED_COPY}/{source.name}"}  # fmt: skip
    if is_shipped(source):  # the skills skimo ships (no pre-training run on this machine)
        record["shipped"] = source.stem
    run = create_run_dir(
        runs_root(runs_dir), preset, f"train-seed{seed}", seed=seed, device=str(dev), argv=argv,
        extra={"pretrained": str(source), "pretrained_checkpoint": record},
    )  # fmt: skip
    with contextlib.ExitStack() as stack:
        try:
            stack.enter_context(dir_lock(run, "skimo train"))
            _copy_file(source, run / record["copy"])
            job = TrainRun(preset, payload, run, device=dev, seed=seed)
        except BaseException:
            shutil.rmtree(run, ignore_errors=True)
            raise
        if on_start is not None:
            on_start(run, job)
        summary = job.run_until(preset.rl.total_steps, hooks)
    summary.update(run=str(run), seed=seed, preset=preset.name)
    return summary


PRETRAINED_COPY = "pretrained"  # <train run>/pretrained/<checkpoint name>: the run's own copy


def _copy_file(source: Path, target: Path) -> None:
    """``target`` becomes a copy of ``source`` (a hard link if possible), never half-written."""
    import os
    import shutil

    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(f".tmp-{target.name}.{os.getpid()}")
    try:
        try:
            os.link(source, tmp)  # checkpoints are replaced, never rewritten: sharing is safe
        except OSError:
            shutil.copyfile(source, tmp)
            with open(tmp, "rb+") as f:
                os.fsync(f.fileno())
        os.replace(tmp, target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _pretrained_for_resume(
    run: Path, manifest: dict[str, Any], preset: Any, given: str | None
) -> dict[str, Any]:
    """The pre-trained checkpoint a train run started from, found again and checked.

    Tried in order: ``given`` (``--pretrained`` on resume, for a run whose copy is gone), the
    run's own copy, the recorded absolute path; each must have the recorded sha256. Runs made
    before the sha256 was recorded fall back to their recorded (maybe relative) path.
    """
    from skimo_cli.engine.checkpoint import resolve_checkpoint
    from skimo_cli.errors import CheckpointError
    from skimo_cli.fsutil import sha256_file

    rec = manifest.get("pretrained_checkpoint") or {}
    want = rec.get("sha256")
    if given is not None:
        candidates = [Path(given).expanduser()]
    else:
        candidates = [run / rec["copy"]] if rec.get("copy") else []
        recorded = rec.get("path") or manifest.get("pretrained")
        if recorded:
            candidates.append(Path(recorded))
    tried: list[str] = []
    for cand in candidates:
        try:
            file = resolve_checkpoint(cand)
        except CheckpointError:
            tried.append(f"{cand} is missing")
            continue
        if want and sha256_file(file) != want:
            tried.append(f"{file} has another sha256")
            continue
        return load_pretrained(file, preset)
    sha = f" (sha256 {want[:12]}…)" if want else ""
    why = "; ".join(tried) if tried else "the manifest records none"
    raise CheckpointError(
        f"the pre-trained checkpoint {run} started from is not found ({why}); pass "
        f"--pretrained PATH to a copy of {Path(rec.get('path') or manifest.get('pretrained') or '?').name}{sha}"
    )


def _train_worker(args: tuple) -> dict[str, Any]:
    import os

    import torch

    from skimo_cli import JOB_THREADS_ENV

    # --jobs processes share the cores: 1 thread each unless --threads said otherwise
    torch.set_num_threads(int(os.environ.get(JOB_THREADS_ENV, "1")))
    preset_dict, pretrained, seed, device, runs_dir, argv = args
    return _train_one(preset_dict, pretrained, seed, device=device, runs_dir=runs_dir, argv=argv)


def train(
    *,
    presets: list[str],
    sets: list[str],
    pretrained: str | None = None,
    seeds: int | None = None,
    seed: int | None = None,
    jobs: int = 1,
    steps: int | None = None,
    device: str = "auto",
    runs_dir: str | None = None,
    resume: str | None = None,
    argv: list[str] | None = None,
    hooks: Any = None,
    on_start: Callable[[Path, Any], None] | None = None,
    on_pretrained: Callable[[Path], None] | None = None,
) -> dict[str, Any]:
    """Downstream RL (Algorithm 3) from a pre-trained run, one run directory per seed.

    Without ``pretrained`` the newest finished pre-training run of the preset is used.
    ``seeds=K`` trains seeds 0..K-1 (``jobs`` processes at a time) and summarises over them.
    """
    from skimo_cli.engine.device import check_device_name, resolve_device
    from skimo_cli.envs.factory import require_env

    if steps is not None and steps <= 0:
        raise UsageError(f"--steps must be positive (got {steps})")
    if seeds is not None and seed is not None:
        raise UsageError("--seeds K and --seed S are exclusive")
    if seeds is not None and seeds <= 0:
        raise UsageError(f"--seeds must be positive (got {seeds})")
    if jobs <= 0:
        raise UsageError(f"--jobs must be positive (got {jobs})")
    check_device_name(device)  # fail early on a bad --device (before torch loads)
    if resume is not None:
        return _train_resume(
            Path(resume).expanduser(), presets=presets, sets=sets, pretrained=pretrained,
            seeds=seeds, seed=seed, jobs=jobs, steps=steps, device=device, runs_dir=runs_dir,
            argv=argv, hooks=hooks, on_start=on_start,
        )  # fmt: skip

    extra = list(sets)
    if steps is not None:
        extra.append(f"rl.total_steps={steps}")
    preset = _resolve_preset(presets, extra)
    require_env(preset, "skimo train")  # an optional simulator (CALVIN): fail at once
    if pretrained:
        pre = _absolute(Path(pretrained))
    else:
        from skimo_cli.errors import CheckpointError

        try:
            pre = find_pretrained(preset.name, runs_dir, preset)
        except CheckpointError:
            shipped = shipped_skill_for(preset)  # a fresh machine: the skills skimo ships
            if shipped is None:
                raise
            pre = shipped
    if not pre.exists():
        from skimo_cli.errors import CheckpointError

        raise CheckpointError(
            f"--pretrained {pre} does not exist (give a pre-training run directory or one of its "
            "checkpoint .pt files)"
        )
    resolve_device(device)  # no CUDA for --device cuda: fail before any run starts
    payload = load_pretrained(pre, preset)  # validate once, before any run starts
    if on_pretrained is not None:
        on_pretrained(Path(payload["path"]))
    seed_list = list(range(seeds)) if seeds is not None else [preset.seed if seed is None else seed]
    preset_dict = preset.model_dump(mode="json")
    results: list[dict[str, Any]] = []
    if jobs > 1 and len(seed_list) > 1:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        args = [(preset_dict, payload["path"], s, device, runs_dir, argv) for s in seed_list]
        with ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("spawn")) as pool:
            results = list(pool.map(_train_worker, args))
    else:
        for s in seed_list:
            results.append(
                _train_one(
                    preset_dict,
                    payload["path"],
                    s,
                    device=device,
                    runs_dir=runs_dir,
                    argv=argv,
                    hooks=hooks,
                    on_start=on_start,
                )
            )
    out = {
        "runs": results,
        "preset": preset.name,
        "pretrained": payload["path"],
        **_over_seeds(results),
    }
    if seeds is not None:  # `skimo train --seeds K` ends with the report over its seeds
        out["report"] = _seeds_report([Path(r["run"]) for r in results])
    return out


def _train_resume(
    run: Path,
    *,
    presets: list[str],
    sets: list[str],
    pretrained: str | None,
    seeds: int | None,
    seed: int | None,
    jobs: int,
    steps: int | None,
    device: str,
    runs_dir: str | None,
    argv: list[str] | None,
    hooks: Any,
    on_start: Callable[[Path, Any], None] | None,
) -> dict[str, Any]:
    """``skimo train --resume RUN``: continue one run exactly, under its lock."""

    from skimo_cli.engine.device import resolve_device
    from skimo_cli.envs.factory import require_env
    from skimo_cli.errors import CheckpointError
    from skimo_cli.runlog.lock import dir_lock
    from skimo_cli.runlog.resume import resume_preset
    from skimo_cli.runlog.rundir import CONFIG, read_manifest

    if not (run / CONFIG).is_file():
        raise CheckpointError(f"{run} is not a run directory (no {CONFIG})")
    for flag, value in (("--seeds", seeds), ("--runs-dir", runs_dir)):
        if value is not None:
            raise UsageError(
                f"{flag} has no effect with --resume (it continues the one run {run}); drop it"
            )
    if jobs != 1:
        raise UsageError(
            f"--jobs has no effect with --resume (it continues the one run {run}); drop it"
        )
    with dir_lock(run, "skimo train"):
        own = _run_preset(run, seed)
        preset, changed = resume_preset(
            own, "train", run=run, presets=presets, sets=sets, steps=steps
        )
        require_env(preset, "skimo train")  # an optional simulator (CALVIN): fail at once
        manifest = read_manifest(run)
        payload = _pretrained_for_resume(run, manifest, preset, pretrained)
        dev = resolve_device(device)
        from skimo_cli.engine.loops.downstream import TrainRun

        job = TrainRun(preset, payload, run, device=dev, seed=preset.seed, resume=True)
        _record_resume(run, "train", manifest, preset, changed, job.env_step, argv, str(dev))
        if on_start is not None:
            on_start(run, job)
        summary = job.run_until(preset.rl.total_steps, hooks)
    summary.update(run=str(run), seed=preset.seed, preset=preset.name)
    summary["resume_changes"] = {k: list(v) for k, v in changed.items()}
    return {"runs": [summary], "preset": preset.name, "pretrained": payload["path"]}


def _seeds_report(runs: list[Path]) -> dict[str, Any]:
    """Curves and final table over the seeds of one `train --seeds K` into <first run>-report."""
    from skimo_cli.errors import SkimoError
    from skimo_cli.sweep.report import write_report

    first = runs[0]
    out = first.with_name(first.name.rsplit("-seed", 1)[0] + "-report")
    try:
        return write_report(runs=runs, out=out)
    except SkimoError as e:  # the runs are intact; say why there is no report
        return {"out": str(out), "error": e.message}


def _over_seeds(results: list[dict[str, Any]]) -> dict[str, Any]:
    import numpy as np

    scores = [r["score_recent_mean"] for r in results if r.get("score_recent_mean") is not None]
    evals = [r["eval"]["score"] for r in results if r.get("eval")]
    out: dict[str, Any] = {"seeds": [r["seed"] for r in results]}
    if scores:
        out["score_recent"] = {"mean": float(np.mean(scores)), "std": float(np.std(scores))}
    if evals:
        out["eval_score"] = {"mean": float(np.mean(evals)), "std": float(np.std(evals))}
    return out


def evaluate(
    target: str,
    *,
    episodes: int | None = None,
    render_offscreen: bool = False,
    seed: int | None = None,
    device: str = "auto",
    out_dir: str | None = None,
    on_episode: Callable[[dict[str, Any]], None] | None = None,
    policy: str = "auto",
    overlays: list[str] | None = None,
    sets: list[str] | None = None,
    data_dir: str | None = None,
) -> dict[str, Any]:
    """Evaluate a downstream checkpoint (a ``train`` run directory or its .pt file), or the
    pre-trained skills of a ``pretrain`` run (``policy="prior"``).

    ``policy``: ``"agent"`` (a train run: CEM or the task policy, no exploration noise),
    ``"prior"`` (skill diagnostics, issue 17: skills sampled from the pre-trained skill prior
    and decoded by pi^L, no planning and no RL; on a pre-training run), ``"auto"`` (the one the
    checkpoint holds). With ``"prior"``, ``overlays`` and ``sets`` change the run's preset before
    evaluating (e.g. ``maze_near``: another goal), the report adds the goal distances, a Maze
    coverage picture (``coverage.png``) and, when the run's dataset is found (``data_dir``),
    the skill dynamics' one-skill latent errors (:mod:`skimo_cli.engine.diagnostics`).

    Writes ``<UTC time>/`` under the run's ``eval/`` folder (or under ``out_dir``): ``eval.json``
    with per-episode results and, with ``render_offscreen``, one MP4 per episode and an MCAP
    log with every step and camera frame. A failed evaluation removes that folder again when it
    holds nothing (unfinished videos are discarded).
    """
    import datetime as dt

    from skimo_cli.engine.device import check_device_name
    from skimo_cli.errors import CheckpointError

    # argument errors before torch loads (they come back at once)
    if episodes is not None and episodes <= 0:
        raise UsageError(f"--episodes must be positive (got {episodes})")
    if policy not in ("auto", "agent", "prior"):
        raise UsageError(f"--policy must be auto, agent or prior (got '{policy}')")
    check_device_name(device)
    if not Path(target).expanduser().exists():
        raise CheckpointError(
            f"{Path(target).expanduser()} does not exist (give a run directory or a checkpoint "
            ".pt file)"
        )

    import torch

    from skimo_cli.engine.agent import SkiMoAgent
    from skimo_cli.engine.checkpoint import load_checkpoint
    from skimo_cli.engine.device import resolve_device
    from skimo_cli.engine.loops.evaluate import (
        COMPRESSED_IMAGE_SCHEMA,
        VideoWriter,
        compressed_image,
        run_episodes,
        summarize,
    )
    from skimo_cli.engine.rl_learner import RLLearner
    from skimo_cli.envs.factory import env_spec, make_env, require_env
    from skimo_cli.fsutil import atomic_write_json
    from skimo_cli.presets import preset_from_dict

    dev = resolve_device(device)
    ckpt = load_checkpoint(Path(target))
    policy = _eval_policy(policy, ckpt, bool(overlays), sets or [])
    if policy == "prior":
        preset = _prior_eval_preset(ckpt, overlays or [], sets or [])
    elif sets:  # acting-only fields (cem.*, rl.use_cem): the model and task stay the run's
        from skimo_cli.presets.loader import apply_overlays

        preset = preset_from_dict(
            apply_overlays(dict(ckpt["preset"]), [], list(sets)), source=ckpt["path"]
        )
    else:
        preset = preset_from_dict(ckpt["preset"], source=ckpt["path"])
    require_env(preset, "skimo eval")  # an optional simulator (CALVIN): fail before building
    if render_offscreen and preset.env.kind != "calvin":  # PyBullet renders on the CPU, no GL
        from skimo_cli.envs.gl import require_offscreen_gl

        require_offscreen_gl()
    if policy == "prior":  # the pre-trained prior as the task policy, acting without CEM
        learner = RLLearner.from_pretrained(ckpt, preset, dev)
    else:
        shell = {
            "kind": "pretrain",
            "path": ckpt["path"],
            "preset": ckpt["preset"],
            "state": {"model": ckpt["state"]["model"]},
        }
        learner = RLLearner.from_pretrained(shell, preset, dev)
        learner.load_state_dict(ckpt["state"])
    agent = SkiMoAgent(learner.model, learner.policy, preset, dev)
    n = episodes or preset.eval.episodes
    s = preset.seed + 20_000 if seed is None else seed
    if ckpt.get("skill_file"):  # no run directory: <runs>/<preset>/<file stem>-skills/eval/
        from skimo_cli.paths import runs_root

        run_dir = runs_root(None) / preset.name / f"{Path(ckpt['path']).stem}-skills"
    else:
        run_dir = Path(ckpt["path"]).parent.parent
    stamp = dt.datetime.now(dt.timezone.utc).strftime("%Y%m%d-%H%M%S")
    out, made = _new_eval_dir(Path(out_dir).expanduser() if out_dir else run_dir / "eval", stamp)
    writer: dict[str, Any] = {"video": None, "episode": -1}
    try:
        size = preset.eval.render_size
        env = make_env(
            preset, render_mode="rgb_array" if render_offscreen else None, render_size=size
        )
        videos: list[str] = []
        mcap = None
        if render_offscreen:
            import yaml

            from skimo_cli.runlog.mcap_log import McapLog
            from skimo_cli.runlog.rundir import CONFIG

            mcap = McapLog(
                out / "eval.mcap",
                manifest={"command": "eval", "checkpoint": ckpt["path"], "seed": s, "episodes": n},
                config_yaml=yaml.safe_dump(ckpt["preset"], sort_keys=False)
                if not (run_dir / CONFIG).exists()
                else (run_dir / CONFIG).read_text(encoding="utf-8"),
            )
        counter = {"t": 0}
        spec = env_spec(preset)

        positions: dict[int, list[Any]] = {}  # prior on Maze: the paths (coverage picture)
        maze = preset.env.kind == "maze" and policy == "prior"

        def on_step(ep: int, t: int, obs, action, reward: float, done: bool, skill) -> None:
            if maze:
                positions.setdefault(ep, []).append(obs[:2].copy())
            if mcap is None:
                return
            if writer["episode"] != ep:
                if writer["video"] is not None:
                    videos.append(str(writer["video"].close()))
                writer["video"] = VideoWriter(out / f"episode_{ep:03d}.mp4", preset.eval.video_fps)
                writer["episode"] = ep
            frame = env.render()
            writer["video"].add(frame)
            ts = counter["t"] * spec.log_ns_per_step  # env time: Foxglove plays in real time
            counter["t"] += 1
            mcap.log("/eval/step", {"step": counter["t"], "episode": ep, "t": t, "state": obs, "action": action,
                                    "reward": reward, "skill": skill, "done": done}, log_time_ns=ts)  # fmt: skip
            mcap.log("/eval/camera", compressed_image(frame, ts), log_time_ns=ts,
                     schema_name="foxglove.CompressedImage", schema=COMPRESSED_IMAGE_SCHEMA)  # fmt: skip

        gen = torch.Generator(device="cpu").manual_seed(s)
        try:
            results = run_episodes(
                agent,
                env,
                preset,
                n,
                seed=s,
                generator=gen,
                schedule_step=int(ckpt["loop"]["schedule_step"]) if policy == "agent" else 0,
                on_step=on_step,
                sample_skills=policy == "prior",
            )
            if writer["video"] is not None:
                videos.append(str(writer["video"].close()))
        finally:
            if mcap is not None:
                mcap.close()
            env.close()
        for r in results:
            if on_episode is not None:
                on_episode(r)
        report = {
            "checkpoint": ckpt["path"],
            "preset": preset.name,
            "policy": policy,
            "overrides": [*(overlays or []), *(sets or [])],
            "eval_selection": preset.cem.eval_selection if preset.rl.use_cem else None,
            ("env_step" if policy == "agent" else "pretrain_step"): int(ckpt["step"]),
            "seed": s,
            "metric": spec.score_name,
            **summarize(results, spec.score_name),
            "per_episode": results,
            "out_dir": str(out),
            "videos": videos,
            "mcap": str(out / "eval.mcap") if mcap is not None else None,
        }
        if policy == "prior":
            paths = [positions[k] for k in sorted(positions)]
            report.update(_prior_diagnostics(ckpt, preset, learner.model, results, paths, out, s, data_dir))  # fmt: skip
        atomic_write_json(out / "eval.json", report)
    except BaseException as e:
        _discard_failed_eval(out, made, writer["video"])
        if isinstance(e, OSError) and e.filename is None:  # a failed write names no file
            from skimo_cli.fsutil import named_os_error

            raise named_os_error(e, out) from e
        raise
    return report


# Fields `skimo eval --set` may change on a trained agent: how it acts, not what it learnt or
# the task it was trained for.
AGENT_EVAL_SET_PREFIXES = ("cem.", "rl.use_cem=")


def _eval_policy(
    policy: str, ckpt: dict[str, Any], changes_preset: bool, sets: tuple[str, ...] | list[str] = ()
) -> str:
    """Which policy ``skimo eval`` runs on ``ckpt`` (see :func:`evaluate`); bad pairs refused."""
    kind = ckpt.get("kind")
    if policy not in ("auto", "agent", "prior"):
        raise UsageError(f"--policy must be auto, agent or prior (got '{policy}')")
    if policy == "auto":
        policy = "prior" if kind == "pretrain" else "agent"
    if policy == "agent" and kind != "train":
        raise UsageError(
            f"{ckpt['path']} is a pre-training checkpoint: it has no trained agent; use "
            "--policy prior to run its skill prior, or give a `skimo train` run"
        )
    if policy == "prior" and kind != "pretrain":
        raise UsageError(
            f"--policy prior runs a pre-training checkpoint, and {ckpt['path']} is a '{kind}' "
            "one; give the pre-training run it started from (its manifest names it)"
        )
    if changes_preset and policy != "prior":
        raise UsageError(
            "--preset applies to --policy prior only (a trained agent is evaluated on the "
            "task it was trained for)"
        )
    if policy != "prior":
        for item in sets:
            if not item.strip().startswith(AGENT_EVAL_SET_PREFIXES):
                raise UsageError(
                    f"--set {item}: on a trained agent only how it acts can change (cem.* or "
                    "rl.use_cem), not the model or the task it was trained for"
                )
    return policy


def _prior_eval_preset(ckpt: dict[str, Any], overlays: list[str], sets: list[str]) -> Any:
    """The pre-training run's preset with ``overlays`` and ``sets`` on top, acting without CEM."""
    from skimo_cli.presets import preset_from_dict
    from skimo_cli.presets.loader import apply_overlays

    data = apply_overlays(dict(ckpt["preset"]), overlays, [*sets, "rl.use_cem=false"])
    return preset_from_dict(data, source=ckpt["path"])


def _prior_diagnostics(
    ckpt: dict[str, Any],
    preset: Any,
    model: Any,
    results: list[dict[str, Any]],
    positions: list[list[Any]],
    out: Path,
    seed: int,
    data_dir: str | None,
) -> dict[str, Any]:
    """Goal, coverage picture (Maze: ``positions``, each episode's path) and the skill dynamics'
    latent errors for ``skimo eval --policy prior``."""
    import numpy as np
    import torch

    from skimo_cli.data.formats import load_dataset
    from skimo_cli.engine.diagnostics import skill_latent_errors
    from skimo_cli.engine.replay import WindowSampler, split_indices
    from skimo_cli.envs.factory import make_env

    extra: dict[str, Any] = {}
    if preset.env.kind == "maze":
        extra["goal"] = list(preset.env.goal) if preset.env.goal is not None else None
        if positions:
            from skimo_cli.envs.maze import GOAL_POS, START_POS
            from skimo_cli.sweep.report import maze_coverage_png

            goal = preset.env.goal or GOAL_POS
            start = preset.env.start or START_POS
            wins = sum(bool(r["success"]) for r in results)
            title = f"skill prior, {len(results)} episodes, {wins} reached the goal"
            paths = [np.asarray(p) for p in positions]
            from skimo_cli.data.maze_coverage import cell_coverage

            extra["coverage"] = cell_coverage(np.concatenate(paths))  # free cells the prior visits
            maze_coverage_png(out / "coverage.png", [(title, paths, goal, start)],
                              "pre-trained skill prior + decoder: early episodes light (goal: red circle)")  # fmt: skip
            extra["coverage_png"] = str(out / "coverage.png")
    try:
        ds = load_dataset(preset.env.dataset, data_dir)
    except SkimoError as e:
        extra["latent_error"] = {"skipped": f"dataset not found ({e.message})"}
        return extra
    if ckpt.get("dataset_sha256") and ds.manifest.get("data_sha256") != ckpt["dataset_sha256"]:
        extra["latent_error"] = {"skipped": "the dataset found is not the one pre-trained on"}
        return extra
    _, val_idx = split_indices(ds.num_trajectories, preset.pretrain.val_fraction)
    idx = val_idx if len(val_idx) else np.arange(ds.num_trajectories)
    windows = WindowSampler(ds, idx, preset.window_length, name="diagnostics").fixed(64, seed)
    env = make_env(preset)
    try:
        model = model.cpu()
        extra["latent_error"] = skill_latent_errors(
            model,
            env,
            {k: torch.from_numpy(v) for k, v in windows.items()},
            rho=preset.pretrain.rho,
            seed=seed,
            generator=torch.Generator(device="cpu").manual_seed(seed),
        )
    finally:
        env.close()
    return extra


def _new_eval_dir(base: Path, stamp: str) -> tuple[Path, list[Path]]:
    """A fresh ``base/<stamp>`` (``<stamp>-2``... when taken); returns it and the folders made."""
    made: list[Path] = []
    try:
        for parent in reversed([base, *base.parents]):
            if not parent.exists():
                parent.mkdir()
                made.append(parent)
        for n in range(1, 1000):
            out = base / (stamp if n == 1 else f"{stamp}-{n}")
            try:
                out.mkdir()
            except FileExistsError:
                continue
            return out, [*made, out]
        raise FileExistsError(errno.EEXIST, "no free evaluation folder name", str(base / stamp))
    except BaseException:
        _discard_failed_eval(None, made, None)
        raise


def _discard_failed_eval(out: Path | None, made: list[Path], video: Any) -> None:
    """After a failed evaluation: drop an unfinished video, then every folder it made if empty."""
    import contextlib

    if video is not None:
        video.abort()
    if out is not None and out.is_dir():  # a folder this evaluation made: its temporaries
        for tmp in out.glob(".tmp-*"):
            with contextlib.suppress(OSError):
                tmp.unlink()
    for folder in reversed(made):  # innermost first; rmdir refuses a folder that holds files
        with contextlib.suppress(OSError):
            folder.rmdir()


def logs_check(run: str) -> dict[str, Any]:
    """Check every ``*.mcap`` below a run directory (``skimo logs check``)."""
    from skimo_cli.errors import CheckpointError
    from skimo_cli.runlog.mcap_log import check_mcap

    root = Path(run).expanduser()
    if not root.is_dir():
        raise CheckpointError(f"{root} is not a directory (give a run directory)")
    files = sorted(root.rglob("*.mcap"))
    if not files:
        raise CheckpointError(f"{root} has no MCAP files (is it a run directory?)")
    reports = [check_mcap(f) for f in files]
    return {"run": str(root), "ok": all(r["ok"] for r in reports), "files": reports}


# ----------------------------------------------------------------------------- ablate / report
def ablate(
    *,
    presets: list[str],
    sets: list[str],
    param: str | None = None,
    values: list[str] | None = None,
    variants: list[str] | None = None,
    seeds: int = 1,
    steps: int | None = None,
    pretrain_steps: int | None = None,
    pretrained: str | None = None,
    executor: str = "local",
    jobs: int = 1,
    address: str | None = None,
    out: str | None = None,
    device: str = "auto",
    data_dir: str | None = None,
    runs_dir: str | None = None,
    dry_run: bool = False,
    argv: list[str] | None = None,
    on_plan: Callable[[Any, dict[str, Any]], None] | None = None,
    on_event: Callable[[str, dict[str, Any]], None] | None = None,
) -> dict[str, Any]:
    """A sweep over one preset field or named variants, every (value, seed) cell resumable.

    Plans and validates everything first (``on_plan(plan, states)`` sees the plan), stops
    there with ``dry_run``, else runs the cells with the executor and ends with the report.
    See :mod:`skimo_cli.sweep` and docs/ablate.md.
    """
    from skimo_cli.sweep.run import run_sweep

    return run_sweep(
        presets=presets, sets=sets, param=param, values=values, variants=variants, seeds=seeds,
        steps=steps, pretrain_steps=pretrain_steps, pretrained=pretrained, executor=executor,
        jobs=jobs, address=address, out=out, device=device, data_dir=data_dir, runs_dir=runs_dir,
        dry_run=dry_run, argv=argv, on_plan=on_plan, on_event=on_event,
    )  # fmt: skip


def report(target: str, *, out: str | None = None) -> dict[str, Any]:
    """Learning curves, final table and (Maze) coverage for a sweep, a run, or a folder of runs."""
    from skimo_cli.sweep.report import write_report

    return write_report(Path(target).expanduser(), Path(out) if out else None)
