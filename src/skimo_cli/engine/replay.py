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
from typing import Any, cast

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
        self._device_data: tuple[Any, Any, Any] | None = None  # (device, obs, actions) copies

    def __len__(self) -> int:
        return int(self.spans.sum())

    def _rows(self, batch_size: int, rng: np.random.Generator) -> np.ndarray:
        which = rng.integers(0, len(self.trajectories), size=batch_size)
        offset = np.floor(rng.random(batch_size) * self.spans[which]).astype(np.int64)
        return (self.starts[which] + offset)[:, None] + self._steps[None, :]  # [B, W]

    def sample(self, batch_size: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """``{"obs": [B, W, obs_dim], "actions": [B, W - 1, action_dim]}`` float32."""
        rows = self._rows(batch_size, rng)
        return {"obs": self.observations[rows], "actions": self.actions[rows[:, :-1]]}

    def sample_torch(
        self, batch_size: int, rng: np.random.Generator, device: Any, *, mirror: bool | None = None
    ) -> dict:
        """:meth:`sample` as tensors on ``device``, the same windows (the same draws from
        ``rng``). Off the CPU the dataset is copied to the device once and the batch is gathered
        there: per batch only the [B, W] row indices cross to the device (asynchronously).
        ``mirror``: force the device copy on or off (default: on off the CPU)."""
        import torch

        device = torch.device(device)
        if not (device.type != "cpu" if mirror is None else mirror):
            return {k: torch.from_numpy(v) for k, v in self.sample(batch_size, rng).items()}
        if self._device_data is None or self._device_data[0] != device:
            self._device_data = (
                device,
                torch.from_numpy(self.observations).to(device),
                torch.from_numpy(self.actions).to(device),
            )
        _, obs, actions = self._device_data
        rows = torch.from_numpy(self._rows(batch_size, rng)).to(device, non_blocking=True)
        return {"obs": obs[rows], "actions": actions[rows[:, :-1]]}

    def fixed(self, count: int, seed: int = 12345) -> dict[str, np.ndarray]:
        """A deterministic set of windows (validation, logging): independent of training RNG."""
        return self.sample(count, np.random.default_rng(seed))


def rng_state(rng: np.random.Generator) -> dict[str, Any]:
    return dict(rng.bit_generator.state)


def rng_from_state(state: dict[str, Any]) -> np.random.Generator:
    bg = np.random.PCG64()
    bg.state = cast(Any, state)  # numpy types it as its TypedDict; any PCG64 state dict is valid
    return np.random.Generator(bg)


class EpisodeReplay:
    """High-level replay of complete episodes for downstream RL (algorithm.md §6.1).

    Episode e stores K_e skill transitions: observations [K_e + 1, obs_dim] (the state at each
    skill boundary, with one more at the end), skills [K_e, Z], summed H-step rewards [K_e] and
    done flags [K_e]. Only complete episodes are sampleable (an unfinished one lives with the
    caller until it ends).

    Sampling (the official ``SeqSampler(N, sample_last_more=True)``): an episode uniformly
    among those with K_e >= N, a start t uniform in {0..K_e - 1} clipped to K_e - N, so the last
    window gets probability N/K_e: the end of an episode, where the sparse reward is, is
    oversampled. Returns N + 1 observations and N skills / rewards / dones.

    Storage is flat, growable arrays with per-episode offsets, so a batch is one gather.
    ``capacity`` counts skill transitions (Table 2 'Replay buffer size'; the official code
    counts episodes): when exceeded, the oldest episodes are dropped.
    """

    def __init__(self, obs_dim: int, skill_dim: int, capacity: int) -> None:
        self.obs_dim, self.skill_dim, self.capacity = obs_dim, skill_dim, capacity
        self._obs = np.zeros((1024, obs_dim), np.float32)
        self._skills = np.zeros((1024, skill_dim), np.float32)
        self._rewards = np.zeros(1024, np.float32)
        self._dones = np.zeros(1024, np.float32)
        self.obs_off: list[int] = []  # start row of each episode in _obs
        self.tr_off: list[int] = []  # start row of each episode in the transition arrays
        self.lengths: list[int] = []  # K_e
        self._n_obs = 0
        self._n_tr = 0
        # + 1 whenever stored rows move (eviction, a reload): a device copy then rebuilds
        self._generation = getattr(self, "_generation", -1) + 1

    # -- storage -------------------------------------------------------------------------------
    def __len__(self) -> int:
        return self._n_tr

    @property
    def num_episodes(self) -> int:
        return len(self.lengths)

    @staticmethod
    def _grow(arr: np.ndarray, need: int) -> np.ndarray:
        if need <= len(arr):
            return arr
        new = np.zeros((max(need, 2 * len(arr)), *arr.shape[1:]), arr.dtype)
        new[: len(arr)] = arr
        return new

    def add_episode(
        self, obs: np.ndarray, skills: np.ndarray, rewards: np.ndarray, dones: np.ndarray
    ) -> None:
        """obs [K+1, obs_dim], skills [K, Z], rewards [K], dones [K] (K >= 1)."""
        k = len(skills)
        if k < 1 or obs.shape != (k + 1, self.obs_dim) or skills.shape != (k, self.skill_dim):
            raise ValueError(
                f"episode shapes: obs {obs.shape}, skills {skills.shape} (need [K+1, {self.obs_dim}], [K, {self.skill_dim}])"
            )
        if len(rewards) != k or len(dones) != k:
            raise ValueError(
                f"episode has {k} skills but {len(rewards)} rewards and {len(dones)} dones"
            )
        self._obs = self._grow(self._obs, self._n_obs + k + 1)
        for name in ("_skills", "_rewards", "_dones"):
            setattr(self, name, self._grow(getattr(self, name), self._n_tr + k))
        self._obs[self._n_obs : self._n_obs + k + 1] = obs
        self._skills[self._n_tr : self._n_tr + k] = skills
        self._rewards[self._n_tr : self._n_tr + k] = rewards
        self._dones[self._n_tr : self._n_tr + k] = dones
        self.obs_off.append(self._n_obs)
        self.tr_off.append(self._n_tr)
        self.lengths.append(k)
        self._n_obs += k + 1
        self._n_tr += k
        if self._n_tr > self.capacity:
            self._evict()

    def _evict(self) -> None:
        drop, removed = 0, 0
        while self._n_tr - removed > self.capacity and drop < len(self.lengths) - 1:
            removed += self.lengths[drop]
            drop += 1
        o0, t0 = self.obs_off[drop], self.tr_off[drop]
        self._obs[: self._n_obs - o0] = self._obs[o0 : self._n_obs]
        for name in ("_skills", "_rewards", "_dones"):
            arr = getattr(self, name)
            arr[: self._n_tr - t0] = arr[t0 : self._n_tr]
        self.obs_off = [o - o0 for o in self.obs_off[drop:]]
        self.tr_off = [t - t0 for t in self.tr_off[drop:]]
        self.lengths = self.lengths[drop:]
        self._n_obs -= o0
        self._n_tr -= t0
        self._generation += 1

    def episode(self, e: int) -> dict[str, np.ndarray]:
        o, t, k = self.obs_off[e], self.tr_off[e], self.lengths[e]
        return {
            "obs": self._obs[o : o + k + 1],
            "skills": self._skills[t : t + k],
            "rewards": self._rewards[t : t + k],
            "dones": self._dones[t : t + k],
        }

    # -- sampling ------------------------------------------------------------------------------
    def can_sample(self, n: int) -> bool:
        return any(k >= n for k in self.lengths)

    def _rows(
        self, batch_size: int, n: int, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray]:
        lengths = np.asarray(self.lengths, dtype=np.int64)
        eligible = np.flatnonzero(lengths >= n)
        if len(eligible) == 0:
            raise ValueError(f"no stored episode has the {n} skills a training window needs")
        e = eligible[rng.integers(0, len(eligible), size=batch_size)]
        k = lengths[e]
        t = np.minimum(np.floor(rng.random(batch_size) * k).astype(np.int64), k - n)
        obs_rows = (np.asarray(self.obs_off, dtype=np.int64)[e] + t)[:, None] + np.arange(n + 1)
        tr_rows = (np.asarray(self.tr_off, dtype=np.int64)[e] + t)[:, None] + np.arange(n)
        return obs_rows, tr_rows

    def sample(self, batch_size: int, n: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """``obs`` [B, N+1, obs_dim], ``skills`` [B, N, Z], ``rewards`` [B, N], ``dones`` [B, N]."""
        obs_rows, tr_rows = self._rows(batch_size, n, rng)
        return {
            "obs": self._obs[obs_rows],
            "skills": self._skills[tr_rows],
            "rewards": self._rewards[tr_rows],
            "dones": self._dones[tr_rows],
        }

    def sample_torch(
        self,
        batch_size: int,
        n: int,
        rng: np.random.Generator,
        device: Any,
        *,
        mirror: bool | None = None,
    ) -> dict:
        """:meth:`sample` as tensors on ``device``: the same windows (the same draws from
        ``rng``). Off the CPU a copy of the buffer lives on the device, extended by each new
        episode (rebuilt after an eviction), and the batch is gathered there: per batch only the
        row indices cross to the device, asynchronously. ``mirror``: force the device copy on
        or off (default: on off the CPU)."""
        import torch

        device = torch.device(device)
        if not (device.type != "cpu" if mirror is None else mirror):
            return {k: torch.from_numpy(v) for k, v in self.sample(batch_size, n, rng).items()}
        rows_on = self._device_mirror(device)
        obs_rows, tr_rows = (
            torch.from_numpy(r).to(device, non_blocking=True)
            for r in self._rows(batch_size, n, rng)
        )
        return {
            "obs": rows_on["obs"][obs_rows],
            "skills": rows_on["skills"][tr_rows],
            "rewards": rows_on["rewards"][tr_rows],
            "dones": rows_on["dones"][tr_rows],
        }

    def _device_mirror(self, device: Any) -> dict:
        """The stored rows on ``device``: copies only what was added since the last call."""
        import torch

        m = getattr(self, "_mirror", None)
        if m is None or m["device"] != device or m["generation"] != self._generation:
            m = {"device": device, "generation": self._generation, "n_obs": 0, "n_tr": 0}
            for key, arr in self._arrays().items():
                m[key] = torch.empty((len(arr), *arr.shape[1:]), dtype=torch.float32, device=device)
            self._mirror = m
        for key, arr in self._arrays().items():
            if len(arr) > len(m[key]):  # the host arrays grew: grow the copy the same way
                grown = torch.empty((len(arr), *arr.shape[1:]), dtype=torch.float32, device=device)
                grown[: len(m[key])] = m[key]
                m[key] = grown
        for key, arr in self._arrays().items():
            lo, hi = (m["n_obs"], self._n_obs) if key == "obs" else (m["n_tr"], self._n_tr)
            if hi > lo:
                m[key][lo:hi] = torch.from_numpy(arr[lo:hi]).to(device)
        m["n_obs"], m["n_tr"] = self._n_obs, self._n_tr
        return m

    def _arrays(self) -> dict[str, np.ndarray]:
        return {"obs": self._obs, "skills": self._skills, "rewards": self._rewards,
                "dones": self._dones}  # fmt: skip

    # -- checkpoints -------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        import torch

        return {
            "obs": torch.from_numpy(self._obs[: self._n_obs].copy()),
            "skills": torch.from_numpy(self._skills[: self._n_tr].copy()),
            "rewards": torch.from_numpy(self._rewards[: self._n_tr].copy()),
            "dones": torch.from_numpy(self._dones[: self._n_tr].copy()),
            "lengths": list(self.lengths),
            "capacity": self.capacity,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.__init__(self.obs_dim, self.skill_dim, int(state["capacity"]))  # type: ignore[misc]
        obs, skills = state["obs"].numpy(), state["skills"].numpy()
        rewards, dones = state["rewards"].numpy(), state["dones"].numpy()
        o = t = 0
        for k in state["lengths"]:
            self.add_episode(
                obs[o : o + k + 1], skills[t : t + k], rewards[t : t + k], dones[t : t + k]
            )
            o += k + 1
            t += k
