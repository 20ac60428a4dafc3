"""Kitchen evaluation diagnostics (issue 25 item 3): subtasks reached in any order, per-subtask
rates, the first subtask reached -- beside the in-order credit the reward gives."""

from __future__ import annotations

import numpy as np
import torch

from skimo_cli.engine.loops.evaluate import run_episodes, summarize
from skimo_cli.presets import load_preset

NAMES = ("microwave", "kettle", "light switch")


class _ScriptedEnv:
    """Each episode brings subtasks to their goal at given steps (``script[episode]``:
    name -> step); ``credited`` subtasks get the in-order flag. ``kettle`` may start at its goal."""

    def __init__(self, script, credited, kettle_at_start=(), leaves=None, length=6):
        self.script, self.credited, self.kettle_at_start = script, credited, kettle_at_start
        self.leaves = leaves or {}  # episode -> (name, step it leaves its goal again)
        self.length = length
        self.ep, self.t = -1, 0

    def _info(self):
        at = {n: (n in self.script[self.ep] and self.t >= self.script[self.ep][n]) for n in NAMES}
        if self.ep in self.leaves and self.t >= self.leaves[self.ep][1]:
            at[self.leaves[self.ep][0]] = False
        if self.ep in self.kettle_at_start:
            at["kettle"] = True
        return {
            "at_goal": at,
            "subtasks": {n: int(n in self.credited[self.ep] and self.t >= 6) for n in NAMES},
        }

    def reset(self, seed=None):
        self.ep, self.t = self.ep + 1, 0
        return np.zeros(30, dtype=np.float32), self._info()

    def step(self, action):
        self.t += 1
        info = self._info()
        return np.zeros(30, np.float32), 0.0, False, self.t >= self.length, info


class _Agent:
    def choose_skill(self, obs, **kw):
        return torch.zeros(2), None, None

    def act(self, obs, z, step=0):
        return np.zeros(9, np.float32)


def test_any_order_counts_rates_and_first_subtask():
    preset = load_preset("kitchen", ["debug"], ["env.episode_length=6"])
    env = _ScriptedEnv(
        script=[{"kettle": 2, "microwave": 4}, {"light switch": 1}, {}, {"kettle": 3}],
        credited=[("microwave",), (), (), ()],
        kettle_at_start=(3,),  # at its goal from the reset: not counted as reached
    )
    results = run_episodes(
        _Agent(), env, preset, 4, seed=0, generator=torch.Generator(), schedule_step=0
    )
    assert [r["reached"] for r in results] == [["kettle", "microwave"], ["light switch"], [], []]
    assert [r["first_reached"] for r in results] == ["kettle", "light switch", None, None]
    assert [r["reached_count"] for r in results] == [2, 1, 0, 0]
    s = summarize(results, "subtasks")
    assert s["reached_mean"] == 0.75
    assert s["reached_rates"] == {"kettle": 0.25, "light switch": 0.25, "microwave": 0.25}
    assert s["subtask_rates"] == {"kettle": 0.0, "light switch": 0.0, "microwave": 0.25}
    assert s["first_reached"] == {"none": 2, "kettle": 1, "light switch": 1}
    assert [r["undone"] for r in results] == [[], [], [], []] and s["undone_rate"] == 0.0


def test_undone_counts_a_credited_subtask_that_leaves_its_goal():
    """Credited at step 6 (the scripted env's credit step), off its goal from step 7: undone.
    Credited and staying at its goal, or leaving its goal without credit: not undone."""
    preset = load_preset("kitchen", ["debug"], ["env.episode_length=8"])
    env = _ScriptedEnv(
        script=[{"microwave": 2}, {"microwave": 2}, {"kettle": 1}],
        credited=[("microwave",), ("microwave",), ()],
        leaves={0: ("microwave", 7), 2: ("kettle", 3)},
        length=8,
    )
    results = run_episodes(
        _Agent(), env, preset, 3, seed=0, generator=torch.Generator(), schedule_step=0
    )
    assert [r["reached"] for r in results] == [["microwave"], ["microwave"], ["kettle"]]
    assert [r["undone"] for r in results] == [["microwave"], [], []]
    assert [r["undone_count"] for r in results] == [1, 0, 0]
    assert summarize(results, "subtasks")["undone_rate"] == 1 / 3


def test_maze_episodes_have_no_subtask_fields():
    s = summarize([{"score": 1.0, "return": 100.0, "length": 5, "success": True}], "success")
    assert not {"reached_mean", "reached_rates", "subtask_rates", "first_reached"} & set(s)
