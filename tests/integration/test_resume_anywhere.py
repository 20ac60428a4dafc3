"""Resume from anywhere, one writer per run, options on resume applied or refused (issue 16)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from skimo_cli.cli.app import app
from skimo_cli.engine.checkpoint import load_checkpoint
from skimo_cli.errors import UsageError
from skimo_cli.runlog.lock import RUN_LOCK, dir_lock
from skimo_cli.runlog.metrics import read_metrics

from .test_pretrain_loop import TINY, _fake_maze_data

runner = CliRunner()


def _pretrain(data, runs, steps="4", *extra):
    args = ["pretrain", *TINY, "--steps", steps, "--data-dir", str(data), "--runs-dir", str(runs),
            "--json", *extra]  # fmt: skip
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    return Path(json.loads(res.stdout)["run"])


def _resume(run, *extra):
    return runner.invoke(app, ["pretrain", "--resume", str(run), *extra])


def _one_line(res):
    lines = [ln for ln in res.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, res.stderr
    return lines[0]


def _train_lines(run):
    return [
        {k: v for k, v in m.items() if not k.startswith("time/")}
        for m in read_metrics(run)
        if m["phase"] == "train"
    ]


# ----------------------------------------------------------------------------- item 2: data
def test_pretrain_resume_uses_the_recorded_dataset(tmp_path, monkeypatch):
    data = tmp_path / "elsewhere"  # not the data root: $SKIMO_DATA_DIR points to tmp_path/data
    _fake_maze_data(data)
    run = _pretrain(data, tmp_path / "runs")
    manifest = json.loads((run / "manifest.json").read_text())
    assert manifest["dataset"]["path"] == str(data / "maze") and manifest["dataset"]["sha256"]
    monkeypatch.chdir(tmp_path)  # the cwd plays no part either
    ok = _resume(run, "--steps", "6", "--json")  # no --data-dir: the recorded dataset
    assert ok.exit_code == 0, ok.output
    assert json.loads(ok.stdout)["step"] == 6
    # the data moved: a one-line error naming where they were and what to pass
    moved = tmp_path / "moved"
    shutil.move(str(data), str(moved))
    bad = _resume(run, "--steps", "8")
    assert bad.exit_code == 3
    line = _one_line(bad)
    assert "is gone from" in line and str(data / "maze") in line and "--data-dir" in line
    # --data-dir: a data root holding the moved copy, or the dataset folder itself
    ok = _resume(run, "--steps", "8", "--data-dir", str(moved), "--json")
    assert ok.exit_code == 0, ok.output
    assert json.loads((run / "manifest.json").read_text())["dataset"]["path"] == str(moved / "maze")
    ok = _resume(run, "--steps", "10", "--json")  # the new place is remembered
    assert ok.exit_code == 0, ok.output
    ok = _resume(run, "--steps", "12", "--data-dir", str(moved / "maze"), "--json")
    assert ok.exit_code == 0, ok.output and json.loads(ok.stdout)["step"] == 12
    # data of the same name but other content: refused before anything is written
    other = tmp_path / "other"
    _fake_maze_data(other, seed=5)
    before = (run / "metrics.jsonl").read_bytes()
    bad = _resume(run, "--steps", "14", "--data-dir", str(other))
    assert bad.exit_code == 6
    line = _one_line(bad)
    assert "was it regenerated" in line and str(other / "maze") in line
    assert (run / "metrics.jsonl").read_bytes() == before
    resumes = json.loads((run / "manifest.json").read_text())["resumes"]
    assert [r["total_steps"] for r in resumes] == [6, 8, 10, 12]


# ----------------------------------------------------------------------------- item 4
def test_resume_refuses_options_it_cannot_apply(tmp_path):
    data = tmp_path / "data"
    _fake_maze_data(data)
    run = _pretrain(data, tmp_path / "runs")
    config = (run / "config.yaml").read_bytes()
    bad = _resume(run, "--set", "pretrain.lr=0.01")
    assert bad.exit_code == 6
    line = _one_line(bad)
    assert "pretrain.lr" in line and "0.01" in line and "cannot change on resume" in line
    bad = _resume(run, "--preset", "kitchen")
    assert bad.exit_code == 6 and "env.dataset" in _one_line(bad)
    bad = _resume(run, "--set", "pretrain.no_such_field=1")
    assert bad.exit_code == 2 and "no_such_field" in bad.stderr
    bad = _resume(run, "--runs-dir", str(tmp_path))
    assert bad.exit_code == 2 and "--runs-dir" in _one_line(bad)
    assert (run / "config.yaml").read_bytes() == config
    assert "resumes" not in json.loads((run / "manifest.json").read_text())
    assert json.loads((run / "summary.json").read_text())["step"] == 4


def test_resume_applies_cadence_overrides_without_changing_what_is_learned(tmp_path):
    data = tmp_path / "data"
    _fake_maze_data(data)
    whole = _pretrain(data, tmp_path / "a", "8")
    run = _pretrain(data, tmp_path / "b", "4")
    res = _resume(run, "--steps", "8", "--set", "pretrain.val_every=2", "--json")
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out["finished"] and out["step"] == 8
    assert out["resume_changes"] == {"pretrain.steps": [4, 8], "pretrain.val_every": [4, 2]}
    cfg = yaml.safe_load((run / "config.yaml").read_text())
    assert cfg["pretrain"]["val_every"] == 2 and cfg["pretrain"]["steps"] == 8
    (entry,) = json.loads((run / "manifest.json").read_text())["resumes"]
    assert entry["at_step"] == 4 and entry["changed"]["pretrain.val_every"] == [4, 2]
    val_steps = [m["step"] for m in read_metrics(run) if m["phase"] == "val"]
    assert val_steps == [4, 6, 8]
    assert _train_lines(run) == _train_lines(whole)  # cadence only: the same training
    again = _resume(run, "--steps", "10", "--json")  # resumes under the run's new config
    assert again.exit_code == 0, again.output
    assert [m["step"] for m in read_metrics(run) if m["phase"] == "val"] == [4, 6, 8, 10]
    # --preset is a check: the same preset passes, and its own cadence does not replace the run's
    i = TINY.index("pretrain.val_every=4")
    same = _resume(run, *TINY[: i - 1], *TINY[i + 1 :], "--steps", "12", "--json")
    assert same.exit_code == 0, same.output
    assert json.loads(same.stdout)["resume_changes"] == {"pretrain.steps": [10, 12]}
    assert yaml.safe_load((run / "config.yaml").read_text())["pretrain"]["val_every"] == 2


# ----------------------------------------------------------------------------- item 3: lock
def test_second_concurrent_resume_is_refused_with_the_lock_message(tmp_path):
    data = tmp_path / "data"
    _fake_maze_data(data)
    run = _pretrain(data, tmp_path / "runs")
    skimo = str(Path(sys.executable).with_name("skimo"))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    first = subprocess.Popen(
        [skimo, "pretrain", "--resume", str(run), "--steps", "100000"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env, start_new_session=True,
    )  # fmt: skip
    try:
        lock = run / RUN_LOCK
        deadline = time.monotonic() + 60
        while not lock.exists() and first.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert lock.exists(), (
            first.stderr.read().decode() if first.poll() is not None else "no lock"
        )
        second = _resume(run, "--steps", "6")
        assert second.exit_code == 2
        line = _one_line(second)
        assert line.startswith(
            f"error: {run} is in use by another skimo pretrain (pid {first.pid} on "
        )
        assert f"delete {lock} if that process is gone" in line
    finally:
        first.send_signal(signal.SIGINT)  # stops after its step, with a checkpoint
        first.wait(timeout=120)
    assert first.returncode == 0, first.stderr.read().decode()
    assert not (run / RUN_LOCK).exists()
    stopped = json.loads((run / "summary.json").read_text())
    assert load_checkpoint(run)["step"] == stopped["step"]  # one writer: latest and summary agree
    ok = _resume(run, "--steps", str(stopped["step"] + 2), "--json")  # free again
    assert ok.exit_code == 0, ok.output
    train_steps = [m["step"] for m in read_metrics(run) if m["phase"] == "train"]
    assert train_steps == sorted(set(train_steps)) and train_steps[-1] == stopped["step"] + 2


def test_lock_of_a_dead_process_is_taken_over(tmp_path):
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)  # fmt: skip
    import socket

    (tmp_path / RUN_LOCK).write_text(
        json.dumps(
            {"pid": int(dead.stdout), "host": socket.gethostname(), "command": "skimo train"}
        )
    )
    with dir_lock(tmp_path, "skimo pretrain") as path:
        assert json.loads(path.read_text())["pid"] == os.getpid()
        with (
            pytest.raises(UsageError, match="in use by another skimo pretrain"),
            dir_lock(tmp_path, "skimo eval"),
        ):
            pass
    assert not (tmp_path / RUN_LOCK).exists()
    (tmp_path / RUN_LOCK).write_text(json.dumps({"pid": 1, "host": "elsewhere"}))
    with (
        pytest.raises(UsageError, match=r"pid 1 on elsewhere\); wait for it, or delete"),
        dir_lock(tmp_path, "skimo train"),
    ):
        pass
    assert (tmp_path / RUN_LOCK).exists()  # another host's lock is never removed


# ----------------------------------------------------------------------------- item 2: train
@pytest.mark.mujoco
def test_moved_train_run_resumes_from_a_third_directory(tmp_path, monkeypatch):
    from .test_train_loop import RL_TINY

    start, moved, third = tmp_path / "start", tmp_path / "moved", tmp_path / "third"
    for d in (start, third):
        d.mkdir()
    monkeypatch.chdir(start)  # relative paths everywhere, as a user types them
    _fake_maze_data(Path("data"))
    _pretrain("data", "runs")
    (pre,) = Path("runs/maze").glob("*-pretrain")
    args = ["train", *TINY, *RL_TINY, "--pretrained", str(pre), "--runs-dir", "runs",
            "--steps", "200", "--json"]  # fmt: skip
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    run = Path(json.loads(res.stdout)["runs"][0]["run"])
    manifest = json.loads((run / "manifest.json").read_text())
    rec = manifest["pretrained_checkpoint"]
    assert Path(rec["path"]).is_absolute() and len(rec["sha256"]) == 64
    assert (run / rec["copy"]).is_file() and Path(manifest["pretrained"]).is_absolute()
    shutil.move(str(start), str(moved))  # the train run and its pre-training, both moved
    monkeypatch.chdir(third)
    here = moved / run.relative_to(start) if run.is_absolute() else moved / run
    res = runner.invoke(app, ["train", "--resume", str(here), "--steps", "400", "--json"])
    assert res.exit_code == 0, res.output
    (r,) = json.loads(res.stdout)["runs"]
    assert (
        r["finished"] and r["step"] >= 400 and r["resume_changes"] == {"rl.total_steps": [200, 400]}
    )
    manifest = json.loads((here / "manifest.json").read_text())
    (entry,) = manifest["resumes"]  # the train manifest records its resumes too
    assert entry["at_step"] == 200 and entry["total_steps"] == 400
    # without its own copy: the recorded path is gone, so say what to pass; --pretrained works
    (here / rec["copy"]).unlink()
    bad = runner.invoke(app, ["train", "--resume", str(here), "--steps", "600"])
    assert bad.exit_code == 6
    line = _one_line(bad)
    assert rec["path"] in line and "--pretrained PATH" in line and rec["sha256"][:12] in line
    moved_pre = moved / Path(rec["path"]).relative_to(start)
    ok = runner.invoke(
        app, ["train", "--resume", str(here), "--steps", "600", "--pretrained", str(moved_pre)]
    )
    assert ok.exit_code == 0, ok.output


@pytest.mark.mujoco
def test_train_resume_refuses_another_preset(tmp_path):
    from .test_train_loop import RL_TINY

    data = tmp_path / "data"
    _fake_maze_data(data)
    pre = _pretrain(data, tmp_path / "runs")
    args = ["train", *TINY, *RL_TINY, "--pretrained", str(pre), "--runs-dir", str(tmp_path / "runs"),
            "--steps", "100", "--json"]  # fmt: skip
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    run = json.loads(res.stdout)["runs"][0]["run"]
    before = json.loads(Path(run, "summary.json").read_text())
    bad = runner.invoke(app, ["train", "--resume", run, "--preset", "kitchen"])
    assert bad.exit_code == 6
    line = _one_line(bad)
    assert "preset mismatch on resume" in line and "name: 'maze' -> 'kitchen'" in line
    bad = runner.invoke(app, ["train", "--resume", run, "--set", "rl.batch_size=16"])
    assert bad.exit_code == 6 and "rl.batch_size: 8 -> 16" in _one_line(bad)
    bad = runner.invoke(app, ["train", "--resume", run, "--seeds", "2"])
    assert bad.exit_code == 2 and "--seeds" in _one_line(bad)
    assert json.loads(Path(run, "summary.json").read_text()) == before
    assert "resumes" not in json.loads(Path(run, "manifest.json").read_text())
