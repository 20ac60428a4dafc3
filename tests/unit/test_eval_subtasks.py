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

    def __init__(self, script, credited, kettle_at_start=()):
        self.script, self.credited, self.kettle_at_start = script, credited, kettle_at_start
        self.ep, self.t = -1, 0

    def _info(self):
        at = {n: (n in self.script[self.ep] and self.t >= self.script[self.ep][n]) for n in NAMES}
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
        return np.zeros(30, np.float32), 0.0, False, self.t >= 6, info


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


def test_maze_episodes_have_no_subtask_fields():
    s = summarize([{"score": 1.0, "return": 100.0, "length": 5, "success": True}], "success")
    assert not {"reached_mean", "reached_rates", "subtask_rates", "first_reached"} & set(s)
