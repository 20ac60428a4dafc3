"""Golden tests against the official SkiMo code, without the official code.

The fixtures in ``fixtures/`` were written by ``make_golden.py`` from the unmodified official
``SkiMoAgent`` (README.md here): a checkpoint in the official file layout and the official
modules' outputs for fixed inputs. These tests import the checkpoint with ``skimo pretrain
import`` and check that the run ``skimo train --pretrained`` loads reproduces those outputs.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from skimo_cli import api
from skimo_cli.cli.app import app
from skimo_cli.engine.rl_learner import RLLearner
from skimo_cli.presets import load_preset

FIXTURES = Path(__file__).parent / "fixtures"
SETS = {  # make_golden.py's small sizes (num_units 16, state_dim 12, lstm_units 8)
    "maze": ["model.hidden_dim=16", "model.state_embed_dim=12", "model.skill_encoder_hidden_dim=16"],
    "kitchen": ["model.hidden_dim=16", "model.state_embed_dim=12", "model.skill_encoder_hidden_dim=8"],
}  # fmt: skip
STEP = {"maze": 140_000, "kitchen": 85_000}


def _close(ours: torch.Tensor, ref: np.ndarray, name: str) -> None:
    torch.testing.assert_close(
        ours.detach().float(),
        torch.from_numpy(ref),
        rtol=1e-5,
        atol=2e-6,
        msg=lambda m: f"{name}: {m}",
    )


@pytest.mark.parametrize("env", ["maze", "kitchen"])
def test_imported_official_agent_reproduces_official_outputs(tmp_path, env):
    ckpt_file = FIXTURES / f"{env}_official.pt"
    ref = dict(np.load(FIXTURES / f"{env}_reference.npz"))
    args = ["pretrain", "import", str(ckpt_file), "--preset", env, "--preset", "official",
            "--runs-dir", str(tmp_path), "--json"] + [a for s in SETS[env] for a in ("--set", s)]  # fmt: skip
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    run = Path(json.loads(res.stdout)["run"])
    assert json.loads((run / "manifest.json").read_text())["imported"]["official_step"] == STEP[env]
    preset = load_preset(env, ["official"], SETS[env])
    ckpt = api.load_pretrained(run, preset)  # what `skimo train --pretrained RUN` does first
    model = RLLearner.from_pretrained(ckpt, preset, "cpu").model.eval()
    obs, z = torch.from_numpy(ref["obs"]), torch.from_numpy(ref["z"])
    with torch.no_grad():
        _close(model.preprocess(obs), ref["preprocessed"], "preprocess")
        h = model.encode(obs)
        _close(h, ref["h"], "E_psi")
        _close(model.encode_target(obs), ref["h_target"], "E^-")
        _close(model.world.next(h, z), ref["h_next"], "D")
        _close(model.world.predict_reward(h, z), ref["reward"], "R")
        q = model.world.Q(h, z)
        _close(q[0], ref["q1"], "Q1")
        _close(q[1], ref["q2"], "Q2")
        mean, std = model.decode(h)
        _close(mean, ref["decoder_mean"], "O mean")
        _close(std, ref["decoder_std"], "O std")
        _close(model.decoder.log_prob(h, model.preprocess(obs)), ref["decoder_log_prob"], "O logp")
        prior = model.skill_prior(h)
        _close(prior.loc, ref["prior_loc"], "p loc")
        _close(prior.scale, ref["prior_scale"], "p scale")
        _close(prior.mode, ref["prior_mode"], "p mode")
        _close(prior.log_prob(torch.from_numpy(ref["y"])), ref["prior_log_prob"], "p log_prob")
        e = model.encode_ll(obs)
        _close(e, ref["ll_embed"], "E^L")
        _close(model.ll_act(e, z), ref["ll_action"], "pi^L")
        e_seq = model.encode_ll(torch.from_numpy(ref["seq_obs"]))
        post = model.skill_posterior(torch.from_numpy(ref["actions"]), e_seq)
        _close(post.loc, ref["posterior_loc"], "q loc")
        _close(post.scale, ref["posterior_scale"], "q scale")


def test_golden_maze_checkpoint_needs_the_official_layer_counts(tmp_path):
    res = CliRunner().invoke(
        app,
        ["pretrain", "import", str(FIXTURES / "maze_official.pt"), "--preset", "maze",
         "--runs-dir", str(tmp_path)] + [a for s in SETS["maze"] for a in ("--set", s)],
    )  # fmt: skip
    assert res.exit_code == 6
    assert "--preset maze --preset official" in res.output
    assert not any(tmp_path.rglob("manifest.json"))


def test_acceptance_command_with_the_sizes_overlay(tmp_path):
    """Issue 15's command on the Maze fixture, its small sizes as a committed overlay file;
    `skimo train --pretrained RUN` then starts from the imported run."""
    sizes = str(FIXTURES / "golden_sizes.yaml")
    runner = CliRunner()
    res = runner.invoke(app, ["pretrain", "import", str(FIXTURES / "maze_official.pt"),
                              "--preset", "maze", "--preset", "official", "--preset", sizes,
                              "--runs-dir", str(tmp_path), "--json"])  # fmt: skip
    assert res.exit_code == 0, res.output
    run = json.loads(res.stdout)["run"]
    assert load_preset("maze", ["official", sizes]) == load_preset(
        "maze", ["official"], SETS["maze"]
    ).model_copy(update={"overlays": ("official", "golden_sizes")})
    tiny = ["rl.warmup_steps=100", "rl.env_steps_per_update=100", "env.episode_length=100",
            "rl.planning_horizon=2", "rl.batch_size=8", "rl.minibatches_per_update=1",
            "cem.iterations=2", "cem.num_samples=16", "cem.num_elites=4", "cem.num_policy_trajs=2"]  # fmt: skip
    res = runner.invoke(
        app,
        ["train", "--preset", "maze", "--preset", "official", "--preset", sizes, "--pretrained", run,
         "--steps", "300", "--runs-dir", str(tmp_path / "t"), "--json"]
        + [a for s in tiny for a in ("--set", s)],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["runs"][0]["finished"]
