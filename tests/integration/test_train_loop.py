"""Downstream RL end to end on a tiny overlay: pretrain -> train -> eval, resume, bad inputs."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from skimo_cli.cli.app import app
from skimo_cli.engine.checkpoint import load_checkpoint
from skimo_cli.runlog.mcap_log import check_mcap
from skimo_cli.runlog.metrics import read_metrics

from .test_pretrain_loop import TINY, _fake_maze_data

runner = CliRunner()
pytestmark = pytest.mark.mujoco

RL_TINY = [
    "--set", "env.episode_length=100", "--set", "rl.total_steps=400", "--set", "rl.warmup_steps=100",
    "--set", "rl.env_steps_per_update=100", "--set", "rl.eval_every=200", "--set", "rl.checkpoint_every=200",
    "--set", "rl.batch_size=8", "--set", "rl.planning_horizon=2", "--set", "rl.plan_log_every=100",
    "--set", "cem.num_samples=16", "--set", "cem.num_elites=4", "--set", "cem.num_policy_trajs=2",
    "--set", "cem.horizon_decay_steps=200",
]  # fmt: skip


@pytest.fixture(scope="module")
def pretrained(tmp_path_factory):
    root = tmp_path_factory.mktemp("pre")
    _fake_maze_data(root / "data")
    args = [
        "pretrain",
        *TINY,
        "--steps",
        "4",
        "--data-dir",
        str(root / "data"),
        "--runs-dir",
        str(root / "runs"),
        "--json",
    ]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    return json.loads(res.stdout)["run"]


def _train(tmp_path, pretrained, *extra):
    args = ["train", "--preset", "maze", "--preset", "debug", *TINY[4:], *RL_TINY, "--pretrained", pretrained,
            "--runs-dir", str(tmp_path / "runs"), "--json", *extra]  # fmt: skip
    return runner.invoke(app, args)


def _metrics(run):
    return [{k: v for k, v in m.items() if not k.startswith("time/")} for m in read_metrics(run)]


def test_pretrain_train_eval(tmp_path, pretrained):
    res = _train(tmp_path, pretrained)
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    (r,) = out["runs"]
    assert r["finished"] and r["step"] >= 400 and r["episodes"] == 4 and r["updates"] > 0
    lines = read_metrics(r["run"])
    phases = {m["phase"] for m in lines}
    assert {"episode", "update", "eval"} <= phases
    upd = next(m for m in lines if m["phase"] == "update")
    assert {"model/loss", "actor/loss", "alpha"} <= set(upd)
    for mcap in sorted((tmp_path / "runs").rglob("train-*.mcap")):
        rep = check_mcap(mcap)
        assert rep["ok"], rep
    topics = {}
    for mcap in (tmp_path / "runs").rglob("train-*.mcap"):
        for t, c in check_mcap(mcap)["topics"].items():
            topics[t] = topics.get(t, 0) + c
    assert topics["/train/step"] == r["step"] and topics["/train/paths"] == 4
    assert topics.get("/train/plan", 0) >= 1 and topics.get("/train/plan_paths", 0) >= 1
    ck = load_checkpoint(r["run"], kind="train")
    assert (
        ck["replay"]["lengths"]
        and sum(ck["replay"]["lengths"]) == sum(len(e) for e in [range(10)] * 4) * 1
    )
    ev = runner.invoke(app, ["eval", r["run"], "--episodes", "2", "--json"])
    assert ev.exit_code == 0, ev.output
    report = json.loads(ev.stdout)
    assert (
        report["episodes"] == 2
        and len(report["per_episode"]) == 2
        and report["metric"] == "success"
    )
    assert all(e["length"] == 100 for e in report["per_episode"])


def test_same_seed_same_run_and_resume(tmp_path, pretrained):
    a = json.loads(_train(tmp_path / "a", pretrained).stdout)["runs"][0]
    b = json.loads(_train(tmp_path / "b", pretrained).stdout)["runs"][0]
    assert _metrics(a["run"]) == _metrics(b["run"])
    # stop after the first checkpoint (step 200), then resume to 400
    c = json.loads(_train(tmp_path / "c", pretrained, "--steps", "200").stdout)["runs"][0]
    assert c["step"] == 200
    res = runner.invoke(app, ["train", "--resume", c["run"], "--steps", "400", "--json"])
    assert res.exit_code == 0, res.output
    assert _metrics(c["run"]) == _metrics(a["run"])
    wa = load_checkpoint(a["run"])["state"]["policy"]
    wc = load_checkpoint(c["run"])["state"]["policy"]
    assert all(torch.equal(wa[k], wc[k]) for k in wa)


def test_bad_inputs(tmp_path, pretrained):
    res = runner.invoke(app, ["train", "--preset", "maze", "--runs-dir", str(tmp_path / "empty")])
    assert res.exit_code == 6 and "skimo pretrain --preset maze" in res.stderr
    res = runner.invoke(
        app,
        ["train", "--preset", "kitchen", "--pretrained", pretrained, "--runs-dir", str(tmp_path)],
    )
    assert res.exit_code == 6 and "obs_dim" in res.stderr
    res = runner.invoke(app, ["train", "--preset", "maze", "--pretrained", str(tmp_path / "nope")])
    assert res.exit_code == 6 and "does not exist" in res.stderr
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    res = runner.invoke(app, ["train", "--preset", "maze", "--pretrained", str(bad)])
    assert res.exit_code == 6 and "unreadable checkpoint" in res.stderr
    res = runner.invoke(app, ["eval", pretrained])
    assert res.exit_code == 6 and "'train' checkpoint is needed" in res.stderr
    res = runner.invoke(app, ["train", "--preset", "maze", "--seeds", "2", "--seed", "1"])
    assert res.exit_code == 2 and "exclusive" in res.stderr


def test_eval_render_offscreen_writes_video_and_frames(tmp_path, pretrained):
    from skimo_cli.envs.gl import select_mujoco_gl

    if select_mujoco_gl().backend is None:
        pytest.skip("no offscreen OpenGL (install libegl1 libegl-mesa0 libgl1-mesa-dri)")
    r = json.loads(_train(tmp_path, pretrained, "--steps", "100").stdout)["runs"][0]
    res = runner.invoke(app, ["eval", r["run"], "--episodes", "1", "--render-offscreen", "--json"])
    assert res.exit_code == 0, res.output
    rep = json.loads(res.stdout)
    assert len(rep["videos"]) == 1 and rep["videos"][0].endswith(".mp4")
    import imageio.v3 as iio

    frames = iio.imread(rep["videos"][0], index=None)
    assert frames.shape[0] == 100 and frames.shape[1:3] == (128, 128)
    mc = check_mcap(rep["mcap"])
    assert mc["ok"] and mc["topics"]["/eval/camera"] == 100 and mc["topics"]["/eval/step"] == 100
    assert np.asarray(frames).std() > 0


def test_seeds_in_parallel_processes(tmp_path, pretrained):
    """--seeds 2 --jobs 2: two spawned processes, one run directory per seed, a summary."""
    res = _train(tmp_path, pretrained, "--seeds", "2", "--jobs", "2", "--steps", "100")
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out["seeds"] == [0, 1] and [r["seed"] for r in out["runs"]] == [0, 1]
    assert len({r["run"] for r in out["runs"]}) == 2 and all(r["finished"] for r in out["runs"])
    assert "score_recent" in out
