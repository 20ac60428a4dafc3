"""Pre-training end to end on a tiny overlay: CLI, determinism, resume, logs, bad inputs."""

from __future__ import annotations

import gzip
import json
import pickle

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from skimo_cli.cli.app import app
from skimo_cli.data.formats import from_trajectories, load_dataset, save_dataset
from skimo_cli.engine.checkpoint import load_checkpoint
from skimo_cli.engine.loops.pretrain import PretrainHooks, PretrainRun
from skimo_cli.presets import load_preset
from skimo_cli.runlog.mcap_log import check_mcap, read_messages
from skimo_cli.runlog.metrics import read_metrics
from skimo_cli.runlog.rundir import create_run_dir

runner = CliRunner()
TINY = ["--preset", "maze", "--preset", "debug", "--set", "pretrain.batch_size=8", "--set", "pretrain.log_every=2",
        "--set", "pretrain.val_every=4", "--set", "pretrain.checkpoint_every=4", "--set", "model.kl_samples=4"]  # fmt: skip


def _fake_maze_data(root, n=12, T=130, seed=0, env="maze", obs_dim=4, act_dim=2):
    """Random-walk data in the real format (no MuJoCo needed): positions stay in the maze box."""
    rng = np.random.default_rng(seed)
    trajs = []
    for _ in range(n):
        a = rng.uniform(-1, 1, (T, act_dim)).astype(np.float32)
        pos = np.cumsum(0.05 * a[:, :2], axis=0) + rng.uniform(5, 35, 2)
        obs = (
            np.concatenate([pos, a[:, :2] * 0.5], axis=1)
            if obs_dim == 4
            else rng.normal(size=(T, obs_dim))
        )
        trajs.append({"obs": obs, "actions": a, "dones": np.r_[np.zeros(T - 1), 1]})
    save_dataset(from_trajectories(trajs, {"env": env, "source": {"kind": "test"}}), root / env)


@pytest.fixture
def data_root(tmp_path):
    root = tmp_path / "data"
    _fake_maze_data(root)
    return root


def _train_metrics(run):
    return [{k: v for k, v in m.items() if not k.startswith("time/")} for m in read_metrics(run)]


def test_cli_pretrain_writes_a_complete_run(tmp_path, data_root):
    res = runner.invoke(
        app,
        [
            "pretrain",
            *TINY,
            "--steps",
            "8",
            "--data-dir",
            str(data_root),
            "--runs-dir",
            str(tmp_path / "runs"),
            "--json",
        ],
    )
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    run = tmp_path / "runs" / "maze" / out["run"].split("/")[-1]
    assert out["finished"] and out["step"] == 8 and out["updates"] == 8
    for name in (
        "manifest.json",
        "config.yaml",
        "metrics.jsonl",
        "summary.json",
        "checkpoints/latest",
        "plots/real_vs_imagined.png",
    ):
        assert (run / name).exists(), name
    lines = read_metrics(run)
    # the first step has a line of its own (the first metrics within seconds, issue 26)
    assert [m["step"] for m in lines if m["phase"] == "train"] == [1, 2, 4, 6, 8]
    assert [m["step"] for m in lines if m["phase"] == "val"] == [4, 8]
    val = [m for m in lines if m["phase"] == "val"][-1]
    assert {
        "loss/recon",
        "loss/consistency",
        "loss/bc",
        "loss/encoder_kl",
        "loss/prior_kl",
        "pred/pos_error_final",
        "pred/pos_error_static_final",
        "pred/latent_mse_final",
    } <= set(val)
    assert val["pred/latent_mse_final"] >= 0 and val["pred/pos_error_static_final"] > 0
    # MCAP: expected topics and counts
    (mcap,) = out["mcap"]
    report = check_mcap(mcap)
    assert report["ok"], report
    assert report["topics"] == {
        "/pretrain/train": 5,
        "/pretrain/val": 2,
        "/pretrain/open_loop": 4,
        "/pretrain/paths": 2,
    }
    msgs = list(read_messages(mcap))
    ol = next(m for t, _s, m, _ in msgs if t == "/pretrain/open_loop")
    assert np.asarray(ol["real"]).shape == (11, 4) and np.asarray(ol["imagined"]).shape == (11, 4)
    assert any(s == "foxglove.SceneUpdate" for _t, s, _m, _ in msgs)
    ckpt = load_checkpoint(run, kind="pretrain")
    assert ckpt["step"] == 8 and ckpt["preset"]["model"]["hidden_dim"] == 32
    assert ckpt["dataset_sha256"] == load_dataset(data_root / "maze").manifest["data_sha256"]


