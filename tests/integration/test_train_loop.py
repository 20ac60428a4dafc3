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
    eps = [m for m in lines if m["phase"] == "episode"]
    planned = [m for m in eps if m["step"] > 100]  # after warm-up: CEM plans, their value check
    assert planned and all(
        {"plan/predicted", "plan/realized", "plan/overestimate"} <= set(m) for m in planned
    )
    assert "plan/predicted" not in eps[0]  # the warm-up episode has no plans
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


def test_warmup_burst_makes_up_the_skipped_updates_once(tmp_path, pretrained):
    """rl.warmup_update_burst (default, official code): the first round after warm-up adds
    warmup_steps * minibatches / env_steps_per_update updates (here 100 * 2 / 100 = 2); later
    rounds are ordinary. paper_literal turns it off."""
    on = json.loads(_train(tmp_path / "on", pretrained).stdout)["runs"][0]
    off = json.loads(
        _train(tmp_path / "off", pretrained, "--set", "rl.warmup_update_burst=false").stdout
    )["runs"][0]
    first = [
        [m["updates"] for m in read_metrics(r["run"]) if m["phase"] == "update"] for r in (on, off)
    ]
    assert first[0][0] == 4 and first[1][0] == 2  # debug: 2 mini-batches per round
    assert np.diff(first[0]).tolist() == np.diff(first[1]).tolist()  # then the same rounds
    assert on["updates"] - off["updates"] == 2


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


def test_periodic_evaluations_see_new_starts_and_resume_alike(tmp_path, pretrained, monkeypatch):
    """The k-th periodic evaluation resets with the seeds after evaluation k-1's (the official
    trainer's eval env resets on without a seed), so two evaluations of one run do not replay one
    start; an interrupted and resumed run evaluates with the same seeds as an unbroken one."""
    from skimo_cli.engine.loops import evaluate as ev

    seen: list[list[int]] = []
    original = ev.run_episodes

    def recording(*args, **kwargs):
        results = original(*args, **kwargs)
        seen.append([r["reset_seed"] for r in results])
        return results

    monkeypatch.setattr(ev, "run_episodes", recording)
    extra = ("--set", "rl.eval_every=100", "--set", "rl.eval_episodes=2")
    _train(tmp_path / "a", pretrained, *extra)
    unbroken, seen[:] = list(seen), []
    assert unbroken == [[10_000, 10_001], [10_002, 10_003], [10_004, 10_005], [10_006, 10_007]]
    c = json.loads(_train(tmp_path / "c", pretrained, *extra, "--steps", "200").stdout)["runs"][0]
    res = runner.invoke(app, ["train", "--resume", c["run"], "--steps", "400", "--json"])
    assert res.exit_code == 0, res.output
    assert seen == unbroken


def test_interrupted_train_resumes_its_log_at_the_checkpoint(tmp_path, pretrained):
    """Stopped inside the episode after the checkpoint at step 200: the resumed run's log
    starts there, every env step is logged once, and no MCAP file is left without messages
    (rotation every 200 steps of a 400-step run used to leave an empty third file)."""
    from skimo_cli import api
    from skimo_cli.engine.loops.downstream import TrainHooks
    from skimo_cli.runlog.mcap_log import read_messages

    class Crash(Exception):
        pass

    def on_episode(record):
        if record["episode"] == 3:  # steps 200-299 are in the log, the checkpoint is at 200
            raise Crash

    sets = [a for a in [*TINY[4:], *RL_TINY, "--set", "rl.log_rotate_steps=200"] if a != "--set"]
    with pytest.raises(Crash):
        api.train(presets=["maze", "debug"], sets=sets, pretrained=pretrained,
                  runs_dir=str(tmp_path / "runs"), hooks=TrainHooks(on_episode=on_episode))  # fmt: skip
    (run,) = [p.parent for p in (tmp_path / "runs").rglob("manifest.json")]

    def steps():
        return [m["step"] for f in sorted((run / "logs").glob("train-*.mcap"))
                for t, _s, m, _ in read_messages(f) if t == "/train/step"]  # fmt: skip

    assert load_checkpoint(run)["step"] == 200 and steps() == list(range(300))
    res = runner.invoke(app, ["train", "--resume", str(run), "--steps", "400", "--json"])
    assert res.exit_code == 0, res.output
    assert steps() == list(range(400))
    checked = runner.invoke(app, ["logs", "check", str(run), "--json"])
    assert checked.exit_code == 0, checked.output
    files = json.loads(checked.stdout)["files"]
    assert [f["path"].rsplit("/", 1)[-1] for f in files] == ["train-000.mcap", "train-001.mcap"]
    assert all(f["messages"] > 0 for f in files)
    assert sum(f["topics"]["/train/paths"] for f in files) == 4


