"""Sweep planning: parameter resolution, value validation, which cells share a pre-training."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from skimo_cli.cli.app import app
from skimo_cli.errors import DataError, PresetError, UsageError
from skimo_cli.sweep import plan as sp
from tests.integration.test_pretrain_loop import _fake_maze_data

runner = CliRunner()


@pytest.fixture
def data(tmp_path):
    _fake_maze_data(tmp_path / "data", n=4, T=40)
    return tmp_path / "data"


def _plan(data, out, **kw):
    kw.setdefault("presets", ["maze", "debug"])
    return sp.build_plan(sp.SweepSpec(out=str(out), data_dir=str(data), **kw))


def test_aliases_and_field_paths():
    assert sp.resolve_param("H") == "model.skill_horizon"
    assert sp.resolve_param("N") == "rl.planning_horizon"
    assert sp.resolve_param("rl.use_cem") == "rl.use_cem"
    with pytest.raises(UsageError, match=r"did you mean rl.use_cem"):
        sp.resolve_param("cem.use_cem")
    with pytest.raises(UsageError, match="--seeds"):
        sp.resolve_param("seed")
    with pytest.raises(UsageError, match="list field"):
        sp.resolve_param("env.tasks")


def test_which_fields_need_their_own_pretraining():
    # every field of the schema is classified by its section (plan.py, "Which fields ...")
    for key in sp.leaf_fields():
        section, _, leaf = key.partition(".")
        own = sp.needs_own_pretraining(key)
        if section == "model":
            assert own, key
        elif section == "pretrain":
            assert own == (
                leaf
                not in {
                    "log_every",
                    "val_every",
                    "checkpoint_every",
                    "checkpoint_minutes",
                    "log_windows",
                }
            ), key
        elif section in ("rl", "cem", "eval"):
            assert not own, key
    assert sp.needs_own_pretraining("env.dataset") and sp.needs_own_pretraining("env.obs_dim")
    assert sp.needs_own_pretraining("env.state_normalization")
    assert not sp.needs_own_pretraining("env.episode_length")
    assert not sp.needs_own_pretraining("env.reward_scale")


def test_rl_values_share_one_pretraining(data, tmp_path):
    plan = _plan(data, tmp_path / "o", param="N", values=["1", "3"], seeds=2, steps=300)
    assert [p.id for p in plan.pretrainings] == ["pretrain/shared"]
    assert plan.pretrainings[0].used_by == ["rl.planning_horizon=1", "rl.planning_horizon=3"]
    assert [c.id for c in plan.cells] == [
        "rl.planning_horizon=1/seed0",
        "rl.planning_horizon=1/seed1",
        "rl.planning_horizon=3/seed0",
        "rl.planning_horizon=3/seed1",
    ]
    assert {c.pretraining for c in plan.cells} == {"pretrain/shared"}
    c = plan.cells[3]
    assert c.runs_dir == "cells/rl.planning_horizon=3/seed1"
    assert c.expect["seed"] == 1 and c.expect["rl"]["planning_horizon"] == 3
    assert c.expect["rl"]["total_steps"] == 300 and c.expect["overlays"] == ["debug"]
    # the shared pre-training is the base preset: the swept value is not in it
    assert plan.pretrainings[0].expect["rl"]["planning_horizon"] == 10
    assert not plan.out.exists()  # planning writes nothing


def test_model_values_get_one_pretraining_each(data, tmp_path):
    plan = _plan(data, tmp_path / "o", param="H", values=["2", "4"], pretrain_steps=7)
    assert [p.id for p in plan.pretrainings] == [
        "pretrain/model.skill_horizon=2",
        "pretrain/model.skill_horizon=4",
    ]
    assert [p.expect["model"]["skill_horizon"] for p in plan.pretrainings] == [2, 4]
    assert all(p.expect["pretrain"]["steps"] == 7 for p in plan.pretrainings)
    assert [c.pretraining for c in plan.cells] == [p.id for p in plan.pretrainings]
    with pytest.raises(UsageError, match="drop --pretrained"):
        _plan(data, tmp_path / "o", param="H", values=["2", "4"], pretrained=str(tmp_path))


def test_variants_mix_shared_and_own_pretraining(data, tmp_path):
    plan = _plan(data, tmp_path / "o", variants=["skimo", "no-cem", "no-joint-training"])
    assert [p.id for p in plan.pretrainings] == ["pretrain/shared", "pretrain/no-joint-training"]
    assert {c.label: c.pretraining for c in plan.cells} == {
        "skimo": "pretrain/shared",
        "no-cem": "pretrain/shared",
        "no-joint-training": "pretrain/no-joint-training",
    }
    nj = plan.pretrainings[1].expect
    assert nj["pretrain"]["joint_training"] is False
    assert plan.cells[1].expect["rl"]["use_cem"] is False


@pytest.mark.parametrize("name", sorted(sp.VARIANTS))
def test_every_known_variant_validates(data, tmp_path, name):
    fields = sp.leaf_fields()
    missing = [s.split("=")[0] for s in sp.VARIANTS[name][1] if s.split("=")[0] not in fields]
    if missing:
        pytest.skip(f"variant {name} needs {', '.join(missing)}, not in the preset schema yet")
    plan = _plan(data, tmp_path / "o", variants=[name])
    for s in sp.VARIANTS[name][1]:
        key, value = s.split("=")
        section, leaf = key.split(".")
        assert sp.canonical(plan.cells[0].expect[section][leaf]) == value


def test_values_are_canonical_labels(data, tmp_path):
    plan = _plan(data, tmp_path / "o", param="use_cem", values=["True", "false"])
    assert [g.label for g in plan.groups] == ["rl.use_cem=true", "rl.use_cem=false"]
    plan = _plan(data, tmp_path / "o", param="rl.actor_lr", values=["1e-3", "3e-4"])
    assert [g.label for g in plan.groups] == ["rl.actor_lr=0.001", "rl.actor_lr=0.0003"]
    with pytest.raises(PresetError, match="the same value"):
        _plan(data, tmp_path / "o", param="rl.actor_lr", values=["1e-3", "0.001"])


def test_one_bad_value_rejects_the_sweep(data, tmp_path):
    with pytest.raises(PresetError) as e:
        _plan(data, tmp_path / "o", param="H", values=["2", "500", "x"])
    assert len(e.value.problems) == 2
    assert (
        "value '500'" in e.value.problems[0] and "less than or equal to 100" in e.value.problems[0]
    )
    # a cross-field check of the schema: rl.env_steps_per_update >= model.skill_horizon
    with pytest.raises(PresetError, match=r"value '60'.*env_steps_per_update \(50\)"):
        _plan(
            data, tmp_path / "o", param="H", values=["2", "60"], sets=["rl.env_steps_per_update=50"]
        )
    with pytest.raises(UsageError, match="sets the swept field"):
        _plan(data, tmp_path / "o", param="N", values=["1"], sets=["rl.planning_horizon=2"])


def test_cli_rejects_before_creating_anything(data, tmp_path):
    out = tmp_path / "out"
    base = [
        "ablate",
        "--preset",
        "maze",
        "--preset",
        "debug",
        "--out",
        str(out),
        "--data-dir",
        str(data),
    ]
    res = runner.invoke(app, [*base, "--param", "H", "--values", "1,5,500"])
    assert res.exit_code == 2 and "value '500'" in res.stderr
    res = runner.invoke(app, [*base, "--variant", "skimo,no-such"])
    assert res.exit_code == 2 and "unknown (choose from: skimo" in res.stderr
    res = runner.invoke(app, [*base, "--param", "H"])
    assert res.exit_code == 2 and "--values" in res.stderr
    res = runner.invoke(app, [*base, "--param", "N", "--values", "1", "--executor", "slurm"])
    assert res.exit_code == 2 and "--executor" in res.stderr
    assert not out.exists()


def test_missing_dataset_is_reported_before_anything_runs(tmp_path):
    with pytest.raises(DataError, match="skimo data fetch maze"):
        _plan(tmp_path / "empty", tmp_path / "o", param="H", values=["2"])


def test_dry_run_prints_the_plan_and_writes_nothing(data, tmp_path):
    out = tmp_path / "out"
    res = runner.invoke(
        app,
        ["ablate", "--preset", "maze", "--preset", "debug", "--variant", "skimo,no-joint-training",
         "--seeds", "2", "--out", str(out), "--data-dir", str(data), "--dry-run", "--json"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    import json

    rows = json.loads(res.stdout)["plan"]
    assert [r["id"] for r in rows] == [
        "pretrain/shared", "pretrain/no-joint-training", "skimo/seed0", "skimo/seed1",
        "no-joint-training/seed0", "no-joint-training/seed1",
    ]  # fmt: skip
    assert {r["state"] for r in rows} == {"new"}
    assert not out.exists()


def test_the_same_command_without_out_continues_its_newest_sweep(data, tmp_path):
    import datetime as dt

    def plan(values, day):
        spec = sp.SweepSpec(presets=["maze", "debug"], param="N", values=values,
                            runs_dir=str(tmp_path / "runs"), data_dir=str(data))  # fmt: skip
        return sp.build_plan(spec, now=dt.datetime(2026, 1, day, tzinfo=dt.timezone.utc))

    first = plan(["1", "3"], 1)
    assert first.out == tmp_path / "runs" / "ablate" / "maze-rl.planning_horizon-20260101-000000"
    sp.write_sweep(first, {})
    assert plan(["1", "3"], 2).out == first.out  # same plan: continued
    assert plan(["1", "5"], 2).out.name == "maze-rl.planning_horizon-20260102-000000"
    doc = sp.read_sweep(first.out)
    assert (
        doc["spec"]["values"] == ["1", "3"] and doc["cells"][0]["pretraining"] == "pretrain/shared"
    )


def test_a_ray_address_that_does_not_answer_fails_at_once():
    import socket

    from skimo_cli.errors import EnvironmentSetupError
    from skimo_cli.sweep.executors import _check_reachable

    with socket.socket() as listening:
        listening.bind(("127.0.0.1", 0))
        listening.listen()
        port = listening.getsockname()[1]
        _check_reachable(f"127.0.0.1:{port}")  # answers: fine
    with pytest.raises(EnvironmentSetupError, match=f"nothing answers at 127.0.0.1:{port}"):
        _check_reachable(f"127.0.0.1:{port}")
    _check_reachable("auto")  # resolved by Ray itself


def test_the_spirl_method_is_a_variant_with_its_own_pretraining(data, tmp_path):
    """`skimo ablate --variant skimo,spirl` (issue 27): SPiRL's cells carry the fields
    presets/spirl.yaml changes on the sweep's presets and get a pre-training of their own."""
    plan = _plan(data, tmp_path / "o", presets=["maze", "maze_near"], variants=["skimo", "spirl"])
    assert [p.id for p in plan.pretrainings] == ["pretrain/shared", "pretrain/spirl"]
    spirl = next(c for c in plan.cells if c.label == "spirl").expect
    assert spirl["rl"]["sac"] is True and spirl["rl"]["use_cem"] is False
    assert spirl["rl"]["target_divergence"] == 10.0 and spirl["rl"]["sac_critic_layers"] == 2
    assert spirl["env"]["goal"] == [16.0, 24.0]  # the sweep's own overlays stay
    pre = plan.pretrainings[1].expect["pretrain"]
    assert pre["joint_training"] is False and pre["recon_coef"] == pre["consistency_coef"] == 0
    # a --set of the sweep wins over the method's value, as for any variant
    sets = sp.method_sets("maze", [], ["rl.batch_size=64"], "spirl")
    assert not any(s.startswith("rl.batch_size=") for s in sets) and "rl.sac=true" in sets
    with pytest.raises(UsageError, match="spirl"):
        _plan(data, tmp_path / "o", variants=["spirll"])
