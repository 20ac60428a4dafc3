"""Skill files (issue 26): export, load everywhere a pre-training is taken, refuse bad files,
continue a pre-training from one, shipped skills, wall-clock checkpoints."""

from __future__ import annotations

import json
import pickle
import struct
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file
from typer.testing import CliRunner

from skimo_cli import api, jobs
from skimo_cli.cli.app import app
from skimo_cli.engine.checkpoint import load_checkpoint
from skimo_cli.engine.skillfile import load_skill_file, read_metadata
from skimo_cli.runlog.metrics import read_metrics

from .test_pretrain_loop import TINY, _fake_maze_data
from .test_resume_anywhere import _one_line, _pretrain, _train_lines
from .test_train_loop import RL_TINY

runner = CliRunner()


def _export(target, out, *extra):
    res = runner.invoke(
        app, ["pretrain", "export", str(target), "--out", str(out), "--json", *extra]
    )
    assert res.exit_code == 0, res.output
    return json.loads(res.stdout)


@pytest.fixture(scope="module")
def pre(tmp_path_factory):
    root = tmp_path_factory.mktemp("skills")
    _fake_maze_data(root / "data")
    run = _pretrain(root / "data", root / "runs", "4")
    return root, run


def test_export_holds_weights_preset_data_and_validation(pre, tmp_path):
    root, run = pre
    out = _export(run, tmp_path / "s.safetensors")
    ckpt = load_checkpoint(run)
    meta = read_metadata(out["path"])
    assert meta["format"] == "skimo-skills" and meta["with_optimizer"] == "false"
    assert int(meta["step"]) == ckpt["step"] == 4 and int(meta["updates"]) == 4
    assert meta["dataset_sha256"] == ckpt["dataset_sha256"] != ""
    assert json.loads(meta["preset"]) == ckpt["preset"]
    val = json.loads(meta["validation"])  # the step-4 validation line of the run
    last = [m for m in read_metrics(run) if m["phase"] == "val"][-1]
    assert val["loss/bc"] == pytest.approx(last["loss/bc"]) and val["step"] == 4
    # every model tensor, bit for bit, and nothing else in a weights-only file
    tensors = load_file(out["path"])
    model = ckpt["state"]["model"]
    assert set(tensors) == {f"model.{k}" for k in model}
    assert all(torch.equal(tensors[f"model.{k}"], v) for k, v in model.items())
    # a skill file loads like a checkpoint: same payload shape, same weights
    payload = load_checkpoint(Path(out["path"]), kind="pretrain")
    assert payload["kind"] == "pretrain" and payload["step"] == 4
    assert all(torch.equal(payload["state"]["model"][k], v) for k, v in model.items())
    # the optimiser state makes it larger; re-exporting a file without it works, adding it not
    full = _export(run, tmp_path / "full.safetensors", "--with-optimizer")
    assert full["bytes"] > out["bytes"] and full["tensors"] > out["tensors"]
    again = _export(full["path"], tmp_path / "again.safetensors")
    assert load_file(again["path"]).keys() == tensors.keys()
    res = runner.invoke(app, ["pretrain", "export", out["path"], "--out", str(tmp_path / "x.safetensors"),
                              "--with-optimizer"])  # fmt: skip
    assert res.exit_code == 6 and "weights only" in _one_line(res)
    res = runner.invoke(app, ["pretrain", "export", str(run), "--out", out["path"]])
    assert res.exit_code == 2 and "--force" in _one_line(res)
    res = runner.invoke(app, ["pretrain", "export", str(run), "--out", out["path"], "--force"])
    assert res.exit_code == 0 and "weights only" in res.stdout and "4 (4 updates)" in res.stdout
    res = runner.invoke(app, ["pretrain", "export", str(run), "--out", str(tmp_path / "x.pt")])
    assert res.exit_code == 2 and ".safetensors" in _one_line(res)


