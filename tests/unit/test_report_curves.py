"""skimo report's mean curves over seeds (sweep.report.curves)."""

from __future__ import annotations

import math
from pathlib import Path

from skimo_cli.sweep.report import GroupData, RunData, curves, ema


def run(episodes, evals, finished, seed=0):
    return RunData(
        path=Path(f"/runs/seed{seed}"),
        preset={},
        seed=seed,
        episodes=episodes,
        evals=evals,
        summary={"finished": finished},
    )


def test_finished_seeds_ending_at_different_steps_hold_their_final_value():
    # Two finished seeds of the same budget, one ending 300 steps later (an episode end).
    a = run([(100, 0.0), (1000, 1.0)], [(500, 0.0), (1000, 1.0)], True, seed=0)
    b = run([(100, 0.0), (1300, 0.0)], [(500, 0.0), (1300, 0.5)], True, seed=1)
    g = GroupData("g", [a, b])
    last = curves(g, "train")[-1]
    assert last[0] == 1300 and last[3] == 2  # both seeds counted at the end
    expected = (ema([0.0, 1.0])[-1] + ema([0.0, 0.0])[-1]) / 2
    assert math.isclose(last[1], expected)
    ev = curves(g, "eval")[-1]
    assert ev[0] == 1300 and ev[3] == 2 and math.isclose(ev[1], 0.75)


def test_an_unfinished_seed_stops_at_its_last_step():
    a = run([(100, 0.0), (1000, 1.0)], [(1000, 1.0)], False, seed=0)
    b = run([(100, 0.0), (2000, 0.0)], [(2000, 0.0)], True, seed=1)
    pts = curves(GroupData("g", [a, b]), "train")
    assert pts[-1][0] == 2000 and pts[-1][3] == 1  # only the finished seed after 1,000
    assert max(n for _, _, _, n in pts) == 2
    assert all(n == 1 for step, _, _, n in pts if step > 1000)


def test_an_archived_run_with_gzipped_metrics_is_read_like_a_live_one(tmp_path):
    """docs/runs/ keeps study runs as config + manifest + summary + metrics.jsonl.gz."""
    import gzip
    import json

    from skimo_cli.sweep.report import load_run

    records = [
        {"step": 900, "phase": "episode", "episode": 1, "score": 0.0, "success": False},
        {"step": 1000, "phase": "train", "model/loss": 1.5},
        {"step": 1800, "phase": "episode", "episode": 2, "score": 1.0, "success": True},
        {"step": 2000, "phase": "eval", "eval/score": 0.5},
    ]
    text = "".join(json.dumps(r) + "\n" for r in records)
    live, archived = tmp_path / "live", tmp_path / "archived"
    for d in (live, archived):
        d.mkdir()
        (d / "config.yaml").write_text("seed: 3\n")
        (d / "manifest.json").write_text(json.dumps({"command": "train --preset maze"}))
    (live / "metrics.jsonl").write_text(text)
    (archived / "metrics.jsonl.gz").write_bytes(gzip.compress(text.encode()))
    a, b = load_run(live), load_run(archived)
    assert b.episodes == [(900, 0.0), (1800, 1.0)] and b.evals == [(2000, 0.5)]
    assert (
        (a.episodes, a.evals, a.seed) == (b.episodes, b.evals, b.seed) == (a.episodes, a.evals, 3)
    )


def _preset(overlays=(), sets=(), base="maze"):
    from skimo_cli.presets import load_preset

    return load_preset(base, list(overlays), list(sets)).model_dump(mode="json")


