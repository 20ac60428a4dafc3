"""CALVIN without its simulator: task-order logic, action/observation mapping, fail-fast checks.

Everything here runs whether or not calvin_env is installed; where its absence matters it is
simulated (``no_calvin``). The tests against the real simulator are in
tests/integration/test_calvin_sim.py.
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from typer.testing import CliRunner

from skimo_cli.cli.app import app
from skimo_cli.envs import calvin
from skimo_cli.envs.calvin import (
    CALVIN_TASKS,
    OrderedSubtasks,
    gripper_command,
    require_calvin,
    state_observation,
    to_env_action,
)
from skimo_cli.errors import EnvironmentSetupError
from tests.calvin_fixture import no_calvin  # noqa: F401  (a fixture)

runner = CliRunner()
DRAWER, BULB, SLIDER, LED = CALVIN_TASKS


# --------------------------------------------------------------------------- task order


def test_subtasks_in_order_earn_one_each_and_finish():
    p = OrderedSubtasks()
    assert p.tasks == ("open_drawer", "turn_on_lightbulb", "move_slider_left", "turn_on_led")
    assert [p.update({DRAWER}), p.update({DRAWER, BULB})] == [1.0, 1.0]
    assert not p.done and p.flags() == {DRAWER: 1, BULB: 1, SLIDER: 0, LED: 0}
    assert p.update({DRAWER, BULB, SLIDER}) == 1.0
    assert p.update({DRAWER, BULB, SLIDER, LED}) == 1.0
    assert p.done and p.completed == list(CALVIN_TASKS) and p.remaining == []
    assert p.update(set(CALVIN_TASKS)) == 0.0  # nothing more once done


def test_out_of_order_subtask_earns_nothing_until_its_turn():
    p = OrderedSubtasks()
    assert p.update({BULB}) == 0.0 and p.update({LED, SLIDER}) == 0.0
    assert p.flags() == dict.fromkeys(CALVIN_TASKS, 0)
    # the drawer opens; the lightbulb, still on since reset, counts on the *next* step
    assert p.update({BULB, DRAWER}) == 1.0 and p.completed == [DRAWER]
    assert p.update({BULB}) == 1.0 and p.completed == [DRAWER, BULB]
    # a subtask that was undone before its turn (slider back right) does not count
    assert p.update({LED}) == 0.0 and p.remaining == [SLIDER, LED]


def test_at_most_one_subtask_per_step_as_in_the_original():
    p = OrderedSubtasks()
    assert p.update(set(CALVIN_TASKS)) == 1.0 and p.completed == [DRAWER]
    assert sum(p.update(set(CALVIN_TASKS)) for _ in range(5)) == 3.0 and p.done


def test_reset_and_bad_task_lists():
    p = OrderedSubtasks([BULB, DRAWER])
    p.update({BULB})
    p.reset()
    assert p.remaining == [BULB, DRAWER] and p.completed == []
    with pytest.raises(ValueError):
        OrderedSubtasks([DRAWER, DRAWER])
    with pytest.raises(ValueError):
        OrderedSubtasks([])


# --------------------------------------------------------------------------- action / observation


@pytest.mark.parametrize(
    ("value", "command"), [(0.0, 1.0), (0.3, 1.0), (1e-9, 1.0), (-1e-9, -1.0), (-0.7, -1.0)]
)
def test_gripper_is_binarised_at_zero(value, command):
    assert gripper_command(value) == command


def test_env_action_keeps_the_pose_clips_it_and_binarises_the_gripper():
    a = to_env_action(np.array([0.1, -0.2, 0.3, 1.5, -3.0, 0.0, 0.2], dtype=np.float32))
    assert a.dtype == np.float64
    np.testing.assert_allclose(a, [0.1, -0.2, 0.3, 1.0, -1.0, 0.0, 1.0], rtol=1e-6)
    assert to_env_action([0, 0, 0, 0, 0, 0, -0.01])[-1] == -1.0
    with pytest.raises(ValueError, match="7-D"):
        to_env_action(np.zeros(6))


def test_observation_is_robot_state_and_the_first_six_scene_values():
    robot, scene = np.arange(15.0), 100 + np.arange(24.0)
    obs = state_observation(robot, scene)
    assert obs.shape == (21,) and obs.dtype == np.float32
    np.testing.assert_array_equal(obs, np.r_[robot, scene[:6]])
    with pytest.raises(ValueError):
        state_observation(np.zeros(14), scene)


# --------------------------------------------------------------------------- registration / fail fast


def test_registered_without_importing_the_simulator():
    code = (
        "import sys, gymnasium as gym, skimo_cli.envs; s = gym.spec('skimo/Calvin-v0'); "
        "print(s.entry_point, s.max_episode_steps, 'calvin_env' in sys.modules, "
        "'pybullet' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["skimo_cli.envs.calvin:CalvinEnv", "360", "False", "False"]


@pytest.mark.usefixtures("no_calvin")
def test_require_calvin_names_the_install_steps():
    with pytest.raises(EnvironmentSetupError) as e:
        require_calvin()
    msg = e.value.message
    assert e.value.exit_code == 5 and "\n" not in msg
    assert "calvin_env" in msg and "git clone --recursive" in msg and "docs/calvin.md" in msg


def test_require_calvin_names_missing_dependencies(monkeypatch):
    monkeypatch.setattr(
        calvin,
        "missing_calvin_modules",
        lambda: ["hydra-core", "numpy-quaternion"],
    )
    with pytest.raises(EnvironmentSetupError, match="pip install hydra-core numpy-quaternion"):
        require_calvin()


@pytest.mark.usefixtures("no_calvin")
def test_make_env_fails_with_the_install_message():
    from skimo_cli.envs.factory import make_env
    from skimo_cli.presets import load_preset

    with pytest.raises(EnvironmentSetupError, match="needs calvin_env, which is not installed"):
        make_env(load_preset("calvin", [], []))


@pytest.mark.usefixtures("no_calvin")
def test_cli_train_fails_at_once_before_looking_for_a_pretrained_run(tmp_path):
    # no pre-training run exists: the calvin_env check must come first (exit 5, not 6)
    res = runner.invoke(
        app, ["train", "--preset", "calvin", "--preset", "debug", "--runs-dir", str(tmp_path)]
    )
    assert res.exit_code == 5, res.output
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and "calvin_env" in lines[0] and "git clone" in lines[0]
    assert not list(tmp_path.iterdir())  # nothing created


@pytest.mark.usefixtures("no_calvin")
def test_cli_eval_fails_before_building_anything(tmp_path, monkeypatch):
    from skimo_cli.engine import checkpoint, rl_learner
    from skimo_cli.presets import load_preset, preset_to_dict

    preset = preset_to_dict(load_preset("calvin", ["debug"], []))
    fake = {"path": str(tmp_path / "x.pt"), "kind": "train", "preset": preset,
            "state": {"model": {}}, "step": 0}  # fmt: skip
    monkeypatch.setattr(checkpoint, "load_checkpoint", lambda *_a, **_k: fake)

    def must_not_build(*_a, **_k):
        raise AssertionError("the learner was built before the calvin_env check")

    monkeypatch.setattr(rl_learner.RLLearner, "from_pretrained", must_not_build)
    res = runner.invoke(app, ["eval", str(tmp_path), "--json"])
    assert res.exit_code == 5, res.output
    assert "skimo eval on preset 'calvin' needs calvin_env" in res.output


# --------------------------------------------------------------------------- shims


def test_git_hash_helper_falls_back_outside_a_git_checkout():
    import types

    def get_git_commit_hash(repo_path):
        raise RuntimeError(f"{repo_path} is not a git repository")  # what git.Repo raises

    module = types.SimpleNamespace(get_git_commit_hash=get_git_commit_hash)
    calvin._patch_git_hash(module)
    assert module.get_git_commit_hash("/nowhere") == "unknown"
    patched = module.get_git_commit_hash
    calvin._patch_git_hash(module)  # idempotent
    assert module.get_git_commit_hash is patched
    ok = types.SimpleNamespace(get_git_commit_hash=lambda _p: "abc123")
    calvin._patch_git_hash(ok)
    assert ok.get_git_commit_hash("/repo") == "abc123"


def test_quiet_stdout_sends_c_level_and_python_prints_to_stderr(capfd):
    import os

    with calvin._quiet_stdout():
        os.write(1, b"from C\n")  # what PyBullet does: straight to file descriptor 1
        print("from Python")
    print("after")
    out, err = capfd.readouterr()
    assert out == "after\n"
    assert "from C" in err and "from Python" in err
