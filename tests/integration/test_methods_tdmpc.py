"""TD-MPC and SPiRL+TD-MPC (issue 27) end to end on tiny presets: train, MCAP with imagined
plans, checkpoint, resume, evaluation; a flat method refuses pre-training and --pretrained; the
hybrid starts from SPiRL's pre-training; `skimo ablate` gives the flat method no pre-training and
lets SPiRL and SPiRL+TD-MPC share theirs."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from skimo_cli import api
from skimo_cli.cli.app import app
from skimo_cli.engine.checkpoint import load_checkpoint
from skimo_cli.runlog.mcap_log import check_mcap
from skimo_cli.runlog.metrics import read_metrics
from skimo_cli.sweep.plan import read_sweep

from .test_ablate import BASE
from .test_methods import SPIRL, _pretrain
from .test_pretrain_loop import _fake_maze_data
from .test_train_loop import RL_TINY

runner = CliRunner()
pytestmark = pytest.mark.mujoco
PEND = ["--preset", "pendulum", "--preset", "debug", "--set", "rl.warmup_steps=200",
        "--set", "rl.env_steps_per_update=200", "--set", "rl.eval_every=200",
        "--set", "rl.checkpoint_every=200", "--set", "rl.eval_episodes=1",
        "--set", "rl.plan_log_every=100"]  # fmt: skip


def test_tdmpc_trains_logs_resumes_and_evaluates(tmp_path):
    runs = str(tmp_path / "runs")
    res = runner.invoke(app, ["train", *PEND, "--steps", "400", "--runs-dir", runs, "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out["pretrained"] is None
    run = Path(out["runs"][0]["run"])
    manifest = json.loads((run / "manifest.json").read_text())
    assert manifest["pretrained_checkpoint"] == {"scratch": True}
    assert not (run / "pretrained").exists()
    first = [m for m in read_metrics(run) if m["phase"] == "update"]
    assert first and all("model/consistency" in m and m["actor/kl"] == 0.0 for m in first)
    episodes = [m for m in read_metrics(run) if m["phase"] == "episode"]
    assert episodes and all(m["length"] == 200 and m["score"] == m["return"] for m in episodes)
    res = runner.invoke(app, ["train", "--resume", str(run), "--steps", "600", "--json"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["runs"][0]["step"] >= 600
    topics = set()
    for mcap in (run / "logs").glob("*.mcap"):
        check = check_mcap(mcap)
        assert check["ok"], check
        topics |= set(check.get("topics", {}))
    assert "/train/plan" in topics  # imagined trajectories of the plans
    ckpt = load_checkpoint(run)
    assert ckpt["kind"] == "train" and ckpt["step"] >= 600
    ev = runner.invoke(app, ["eval", str(run), "-n", "1", "--json"])
    assert ev.exit_code == 0, ev.output
    assert json.loads(ev.stdout)["metric"] == "return"


def test_a_flat_method_refuses_pretraining_and_pretrained(tmp_path):
    res = runner.invoke(app, ["pretrain", "--preset", "pendulum", "--runs-dir", str(tmp_path)])
    assert res.exit_code != 0
    assert "flat method" in res.output and "no skills to pre-train" in res.output
    res = runner.invoke(app, ["train", "--preset", "pendulum", "--pretrained", str(tmp_path),
                              "--runs-dir", str(tmp_path)])  # fmt: skip
    assert res.exit_code != 0 and "drop --pretrained" in res.output
    assert not any(tmp_path.rglob("*-train-seed*"))


def test_spirl_tdmpc_trains_from_the_spirl_pretraining(tmp_path):
    _fake_maze_data(tmp_path / "data")
    spirl = _pretrain(tmp_path, SPIRL)
    hybrid = ["--preset", "maze", "--preset", "spirl_tdmpc", *SPIRL[4:]]
    args = ["train", *hybrid, *RL_TINY, "--runs-dir", str(tmp_path / "runs"), "--json"]
    res = runner.invoke(app, [*args, "--steps", "200"])  # finds SPiRL's pre-training itself
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out["pretrained"].startswith(str(spirl))
    run = Path(out["runs"][0]["run"])
    config = (run / "config.yaml").read_text()
    assert "world_model_init: scratch" in config and "warmup_policy: prior" in config
    res = runner.invoke(app, ["train", "--resume", str(run), "--steps", "400", "--json"])
    assert res.exit_code == 0, res.output
    ups = [m for m in read_metrics(run) if m["phase"] == "update"]
    assert ups and all(m["alpha"] == 1.0 and m["actor/kl"] > 0 for m in ups)
    ev = runner.invoke(app, ["eval", str(run), "-n", "1", "--json"])
    assert ev.exit_code == 0, ev.output


def test_ablate_fig4_methods_share_or_skip_pretraining(tmp_path):
    data = tmp_path / "data"
    _fake_maze_data(data)
    out = tmp_path / "sweep"
    res = api.ablate(
        out=str(out), data_dir=str(data), device="cpu", presets=["maze", "debug"],
        variants=["spirl", "spirl_tdmpc", "tdmpc"], seeds=1, steps=200, pretrain_steps=4,
        sets=[*BASE, "rl.planning_horizon=1"], executor="inline", jobs=1,
    )  # fmt: skip
    sweep = read_sweep(out)
    assert [p["id"] for p in sweep["pretrainings"]] == ["pretrain/spirl"]
    cells = {c["label"]: c for c in sweep["cells"]}
    assert cells["spirl_tdmpc"]["pretraining"] == "pretrain/spirl"
    assert cells["tdmpc"]["pretraining"] == "none"
    assert all(c["status"] == "done" for c in sweep["cells"]), sweep["cells"]
    assert res is not None