def test_train_and_eval_take_a_skill_file_and_act_as_from_the_run(pre, tmp_path):
    root, run = pre
    skills = _export(run, tmp_path / "maze-tiny.safetensors")["path"]
    base = ["train", "--preset", "maze", "--preset", "debug", *TINY[4:], *RL_TINY, "--steps", "200",
            "--json"]  # fmt: skip
    a = runner.invoke(app, [*base, "--pretrained", skills, "--runs-dir", str(tmp_path / "a")])
    b = runner.invoke(app, [*base, "--pretrained", str(run), "--runs-dir", str(tmp_path / "b")])
    assert a.exit_code == 0 and b.exit_code == 0, a.output + b.output
    ra, rb = json.loads(a.stdout)["runs"][0]["run"], json.loads(b.stdout)["runs"][0]["run"]

    # the same learning from the file as from the run it came from
    def strip(r):
        return [{k: v for k, v in m.items() if not k.startswith("time/")} for m in read_metrics(r)]  # noqa: E731

    assert strip(ra) == strip(rb)
    manifest = json.loads((Path(ra) / "manifest.json").read_text())
    assert manifest["pretrained_checkpoint"]["copy"] == "pretrained/maze-tiny.safetensors"
    assert (Path(ra) / "pretrained" / "maze-tiny.safetensors").is_file()
    assert "shipped" not in manifest["pretrained_checkpoint"]
    # resume finds the run's copy of the file
    res = runner.invoke(app, ["train", "--resume", ra, "--steps", "400", "--json"])
    assert res.exit_code == 0, res.output
    # --policy prior on the file: results beside the runs, not beside the file
    data = root / "data"
    res = runner.invoke(app, ["eval", skills, "--policy", "prior", "-n", "1", "--data-dir", str(data),
                              "--json"])  # fmt: skip
    assert res.exit_code == 0, res.output
    rep = json.loads(res.stdout)
    assert rep["policy"] == "prior" and rep["pretrain_step"] == 4
    assert Path(rep["out_dir"]).parent == tmp_path / "runs" / "maze" / "maze-tiny-skills" / "eval"
    res = runner.invoke(app, ["eval", str(run), "--policy", "prior", "-n", "1", "--data-dir", str(data),
                              "--json"])  # fmt: skip
    assert json.loads(res.stdout)["per_episode"] == rep["per_episode"]


def _crafted(tmp_path, good, name, change):
    tensors = load_file(good)
    meta = read_metadata(good)
    change(tensors, meta)
    path = tmp_path / name
    save_file(tensors, str(path), metadata=meta)
    return path


def _fix_digest(tensors, meta):
    from skimo_cli.engine.skillfile import _digest

    meta["tensors_sha256"] = _digest(tensors)


