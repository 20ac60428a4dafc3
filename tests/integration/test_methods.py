"""Fig. 4 methods in the engine (issue 27): SPiRL end to end on a tiny overlay -- what its
pre-training trains, its downstream learner, run directory, resume, evaluation, and that SkiMo
and SPiRL never pick each other's pre-training by themselves."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from skimo_cli.cli.app import app
from skimo_cli.engine.checkpoint import load_checkpoint
from skimo_cli.runlog.mcap_log import check_mcap
from skimo_cli.runlog.metrics import read_metrics

from .test_pretrain_loop import TINY, _fake_maze_data
from .test_train_loop import RL_TINY

runner = CliRunner()
pytestmark = pytest.mark.mujoco
SPIRL = ["--preset", "maze", "--preset", "spirl", *TINY[2:]]  # spirl, then debug shrinks it


def _pretrain(root, presets, steps="4"):
    args = ["pretrain", *presets, "--steps", steps, "--data-dir", str(root / "data"),
            "--runs-dir", str(root / "runs"), "--json"]  # fmt: skip
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    return Path(json.loads(res.stdout)["run"])


@pytest.fixture(scope="module")
def pre(tmp_path_factory):
    root = tmp_path_factory.mktemp("methods")
    _fake_maze_data(root / "data")
    return root, _pretrain(root, SPIRL), _pretrain(root, TINY)


def test_spirl_pretraining_trains_skills_and_prior_but_no_model(pre):
    """lambda_O = lambda_L = 0, non-joint: E_psi, D and O keep their initial weights; the skill
    encoder, the low-level policy and the prior learn."""
    from skimo_cli.engine.world_model import build_model
    from skimo_cli.presets import preset_from_dict

    _root, spirl, _skimo = pre
    ckpt = load_checkpoint(spirl)
    start = build_model(preset_from_dict(ckpt["preset"])).state_dict()
    after = ckpt["state"]["model"]
    changed = {
        k.split(".")[0] + "." + k.split(".")[1]
        for k in after
        if not torch.equal(after[k], start[k])
    }
    assert not any(k.startswith(("world.encoder", "world.dynamics", "decoder")) for k in changed), (
        changed
    )
    for part in ("skill_encoder", "ll_policy", "prior"):
        assert any(k.startswith(part) for k in changed), (part, changed)
    val = [m for m in read_metrics(spirl) if m["phase"] == "val"][-1]
    assert val["loss/bc"] > 0 and val["loss/prior_kl"] > 0


def test_spirl_trains_evaluates_and_resumes(pre, tmp_path):
    root, spirl, _skimo = pre
    args = ["train", *SPIRL, *RL_TINY, "--set", "rl.planning_horizon=1", "--pretrained", str(spirl),
            "--runs-dir", str(tmp_path / "runs"), "--json"]  # fmt: skip
    res = runner.invoke(app, [*args, "--steps", "200"])
    assert res.exit_code == 0, res.output
    run = Path(json.loads(res.stdout)["runs"][0]["run"])
    config = (run / "config.yaml").read_text()
    assert "sac: true" in config and "use_cem: false" in config
    # the observation critic has SPiRL's sizes: 256 wide, 2 layers on Maze
    state = load_checkpoint(run)["state"]["model"]
    assert state["world.critic.first.weight"].shape == (2, 4 + 10, 256)  # twin Q on [s; z]
    layers = [k for k in state if k.startswith("world.critic.layers.") and k.endswith(".weight")]
    assert len(layers) == 1  # 2 Linear layers in all: the first and the output
    res = runner.invoke(app, ["train", "--resume", str(run), "--steps", "400", "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)["runs"][0]
    assert out["finished"] and out["step"] >= 400 and out["updates"] > 0
    updates = [m for m in read_metrics(run) if m["phase"] == "update"]
    assert updates and all("actor/kl" in m and "alpha" in m for m in updates)
    for mcap in (run / "logs").glob("*.mcap"):
        assert check_mcap(mcap)["ok"]
    ev = runner.invoke(app, ["eval", str(run), "-n", "1", "--json"])
    assert ev.exit_code == 0, ev.output
    assert json.loads(ev.stdout)["policy"] == "agent"


def test_skimo_and_spirl_never_pick_each_others_pretraining(pre, tmp_path):
    root, spirl, skimo = pre
    base = ["train", *RL_TINY, "--steps", "100", "--runs-dir", str(root / "runs"), "--json"]
    res = runner.invoke(app, [*base[:1], *SPIRL, *base[1:], "--set", "rl.planning_horizon=1"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["pretrained"].startswith(str(spirl))
    res = runner.invoke(app, [*base[:1], *TINY, *base[1:]])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["pretrained"].startswith(str(skimo))


def test_spirl_with_its_original_open_loop_skills_end_to_end(tmp_path):
    """`--set model.skill_decoder=open_loop`: SPiRL's original skills pre-train, train and
    evaluate (a SPiRL pre-training of the other decoder is not picked by itself)."""
    _fake_maze_data(tmp_path / "data")
    open_loop = [*SPIRL, "--set", "model.skill_decoder=open_loop"]
    pre = _pretrain(tmp_path, open_loop)
    assert any(k.startswith("open_loop.") for k in load_checkpoint(pre)["state"]["model"])
    args = ["train", *open_loop, *RL_TINY, "--set", "rl.planning_horizon=1", "--steps", "200",
            "--runs-dir", str(tmp_path / "runs"), "--json"]  # fmt: skip
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    run = Path(json.loads(res.stdout)["runs"][0]["run"])
    ev = runner.invoke(app, ["eval", str(run), "-n", "1", "--json"])
    assert ev.exit_code == 0, ev.output


def test_policy_plan_overlay_plans_over_the_policy_only(pre, tmp_path):
    """`--preset policy_plan` (an experiment of issue 25): the run plans (plan diagnostics in
    its episodes) with no Gaussian candidates, and evaluates."""
    root, _spirl, skimo = pre
    pairs = zip(RL_TINY[::2], RL_TINY[1::2], strict=True)
    rl = [x for flag, val in pairs if not val.startswith("cem.num") for x in (flag, val)]
    args = ["train", *TINY, "--preset", "policy_plan", *rl, "--pretrained", str(skimo),
            "--steps", "300", "--runs-dir", str(tmp_path / "runs"), "--json"]  # fmt: skip
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    run = Path(json.loads(res.stdout)["runs"][0]["run"])
    config = (run / "config.yaml").read_text()
    assert "num_samples: 0" in config and "num_policy_trajs: 25" in config
    eps = [m for m in read_metrics(run) if m["phase"] == "episode" and m["step"] > 100]
    assert eps and all("plan/predicted" in m for m in eps)
    ev = runner.invoke(app, ["eval", str(run), "-n", "1", "--json"])
    assert ev.exit_code == 0, ev.output
