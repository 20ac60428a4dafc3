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
