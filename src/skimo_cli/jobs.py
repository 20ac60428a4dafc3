"""The engine's entry points for runs: pre-training, downstream RL, finding and loading a
pre-training (run, checkpoint, skill file, or the skills skimo ships).

:mod:`skimo_cli.api` (the CLI's door) and :mod:`skimo_cli.sweep` (``skimo ablate``'s
executors) both call these; neither imports the other's callers, so there is no import circle.
Heavy modules are imported inside the functions, as in ``api``.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from skimo_cli.errors import CheckpointError, SkimoError, UsageError


def resolve_preset(presets: list[str], sets: list[str]) -> Any:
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
        preset = resolve_preset(presets, extra_sets)
        if preset.model.low_level == "primitive":
            raise UsageError(
                f"preset '{preset.name}' is a flat method (model.low_level: primitive): it has no "
                "skills to pre-train; run `skimo train` with it directly"
            )
        ds_path = absolute_path(resolve_dataset_path(preset.env.dataset, data_dir))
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
    return _pretrain_result(summary, run, preset, dev, changed if resume is not None else None)


def _pretrain_result(
    summary: dict[str, Any], run: Path, preset: Any, dev: Any, changed: dict[str, Any] | None
) -> dict[str, Any]:
    """The loop's summary with where the run, its logs and its plot are (and resume changes)."""
    summary.update(run=str(run), preset=preset.name, device=str(dev))
    summary["mcap"] = sorted(str(p) for p in (run / "logs").glob("*.mcap"))
    png = run / "plots" / "real_vs_imagined.png"
    summary["plot"] = str(png) if png.exists() else None
    if changed is not None:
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
    ds_path = absolute_path(resolve_dataset_path(preset.env.dataset, data_dir))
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
    origin = {"skill_file": str(absolute_path(file)), "sha256": sha256_file(file),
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
    summary["resumed_from"] = str(file)
    return _pretrain_result(summary, run, preset, dev, changed)


def absolute_path(path: Path) -> Path:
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
    return ds, absolute_path(where)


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
    from skimo_cli.presets.compare import method_mismatch, pretrained_mismatch

    ours = preset.model_dump(mode="json")
    for entry in shipped_skills()["skills"]:
        if not entry["ok"] or entry.get("env") not in (None, preset.env.dataset):
            continue
        theirs = entry.get("preset")
        if not isinstance(theirs, dict):
            continue
        theirs = as_schema_dict(theirs, entry["path"])
        if not pretrained_mismatch(theirs, ours) and not method_mismatch(theirs, ours):
            return Path(entry["path"])
    return None


def is_shipped(path: Path) -> bool:
    try:
        return Path(path).resolve().parent == shipped_dir()
    except OSError:
        return False


def as_schema_dict(data: dict[str, Any], source: str) -> dict[str, Any]:
    """A recorded preset through today's schema (a field added since gets its default); the raw
    dict when it no longer validates (the mismatch message then names the fields)."""
    from skimo_cli.presets import preset_from_dict, preset_to_dict

    try:
        return preset_to_dict(preset_from_dict(data, source=source))
    except SkimoError:
        return data


class NoPretrainingRun(CheckpointError):
    """No finished pre-training run of the preset at all (a fresh machine): the shipped skills
    may serve. Runs that exist but do not fit are a plain CheckpointError naming each."""


def find_pretrained(preset_name: str, runs_dir: str | None, preset: Any = None) -> Path:
    """The newest *finished* pre-training run of ``preset_name`` under the runs root.

    With ``preset`` (the downstream run's), the newest one whose recorded preset fits it
    (environment dimensions, dataset, every model field, and the method: SkiMo's joint
    pre-training or SPiRL's skills and prior only, ``compare.method_mismatch``); when none fits,
    the error names each run skipped and why.
    """
    import json

    import yaml

    from skimo_cli.errors import CheckpointError
    from skimo_cli.paths import runs_root
    from skimo_cli.presets.compare import (
        method_mismatch,
        preset_flags,
        preset_label,
        pretrained_mismatch,
    )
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
        raise NoPretrainingRun(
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
        theirs = as_schema_dict(raw, str(run / CONFIG))
        # the architecture, and the method: SkiMo never picks SPiRL's model-free skills
        problems = pretrained_mismatch(theirs, ours) + method_mismatch(theirs, ours)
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
    theirs = as_schema_dict(ckpt["preset"], ckpt["path"])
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
    source: Path | None = None
    if pretrained_path == SCRATCH:  # a flat method: fresh networks, nothing to record or copy
        from skimo_cli.engine.rl_learner import scratch_payload

        payload = scratch_payload(preset)
        record: dict[str, Any] = {"scratch": True}
    else:
        payload = load_pretrained(absolute_path(Path(pretrained_path)), preset)
        source = Path(payload["path"])
        record = {"path": str(source), "sha256": sha256_file(source),
                  "copy": f"{PRETRAINED_COPY}/{source.name}"}  # fmt: skip
        if is_shipped(source):  # the skills skimo ships (no pre-training run on this machine)
            record["shipped"] = source.stem
    run = create_run_dir(
        runs_root(runs_dir), preset, f"train-seed{seed}", seed=seed, device=str(dev), argv=argv,
        extra={"pretrained": None if source is None else str(source), "pretrained_checkpoint": record},
    )  # fmt: skip
    with contextlib.ExitStack() as stack:
        try:
            stack.enter_context(dir_lock(run, "skimo train"))
            if source is not None:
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
SCRATCH = "<scratch>"  # the pre-training "path" of a flat method's runs: nothing pre-trained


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
    if rec.get("scratch"):  # a flat method's run: its learner state is in its own checkpoint
        from skimo_cli.engine.rl_learner import scratch_payload

        if given is not None:
            raise UsageError(
                f"--pretrained: {run} is a flat method's run (nothing pre-trained); drop it"
            )
        return scratch_payload(preset)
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
    preset = resolve_preset(presets, extra)
    require_env(preset, "skimo train")  # an optional simulator (CALVIN): fail at once
    if preset.model.low_level == "primitive":  # a flat method: nothing pre-trained to start from
        if pretrained:
            raise UsageError(
                f"--pretrained: preset '{preset.name}' is a flat method (model.low_level: "
                "primitive) and learns from scratch; drop --pretrained"
            )
        resolve_device(device)
        return _train_seeds(
            preset, SCRATCH, seeds, seed, jobs, device, runs_dir, argv, hooks, on_start
        )
    if pretrained:
        pre = absolute_path(Path(pretrained))
    else:
        try:
            pre = find_pretrained(preset.name, runs_dir, preset)
        except NoPretrainingRun:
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
    return _train_seeds(
        preset, str(payload["path"]), seeds, seed, jobs, device, runs_dir, argv, hooks, on_start
    )


def _train_seeds(
    preset: Any,
    pretrained_path: str,
    seeds: int | None,
    seed: int | None,
    jobs: int,
    device: str,
    runs_dir: str | None,
    argv: list[str] | None,
    hooks: Any,
    on_start: Callable[[Path, Any], None] | None,
) -> dict[str, Any]:
    """One run per seed from ``pretrained_path`` (:data:`SCRATCH`: nothing pre-trained)."""
    seed_list = list(range(seeds)) if seeds is not None else [preset.seed if seed is None else seed]
    preset_dict = preset.model_dump(mode="json")
    results: list[dict[str, Any]] = []
    if jobs > 1 and len(seed_list) > 1:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        args = [(preset_dict, pretrained_path, s, device, runs_dir, argv) for s in seed_list]
        with ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("spawn")) as pool:
            results = list(pool.map(_train_worker, args))
    else:
        for s in seed_list:
            results.append(
                _train_one(
                    preset_dict,
                    pretrained_path,
                    s,
                    device=device,
                    runs_dir=runs_dir,
                    argv=argv,
                    hooks=hooks,
                    on_start=on_start,
                )
            )
    return {
        "runs": results,
        "preset": preset.name,
        "pretrained": None if pretrained_path == SCRATCH else pretrained_path,
        **_over_seeds(results),
    }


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
    return {"runs": [summary], "preset": preset.name, "pretrained": payload["path"] or None}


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
