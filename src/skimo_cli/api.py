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
from skimo_cli.jobs import (  # the engine's run entry points, re-exported for the CLI
    absolute_path,
    find_pretrained,
    is_shipped,
    load_pretrained,
    pretrain,
    resolve_preset,
    shipped_dir,
    shipped_skill_for,
    shipped_skills,
)
from skimo_cli.jobs import train as _train_runs
from skimo_cli.paths import data_root

__all__ = [
    "ablate", "data_fetch", "data_info", "evaluate", "find_pretrained", "is_shipped",
    "load_pretrained", "logs_check", "presets_list", "presets_show", "presets_validate",
    "pretrain", "pretrain_export", "pretrain_import", "report", "shipped_dir",
    "shipped_skill_for", "shipped_skills", "train",
]  # fmt: skip

Progress = Callable[[int, int | None], None]

DATASETS = ("maze", "kitchen", "calvin")
SOURCES = ("official", "generate")


# ----------------------------------------------------------------------------- train
def train(**kwargs: Any) -> dict[str, Any]:
    """Downstream RL (:func:`skimo_cli.jobs.train`); ``seeds=K`` then ends with the report over
    its seeds (curves and final table in ``<first run>-report``)."""
    out = _train_runs(**kwargs)
    if kwargs.get("seeds") is not None and kwargs.get("resume") is None:
        out["report"] = _seeds_report([Path(r["run"]) for r in out["runs"]])
    return out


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

    preset = resolve_preset(presets, sets)
    source = absolute_path(Path(checkpoint))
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
    from skimo_cli.engine.checkpoint import load_checkpoint
    from skimo_cli.engine.skillfile import SUFFIX, export_skill_file
    from skimo_cli.errors import CheckpointError
    from skimo_cli.fsutil import sha256_file
    from skimo_cli.runlog.rundir import read_manifest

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
        try:  # a checkpoint copied out of its run has no manifest: the source says less
            manifest = read_manifest(run)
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

    from skimo_cli.engine.checkpoint import load_checkpoint
    from skimo_cli.engine.device import resolve_device
    from skimo_cli.engine.loops.evaluate import (
        COMPRESSED_IMAGE_SCHEMA,
        VideoWriter,
        compressed_image,
        run_episodes,
        summarize,
    )
    from skimo_cli.engine.methods import build_agent, build_learner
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
        learner = build_learner(shell, preset, dev)  # the run's method (rl.algorithm)
        learner.load_state_dict(ckpt["state"])
    agent = build_agent(learner, preset, dev)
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

        gen = torch.Generator(device=dev).manual_seed(s)  # on the agent's device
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
