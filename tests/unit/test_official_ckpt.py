"""``skimo pretrain import``: official checkpoints -> skimo pre-training runs (issue 15)."""

from __future__ import annotations

import io
import json
import pathlib
import zipfile
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from skimo_cli import api
from skimo_cli.cli.app import app
from skimo_cli.engine.official_ckpt import map_official_state, read_official_checkpoint
from skimo_cli.engine.world_model import build_model
from skimo_cli.errors import CheckpointError
from skimo_cli.presets import load_preset
from tests.official_ckpt_fixture import OfficialAgent, Sizes, official_head

runner = CliRunner()
SMALL = ["model.hidden_dim=16", "model.state_embed_dim=12", "model.skill_encoder_hidden_dim=16"]
SMALL_KITCHEN = [*SMALL[:2], "model.skill_encoder_hidden_dim=8"]
MAZE = Sizes()
KITCHEN = Sizes(obs=30, act=9, lstm=True, lstm_units=8)


def _preset(env: str, overlays: tuple[str, ...] = ("official",)):
    return load_preset(env, list(overlays), SMALL_KITCHEN if env == "kitchen" else SMALL)


def _import(agent: OfficialAgent, tmp_path: Path, env: str, overlays=("official",)):
    path = agent.save(tmp_path / "ckpt_00000140000.pt")
    preset = _preset(env, overlays)
    model = build_model(preset, seed=123)
    report = map_official_state(read_official_checkpoint(path), model, preset, str(path))
    return model, report


@pytest.mark.parametrize(("env", "sizes"), [("maze", MAZE), ("kitchen", KITCHEN)])
def test_imported_modules_reproduce_the_official_outputs(tmp_path, env, sizes):
    agent = OfficialAgent(sizes, seed=1)
    model, report = _import(agent, tmp_path, env)
    assert report.step == 140_000
    assert "joint_optim" in report.unused and "ob_norm" in report.unused
    assert "skill_agent.ob_norm" in report.unused
    g = torch.Generator().manual_seed(0)
    b, s = 7, sizes
    x = torch.randn(b, s.obs, generator=g)  # preprocessed observations
    z = torch.rand(b, s.z, generator=g) * 2 - 1
    meta, skill = agent.meta, agent.skill
    close = dict(rtol=1e-5, atol=1e-6)
    with torch.no_grad():
        h = agent.encode(meta["model"].encoder, x)
        torch.testing.assert_close(model.world.encoder(x), h, **close)
        torch.testing.assert_close(
            model.target.encoder(x), agent.encode(meta["model_target"].encoder, x), **close
        )
        e = agent.encode(skill["encoder"], x)
        torch.testing.assert_close(model.ll_encoder(x), e, **close)
        hz = torch.cat([h, z], -1)
        torch.testing.assert_close(model.world.next(h, z), meta["model"].dynamics.fcs(hz), **close)
        torch.testing.assert_close(
            model.world.predict_reward(h, z), agent.critic(meta["model"].reward, hz)[0], **close
        )
        q1, q2 = agent.critic(meta["model"].critic, hz)
        torch.testing.assert_close(model.world.Q(h, z), torch.stack([q1, q2]), **close)
        mean, std = model.decode(h)
        m, raw = meta["decoder"]["decoders"]["ob"]["fc"].fcs(h).chunk(2, -1)
        torch.testing.assert_close(mean, m, **close)
        torch.testing.assert_close(std, (raw.tanh() + 1) * 0.7 + 0.1, **close)
        prior = model.skill_prior(h)
        loc, scale = official_head(meta["actor"]["fc"].fcs(h))
        torch.testing.assert_close(prior.loc, loc, **close)
        torch.testing.assert_close(prior.scale, scale, **close)
        loc, _ = official_head(skill["actor"]["fc"].fcs(torch.cat([e, z], -1)))
        torch.testing.assert_close(model.ll_act(e, z), torch.tanh(loc), **close)
        actions = torch.rand(b, s.horizon, s.act, generator=g) * 2 - 1
        embeds = torch.randn(b, s.horizon, s.dh, generator=g)
        q = model.skill_posterior(actions, embeds)
        loc, scale = agent.skill_posterior(actions, embeds)
        torch.testing.assert_close(q.loc, loc, **close)
        torch.testing.assert_close(q.scale, scale, **close)