def _run(tmp_path, data_root, name, steps, resume_run=None, stop_at=None):
    preset = load_preset(
        "maze",
        ["debug"],
        [
            "pretrain.batch_size=8",
            "pretrain.log_every=2",
            "pretrain.val_every=3",
            "pretrain.checkpoint_every=100",
            "model.kl_samples=4",
        ],
    )
    ds = load_dataset(data_root / "maze")
    run = resume_run or create_run_dir(tmp_path / name, preset, "pretrain", seed=0, device="cpu")
    job = PretrainRun(
        preset, ds, run, device=torch.device("cpu"), seed=0, resume=resume_run is not None
    )
    hooks = PretrainHooks(should_stop=(lambda: job.step >= stop_at) if stop_at else (lambda: False))
    return run, job.run_until(steps, hooks)


def test_same_seed_same_metrics_and_resume_equals_uninterrupted(tmp_path, data_root):
    run_a, _ = _run(tmp_path, data_root, "a", 9)
    run_b, _ = _run(tmp_path, data_root, "b", 9)
    assert _train_metrics(run_a) == _train_metrics(run_b)
    # interrupted at step 5 (Ctrl-C path: should_stop -> final checkpoint), then resumed
    run_c, first = _run(tmp_path, data_root, "c", 9, stop_at=5)
    assert first["stopped_early"] and not first["finished"] and first["step"] == 5
    assert load_checkpoint(run_c)["step"] == 5
    _, second = _run(tmp_path, data_root, "c", 9, resume_run=run_c)
    assert second["finished"]
    assert _train_metrics(run_c) == _train_metrics(run_a)
    assert len(list((run_c / "logs").glob("pretrain-*.mcap"))) == 2
    wa = load_checkpoint(run_a)["state"]["model"]
    wc = load_checkpoint(run_c)["state"]["model"]
    assert all(torch.equal(wa[k], wc[k]) for k in wa)


def test_missing_dataset(tmp_path):
    res = runner.invoke(
        app,
        [
            "pretrain",
            *TINY,
            "--data-dir",
            str(tmp_path / "none"),
            "--runs-dir",
            str(tmp_path / "runs"),
        ],
    )
    assert res.exit_code == 3 and "skimo data fetch maze" in res.stderr
    assert not (tmp_path / "runs").exists()


def test_dataset_of_wrong_env_or_dimension(tmp_path):
    root = tmp_path / "data"
    _fake_maze_data(root, env="maze", obs_dim=30, act_dim=9)  # kitchen-shaped data under 'maze'
    res = runner.invoke(
        app, ["pretrain", *TINY, "--data-dir", str(root), "--runs-dir", str(tmp_path / "runs")]
    )
    assert res.exit_code == 3 and "obs/action dims 30/9" in res.stderr and "needs 4/2" in res.stderr
    root2 = tmp_path / "data2"
    _fake_maze_data(root2, env="kitchen")
    (root2 / "kitchen").rename(root2 / "maze")
    res = runner.invoke(
        app, ["pretrain", *TINY, "--data-dir", str(root2), "--runs-dir", str(tmp_path / "runs")]
    )
    assert res.exit_code == 3 and "is 'kitchen' data" in res.stderr


def test_too_short_trajectories_leave_no_run_dir(tmp_path):
    root = tmp_path / "data"
    _fake_maze_data(root, T=50)
    res = runner.invoke(
        app, ["pretrain", *TINY, "--data-dir", str(root), "--runs-dir", str(tmp_path / "runs")]
    )
    assert res.exit_code == 3 and "101 steps" in res.stderr
    assert not list((tmp_path / "runs").rglob("config.yaml"))


def test_resume_errors_keep_checkpoints_intact(tmp_path, data_root):
    common = ["--data-dir", str(data_root), "--runs-dir", str(tmp_path / "runs"), "--json"]
    res = runner.invoke(app, ["pretrain", *TINY, "--steps", "4", *common])
    run = json.loads(res.stdout)["run"]
    good = load_checkpoint(run)
    # preset mismatch
    bad = runner.invoke(
        app,
        [
            "pretrain",
            "--preset",
            "maze",
            "--preset",
            "debug",
            "--resume",
            run,
            "--data-dir",
            str(data_root),
        ],
    )
    assert (
        bad.exit_code == 6
        and "preset mismatch on resume" in bad.stderr
        and "pretrain.batch_size" in bad.stderr
    )
    # not a run dir
    bad = runner.invoke(app, ["pretrain", "--resume", str(tmp_path), "--data-dir", str(data_root)])
    assert bad.exit_code == 6 and "not a run directory" in bad.stderr
    # corrupt checkpoint
    latest = tmp_path / "corrupt"
    import shutil

    shutil.copytree(run, latest)
    ck = latest / "checkpoints" / (latest / "checkpoints" / "latest").read_text().strip()
    ck.write_bytes(ck.read_bytes()[:200])
    bad = runner.invoke(app, ["pretrain", "--resume", str(latest), "--data-dir", str(data_root)])
    assert bad.exit_code == 6 and "unreadable checkpoint" in bad.stderr
    # the original run is untouched and still resumes
    again = load_checkpoint(run)["state"]["model"]
    assert all(torch.equal(again[k], v) for k, v in good["state"]["model"].items())
    ok = runner.invoke(
        app, ["pretrain", "--resume", run, "--steps", "6", "--data-dir", str(data_root), "--json"]
    )
    assert ok.exit_code == 0, ok.output
    assert json.loads(ok.stdout)["step"] == 6
    # a dataset regenerated under the run's feet
    _fake_maze_data(data_root, seed=5)
    bad = runner.invoke(
        app, ["pretrain", "--resume", run, "--steps", "8", "--data-dir", str(data_root)]
    )
    assert bad.exit_code == 6 and "was it regenerated" in bad.stderr


