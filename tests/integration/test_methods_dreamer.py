"""Dreamer and SPiRL+Dreamer (issue 27) end to end on tiny presets: train, MCAP with imagined
rollouts, checkpoint, resume, evaluation; the hybrid from SPiRL's pre-training; ablate plans."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from skimo_cli.cli.app import app
from skimo_cli.runlog.mcap_log import check_mcap
from skimo_cli.runlog.metrics import read_metrics

from .test_methods import SPIRL, _pretrain
from .test_pretrain_loop import _fake_maze_data
from .test_train_loop import RL_TINY

runner = CliRunner()
pytestmark = pytest.mark.mujoco
SMALL = ["dreamer.deter_dim=16", "dreamer.stoch_dim=4", "dreamer.units=16", "dreamer.embed_dim=8",
         "dreamer.encoder_hidden=16", "dreamer.imagine_horizon=3", "dreamer.sequence_length=5",
         "rl.minibatches_per_update=2", "rl.batch_size=4"]  # fmt: skip
SETS = [x for s in SMALL for x in ("--set", s)]


def test_dreamer_trains_logs_resumes_and_evaluates(tmp_path):
    args = ["train", "--preset", "pendulum", "--preset", "dreamer", "--preset", "debug", *SETS,
            "--set", "rl.warmup_steps=200", "--set", "rl.env_steps_per_update=200",
            "--set", "rl.eval_every=200", "--set", "rl.checkpoint_every=200",
            "--set", "rl.eval_episodes=1", "--set", "rl.plan_log_every=100",
            "--runs-dir", str(tmp_path / "runs"), "--json"]  # fmt: skip
    res = runner.invoke(app, [*args, "--steps", "400"])
    assert res.exit_code == 0, res.output
    run = Path(json.loads(res.stdout)["runs"][0]["run"])
    ups = [m for m in read_metrics(run) if m["phase"] == "update"]
    assert ups and all({"model/kl", "actor/return", "critic/loss"} <= set(m) for m in ups)
    res = runner.invoke(app, ["train", "--resume", str(run), "--steps", "600", "--json"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["runs"][0]["step"] >= 600
    topics = set()
    for mcap in (run / "logs").glob("*.mcap"):
        check = check_mcap(mcap)
        assert check["ok"], check
        topics |= set(check.get("topics", {}))
    assert "/train/plan" in topics  # the imagined rollouts
    ev = runner.invoke(app, ["eval", str(run), "-n", "1", "--json"])
    assert ev.exit_code == 0, ev.output


def test_spirl_dreamer_trains_from_the_spirl_pretraining(tmp_path):
    _fake_maze_data(tmp_path / "data")
    spirl = _pretrain(tmp_path, SPIRL)
    hybrid = ["--preset", "maze", "--preset", "spirl_dreamer", *SPIRL[4:]]
    # SETS come after RL_TINY: their rl.batch_size wins
    args = ["train", *hybrid, *RL_TINY, *SETS, "--runs-dir", str(tmp_path / "runs"), "--json"]
    res = runner.invoke(app, [*args, "--steps", "200"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out["pretrained"].startswith(str(spirl))
    run = Path(out["runs"][0]["run"])
    res = runner.invoke(app, ["train", "--resume", str(run), "--steps", "400", "--json"])
    assert res.exit_code == 0, res.output
    ups = [m for m in read_metrics(run) if m["phase"] == "update"]
    assert ups and all(m["actor/kl"] > 0 for m in ups)
    ev = runner.invoke(app, ["eval", str(run), "-n", "1", "--json"])
    assert ev.exit_code == 0, ev.output
