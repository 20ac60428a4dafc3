"""Kitchen play-data generation (issue 7): subtask sequences, determinism, manifest, summary."""

from __future__ import annotations

import collections

import numpy as np
import pytest

from skimo_cli.data.formats import Dataset, from_trajectories
from skimo_cli.errors import EnvironmentSetupError, UsageError

try:
    from skimo_cli.data import generate_kitchen as G
    from skimo_cli.data import kitchen_control as kc
except EnvironmentSetupError as _err:  # mujoco cannot be imported (bad MUJOCO_GL)
    pytest.skip(_err.message, allow_module_level=True)


# gymnasium-robotics KitchenEnv.init_qpos[:7] (= D4RL's kitchen start pose)
D4RL_ARM_START = np.array(
    [0.148388023, -1.76848573, 1.84390296, -2.4768576, 0.260252026, 0.712533105, 1.59515394]
)


def _same(a: Dataset, b: Dataset) -> bool:
    return all(
        np.array_equal(getattr(a, k), getattr(b, k))
        for k in ("observations", "actions", "dones", "offsets")
    )


@pytest.fixture(scope="module")
def small() -> Dataset:
    return G.generate_kitchen_dataset(2, seed=5)


# --------------------------------------------------------------------------- sequences


def test_transition_rows_are_distributions_and_misaligned_is_rare():
    names = list(kc.SUBTASKS)
    assert list(G.TRANSITIONS) == [G.START, *names]
    for row, probs in G.TRANSITIONS.items():
        assert len(probs) == len(names) and sum(probs) == pytest.approx(1.0)
        if row != G.START:
            assert probs[names.index(row)] == 0.0  # never the same subtask twice
    micro = dict(zip(names, G.TRANSITIONS["microwave"], strict=True))
    assert micro["kettle"] >= 20 * micro["light switch"]  # Kitchen common, Mis-aligned rare


def test_next_subtask_follows_the_row_and_skips_done_and_last_only():
    rng = np.random.default_rng(0)
    draws = collections.Counter(
        G.next_subtask("microwave", ["microwave"], rng) for _ in range(4000)
    )
    assert "microwave" not in draws and "hinge cabinet" not in draws  # done / last only
    probs = dict(zip(kc.SUBTASKS, G.TRANSITIONS["microwave"], strict=True))
    mass = sum(p for t, p in probs.items() if t not in ("microwave", "hinge cabinet"))
    for t in ("kettle", "bottom burner", "slide cabinet"):
        assert draws[t] / 4000 == pytest.approx(probs[t] / mass, abs=0.03)
    done = ["microwave", "kettle", "slide cabinet"]
    last = collections.Counter(G.next_subtask("slide cabinet", done, rng) for _ in range(2000))
    assert last["hinge cabinet"] / 2000 == pytest.approx(0.60 / 0.85, abs=0.04)
    everything = [t for t in kc.SUBTASKS if t != "hinge cabinet"]
    assert G.next_subtask("kettle", everything, rng, exclude=("hinge cabinet",)) is None


@pytest.mark.mujoco
def test_transition_counts_of_hand_made_sequences():
    tc = G.transition_counts([["microwave", "kettle"], ["microwave", "light switch", "kettle"]])
    rows, cols, counts = tc["rows"], tc["columns"], np.array(tc["counts"])
    assert rows[0] == G.START and cols == list(kc.SUBTASKS) and counts.shape == (8, 7)
    assert counts[0, cols.index("microwave")] == 2
    assert counts[rows.index("microwave"), cols.index("kettle")] == 1
    assert counts[rows.index("microwave"), cols.index("light switch")] == 1
    assert counts[rows.index("light switch"), cols.index("kettle")] == 1
    assert counts.sum() == 5


@pytest.mark.mujoco
def test_subtask_order_reads_first_completions_from_states():
    idx, goals, _ = kc.subtask_definitions()
    states = np.zeros((6, 30))
    states[:, idx["kettle"]] = goals["kettle"] + 1.0  # far
    states[3:, idx["microwave"]] = goals["microwave"]  # done from step 3
    states[1:, idx["slide cabinet"]] = goals["slide cabinet"]  # done from step 1
    states[5:, idx["kettle"]] = goals["kettle"]  # done at the last step
    states[:, idx["light switch"]] = goals["light switch"]  # already at the goal: not counted
    assert G.subtask_order(states) == ["slide cabinet", "microwave", "kettle"]


def test_bad_arguments_are_usage_errors():
    for kwargs in ({"episodes": 0}, {"episodes": 1, "jobs": 0}, {"episodes": 1, "seed": -1}):
        with pytest.raises(UsageError):
            G.generate_kitchen_dataset(**kwargs)


# --------------------------------------------------------------------------- generation


@pytest.mark.mujoco
def test_generated_trajectories_have_the_recorded_format(small):
    assert small.obs_dim == 30 and small.action_dim == 9 and small.num_trajectories == 2
    for i in range(small.num_trajectories):
        tr = small.trajectory(i)
        assert len(tr["obs"]) == len(tr["actions"]) <= G.MAX_STEPS
        assert tr["dones"][-1] == 1 and not tr["dones"][:-1].any()
        assert np.abs(tr["actions"]).max() <= 1.0
        start = tr["obs"][0].astype(np.float64)
        # the D4RL start pose (+ initial-state and observation noise, 0.01 rad each at most)
        assert np.abs(start[:7] - D4RL_ARM_START).max() < 0.021
        order = G.subtask_order(tr["obs"])
        assert 1 <= len(order) <= G.SUBTASKS_PER_TRAJECTORY