def test_cli_import_writes_a_run_that_train_and_eval_accept(tmp_path):
    path = OfficialAgent(MAZE, seed=2).save(tmp_path / "maze_ckpt_00000140000.pt")
    runs = tmp_path / "runs"
    args = ["pretrain", "import", str(path), "--preset", "maze", "--preset", "official",
            "--runs-dir", str(runs), "--json"] + [a for s in SMALL for a in ("--set", s)]  # fmt: skip
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    run = Path(out["run"])
    manifest = json.loads((run / "manifest.json").read_text())
    imported = manifest["imported"]
    assert imported["source"] == str(path)
    from skimo_cli.fsutil import sha256_file

    assert imported["sha256"] == sha256_file(path)
    assert "official release" in imported["origin"]
    assert (run / "config.yaml").is_file()
    assert json.loads((run / "summary.json").read_text())["finished"] is True
    # what `skimo train --pretrained RUN` does with it
    preset = _preset("maze")
    ckpt = api.load_pretrained(run, preset)
    assert ckpt["kind"] == "pretrain" and ckpt["step"] == 140_000
    from skimo_cli.engine.rl_learner import RLLearner

    learner = RLLearner.from_pretrained(ckpt, preset, "cpu")
    x = torch.randn(3, 4)
    agent = OfficialAgent(MAZE, seed=2)  # same seed: same tensors as the file
    h = agent.encode(agent.meta["model"].encoder, learner.model.preprocess(x))
    torch.testing.assert_close(learner.model.encode(x), h, rtol=1e-5, atol=1e-6)
    # and `skimo train` finds it as the newest finished pre-training run of the preset
    assert api.find_pretrained("maze", str(runs)) == run


def test_existing_pretrain_invocations_still_parse(tmp_path):
    res = runner.invoke(app, ["pretrain", "--help"])
    assert res.exit_code == 0 and "--resume" in res.output and "pretrain import" in res.output
    res = runner.invoke(app, ["pretrain", "--preset", "no_such_preset"])
    assert res.exit_code == 2, res.output
    res = runner.invoke(app, ["pretrain", "import", "--help"])
    assert res.exit_code == 0 and "CKPT" in res.output


def test_crafted_pickle_is_refused_and_nothing_runs(tmp_path):
    marker = tmp_path / "ran"

    class Payload:
        def __reduce__(self):
            return (pathlib.Path.touch, (marker,))

    path = tmp_path / "evil.pt"
    torch.save({"step": 1, "agent": {"meta_agent": Payload()}}, path)
    with pytest.raises(
        CheckpointError, match=r"refused, its pickle references .*getattr.*pathlib.*could run code"
    ):
        read_official_checkpoint(path)
    assert not marker.exists()
    res = runner.invoke(app, ["pretrain", "import", str(path), "--preset", "maze",
                              "--preset", "official", "--runs-dir", str(tmp_path / "runs")])  # fmt: skip
    assert res.exit_code == 6
    assert not marker.exists()
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").rglob("*.pt"))


def _rewrite(agent: OfficialAgent, change) -> dict:
    state = agent.agent_state()
    change(state)
    return state


def test_renamed_tensor_is_named(tmp_path):
    agent = OfficialAgent(MAZE)

    def rename(state):
        d = state["meta_agent"]["model"]
        d["dynamics.fcs.4.weight_renamed"] = d.pop("dynamics.fcs.4.weight")

    path = agent.save(tmp_path / "c.pt", agent=_rewrite(agent, rename))
    preset = _preset("maze")
    with pytest.raises(CheckpointError) as e:
        map_official_state(read_official_checkpoint(path), build_model(preset), preset, "c.pt")
    msg = str(e.value)
    assert "missing tensor meta_agent.model.dynamics.fcs.4.weight " in msg
    assert "unexpected tensor meta_agent.model.dynamics.fcs.4.weight_renamed" in msg
    assert "\n" not in msg


