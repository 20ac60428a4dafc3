"""Offline window sampling for pre-training (algorithm.md §2.1, §6.1, §6.2).

Pre-training draws B windows of W = N*H + 1 consecutive steps: the states s_0..s_{NH} and the
actions a_0..a_{NH-1} (the last action of the window is dropped). As in the official sampler,
a window is drawn by picking a trajectory uniformly among those with at least W steps, then a
start uniformly inside it; trajectories shorter than W are never sampled.

The split into training and validation trajectories is by file order, not shuffled
(algorithm.md §6.2): trajectory i is a training trajectory iff i < (1 - val_fraction) * E.

Batches are built with one fancy-indexing gather (no Python loop per sample) from a
``numpy.random.Generator`` whose state is saved in checkpoints, so a resumed run draws exactly
the windows an uninterrupted run would.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from skimo_cli.data.formats import Dataset
from skimo_cli.errors import DataError


def split_indices(num_trajectories: int, val_fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """(train, val) trajectory indices by file order: i < (1 - val_fraction) * E is train.

    With ``val_fraction > 0`` and at least two trajectories, at least one is held out.
    """
    cut = math.ceil((1.0 - val_fraction) * num_trajectories)
    cut = min(max(cut, 1), num_trajectories)
    if val_fraction > 0 and num_trajectories >= 2:
        cut = min(cut, num_trajectories - 1)  # a tiny dataset still gets one validation trajectory
    idx = np.arange(num_trajectories)
    return idx[:cut], idx[cut:]


class WindowSampler:
    """Uniform windows of ``window`` steps from the chosen trajectories of a dataset."""

    def __init__(
        self, dataset: Dataset, trajectories: np.ndarray, window: int, *, name: str = "train"
    ):
        lengths = dataset.lengths[trajectories]
        keep = trajectories[lengths >= window]
        if len(keep) == 0:
            longest = int(lengths.max()) if len(lengths) else 0
            raise DataError(
                f"no {name} trajectory has the {window} steps a pre-training window needs "
                f"(longest: {longest}); use a preset with fewer skills or a longer dataset"
            )
        self.window = window
        self.trajectories = keep
        self.starts = dataset.offsets[keep]
        self.spans = dataset.lengths[keep] - window + 1  # number of valid starts per trajectory
        self.observations = dataset.observations
        self.actions = dataset.actions
        self._steps = np.arange(window)

    def __len__(self) -> int:
        return int(self.spans.sum())

    def sample(self, batch_size: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """``{"obs": [B, W, obs_dim], "actions": [B, W - 1, action_dim]}`` float32."""
        which = rng.integers(0, len(self.trajectories), size=batch_size)
        offset = np.floor(rng.random(batch_size) * self.spans[which]).astype(np.int64)
        rows = (self.starts[which] + offset)[:, None] + self._steps[None, :]
        return {"obs": self.observations[rows], "actions": self.actions[rows[:, :-1]]}

    def fixed(self, count: int, seed: int = 12345) -> dict[str, np.ndarray]:
        """A deterministic set of windows (validation, logging): independent of training RNG."""
        return self.sample(count, np.random.default_rng(seed))


def rng_state(rng: np.random.Generator) -> dict[str, Any]:
    return rng.bit_generator.state


def rng_from_state(state: dict[str, Any]) -> np.random.Generator:
    bg = np.random.PCG64()
    bg.state = state
    return np.random.Generator(bg)