@pytest.mark.parametrize(
    "case, expect",
    [
        ("pickle", "not a readable safetensors skill file"),
        ("foreign", "not a skimo skill file"),
        ("flipped", "checksum"),
        ("shape", "wrong shapes"),
        ("missing", "missing tensors"),
        ("extra", "unexpected tensors"),
        ("truncated", "not a readable safetensors skill file"),
    ],
)
def test_crafted_files_are_refused_in_one_line_and_nothing_runs(pre, tmp_path, case, expect):
    root, run = pre
    good = _export(run, tmp_path / "good.safetensors")["path"]
    key = "model.world.dynamics.net.0.weight"
    if case == "pickle":
        bad = tmp_path / "evil.safetensors"
        bad.write_bytes(pickle.dumps({"state": torch.zeros(3)}))
    elif case == "foreign":
        bad = tmp_path / "foreign.safetensors"
        save_file({"w": torch.zeros(2)}, str(bad), metadata={"format": "pt"})
    elif case == "truncated":
        bad = tmp_path / "cut.safetensors"
        raw = Path(good).read_bytes()
        bad.write_bytes(raw[: len(raw) // 2])
    elif case == "flipped":
        bad = tmp_path / "flipped.safetensors"
        raw = bytearray(Path(good).read_bytes())
        raw[-5] ^= 0xFF  # a byte of the last tensor
        bad.write_bytes(bytes(raw))
    else:

        def change(t, meta):
            names = sorted(k for k in t if k.startswith("model.world"))
            k = key if key in t else names[0]
            if case == "shape":
                t[k] = torch.zeros(*t[k].shape[:-1], t[k].shape[-1] + 1)
            elif case == "missing":
                del t[k]
            else:
                t["model.world.extra_head.weight"] = torch.zeros(2, 2)
            _fix_digest(t, meta)

        bad = _crafted(tmp_path, good, f"{case}.safetensors", change)
    runs = tmp_path / "runs"
    res = runner.invoke(app, ["train", "--preset", "maze", "--preset", "debug", *TINY[4:], "--pretrained",
                              str(bad), "--runs-dir", str(runs)])  # fmt: skip
    assert res.exit_code == 6, res.output
    assert expect in _one_line(res)
    assert not runs.exists()  # nothing ran, nothing was written
    res = runner.invoke(app, ["eval", str(bad), "--policy", "prior"])
    assert res.exit_code == 6 and expect in _one_line(res)


def test_a_header_claiming_more_than_the_file_is_refused(tmp_path):
    bad = tmp_path / "huge.safetensors"
    bad.write_bytes(struct.pack("<Q", 1 << 40) + b"{}")
    with pytest.raises(Exception) as e:
        load_skill_file(bad)
    assert "not a readable safetensors skill file" in str(e.value)


def test_a_file_that_does_not_fit_the_preset_names_the_fields(pre, tmp_path):
    root, run = pre
    skills = _export(run, tmp_path / "s.safetensors")["path"]
    res = runner.invoke(app, ["train", "--preset", "maze", "--pretrained", skills, "--runs-dir",
                              str(tmp_path / "runs")])  # fmt: skip
    assert res.exit_code == 6
    line = _one_line(res)
    assert "model.hidden_dim" in line and "s.safetensors" in line


def test_pretrain_resume_from_a_skill_file_equals_resuming_the_run(tmp_path):
    data = tmp_path / "data"
    _fake_maze_data(data)
    run = _pretrain(data, tmp_path / "a", "4")
    skills = _export(run, tmp_path / "s.safetensors", "--with-optimizer")["path"]
    weights_only = _export(run, tmp_path / "w.safetensors")["path"]
    # the run itself, resumed to step 8
    res = runner.invoke(app, ["pretrain", "--resume", str(run), "--steps", "8", "--json"])
    assert res.exit_code == 0, res.output
    # elsewhere: a new run from the file, counting on from step 4
    res = runner.invoke(app, ["pretrain", "--resume", skills, "--steps", "8", "--data-dir", str(data),
                              "--runs-dir", str(tmp_path / "b"), "--json"])  # fmt: skip
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    other = Path(out["run"])
    assert other != run and out["step"] == 8 and out["updates"] == 8
    assert _train_lines(other) == [m for m in _train_lines(run) if m["step"] > 4]
    wa, wb = load_checkpoint(run)["state"], load_checkpoint(other)["state"]
    assert all(torch.equal(wa["model"][k], wb["model"][k]) for k in wa["model"])
    manifest = json.loads((other / "manifest.json").read_text())
    assert (
        manifest["resumed_from"]["step"] == 4 and manifest["resumed_from"]["skill_file"] == skills
    )
    # a weights-only file, other data, a finished step count: one line each, no run left behind
    for args, code, words in (
        (["--resume", weights_only, "--steps", "8"], 6, "weights only"),
        (["--resume", skills, "--steps", "4"], 2, "--steps larger than 4"),
    ):
        res = runner.invoke(
            app, ["pretrain", *args, "--data-dir", str(data), "--runs-dir", str(tmp_path / "c")]
        )
        assert res.exit_code == code and words in _one_line(res), res.output
    _fake_maze_data(tmp_path / "other", seed=3)
    res = runner.invoke(app, ["pretrain", "--resume", skills, "--steps", "8", "--data-dir",
                              str(tmp_path / "other"), "--runs-dir", str(tmp_path / "c")])  # fmt: skip
    assert res.exit_code == 6 and "sha256" in _one_line(res)
    assert not (tmp_path / "c").exists()


def test_shipped_skills_are_used_when_no_run_fits_and_said_so(pre, tmp_path, monkeypatch):
    root, run = pre
    folder = tmp_path / "shipped"
    folder.mkdir()
    made = _export(run, folder / "maze-debug.safetensors")
    ckpt = load_checkpoint(run)
    index = {"skills": {"maze-debug": {"file": "maze-debug.safetensors", "sha256": made["sha256"],
                                       "env": "maze", "preset": ckpt["preset"], "updates": 4}}}  # fmt: skip
    (folder / "index.json").write_text(json.dumps(index))
    monkeypatch.setattr(jobs, "shipped_dir", lambda: folder)
    listed = json.loads(runner.invoke(app, ["pretrain", "shipped", "--json"]).stdout)
    assert [(e["name"], e["ok"]) for e in listed["skills"]] == [("maze-debug", True)]
    table = runner.invoke(app, ["pretrain", "shipped"])
    assert table.exit_code == 0 and "maze-debug" in table.stdout and "ok" in table.stdout
    args = ["train", "--preset", "maze", "--preset", "debug", *TINY[4:], *RL_TINY, "--steps", "100",
            "--runs-dir", str(tmp_path / "fresh")]  # fmt: skip
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    assert "skills shipped with skimo" in res.stderr and "maze-debug.safetensors" in res.stderr
    trained = next((tmp_path / "fresh" / "maze").glob("*-train-seed0"))
    rec = json.loads((trained / "manifest.json").read_text())["pretrained_checkpoint"]
    assert rec["shipped"] == "maze-debug" and rec["sha256"] == made["sha256"]
    # a preset no shipped file fits still gets the "pre-train first" error
    res = runner.invoke(app, ["train", "--preset", "maze", "--runs-dir", str(tmp_path / "fresh2")])
    assert res.exit_code == 6 and "skimo pretrain" in _one_line(res)
    # an altered shipped file is listed as such and never used
    raw = bytearray((folder / "maze-debug.safetensors").read_bytes())
    raw[-1] ^= 1
    (folder / "maze-debug.safetensors").write_bytes(bytes(raw))
    listed = json.loads(runner.invoke(app, ["pretrain", "shipped", "--json"]).stdout)
    assert listed["skills"][0]["ok"] is False and "sha256" in listed["skills"][0]["problem"]
    res = runner.invoke(app, args[:-1] + [str(tmp_path / "fresh3")])
    assert res.exit_code == 6


def test_the_package_ships_sound_skill_files():
    """Every file in skimo_cli/skills/index.json is present, has its sha256, loads, and fits the
    preset it names (the shipped Maze skills fit `--preset maze`)."""
    from skimo_cli.presets import load_preset

    listed = api.shipped_skills()
    assert {"maze", "kitchen"} <= {e["name"] for e in listed["skills"]}
    for e in listed["skills"]:
        assert e["ok"], e
        payload = load_skill_file(e["path"])
        preset = load_preset(
            e["preset_label"].split(" + ")[0], e["preset_label"].split(" + ")[1:], []
        )
        assert api.shipped_skill_for(preset) is not None
        assert payload["state"]["num_updates"] == e["updates"]


def test_wall_clock_checkpoints_keep_only_the_newest_timed_one(tmp_path):
    """checkpoint_minutes: a checkpoint whenever the time is up, the step ones kept, a timed one
    replaced by the next; the first metrics line comes right after the first step."""
    from skimo_cli.data.formats import load_dataset
    from skimo_cli.engine.loops.pretrain import PretrainRun
    from skimo_cli.presets import load_preset
    from skimo_cli.runlog.rundir import create_run_dir

    _fake_maze_data(tmp_path / "data")
    sets = ["pretrain.batch_size=8", "pretrain.log_every=5", "pretrain.val_every=100",
            "pretrain.checkpoint_every=4", "pretrain.checkpoint_minutes=0.2", "model.kl_samples=4"]  # fmt: skip
    preset = load_preset("maze", ["debug"], sets)
    run = create_run_dir(tmp_path / "runs", preset, "pretrain", seed=0, device="cpu")
    job = PretrainRun(
        preset, load_dataset(tmp_path / "data" / "maze"), run, device=torch.device("cpu"), seed=0
    )
    clock = iter(range(0, 10_000, 7))  # each reading 7 s after the last; due every 12 s
    job.clock = lambda: float(next(clock))
    seen: list[list[str]] = []
    from skimo_cli.engine.loops.hooks import PretrainHooks

    def on_step(step, total, metrics):
        seen.append(sorted(p.name for p in (run / "checkpoints").glob("step_*.pt")))

    job.run_until(10, PretrainHooks(on_step=on_step))
    # readings: start 0; steps 1: 7, 2: 14 -> timed (21); 4: step ckpt (35); 6: timed (56);
    # 8: step ckpt (70); 10: timed, then the final one under the same name
    assert seen[2] == ["step_000000002.pt"]  # seen after step 3: the timed one of step 2
    assert seen[4] == ["step_000000004.pt"]  # the step-4 checkpoint replaced it
    assert seen[6] == ["step_000000004.pt", "step_000000006.pt"]
    names = sorted(p.name for p in (run / "checkpoints").glob("step_*.pt"))
    assert names == ["step_000000004.pt", "step_000000008.pt", "step_000000010.pt"]
    steps = [m["step"] for m in read_metrics(run) if m["phase"] == "train"]
    assert steps == [1, 5, 10]


@pytest.mark.mujoco
def test_downstream_wall_clock_checkpoints_fall_on_episode_ends(pre, tmp_path):
    """rl.checkpoint_minutes: a timed checkpoint at the first episode end after the time is up,
    replaced by the next checkpoint; the env-step ones and the final one stay."""
    from skimo_cli.engine.loops.downstream import TrainRun
    from skimo_cli.engine.loops.hooks import TrainHooks
    from skimo_cli.presets import load_preset
    from skimo_cli.runlog.rundir import create_run_dir

    _root, run = pre
    sets = [a for a in TINY[4:] + RL_TINY if a != "--set"] + ["rl.checkpoint_minutes=0.2"]
    preset = load_preset("maze", ["debug"], sets)
    out = create_run_dir(tmp_path / "runs", preset, "train-seed0", seed=0, device="cpu")
    job = TrainRun(
        preset, load_checkpoint(run, kind="pretrain"), out, device=torch.device("cpu"), seed=0
    )
    clock = iter(range(0, 10_000, 13))  # 13 s per reading; due after 12 s
    job.clock = lambda: float(next(clock))
    seen: list[list[str]] = []

    def on_episode(record):
        seen.append(sorted(p.name for p in (out / "checkpoints").glob("step_*.pt")))

    job.run_until(400, TrainHooks(on_episode=on_episode))
    # episode ends at 100 (timed), 200 (rl.checkpoint_every), 300 (timed), 400 (the end)
    assert seen[1] == ["step_000000100.pt"]
    assert seen[2] == ["step_000000200.pt"]
    assert seen[3] == ["step_000000200.pt", "step_000000300.pt"]
    names = sorted(p.name for p in (out / "checkpoints").glob("step_*.pt"))
    assert names == ["step_000000200.pt", "step_000000400.pt"]
