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