def test_bad_inputs(tmp_path, pretrained):
    # no run and no shipped skills that fit (maze + debug): pre-train first
    res = runner.invoke(app, ["train", "--preset", "maze", "--preset", "debug", "--runs-dir", str(tmp_path / "empty")])  # fmt: skip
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
    res = runner.invoke(app, ["eval", pretrained, "--policy", "agent"])
    assert res.exit_code == 2 and "no trained agent" in res.stderr
    res = runner.invoke(app, ["eval", pretrained, "--policy", "best"])
    assert res.exit_code == 2 and "--policy must be" in res.stderr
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


def test_eval_prior_on_a_pretraining_run(tmp_path, pretrained):
    """`skimo eval PRETRAIN_RUN --policy prior`: the skill prior + decoder on the preset's goal,
    goal distances, coverage picture, latent errors; a train run still evaluates its agent."""
    from pathlib import Path

    data = Path(pretrained).parents[2] / "data"
    args = ["eval", pretrained, "--policy", "prior", "--episodes", "2", "--preset", "maze_near",
            "--data-dir", str(data), "--out", str(tmp_path / "ev"), "--json"]  # fmt: skip
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    rep = json.loads(res.stdout)
    assert rep["policy"] == "prior" and rep["goal"] == [16.0, 24.0] and rep["episodes"] == 2
    for ep in rep["per_episode"]:
        assert 0 <= ep["distance_min"] <= ep["distance_final"]
        assert ep["success"] == (ep["distance_min"] <= 2.0)
    assert rep["distance_min_mean"] <= rep["distance_final_mean"]
    lat = rep["latent_error"]
    for key in ("offline_posterior", "env_posterior", "env_prior", "env_prior_rho_sum"):
        assert np.isfinite(lat[key]) and lat[key] >= 0, key
    assert lat["windows"] > 0 and lat["pos_error_vs_data"] >= 0
    # the scale of the latent and the errors relative to it (issue 26 item 4)
    assert lat["target_var"] > 0
    assert np.isclose(lat["offline_posterior_rel"], lat["offline_posterior"] / lat["target_var"])
    for kind in ("posterior", "prior", "prior_mode"):
        err = lat[f"env_{kind}_same_start"]
        assert np.isclose(lat[f"env_{kind}_same_start_rel"], err / lat["target_var"])
        assert lat[f"env_{kind}_pos_error"] >= 0 and lat[f"env_{kind}_moved"] >= 0
    assert lat["decoder_pos_error"] >= 0
    assert lat["prior_nn_distance"] > 0 and lat["posterior_nn_distance"] >= 0
    assert -1 <= lat["prior_error_distance_spearman"] <= 1
    assert lat["env_prior_near_rel"] >= 0 and lat["env_prior_far_rel"] >= 0
    assert Path(rep["coverage_png"]).is_file()
    cov = rep["coverage"]  # free cells the prior's episodes pass through
    assert 1 <= cov["cells_visited"] <= cov["free_cells"] == 1182 and cov["outside"] == 0
    # seeded: the same episodes again (prior samples from the evaluation seed)
    again = json.loads(runner.invoke(app, args).stdout)
    assert again["per_episode"] == rep["per_episode"]
    # auto = prior on a pre-training run; without the data the latent errors say why not
    res = runner.invoke(app, ["eval", pretrained, "-n", "1", "--data-dir", str(tmp_path / "none"), "--json"])  # fmt: skip
    assert res.exit_code == 0, res.output
    rep = json.loads(res.stdout)
    assert rep["policy"] == "prior" and "skipped" in rep["latent_error"]
    # a train run evaluates its agent; prior-only options are refused there
    r = json.loads(_train(tmp_path, pretrained, "--steps", "100").stdout)["runs"][0]
    res = runner.invoke(app, ["eval", r["run"], "-n", "1", "--json"])
    assert res.exit_code == 0 and json.loads(res.stdout)["policy"] == "agent"
    res = runner.invoke(app, ["eval", r["run"], "--policy", "prior"])
    assert res.exit_code == 2 and "pre-training run it started from" in res.stderr
    res = runner.invoke(app, ["eval", r["run"], "--preset", "maze_near"])
    assert res.exit_code == 2 and "--policy prior only" in res.stderr
    # how a trained agent acts may change (cem.*, rl.use_cem); its model or task may not
    res = runner.invoke(app, ["eval", r["run"], "-n", "1", "--set", "cem.eval_selection=mean", "--json"])  # fmt: skip
    assert res.exit_code == 0, res.output
    ev = json.loads(res.stdout)
    assert ev["policy"] == "agent" and ev["eval_selection"] == "mean"
    assert ev["overrides"] == ["cem.eval_selection=mean"]
    res = runner.invoke(app, ["eval", r["run"], "--set", "env.goal=[16,24]"])
    assert res.exit_code == 2 and "--set env.goal=[16,24]" in res.stderr
    res = runner.invoke(app, ["eval", r["run"], "--set", "cem.eval_selection=median"])
    assert res.exit_code == 2 and "eval_selection" in res.stderr
