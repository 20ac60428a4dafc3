"""Pre-training windows: shapes, contiguity, eligibility, split, reproducibility."""

from __future__ import annotations

import numpy as np
import pytest

from skimo_cli.data.formats import from_trajectories
from skimo_cli.engine.replay import WindowSampler, rng_from_state, rng_state, split_indices
from skimo_cli.errors import DataError


def _dataset(lengths):
    trajs = []
    base = 0
    for T in lengths:
        # observation k of the whole dataset encodes its global row index, so windows can be checked
        idx = np.arange(base, base + T, dtype=np.float32)
        trajs.append(
            {
                "obs": np.stack([idx, idx], 1),
                "actions": idx[:, None] + 0.5,
                "dones": np.r_[np.zeros(T - 1), 1],
            }
        )
        base += T
    return from_trajectories(trajs)


def test_windows_are_contiguous_inside_one_trajectory():
    ds = _dataset([30, 5, 50])
    s = WindowSampler(ds, np.arange(3), window=21)
    assert list(s.trajectories) == [0, 2]  # the 5-step trajectory can never hold a window
    b = s.sample(256, np.random.default_rng(0))
    assert b["obs"].shape == (256, 21, 2) and b["actions"].shape == (256, 20, 1)
    rows = b["obs"][:, :, 0]
    assert np.all(np.diff(rows, axis=1) == 1)
    first = rows[:, 0]
    in_t0 = (first >= 0) & (first + 20 < 30)
    in_t2 = (first >= 35) & (first + 20 < 85)
    assert np.all(in_t0 | in_t2)
    np.testing.assert_array_equal(b["actions"][:, :, 0], rows[:, :-1] + 0.5)


def test_trajectory_then_start_uniform():
    ds = _dataset([22, 200])  # 2 starts vs 180 starts: trajectories still drawn 50/50
    s = WindowSampler(ds, np.arange(2), window=21)
    first = s.sample(20000, np.random.default_rng(1))["obs"][:, 0, 0]
    frac_t0 = np.mean(first < 22)
    assert 0.47 < frac_t0 < 0.53
    assert set(np.unique(first[first < 22])) == {0.0, 1.0}


def test_same_state_same_windows():
    ds = _dataset([40, 60, 80])
    s = WindowSampler(ds, np.arange(3), window=11)
    rng = np.random.default_rng(7)
    s.sample(8, rng)
    saved = rng_state(rng)
    a = s.sample(16, rng)["obs"]
    b = s.sample(16, rng_from_state(saved))["obs"]
    np.testing.assert_array_equal(a, b)


def test_split_by_file_order():
    train, val = split_indices(3046, 0.01)
    assert len(train) == 3016 and len(val) == 30 and train[-1] == 3015 and val[0] == 3016
    train, val = split_indices(603, 0.01)
    assert (len(train), len(val)) == (597, 6)
    train, val = split_indices(10, 0.0)
    assert len(val) == 0


def test_too_short_dataset_is_a_clear_error():
    ds = _dataset([10, 12])
    with pytest.raises(DataError, match="no train trajectory has the 101 steps"):
        WindowSampler(ds, np.arange(2), window=101)


def _episode(k, obs_dim=3, z=2, start=0.0):
    obs = np.arange(start, start + k + 1, dtype=np.float32)[:, None].repeat(obs_dim, 1)
    skills = np.arange(start, start + k, dtype=np.float32)[:, None].repeat(z, 1)
    rewards = np.zeros(k, np.float32)
    rewards[-1] = 100
    dones = np.zeros(k, np.float32)
    dones[-1] = 1
    return obs, skills, rewards, dones


def test_episode_replay_windows_and_end_oversampling():
    from skimo_cli.engine.replay import EpisodeReplay

    rb = EpisodeReplay(3, 2, capacity=10_000)
    rb.add_episode(*_episode(3, start=1000))  # too short for N = 5: never sampled
    rb.add_episode(*_episode(20))
    assert len(rb) == 23 and rb.num_episodes == 2 and rb.can_sample(5) and not rb.can_sample(21)
    b = rb.sample(20000, 5, np.random.default_rng(0))
    assert b["obs"].shape == (20000, 6, 3) and b["skills"].shape == (20000, 5, 2)
    first = b["obs"][:, 0, 0]
    assert first.max() <= 15 and first.min() >= 0  # start clipped to K - N = 15
    np.testing.assert_array_equal(b["obs"][:, :, 0], first[:, None] + np.arange(6))
    np.testing.assert_array_equal(b["skills"][:, :, 0], b["obs"][:, :-1, 0])
    # the last window has probability N/K = 5/20, every other start 1/20
    assert abs(np.mean(first == 15) - 0.25) < 0.02 and abs(np.mean(first == 3) - 0.05) < 0.01
    assert np.all((b["rewards"][:, -1] == 100) == (first == 15))


def test_episode_replay_capacity_and_state_round_trip():
    from skimo_cli.engine.replay import EpisodeReplay

    rb = EpisodeReplay(3, 2, capacity=25)
    for i in range(4):
        rb.add_episode(*_episode(10, start=100 * i))
    assert len(rb) <= 25 and rb.episode(0)["obs"][0, 0] == 200  # the oldest two were dropped
    rb2 = EpisodeReplay(3, 2, capacity=1)
    rb2.load_state_dict(rb.state_dict())
    a = rb.sample(64, 4, np.random.default_rng(3))
    b = rb2.sample(64, 4, np.random.default_rng(3))
    for key, v in a.items():
        np.testing.assert_array_equal(v, b[key])
    with pytest.raises(ValueError, match="episode shapes"):
        rb.add_episode(np.zeros((3, 3)), np.zeros((3, 2)), np.zeros(3), np.zeros(3))
