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