@pytest.mark.mujoco
def test_manifest_counts_attempts_successes_and_transitions(small):
    src, gen = small.manifest["source"], small.manifest["generator"]
    assert src["kind"] == "generate" and src["generator"] == G.GENERATOR_NAME
    assert src["seed"] == 5 and src["episodes_requested"] == 2
    assert src["action_noise"] == G.ACTION_NOISE and src["init_noise"] == 0.1
    assert small.manifest["env"] == "kitchen"
    attempts, successes = gen["subtask_attempts"], gen["subtask_successes"]
    assert set(attempts) == set(kc.SUBTASKS)
    assert all(successes[t] <= attempts[t] for t in kc.SUBTASKS)
    failed = sum(gen["failed_attempts"].values())
    assert sum(attempts.values()) == sum(successes.values()) + failed
    counts = np.array(gen["transitions"]["counts"])
    assert counts.sum() == sum(successes.values())  # one transition per completed subtask
    assert counts[0].sum() == 2  # one start per trajectory
    assert sum(gen["outcomes"].values()) == 2
    per = gen["subtasks_per_trajectory"]
    assert sum(int(k) * v for k, v in per.items()) == sum(successes.values())
    for t in kc.SUBTASKS:
        rate = gen["subtask_success_rate"][t]
        assert rate is None if attempts[t] == 0 else rate == successes[t] / attempts[t]
    # the subtasks the states show, in order, are the generator's own transitions
    from_states = G.transition_counts(
        [G.subtask_order(small.trajectory(i)["obs"]) for i in range(small.num_trajectories)]
    )
    assert from_states["counts"] == gen["transitions"]["counts"]


@pytest.mark.mujoco
def test_same_seed_same_trajectory_and_different_seed_differs(small):
    worker = G.TrajectoryWorker()
    try:
        again = G.generate_trajectory(worker, 5, 1)  # trajectory 1 of `small`, on its own
        other = G.generate_trajectory(worker, 6, 1)
    finally:
        worker.close()
    tr = small.trajectory(1)
    assert np.array_equal(again.obs, tr["obs"]) and np.array_equal(again.actions, tr["actions"])
    assert len(other.obs) != len(again.obs) or not np.array_equal(other.obs, again.obs)


@pytest.mark.slow
@pytest.mark.mujoco
def test_dataset_is_independent_of_jobs(small):
    calls = []
    parallel = G.generate_kitchen_dataset(
        2, seed=5, jobs=2, progress=lambda d, t: calls.append((d, t))
    )
    assert _same(small, parallel) and small.manifest == parallel.manifest
    assert calls[-1] == (2, 2)


@pytest.mark.mujoco
def test_summary_of_an_imported_style_dataset_without_generator_stats():
    idx, goals, _ = kc.subtask_definitions()
    obs = np.zeros((4, 30), dtype=np.float32)
    obs[:, idx["kettle"]] = goals["kettle"] + 1.0
    obs[2:, idx["microwave"]] = goals["microwave"]
    ds = from_trajectories(
        [{"obs": obs, "actions": np.zeros((4, 9)), "dones": [0, 0, 0, 1]}], {"env": "kitchen"}
    )
    s = G.kitchen_subtask_summary(ds)
    assert s["trajectories_completing"]["microwave"] == 1 and s["mean_subtasks_per_trajectory"] == 1
    assert "success_rate" not in s
    assert np.array(s["transitions"]["counts"])[0, list(kc.SUBTASKS).index("microwave")] == 1


def _trajectory(done_at: dict[str, int], T: int = 6) -> dict:
    """States [T, 30] with every subtask away from its goal except those in ``done_at``, which
    reach their goal at the given step and stay there."""
    idx, goals, _ = kc.subtask_definitions()
    obs = np.zeros((T, 30), dtype=np.float32)
    for name in kc.SUBTASKS:
        obs[:, idx[name]] = goals[name] + 1.0
    for name, t in done_at.items():
        obs[t:, idx[name]] = goals[name]
    return {"obs": obs, "actions": np.zeros((T, 9)), "dones": [0] * (T - 1) + [1]}


@pytest.mark.mujoco
def test_task_sequence_counts_of_hand_made_trajectories():
    """`skimo data info kitchen`: the paper's two task orders, from the start, in order with
    others between, and as the environment's in-order reward would credit them."""
    trajs = [
        _trajectory({"microwave": 1, "kettle": 2, "bottom burner": 3, "light switch": 4}),
        # kettle before microwave: not in order, but the reward credits both when the microwave
        # is done (the kettle is still at its goal), then the burner
        _trajectory({"kettle": 1, "microwave": 2, "bottom burner": 3}),
        _trajectory({"light switch": 1}),
    ]
    ds = from_trajectories(trajs, {"env": "kitchen"})
    c = G.kitchen_subtask_summary(ds)["task_sequences"]
    assert c["trajectories"] == 3
    k = c["kitchen"]
    assert k["tasks"] == ["microwave", "kettle", "bottom burner", "light switch"]
    assert k["from_start"] == {"1": 1, "2": 1, "3": 1, "4": 1}
    assert k["in_order"] == {"1": 2, "2": 1, "3": 1, "4": 1}
    assert k["credited"] == {"1": 2, "2": 2, "3": 2, "4": 1}
    m = c["misaligned"]
    assert m["tasks"] == ["microwave", "light switch", "slide cabinet", "hinge cabinet"]
    assert m["from_start"] == {"1": 1, "2": 0, "3": 0, "4": 0}
    assert m["in_order"] == {"1": 2, "2": 1, "3": 0, "4": 0}
    assert m["credited"] == {"1": 2, "2": 1, "3": 0, "4": 0}
