"""Presets reproduce Table 2 column by column; schema rules reject bad values."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from skimo_cli.errors import PresetError
from skimo_cli.presets import available_presets, load_preset, preset_from_dict, preset_to_dict
from skimo_cli.presets.loader import presets_dir, validate_preset_file

# Table 2 of the appendix (../shared/seeds/000_*.txt), one column per environment.
# (Kitchen and Mis-aligned Kitchen share the FrankaKitchen column.)
TABLE2 = {
    "model.num_layers": (5, 5, 5),
    "model.activation": ("elu", "elu", "elu"),
    "model.hidden_dim": (128, 128, 256),
    "model.state_embed_dim": (128, 256, 256),
    "model.skill_encoder": ("mlp", "lstm", "lstm"),
    "model.skill_encoder_hidden_dim": (128, 128, 128),
    "pretrain.batch_size": (512, 512, 512),
    "pretrain.minibatches_per_step": (5, 5, 5),
    "pretrain.lr": (1e-3, 1e-3, 1e-3),
    "pretrain.encoder_kl_coef": (1e-4, 1e-4, 1e-4),
    "pretrain.recon_coef": (1, 1, 1),
    "pretrain.consistency_coef": (2, 2, 2),
    "pretrain.bc_coef": (2, 2, 2),
    "pretrain.rho": (0.5, 0.5, 0.5),
    "pretrain.prior_coef": (1, 1, 1),
    "rl.model_lr": (1e-3, 1e-3, 1e-3),
    "rl.actor_lr": (1e-3, 1e-3, 1e-3),
    "model.skill_dim": (10, 10, 10),
    "model.skill_horizon": (10, 10, 10),
    "rl.planning_horizon": (10, 3, 1),
    "rl.batch_size": (128, 256, 256),
    "rl.minibatches_per_update": (10, 10, 10),
    "env.state_normalization": (True, False, False),
    "rl.alpha": (1, 0.5, 0.1),
    "rl.alpha_lr": (3e-4, 0, 0),
    "rl.target_divergence": (3, None, None),
    "rl.warmup_steps": (50_000, 5_000, 5_000),
    "rl.env_steps_per_update": (500, 500, 500),
    "rl.buffer_size": (1_000_000, 1_000_000, 1_000_000),
    "rl.target_update_freq": (2, 2, 2),
    "rl.target_tau": (0.01, 0.01, 0.01),
    "rl.gamma": (0.99, 0.99, 0.99),
    "rl.reward_coef": (0.5, 0.5, 0.5),
    "rl.value_coef": (0.1, 0.1, 0.1),
    "cem.iterations": (6, 6, 6),
    "cem.num_samples": (512, 512, 512),
    "cem.num_policy_trajs": (25, 25, 25),
    "cem.num_elites": (64, 64, 64),
    "cem.momentum": (0.1, 0.1, 0.1),
    "cem.temperature": (0.5, 0.5, 0.5),
    "cem.max_std": (0.5, 0.5, 0.5),
    "cem.min_std": (0.01, 0.01, 0.01),
    "cem.std_decay_steps": (100_000, 25_000, 25_000),
    "cem.horizon_decay_steps": (100_000, 25_000, 25_000),
}
COLUMN = {"maze": 0, "kitchen": 1, "misaligned_kitchen": 1, "calvin": 2}
ENV_FACTS = {  # appendix C.3
    "maze": (4, 2, 2000, "skimo/Maze-v0", "maze"),
    "kitchen": (30, 9, 280, "skimo/Kitchen-v0", "kitchen"),
    "misaligned_kitchen": (30, 9, 280, "skimo/MisalignedKitchen-v0", "kitchen"),
    "calvin": (21, 7, 360, "skimo/Calvin-v0", "calvin"),
}


def _get(d: dict, path: str):
    for part in path.split("."):
        d = d[part]
    return d


@pytest.mark.parametrize("name", list(COLUMN))
def test_every_table2_value(name):
    data = preset_to_dict(load_preset(name))
    for path, values in TABLE2.items():
        assert _get(data, path) == values[COLUMN[name]], (name, path)
    obs, act, length, gym_id, dataset = ENV_FACTS[name]
    env = data["env"]
    assert (env["obs_dim"], env["action_dim"], env["episode_length"]) == (obs, act, length)
    assert (env["gym_id"], env["dataset"]) == (gym_id, dataset)
    assert len(env["tasks"]) == (1 if name == "maze" else 4)


def test_kitchen_tasks_in_order():
    assert load_preset("kitchen").env.tasks == (
        "microwave",
        "kettle",
        "bottom burner",
        "light switch",
    )
    assert load_preset("misaligned_kitchen").env.tasks == (
        "microwave",
        "light switch",
        "slide cabinet",
        "hinge cabinet",
    )


def test_paper_defaults_and_official_overlay():
    paper = load_preset("maze")
    off = load_preset("maze", ["official"])
    assert (paper.model.state_encoder_layers, off.model.state_encoder_layers) == (5, 2)
    assert (paper.model.obs_decoder_layers, off.model.obs_decoder_layers) == (5, 3)
    assert (paper.cem.init_std, off.cem.init_std) == (1.0, 2.0)
    assert (paper.cem.warm_start, off.cem.warm_start) == (False, True)
    assert (paper.cem.action_selection, off.cem.action_selection) == ("gaussian", "elite")
    # where the appendix leaves the meaning open, the default already is the official reading
    assert paper.cem.std_schedule == off.cem.std_schedule == "lower_bound"
    assert paper.rl.reward_value_terms == off.rl.reward_value_terms == "official"
    assert (paper.rl.actor_objective, off.rl.actor_objective) == ("imagined", "h0")
    assert off.cem.std_decay_steps == off.cem.horizon_decay_steps == 1_000_000
    assert off.overlays == ("official",)
    k, ko = load_preset("kitchen"), load_preset("kitchen", ["official"])
    assert (k.rl.planning_horizon, ko.rl.planning_horizon) == (3, 10)
    assert (k.pretrain.num_skills, ko.pretrain.num_skills) == (3, 10)
    assert ko.cem.std_decay_steps == 25_000  # per-preset part applies to maze only
    assert load_preset("calvin", ["official"]).rl.planning_horizon == 1


def test_every_field_has_a_description():
    from skimo_cli.presets.schema import Preset

    def walk(model, prefix=""):
        for name, field in model.model_fields.items():
            ann = field.annotation
            if isinstance(ann, type) and hasattr(ann, "model_fields"):
                walk(ann, f"{prefix}{name}.")
            else:
                assert field.description, f"{prefix}{name} has no description"

    walk(Preset)


def test_overlays_stack_in_order_and_set_applies_last():
    p = load_preset("maze", ["debug"], ["rl.batch_size=7", "pretrain.lr=1e-4", "rl.use_cem=false"])
    assert p.model.hidden_dim == 32 and p.env.episode_length == 300
    assert p.rl.batch_size == 7 and p.pretrain.lr == pytest.approx(1e-4) and p.rl.use_cem is False
    assert p.overlays == ("debug",)


def test_frozen():
    p = load_preset("maze")
    from pydantic import ValidationError

    with pytest.raises(ValidationError, match="frozen"):
        p.rl.batch_size = 3  # type: ignore[misc]


def test_round_trip_through_dict():
    for name in COLUMN:
        p = load_preset(name, ["official"])
        assert preset_from_dict(preset_to_dict(p)) == p


@pytest.mark.parametrize(
    ("sets", "needle"),
    [
        (
            ["cem.num_elites=600"],
            "cem: num_elites (600) must be <= num_samples + num_policy_trajs (537)",
        ),
        (["cem.min_std=0.9"], "min_std (0.9) must be <= max_std (0.5)"),
        (["rl.batch_size=-3"], "rl.batch_size: Input should be greater than 0 (got -3)"),
        (["rl.gamma=1.5"], "rl.gamma: Input should be less than or equal to 1 (got 1.5)"),
        (["rl.batchsize=3"], "rl.batchsize: unknown field"),
        (["model.activation=gelu"], "model.activation: Input should be"),
        (["rl.target_divergence=null"], "alpha_lr > 0 needs target_divergence"),
        (["rl.env_steps_per_update=5"], "must be >= model.skill_horizon"),
    ],
)
def test_bad_values_name_field_value_and_rule(sets, needle):
    with pytest.raises(PresetError) as exc:
        load_preset("maze", [], sets)
    assert any(needle in line for line in exc.value.problems), exc.value.problems


def test_all_problems_reported_at_once():
    with pytest.raises(PresetError) as exc:
        load_preset("maze", [], ["rl.batch_size=0", "rl.gamma=2", "cem.iterations=0"])
    assert len(exc.value.problems) == 3


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (("nosuch",), "unknown preset 'nosuch'"),
        (("debug",), "is an overlay"),
        (("maze", ["kitchen"]), "is a base preset, not an overlay"),
        (("maze", [], ["noequals"]), "expected KEY=VALUE"),
        (("maze", [], ["rl.batch_size.x=1"]), "rl.batch_size is not a section"),
    ],
)
def test_loader_errors(args, needle):
    with pytest.raises(PresetError, match=needle.replace("(", r"\(").replace(")", r"\)")):
        load_preset(*args)


def test_validate_file(tmp_path: Path):
    good = tmp_path / "mine.yaml"
    data = yaml.safe_load((presets_dir() / "maze.yaml").read_text())
    data["rl"]["batch_size"] = 64
    good.write_text(yaml.safe_dump(data))
    assert validate_preset_file(str(good)).rl.batch_size == 64
    bad = tmp_path / "bad.yaml"
    data["cem"]["num_elites"] = 10_000
    data["model"]["hidden_dim"] = "wide"
    bad.write_text(yaml.safe_dump(data))
    with pytest.raises(PresetError) as exc:
        validate_preset_file(str(bad))
    assert len(exc.value.problems) == 2
    broken = tmp_path / "broken.yaml"
    broken.write_text("model: [unclosed\n")
    with pytest.raises(PresetError, match="invalid YAML"):
        validate_preset_file(str(broken))
    overlay = tmp_path / "ov.yaml"
    overlay.write_text("overlay: true\ncem: {num_elites: 4000}\n")
    with pytest.raises(PresetError) as exc:
        validate_preset_file(str(overlay))
    assert all("[on " in line for line in exc.value.problems)


def test_shipped_files_all_validate():
    listing = available_presets()
    # the paper's four environments, plus the flat methods' learning check (issue 27)
    assert {e["name"] for e in listing["presets"]} == set(COLUMN) | {"pendulum"}
    assert {"debug", "official"} <= {e["name"] for e in listing["overlays"]}
    for kind in ("presets", "overlays"):
        for e in listing[kind]:
            validate_preset_file(e["path"])


def test_docs_presets_page_is_up_to_date():
    from skimo_cli.presets.docgen import render

    page = Path(__file__).resolve().parents[2] / "docs" / "presets.md"
    assert page.read_text(encoding="utf-8") == render(), (
        "run `make docs` to regenerate docs/presets.md"
    )


# Issue 17: the fields whose default moved to the official code's reading, and what
# `paper_literal` restores (our earlier readings of places the appendix leaves open).
PAPER_LITERAL = {
    ("cem", "std_schedule"): ("lower_bound", "upper_bound"),
    ("rl", "reward_value_terms"): ("official", "paper"),
    ("cem", "eval_selection"): ("elite", "mean"),
    ("rl", "warmup_update_burst"): (True, False),
}


@pytest.mark.parametrize("name", list(COLUMN))
def test_paper_literal_restores_each_changed_default(name):
    default, literal = load_preset(name), load_preset(name, ["paper_literal"])
    d, lit = preset_to_dict(default), preset_to_dict(literal)
    for (section, key), (new, old) in PAPER_LITERAL.items():
        assert (d[section][key], lit[section][key]) == (new, old), f"{section}.{key}"
    # and nothing else changes
    for section in ("env", "model", "pretrain", "rl", "cem", "eval"):
        for key, value in d[section].items():
            if (section, key) not in PAPER_LITERAL:
                assert lit[section][key] == value, f"{section}.{key}"


def test_maze_goal_overlays_and_validation():
    from skimo_cli.envs.maze import path_steps

    paper, near, mid = (load_preset("maze", o) for o in ([], ["maze_near"], ["maze_mid"]))
    assert (paper.env.goal, near.env.goal, mid.env.goal) == ((18, 8), (16, 24), (18, 18))
    assert paper.env.start == near.env.start == (10, 24) and paper.env.start_range == 2.0
    steps = [path_steps(p.env.start, p.env.goal) for p in (near, mid, paper)]
    assert steps == [12, 20, 34]
    # the same pre-training serves all three: only env.goal/env.tasks differ
    a, b = preset_to_dict(paper), preset_to_dict(near)
    assert {k for k in a["env"] if a["env"][k] != b["env"][k]} == {"goal", "tasks"}
    assert {s: a[s] == b[s] for s in ("model", "pretrain", "rl", "cem")} == dict.fromkeys(
        ("model", "pretrain", "rl", "cem"), True
    )
    with pytest.raises(PresetError) as exc:  # (0, 0) is in the border wall
        load_preset("maze", [], ["env.goal=[0, 0]"])
    assert "env.goal" in str(exc.value) and "wall" in str(exc.value)
    assert len(exc.value.problems) == 1
    with pytest.raises(PresetError, match="env.start"):
        load_preset("maze", [], ["env.start=[1, 0]"])
    with pytest.raises(PresetError, match="cannot be reached"):  # (16, 20) is free but isolated
        load_preset("maze", [], ["env.goal=[16, 20]"])
    with pytest.raises(PresetError, match="only the Maze"):
        load_preset("kitchen", [], ["env.goal=[1, 1]"])
    with pytest.raises(PresetError, match="applies to preset"):
        load_preset("kitchen", ["maze_near"])


@pytest.mark.parametrize(
    "expr",
    ["model.hidden_dim=true", "rl.alpha=false", "cem.max_std=true", "rl.target_divergence=true"],
)
def test_booleans_are_not_numbers(expr):
    with pytest.raises(PresetError) as exc:
        load_preset("maze", [], [expr])
    assert exc.value.problems and "boolean" in exc.value.problems[0]
    assert exc.value.problems[0].startswith(f"maze: {expr.split('=')[0]}:")


def test_the_spirl_overlay_gives_spirls_settings_per_environment():
    """presets/spirl.yaml (issue 27): algorithm.md §10's stand-in, SPiRL's SAC values where §10
    is silent (SkiMo's spirl_agent.py: target divergence 10 on Maze, 5 on Kitchen)."""
    maze = load_preset("maze", ["spirl"])
    assert (
        maze.pretrain.joint_training,
        maze.pretrain.recon_coef,
        maze.pretrain.consistency_coef,
    ) == (False, 0.0, 0.0)
    assert maze.rl.sac and not maze.rl.use_cem and maze.rl.prior_reg_critic
    assert maze.rl.planning_horizon == 1 and maze.rl.target_divergence == 10.0
    assert (maze.rl.batch_size, maze.rl.sac_critic_hidden_dim, maze.rl.sac_critic_layers) == (
        128,
        256,
        2,
    )
    assert (maze.rl.actor_lr, maze.rl.model_lr, maze.rl.alpha_lr, maze.rl.target_tau) == (
        3e-4,
        3e-4,
        3e-4,
        5e-3,
    )
    kitchen = load_preset("kitchen", ["spirl"])
    assert kitchen.rl.target_divergence == 5.0 and kitchen.rl.alpha_lr == 3e-4  # tuned, not fixed
    assert (kitchen.rl.batch_size, kitchen.rl.sac_critic_layers) == (256, 5)
    assert load_preset("misaligned_kitchen", ["spirl"]).rl.target_divergence == 5.0
    with pytest.raises(PresetError, match="applies to"):
        load_preset("calvin", ["spirl"])
