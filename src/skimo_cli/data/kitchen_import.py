"""Kitchen data from the two public HDF5 layouts: a Minari dataset directory and a D4RL file.

Both become the project's format (:mod:`skimo_cli.data.formats`) through the same §6.2 rules
as the official file (:func:`skimo_cli.data.official.convert_official`: final done forced,
split at interior dones), with the 30-D SkiMo state (algorithm.md §6.3):

* **Minari** (``D4RL/kitchen/mixed-v2``, ``partial-v2``, ``complete-v2``): a directory with
  ``data/main_data.hdf5`` (and ``data/metadata.json``), one group ``episode_<k>`` per episode
  holding ``actions`` [T, 9], ``terminations`` / ``truncations`` [T] and ``observations`` with
  **T + 1** rows -- for FrankaKitchen a group mirroring the Dict space, whose ``observation``
  [T + 1, 59] is the one read. The state is ``observation[:, 0:9] ++ observation[:, 18:39]``
  and the final row (the observation after the last action) is dropped, so that
  ``obs[k]`` is the state in which ``actions[k]`` was taken. Episodes are read in the
  numeric order of ``k``; ``done = terminations | truncations``. A ``metadata.json`` whose
  ``total_episodes`` / ``total_steps`` disagree with the file is refused (incomplete copy).
* **D4RL HDF5** (``kitchen_mixed-v0.hdf5`` and friends): flat ``observations`` [N, 60] (30-D
  state ++ 30-D goal), ``actions`` [N, 9], ``terminals`` [N] and ``timeouts`` [N]. As the
  official ``scripts/convert_kitchen_data.py`` does, episodes end at every step with
  ``terminals or timeouts``, the first 30 observation dimensions are kept, and steps after the
  last end (an unfinished episode) are dropped; the manifest counts them.

h5py is an optional dependency (``pip install 'skimo[hdf5]'``); reading fails with a one-line
:class:`~skimo_cli.errors.EnvironmentSetupError` saying so when it is missing. Every problem
with a file is a :class:`~skimo_cli.errors.DataError` naming the file and, where it applies,
the episode and field.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from skimo_cli.data.formats import Dataset
from skimo_cli.data.official import convert_official
from skimo_cli.errors import DataError, EnvironmentSetupError
from skimo_cli.fsutil import sha256_file

Progress = Callable[[int, int | None], None]

HDF5_MAGIC = b"\x89HDF\r\n\x1a\n"
MINARI_FILE = "main_data.hdf5"
MINARI_METADATA = "metadata.json"
# 59-D FrankaKitchen observation -> 30-D state; the same as skimo_cli.envs.kitchen.OBS_INDICES
# (not imported from there: that module needs mujoco, reading data does not).
KITCHEN_OBS_INDICES = np.r_[0:9, 18:39]
_EPISODE = re.compile(r"^episode_(\d+)$")


def _h5py() -> Any:
    try:
        import h5py
    except ImportError:
        raise EnvironmentSetupError(
            "reading HDF5 data needs h5py: pip install 'skimo[hdf5]' (or pip install h5py)"
        ) from None
    return h5py


def is_hdf5(path: Path) -> bool:
    """True when ``path`` is a file with the HDF5 signature (at 0 or a user-block offset)."""
    if not path.is_file():
        return False
    try:
        with open(path, "rb") as f:
            for offset in (0, 512, 1024, 2048):
                f.seek(offset)
                if f.read(8) == HDF5_MAGIC:
                    return True
    except OSError:
        return False
    return False


def _open(path: Path) -> Any:
    h5py = _h5py()
    try:
        return h5py.File(path, "r")
    except OSError as e:
        raise DataError(f"{path}: not a readable HDF5 file ({_one_line(e)})") from None


def _one_line(error: BaseException) -> str:
    return " ".join(str(error).split()) or type(error).__name__


# --------------------------------------------------------------------------- observations


def state_from_observations(obs: np.ndarray, where: str) -> tuple[np.ndarray, str]:
    """The 30-D state of kitchen observations ``[T, D]`` and how it was taken.

    59-D (FrankaKitchen): ``[0:9] ++ [18:39]``; 60-D (D4RL, state ++ goal): ``[:30]``;
    30-D: as is. Any other width is a DataError naming ``where``.
    """
    dim = obs.shape[1]
    if dim == 59:
        return obs[:, KITCHEN_OBS_INDICES], "observation[0:9] ++ observation[18:39] (59-D)"
    if dim == 60:
        return obs[:, :30], "observations[:30] (60-D D4RL state ++ goal)"
    if dim == 30:
        return obs, "as stored (30-D)"
    raise DataError(
        f"{where}: observations have {dim} dimensions; a kitchen observation has 59 "
        "(FrankaKitchen), 60 (D4RL, state ++ goal) or 30 (SkiMo state)"
    )


def _array(node: Any, key: str, where: str, *, ndim: int | None = None) -> np.ndarray:
    if key not in node:
        present = ", ".join(sorted(node.keys())) or "nothing"
        raise DataError(f"{where}: no '{key}' (has {present})")
    item = node[key]
    if not hasattr(item, "shape") or not hasattr(item, "dtype"):
        raise DataError(f"{where}: '{key}' is a group, expected an array")
    try:
        arr = np.asarray(item[()])
    except (OSError, ValueError, TypeError) as e:
        raise DataError(f"{where}: '{key}' cannot be read ({_one_line(e)})") from None
    if arr.dtype.kind not in "biuf":
        raise DataError(f"{where}: '{key}' has dtype {arr.dtype}, expected numbers")
    if arr.ndim == 2 and arr.shape[1] == 1 and ndim == 1:
        arr = arr[:, 0]
    if ndim is not None and arr.ndim != ndim:
        raise DataError(f"{where}: '{key}' has shape {arr.shape}, expected {ndim} dimension(s)")
    if arr.dtype.kind == "f" and not np.isfinite(arr).all():
        raise DataError(f"{where}: '{key}' contains NaN or inf")
    return arr


# --------------------------------------------------------------------------- Minari


def minari_file(path: Path) -> Path | None:
    """``main_data.hdf5`` of a Minari dataset at ``path`` (its directory, ``data/`` or file)."""
    if path.is_dir():
        for candidate in (path / "data" / MINARI_FILE, path / MINARI_FILE):
            if candidate.is_file():
                return candidate
        return None
    if not is_hdf5(path):
        return None
    if path.name == MINARI_FILE:
        return path
    try:
        import h5py
    except ImportError:  # decided by the file name alone; loading then explains what is missing
        return None
    try:
        with h5py.File(path, "r") as f:
            return path if any(_EPISODE.match(k) for k in f) else None
    except OSError:
        return None


def _minari_metadata_only(path: Path) -> Path | None:
    """``metadata.json`` of a Minari directory that has no ``main_data.hdf5`` (another format)."""
    if not path.is_dir():
        return None
    for candidate in (path / "data" / MINARI_METADATA, path / MINARI_METADATA):
        if candidate.is_file():
            return candidate
    return None


def is_minari(path: Path) -> bool:
    return minari_file(path) is not None or _minari_metadata_only(path) is not None


def _read_metadata(h5: Path) -> dict[str, Any]:
    meta_path = h5.parent / MINARI_METADATA
    if not meta_path.is_file():
        return {}
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise DataError(f"{meta_path}: unreadable Minari metadata ({_one_line(e)})") from None
    if not isinstance(meta, dict):
        raise DataError(f"{meta_path}: expected a JSON object")
    return meta


def _minari_observation(group: Any, where: str) -> np.ndarray:
    if "observations" not in group:
        present = ", ".join(sorted(group.keys())) or "nothing"
        raise DataError(f"{where}: no 'observations' (has {present})")
    node = group["observations"]
    if hasattr(node, "shape"):  # a Box observation space: a plain array
        return _array(group, "observations", where, ndim=2)
    if "observation" not in node:  # a Dict space: FrankaKitchen's "observation" entry
        raise DataError(
            f"{where}: 'observations' is a group without 'observation' (has "
            f"{', '.join(sorted(node.keys())) or 'nothing'}); not FrankaKitchen data"
        )
    return _array(node, "observation", f"{where}/observations", ndim=2)


def _minari_episodes(
    f: Any, h5: Path, progress: Progress | None
) -> Iterator[tuple[dict[str, np.ndarray], str]]:
    keys = sorted((int(m.group(1)), k) for k in f if (m := _EPISODE.match(k)))
    if not keys:
        raise DataError(f"{h5}: no episode_<k> groups (not a Minari dataset file)")
    for n, (_, key) in enumerate(keys):
        where = f"{h5}: {key}"
        group = f[key]
        obs = _minari_observation(group, where)
        actions = _array(group, "actions", where, ndim=2)
        flags = [
            _array(group, name, where, ndim=1) != 0
            for name in ("terminations", "truncations")
            if name in group
        ]
        if not flags:
            raise DataError(f"{where}: neither 'terminations' nor 'truncations'")
        dones = np.logical_or.reduce(flags)
        if len(obs) != len(actions) + 1:
            raise DataError(
                f"{where}: {len(obs)} observations for {len(actions)} actions; a Minari episode "
                "stores one observation more than actions"
            )
        if any(len(fl) != len(actions) for fl in flags):
            raise DataError(f"{where}: terminations/truncations do not have {len(actions)} rows")
        state, how = state_from_observations(obs[:-1], where)
        if progress is not None:
            progress(n + 1, len(keys))
        yield {"obs": state, "actions": actions, "dones": dones.astype(np.uint8)}, how


def import_minari(env: str, path: str | Path, *, progress: Progress | None = None) -> Dataset:
    """Convert a Minari kitchen dataset (directory, its ``data/`` or ``main_data.hdf5``)."""
    path = Path(path).expanduser()
    h5 = minari_file(path)
    if h5 is None:
        meta = _minari_metadata_only(path)
        if meta is not None:
            fmt = _read_metadata(meta.parent / MINARI_FILE).get("data_format", "not HDF5")
            raise DataError(
                f"{path}: a Minari dataset without data/{MINARI_FILE} (data_format: {fmt}); "
                "only Minari's HDF5 layout is supported, as the D4RL kitchen datasets use"
            )
        raise DataError(
            f"{path}: not a Minari dataset (expected data/{MINARI_FILE} inside the directory)"
        )
    metadata = _read_metadata(h5)
    with _open(h5) as f:
        trajectories, hows = [], set()
        for tr, how in _minari_episodes(f, h5, progress):
            trajectories.append(tr)
            hows.add(how)
    steps = sum(len(tr["actions"]) for tr in trajectories)
    for key, actual in (("total_episodes", len(trajectories)), ("total_steps", steps)):
        if key in metadata and isinstance(metadata[key], int) and metadata[key] != actual:
            raise DataError(
                f"{h5}: holds {actual} {key.split('_')[1]} but {MINARI_METADATA} says "
                f"{metadata[key]} (an incomplete or modified copy; copy the dataset directory again)"
            )
    source: dict[str, Any] = {
        "kind": "minari",
        "file": str(h5.resolve()),
        "sha256": sha256_file(h5),
    }
    for key in ("dataset_id", "minari_version"):
        if key in metadata and isinstance(metadata[key], (str, int, float)):
            source[key] = metadata[key]
    ds = convert_official(trajectories, env, source=source)
    ds.manifest["conversion"].update(
        observation=" / ".join(sorted(hows)),
        final_observation_dropped=True,
        done="terminations | truncations",
    )
    return ds


# --------------------------------------------------------------------------- D4RL HDF5


def is_d4rl_hdf5(path: Path) -> bool:
    return is_hdf5(path)


def import_d4rl_hdf5(env: str, path: str | Path, *, progress: Progress | None = None) -> Dataset:
    """Convert a D4RL-format kitchen HDF5 file (flat arrays, cut at terminals or timeouts)."""
    path = Path(path).expanduser()
    where = str(path)
    with _open(path) as f:
        if any(_EPISODE.match(k) for k in f):
            raise DataError(f"{path}: holds Minari episode groups; pass its dataset directory")
        obs = _array(f, "observations", where, ndim=2)
        actions = _array(f, "actions", where, ndim=2)
        terminals = _array(f, "terminals", where, ndim=1) != 0
        has_timeouts = "timeouts" in f
        timeouts = (
            _array(f, "timeouts", where, ndim=1) != 0
            if has_timeouts
            else np.zeros(len(terminals), dtype=bool)
        )
    n = len(obs)
    lengths = {
        "observations": n,
        "actions": len(actions),
        "terminals": len(terminals),
        "timeouts": len(timeouts),
    }
    if len(set(lengths.values())) != 1:
        shown = ", ".join(f"{k} {v}" for k, v in lengths.items())
        raise DataError(f"{path}: arrays have different lengths ({shown})")
    state, how = state_from_observations(obs, where)
    ends = np.flatnonzero(terminals | timeouts)
    if len(ends) == 0:
        raise DataError(
            f"{path}: no step has terminals or timeouts set, so there are no episode ends to cut at"
        )
    starts = np.r_[0, ends[:-1] + 1]
    trajectories = []
    for i, (a, b) in enumerate(zip(starts, ends + 1, strict=True)):
        dones = np.zeros(b - a, dtype=np.uint8)
        dones[-1] = 1
        trajectories.append({"obs": state[a:b], "actions": actions[a:b], "dones": dones})
        if progress is not None:
            progress(i + 1, len(ends))
    source = {"kind": "d4rl-hdf5", "file": str(path.resolve()), "sha256": sha256_file(path)}
    ds = convert_official(trajectories, env, source=source)
    ds.manifest["conversion"].update(
        observation=how,
        episode_ends="terminals or timeouts" if has_timeouts else "terminals (no timeouts array)",
        dropped_tail_steps=int(n - (ends[-1] + 1)),
    )
    return ds


__all__ = [
    "import_d4rl_hdf5",
    "import_minari",
    "is_d4rl_hdf5",
    "is_hdf5",
    "is_minari",
    "state_from_observations",
    "minari_file",
]