def test_reshaped_tensor_is_named(tmp_path):
    agent = OfficialAgent(MAZE)

    def reshape(state):
        d = state["skill_agent"]["actor"]
        d["fc.fcs.2.weight"] = torch.zeros(16, 15)

    path = agent.save(tmp_path / "c.pt", agent=_rewrite(agent, reshape))
    preset = _preset("maze")
    with pytest.raises(CheckpointError, match=r"tensor skill_agent\.actor\.fc\.fcs\.2\.weight "
                       r"has shape \[16, 15\], but --preset maze needs \[16, 16\]"):  # fmt: skip
        map_official_state(read_official_checkpoint(path), build_model(preset), preset, "c.pt")


def test_wrong_preset_names_the_preset_to_use(tmp_path):
    path = OfficialAgent(MAZE).save(tmp_path / "maze.pt")
    data = read_official_checkpoint(path)
    kitchen = _preset("kitchen")
    with pytest.raises(CheckpointError, match=r"env\.obs_dim 4 \(preset: 30\).*use --preset maze "
                       r"--preset official"):  # fmt: skip
        map_official_state(data, build_model(kitchen), kitchen, "maze.pt")
    plain = _preset("maze", ())
    with pytest.raises(CheckpointError, match=r"model\.state_encoder_layers 2 \(preset: 5\).*"
                       r"use --preset maze --preset official"):  # fmt: skip
        map_official_state(data, build_model(plain), plain, "maze.pt")
    # the full-size official Maze checkpoint needs no --set
    full = OfficialAgent(Sizes(u=128, dh=128, lstm_units=128)).save(tmp_path / "full.pt")
    data = read_official_checkpoint(full)
    paper = load_preset("maze")
    with pytest.raises(CheckpointError, match=r"use --preset maze --preset official$"):
        map_official_state(data, build_model(paper), paper, "full.pt")
    official = load_preset("maze", ["official"])
    map_official_state(data, build_model(official), official, "full.pt")


def test_downstream_rl_checkpoint_is_refused(tmp_path):
    agent = OfficialAgent(MAZE)
    state = agent.agent_state()
    state["skill_prior"] = state["meta_agent"]
    path = agent.save(tmp_path / "rl.pt", agent=state)
    preset = _preset("maze")
    with pytest.raises(CheckpointError, match="downstream-RL checkpoint"):
        map_official_state(read_official_checkpoint(path), build_model(preset), preset, "rl.pt")


def test_numpy_1_pickle_spelling_loads(tmp_path):
    """The released files were written with NumPy 1.x: ``numpy.core.multiarray`` globals."""
    path = OfficialAgent(MAZE).save(tmp_path / "new.pt")
    old = tmp_path / "old.pt"
    with zipfile.ZipFile(path) as zin, zipfile.ZipFile(old, "w") as zout:
        for info in zin.infolist():
            data = zin.read(info)
            if info.filename.endswith("data.pkl"):
                assert b"numpy._core.multiarray" in data
                data = data.replace(b"numpy._core.multiarray", b"numpy.core.multiarray")
            zout.writestr(info, data)
    ckpt = read_official_checkpoint(old)
    assert ckpt["agent"]["ob_norm"]["ob"]["count"].tolist() == [1.0]


def test_failed_import_leaves_no_run(tmp_path):
    agent = OfficialAgent(MAZE)
    path = agent.save(tmp_path / "c.pt", agent=_rewrite(
        agent, lambda s: s["meta_agent"]["decoder"].pop("decoders.ob.fc.fcs.4.bias")))  # fmt: skip
    runs = tmp_path / "runs"
    with pytest.raises(CheckpointError, match=r"missing tensor meta_agent\.decoder\.decoders\.ob"):
        api.pretrain_import(str(path), presets=["maze", "official"], sets=SMALL,
                            runs_dir=str(runs))  # fmt: skip
    assert not runs.exists() or not any(runs.rglob("manifest.json"))
    res = runner.invoke(app, ["pretrain", "import", str(tmp_path / "absent.pt"),
                              "--preset", "maze", "--runs-dir", str(runs)])  # fmt: skip
    assert res.exit_code == 6


def test_truncated_file_is_refused(tmp_path):
    path = OfficialAgent(MAZE).save(tmp_path / "c.pt")
    raw = path.read_bytes()
    path.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(CheckpointError, match="c.pt"):
        read_official_checkpoint(path)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(io.BytesIO(b"not a checkpoint").getvalue())
    with pytest.raises(CheckpointError, match="junk.pt"):
        read_official_checkpoint(junk)