def test_official_file_fixture_pretrains(tmp_path):
    """The official gzip-pickle format -> import -> a few pre-training steps."""
    rng = np.random.default_rng(1)
    trajs = [{"obs": np.c_[rng.uniform(5, 30, (120, 2)), rng.normal(size=(120, 2))].astype(np.float32),
              "actions": rng.uniform(-1, 1, (120, 2)).astype(np.float32), "dones": np.zeros(120)} for _ in range(5)]  # fmt: skip
    f = tmp_path / "maze.gz"
    with gzip.open(f, "wb") as fh:
        pickle.dump(trajs, fh)
    root = str(tmp_path / "data")
    assert (
        runner.invoke(
            app, ["data", "fetch", "maze", "--from", str(f), "--data-dir", root]
        ).exit_code
        == 0
    )
    res = runner.invoke(
        app,
        [
            "pretrain",
            *TINY,
            "--steps",
            "2",
            "--data-dir",
            root,
            "--runs-dir",
            str(tmp_path / "runs"),
            "--json",
        ],
    )
    assert res.exit_code == 0, res.output


def test_ctrl_c_stops_cleanly_with_final_checkpoint(tmp_path, data_root):
    """A real SIGINT to a running `skimo pretrain`: final checkpoint, closed MCAP, exit 0."""
    import os
    import signal
    import subprocess
    import sys
    import time

    env = {**os.environ, "SKIMO_DATA_DIR": str(data_root), "SKIMO_RUNS_DIR": str(tmp_path / "runs")}
    cmd = [
        sys.executable,
        "-m",
        "skimo_cli.cli.app",
        "pretrain",
        *TINY,
        "--steps",
        "100000",
        "--json",
    ]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while not list((tmp_path / "runs").rglob("metrics.jsonl")) or not read_metrics(
            next((tmp_path / "runs").rglob("metrics.jsonl")).parent
        ):
            assert proc.poll() is None, proc.stderr.read()
            assert time.monotonic() < deadline
            time.sleep(0.2)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    summary = json.loads(out)
    assert summary["stopped_early"] and not summary["finished"] and 0 < summary["step"] < 100000
    assert load_checkpoint(summary["run"])["step"] == summary["step"]
    assert all(check_mcap(p)["ok"] for p in summary["mcap"])
    assert "stopping after this step" in err


def _start_pretrain(tmp_path, data_root, *extra):
    """`skimo pretrain` on the tiny overlay as a real process, for a kill -9."""
    import os
    import subprocess
    import sys

    env = {**os.environ, "SKIMO_DATA_DIR": str(data_root), "SKIMO_RUNS_DIR": str(tmp_path / "runs")}
    cmd = [
        sys.executable,
        "-m",
        "skimo_cli.cli.app",
        "pretrain",
        *TINY,
        *extra,
        "--steps",
        "100000",
    ]
    return subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def _kill(proc):
    import signal

    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL


def _mcap_steps(run, topic="/pretrain/train"):
    """The steps of ``topic`` over every MCAP file of the run, in file order."""
    return [m["step"] for f in sorted((run / "logs").glob("pretrain-*.mcap"))
            for t, _s, m, _ in read_messages(f) if t == topic]  # fmt: skip


