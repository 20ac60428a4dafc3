"""Kitchen end to end on the debug overlay: import fixture data, pretrain (both presets), train, eval."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from skimo_cli.cli.app import app
from skimo_cli.runlog.mcap_log import check_mcap, read_messages
from skimo_cli.runlog.metrics import read_metrics
from tests.kitchen_fixtures import write_minari

pytest.importorskip("h5py")
runner = CliRunner()
pytestmark = pytest.mark.mujoco

PRE_TINY = ["--preset", "debug", "--set", "pretrain.batch_size=8", "--set", "pretrain.log_every=2",
            "--set", "pretrain.val_every=4", "--set", "pretrain.checkpoint_every=4",
            "--set", "model.kl_samples=4"]  # fmt: skip
RL_TINY = [
    "--set", "env.episode_length=60", "--set", "rl.total_steps=120", "--set", "rl.warmup_steps=60",
    "--set", "rl.env_steps_per_update=60", "--set", "rl.eval_every=120", "--set", "rl.checkpoint_every=120",
    "--set", "rl.batch_size=4", "--set", "rl.planning_horizon=2", "--set", "rl.plan_log_every=60",
    "--set", "cem.num_samples=16", "--set", "cem.num_elites=4", "--set", "cem.num_policy_trajs=2",
    "--set", "cem.horizon_decay_steps=120",
]  # fmt: skip


@pytest.fixture(scope="module")
def roots(tmp_path_factory):
    root = tmp_path_factory.mktemp("kitchen")
    ds_dir, _ = write_minari(root / "minari", (60,) * 10)
    res = runner.invoke(
        app, ["data", "fetch", "kitchen", "--from", str(ds_dir), "--data-dir", str(root / "data")]
    )
    assert res.exit_code == 0, res.output
    return root


def _pretrain(root, preset):
    args = ["pretrain", "--preset", preset, *PRE_TINY, "--steps", "4", "--data-dir",
            str(root / "data"), "--runs-dir", str(root / "runs"), "--json"]  # fmt: skip
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    return json.loads(res.stdout)


@pytest.fixture(scope="module")
def pretrained(roots):
    return {p: _pretrain(roots, p) for p in ("kitchen", "misaligned_kitchen")}


@pytest.mark.parametrize("preset", ["kitchen", "misaligned_kitchen"])
def test_pretrain_a_few_steps_on_kitchen_data(pretrained, preset):
    out = pretrained[preset]
    assert out["finished"] and out["step"] == 4 and f"/{preset}/" in out["run"]
    lines = read_metrics(out["run"])
    assert [m["step"] for m in lines if m["phase"] == "train"] == [1, 2, 4]
    val = [m for m in lines if m["phase"] == "val"][-1]
    losses = {"loss/recon", "loss/consistency", "loss/bc", "loss/encoder_kl", "loss/prior_kl"}
    assert losses <= set(val) and all(np.isfinite(val[k]) for k in losses)
    assert "pred/pos_error_final" not in val  # a Maze-only metric
    assert not (Path(out["run"]) / "plots" / "real_vs_imagined.png").exists()  # Maze-only plot


def test_train_then_eval_on_kitchen(roots, pretrained):
    from skimo_cli.envs.kitchen import SUBTASK_NAMES

    pre = pretrained["kitchen"]["run"]
    res = runner.invoke(
        app,
        ["train", "--preset", "kitchen", *PRE_TINY, *RL_TINY, "--pretrained", pre,
         "--runs-dir", str(roots / "runs"), "--json"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    (r,) = json.loads(res.stdout)["runs"]
    assert r["finished"] and r["step"] == 120 and r["episodes"] == 2 and r["updates"] > 0
    episodes = [m for m in read_metrics(r["run"]) if m["phase"] == "episode"]
    assert [m["length"] for m in episodes] == [60, 60]
    assert all(m["score"] == m["return"] and 0 <= m["score"] <= 4 for m in episodes)
    names = {f"subtask/{n}" for n in SUBTASK_NAMES}  # the original's per-subtask log
    for m in episodes:
        assert {k for k in m if k.startswith("subtask/")} == names
        assert sum(m[k] for k in names) == m["return"]  # one reward per subtask credited
        # training episodes count the subtasks reached in any order too
        assert m["reached_count"] == len(m["reached"]) and set(m["reached"]) <= set(SUBTASK_NAMES)
        assert {n for n in SUBTASK_NAMES if m[f"subtask/{n}"]} <= set(m["reached"])
    for mcap in (roots / "runs").rglob("train-*.mcap"):
        assert check_mcap(mcap)["ok"]
        # the log clock is the Kitchen control period (0.08 s per env step), not Maze's 0.01 s
        steps = {m["step"]: t for topic, _, m, t in read_messages(mcap) if topic == "/train/step"}
        assert len(steps) > 1
        assert all(t == s * 80_000_000 for s, t in steps.items())
    ev = runner.invoke(app, ["eval", r["run"], "--episodes", "1", "--json"])
    assert ev.exit_code == 0, ev.output
    report = json.loads(ev.stdout)
    assert report["metric"] == "subtasks" and report["per_episode"][0]["length"] == 60
    assert "subtasks" in report and report["subtasks"] == report["score_mean"]
    ep = report["per_episode"][0]
    assert {k for k in ep if k.startswith("subtask/")} == names
    assert sum(ep[k] for k in names) == ep["return"]


def test_eval_prior_on_a_kitchen_pretraining_run(roots, pretrained):
    """`skimo eval KITCHEN_PRETRAIN_RUN --policy prior --episodes 5 --json`: the score, the
    subtasks reached in any order, per-subtask rates, the first reached, the latent errors; and
    the one-line summary in the table output (issue 25 item 3)."""
    from skimo_cli.envs.kitchen import SUBTASK_NAMES

    pre = pretrained["kitchen"]["run"]
    args = ["eval", pre, "--policy", "prior", "--episodes", "5", "--data-dir", str(roots / "data")]
    res = runner.invoke(app, [*args, "--json"])
    assert res.exit_code == 0, res.output
    rep = json.loads(res.stdout)
    assert rep["policy"] == "prior" and rep["episodes"] == 5 and rep["metric"] == "subtasks"
    eps = rep["per_episode"]
    for ep in eps:
        assert ep["reached_count"] == len(ep["reached"]) == len(set(ep["reached"]))
        assert set(ep["reached"]) <= set(SUBTASK_NAMES)
        assert ep["first_reached"] == (ep["reached"][0] if ep["reached"] else None)
        # a subtask credited in order was at its goal during the episode
        credited = {n for n in SUBTASK_NAMES if ep[f"subtask/{n}"]}
        assert credited <= set(ep["reached"])
    assert rep["reached_mean"] == np.mean([ep["reached_count"] for ep in eps])
    assert sum(rep["first_reached"].values()) == 5
    assert set(rep["subtask_rates"]) == set(SUBTASK_NAMES)
    for name, rate in rep["reached_rates"].items():
        assert rate == np.mean([name in ep["reached"] for ep in eps])
    assert np.isfinite(rep["latent_error"]["offline_posterior"])
    table = runner.invoke(app, args)
    assert table.exit_code == 0 and "reached in any order per episode" in table.stdout


@pytest.mark.slow
@pytest.mark.render
def test_eval_render_offscreen_kitchen_video(roots, pretrained):
    from skimo_cli.envs.gl import select_mujoco_gl

    if select_mujoco_gl().backend is None:
        pytest.skip("no offscreen OpenGL (install libegl1 libegl-mesa0 libgl1-mesa-dri)")
    pre = pretrained["misaligned_kitchen"]["run"]
    res = runner.invoke(
        app,
        ["train", "--preset", "misaligned_kitchen", *PRE_TINY, *RL_TINY, "--steps", "60",
         "--pretrained", pre, "--runs-dir", str(roots / "runs"), "--json"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    run = json.loads(res.stdout)["runs"][0]["run"]
    ev = runner.invoke(app, ["eval", run, "--episodes", "1", "--render-offscreen", "--json"])
    assert ev.exit_code == 0, ev.output
    rep = json.loads(ev.stdout)
    import imageio.v3 as iio

    frames = iio.imread(rep["videos"][0], index=None)
    assert frames.shape[0] == 60 and frames.shape[1:3] == (128, 128)  # debug: render_size 128
    assert np.asarray(frames).std() > 10
    mc = check_mcap(rep["mcap"])
    assert mc["ok"] and mc["topics"]["/eval/camera"] == 60