def test_group_labels_name_only_what_differs_between_the_groups():
    """Runs made with other overlays are named by those overlays (not by the fields they
    set); a field appears only where a run's own presets do not explain it (issue 25)."""
    from skimo_cli.sweep.report import group_labels

    presets = [
        _preset(["maze_near"]),
        _preset(["maze_near", "paper_literal"]),  # changes many fields: named by the overlay
        _preset(["maze_near"], ["rl.use_cem=false"]),  # a --set on top
        _preset([]),  # the paper's goal: the base preset alone
    ]
    assert group_labels(presets) == [
        "maze_near",
        "maze_near + paper_literal",
        "maze_near, use_cem=false",
        "maze",
    ]
    # the same presets: only the differing fields, by their shortest unambiguous names
    # (on a tie the preset's own value goes unsaid: alpha=1; neither goal is the preset's)
    same = [_preset([], ["env.goal=[18,18]", "rl.alpha=0.1"]), _preset([], ["env.goal=[16,24]"])]
    assert group_labels(same) == ["goal=[18, 18], alpha=0.1", "goal=[16, 24]"]
    # overlays every run shares are not mentioned (the base names the run with no other)
    shared = [_preset(["debug", "maze_near"]), _preset(["debug", "maze_near", "paper_literal"])]
    assert group_labels(shared) == ["maze", "paper_literal"]
    # how often a run evaluates or checkpoints does not name it (nor split a group)
    cadence = [
        _preset(["maze_near"], ["rl.eval_every=25000", "rl.checkpoint_every=25000"]),
        _preset(["maze_near"]),
    ]
    assert group_labels(cadence) == ["maze", "maze"]
    # one differing field keeps its full name, as `skimo ablate --param` labels cells
    one = [_preset([], ["rl.planning_horizon=1"]), _preset([], ["rl.planning_horizon=2"])]
    assert group_labels(one) == ["rl.planning_horizon=1", "rl.planning_horizon=2"]


def test_the_legend_fits_inside_the_figure_with_many_long_labels():
    from skimo_cli.sweep.report import _plt, curves_figure

    labels = [
        f"maze_near + paper_literal, use_cem=false, warmup_update_burst=false, n={i}"
        for i in range(9)
    ]
    pts = [(1000 * k, 0.1 * k, 0.05, 1) for k in range(10)]
    data = {g: {"train": pts, "eval": pts} for g in labels}
    fig, _top = curves_figure(data, labels, "success", "a title")
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    (legend,) = fig.legends
    box, page = legend.get_window_extent(renderer), fig.bbox
    assert box.x0 >= page.x0 and box.x1 <= page.x1 and box.y0 >= page.y0 and box.y1 <= page.y1
    assert len(legend.get_texts()) == len(labels)  # one entry per group, not per panel
    for ax in fig.axes:  # and it overlaps no panel
        assert ax.get_window_extent(renderer).y0 > box.y1
    _plt().close(fig)


def test_window_table_per_seed_means_over_seeds_and_evaluations():
    from skimo_cli.sweep.report import window_rows

    a = run(
        [(10_000, 0.0), (20_000, 1.0), (30_000, 1.0)], [(25_000, 0.0), (50_000, 1.0)], True, seed=0
    )
    b = run([(24_999, 0.0), (40_000, 0.0), (45_000, 1.0)], [(25_000, 1.0)], True, seed=1)
    rows = window_rows([GroupData("g", [a, b])])
    assert [(r["from"], r["to"]) for r in rows] == [(0, 25_000), (25_000, 50_000), (50_000, 75_000)]
    first, second, third = rows
    assert first["per_seed"] == "0.50 / 0.00" and first["episodes"] == 3
    assert math.isclose(first["train_mean"], 0.25) and math.isclose(first["train_std"], 0.25)
    assert math.isnan(first["eval_mean"])  # no evaluation ended before 25,000
    assert second["per_seed"] == "1.00 / 0.50" and math.isclose(second["eval_mean"], 0.5)
    assert third["seeds"] == 0 and third["eval_mean"] == 1.0  # an evaluation only


def test_labels_ignore_fields_added_since_a_run_was_made():
    """A run written before a schema field existed (its config lacks it) is not labelled by it."""
    from skimo_cli.presets import load_preset, preset_to_dict
    from skimo_cli.sweep.report import group_labels

    new = preset_to_dict(load_preset("maze", ["debug"], ["rl.batch_size=64"]))
    old = preset_to_dict(load_preset("maze", ["debug"], []))
    del old["dreamer"]  # the section added later
    del old["rl"]["algorithm"]
    labels = group_labels([old, new])
    assert labels == ["maze", "rl.batch_size=64"]  # the preset's own batch size goes unsaid