@pytest.mark.slow
def test_kill_9_after_20_s_keeps_every_message_older_than_the_flush_interval(tmp_path, data_root):
    import time

    from skimo_cli.runlog.mcap_log import FLUSH_SECONDS

    start = time.monotonic()
    proc = _start_pretrain(tmp_path, data_root)
    seen: dict[int, float] = {}  # train step -> when its metrics line appeared

    def old_enough() -> int:  # steps logged more than a flush interval (+ margin) ago
        now = time.monotonic()
        return sum(t < now - FLUSH_SECONDS - 0.5 for t in seen.values())

    try:
        # 20 s after the start, later only while a loaded host has not logged 3 steps old
        # enough for the check to mean something (at most 120 s)
        while time.monotonic() - start < 20 or (
            old_enough() < 3 and time.monotonic() - start < 120
        ):
            assert proc.poll() is None, proc.stderr.read()
            for path in (tmp_path / "runs").rglob("metrics.jsonl"):
                for m in read_metrics(path.parent):
                    if m["phase"] == "train":
                        seen.setdefault(m["step"], time.monotonic())
            time.sleep(0.05)
        killed_at = time.monotonic()
        _kill(proc)
    finally:
        if proc.poll() is None:
            proc.kill()
    (run,) = (tmp_path / "runs" / "maze").iterdir()
    (log,) = (run / "logs").glob("*.mcap")
    old = sorted(s for s, t in seen.items() if t < killed_at - FLUSH_SECONDS - 0.5)
    assert len(old) >= 3, seen  # the run got far enough for the check to mean something
    in_log = _mcap_steps(run)
    assert set(old) <= set(in_log) and in_log == sorted(set(in_log))
    report = check_mcap(log)
    assert not report["ok"] and not report["closed"] and report["messages"] > 0
    assert report["last_step"] >= old[-1] and "not closed cleanly" in report["problem"]


def test_kill_9_then_resume_logs_every_step_once(tmp_path, data_root):
    """A kill after the log got past the checkpoint: the resumed run's log starts at the
    checkpoint, no step twice, `logs check` passes."""
    import time

    proc = _start_pretrain(tmp_path, data_root, "--set", "pretrain.checkpoint_every=12")
    try:
        deadline = time.monotonic() + 120
        while True:  # until the killed file will hold steps past the latest checkpoint
            assert proc.poll() is None, proc.stderr.read()
            assert time.monotonic() < deadline
            time.sleep(0.1)
            runs = list((tmp_path / "runs").rglob("checkpoints/latest"))
            if not runs:
                continue
            run = runs[0].parent.parent
            ckpt_step = int(runs[0].read_text().strip().split("_")[1].split(".")[0])
            if max(_mcap_steps(run), default=0) > ckpt_step:
                break
        _kill(proc)
    finally:
        if proc.poll() is None:
            proc.kill()
    ckpt_step = load_checkpoint(run)["step"]
    killed_steps = _mcap_steps(run)
    assert killed_steps[-1] > ckpt_step  # these would appear twice after the resume
    res = runner.invoke(app, ["pretrain", "--resume", str(run), "--steps", str(ckpt_step + 6),
                              "--data-dir", str(data_root), "--json"])  # fmt: skip
    assert res.exit_code == 0, res.output
    metrics_steps = [m["step"] for m in read_metrics(run) if m["phase"] == "train"]
    assert _mcap_steps(run) == metrics_steps == [1, *range(2, ckpt_step + 7, 2)]
    val_steps = [m["step"] for m in read_metrics(run) if m["phase"] == "val"]
    assert _mcap_steps(run, "/pretrain/val") == val_steps == sorted(set(val_steps))
    checked = runner.invoke(app, ["logs", "check", str(run), "--json"])
    assert checked.exit_code == 0, checked.output
    files = json.loads(checked.stdout)["files"]
    assert len(files) == 2 and files[0]["last_step"] == ckpt_step


def test_logs_check(tmp_path, data_root):
    res = runner.invoke(
        app,
        [
            "pretrain",
            *TINY,
            "--steps",
            "4",
            "--data-dir",
            str(data_root),
            "--runs-dir",
            str(tmp_path / "runs"),
            "--json",
        ],
    )
    run = json.loads(res.stdout)["run"]
    ok = runner.invoke(app, ["logs", "check", run, "--json"])
    assert ok.exit_code == 0, ok.output
    rep = json.loads(ok.stdout)
    assert (
        rep["ok"] and len(rep["files"]) == 1 and rep["files"][0]["topics"]["/pretrain/train"] == 3
    )
    # a log cut short (as a kill would leave it) is reported, with exit code 3
    path = rep["files"][0]["path"]
    from pathlib import Path

    raw = Path(path).read_bytes()
    Path(path).write_bytes(raw[: len(raw) // 2])
    bad = runner.invoke(app, ["logs", "check", run])
    assert bad.exit_code == 3 and "no" in bad.stdout
    missing = runner.invoke(app, ["logs", "check", str(tmp_path / "nope")])
    assert missing.exit_code == 6 and "not a directory" in missing.stderr