def test_labels_name_only_what_sets_a_run_apart_and_its_pretraining():
    """Kitchen's study beside its experiments (issue 25): each experiment by what it changed,
    the default runs by the preset alone; runs from other pre-trainings are other settings."""
    from skimo_cli.sweep.report import group_labels

    def kitchen(*sets):
        return _preset([], sets, base="kitchen")

    presets = [
        kitchen(), kitchen(),  # two seeds of the default
        kitchen("cem.min_std=0.1"),
        kitchen("rl.use_cem=false"),
        kitchen("cem.action_selection=elite", "cem.init_std=2", "cem.warm_start=true"),
    ]  # fmt: skip
    assert group_labels(presets) == [
        "kitchen",
        "kitchen",
        "min_std=0.1",
        "use_cem=false",
        "action_selection=elite, init_std=2, warm_start=true",
    ]
    a = ("sha-a", "/r/kitchen/20261223-pretrain/checkpoints/step_000004000.pt")
    b = ("sha-b", "/r/kitchen/20261223-pretrain/checkpoints/step_000001000.pt")
    c = ("sha-c", "/other/20261224-pretrain/checkpoints/step_000004000.pt")
    labels = group_labels([kitchen(), kitchen(), kitchen()], [a, a, b])
    assert labels == ["pretrained=step_000004000"] * 2 + ["pretrained=step_000001000"]
    labels = group_labels([kitchen(), kitchen(), kitchen()], [a, c, b])
    assert labels == [
        "pretrained=20261223-pretrain/step_000004000",
        "pretrained=20261224-pretrain/step_000004000",
        "pretrained=step_000001000",
    ]
    # the checkpoints/ folder stays where dropping it would name two pre-trainings alike
    d = ("sha-d", "/other/20261224-pretrain/step_000004000.pt")
    labels = group_labels([kitchen(), kitchen()], [c, d])
    assert labels[0] != labels[1] and "checkpoints" in labels[0]
    # other presets too: the pre-training named only where it is not the common one
    mis = _preset(base="misaligned_kitchen")
    assert group_labels([kitchen(), mis, kitchen()], [a, a, b]) == [
        "kitchen",
        "misaligned_kitchen",
        "kitchen, pretrained=step_000001000",
    ]
    # one pre-training for all: not mentioned; two settings: the preset's value goes unsaid
    assert group_labels([kitchen(), kitchen("rl.use_cem=false")], [a, a]) == [
        "kitchen",
        "rl.use_cem=false",
    ]
    # a tie where neither value is the preset's: both named
    two = [kitchen("rl.planning_horizon=5"), kitchen("rl.planning_horizon=10")]
    assert group_labels(two) == ["rl.planning_horizon=5", "rl.planning_horizon=10"]
    # four settings with a two-two tie on action_selection: the preset's 'gaussian' unsaid
    four = [
        kitchen(), kitchen("rl.use_cem=false"),
        kitchen("cem.action_selection=elite", "cem.init_std=2"),
        kitchen("cem.action_selection=elite", "cem.num_samples=0", "cem.num_elites=5"),
    ]  # fmt: skip
    assert group_labels(four) == [
        "kitchen",
        "use_cem=false",
        "action_selection=elite, init_std=2",
        "action_selection=elite, num_elites=5, num_samples=0",
    ]


def test_a_folder_of_links_to_runs_finds_each_run_once(tmp_path):
    """`skimo report` over a comparison folder of symbolic links to runs kept elsewhere finds
    them (Path.rglob does not follow links before Python 3.13), each real run once, and a link
    back up the tree does not loop."""
    import json
    import os

    from skimo_cli.sweep.report import _train_runs_below

    store = tmp_path / "store"
    runs = []
    for name in ("a", "b"):
        d = store / "maze" / name
        (d / "checkpoints").mkdir(parents=True)
        (d / "config.yaml").write_text("seed: 0\n")
        (d / "manifest.json").write_text(json.dumps({"command": "train --preset maze"}))
        runs.append(d)
    pre = store / "maze" / "p"  # a pre-training run is not a training run
    pre.mkdir()
    (pre / "config.yaml").write_text("seed: 0\n")
    (pre / "manifest.json").write_text(json.dumps({"command": "pretrain --preset maze"}))
    cmp_dir = tmp_path / "compare"
    (cmp_dir / "group1").mkdir(parents=True)
    os.symlink(runs[0], cmp_dir / "group1" / "seed0")
    os.symlink(runs[0], cmp_dir / "group1" / "again")  # the same run twice
    os.symlink(runs[1], cmp_dir / "b")
    os.symlink(pre, cmp_dir / "p")
    os.symlink(cmp_dir, cmp_dir / "group1" / "loop")  # a cycle
    found = _train_runs_below(cmp_dir)
    assert sorted(os.path.realpath(p) for p in found) == sorted(os.path.realpath(r) for r in runs)
    assert _train_runs_below(store) == sorted(runs)
