"""The project's own pickle-free dataset format.

A dataset is a directory ``<data_root>/<name>/`` holding

* ``dataset.npz`` -- a compressed NumPy archive (loaded with ``allow_pickle=False``) with
  ``observations`` float32 [S, obs_dim], ``actions`` float32 [S, action_dim], ``dones`` uint8 [S]
  and ``offsets`` int64 [E + 1]: trajectory ``i`` is rows ``offsets[i]:offsets[i + 1]``.
  ``observations[k]`` is the state in which ``actions[k]`` was taken (the official convention,
  algorithm.md §6.2), so each trajectory has as many observations as actions.
* ``manifest.json`` -- what the data is (env, source, sha256 of the source file and of
  ``dataset.npz``, counts, dimensions, format version, generator parameters).

The whole directory is built under a temporary name and renamed into place, so an interrupted
import never leaves a half-written dataset behind.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import os
import shlex
import shutil
import tempfile
import zipfile
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from skimo_cli import __version__
from skimo_cli.errors import DataError
from skimo_cli.fsutil import sha256_file
from skimo_cli.paths import data_root

FORMAT_NAME = "skimo-dataset"
FORMAT_VERSION = 1
ARRAYS_FILE = "dataset.npz"
MANIFEST_FILE = "manifest.json"
_REQUIRED = ("observations", "actions", "dones", "offsets")


@dataclass(frozen=True)
class Dataset:
    """Trajectories stored as concatenated arrays plus offsets (see module docstring)."""

    observations: np.ndarray
    actions: np.ndarray
    dones: np.ndarray
    offsets: np.ndarray
    manifest: dict[str, Any] = field(default_factory=dict)

    @property
    def num_trajectories(self) -> int:
        return int(len(self.offsets) - 1)

    @property
    def num_steps(self) -> int:
        return int(self.offsets[-1])

    @property
    def lengths(self) -> np.ndarray:
        return np.diff(self.offsets)

    @property
    def obs_dim(self) -> int:
        return int(self.observations.shape[1])

    @property
    def action_dim(self) -> int:
        return int(self.actions.shape[1])

    def trajectory(self, i: int) -> dict[str, np.ndarray]:
        a, b = int(self.offsets[i]), int(self.offsets[i + 1])
        return {
            "obs": self.observations[a:b],
            "actions": self.actions[a:b],
            "dones": self.dones[a:b],
        }


def from_trajectories(
    trajectories: Iterable[dict[str, np.ndarray]], manifest: dict[str, Any] | None = None
) -> Dataset:
    """Concatenate ``{"obs", "actions", "dones"}`` dicts into a :class:`Dataset`.

    Raises DataError naming the trajectory index when shapes disagree.
    """
    obs, act, done, lengths = [], [], [], []
    obs_dim = act_dim = None
    for i, tr in enumerate(trajectories):
        o = np.asarray(tr["obs"], dtype=np.float32)
        a = np.asarray(tr["actions"], dtype=np.float32)
        d = np.asarray(tr["dones"]).astype(np.uint8).reshape(-1)
        if o.ndim != 2 or a.ndim != 2:
            raise DataError(
                f"trajectory {i}: obs and actions must be 2-D, got {o.shape} and {a.shape}"
            )
        if not (len(o) == len(a) == len(d)):
            raise DataError(
                f"trajectory {i}: obs/actions/dones lengths differ ({len(o)}, {len(a)}, {len(d)})"
            )
        if obs_dim is None:
            obs_dim, act_dim = o.shape[1], a.shape[1]
        elif o.shape[1] != obs_dim or a.shape[1] != act_dim:
            raise DataError(
                f"trajectory {i}: dimensions ({o.shape[1]}, {a.shape[1]}) differ from the first "
                f"trajectory's ({obs_dim}, {act_dim})"
            )
        if len(o) == 0:
            continue
        obs.append(o)
        act.append(a)
        done.append(d)
        lengths.append(len(o))
    if not lengths:
        raise DataError("no non-empty trajectories")
    offsets = np.zeros(len(lengths) + 1, dtype=np.int64)
    np.cumsum(lengths, out=offsets[1:])
    return Dataset(
        observations=np.concatenate(obs),
        actions=np.concatenate(act),
        dones=np.concatenate(done),
        offsets=offsets,
        manifest=dict(manifest or {}),
    )


def length_summary(lengths: Sequence[int] | np.ndarray) -> dict[str, float]:
    arr = np.asarray(lengths)
    return {
        "min": int(arr.min()),
        "p5": float(np.percentile(arr, 5)),
        "median": float(np.median(arr)),
        "mean": float(arr.mean()),
        "p95": float(np.percentile(arr, 95)),
        "max": int(arr.max()),
    }


def _validate(ds: Dataset, where: str) -> None:
    o, a, d, off = ds.observations, ds.actions, ds.dones, ds.offsets
    if o.ndim != 2 or a.ndim != 2 or d.ndim != 1 or off.ndim != 1:
        raise DataError(
            f"{where}: arrays have the wrong rank (re-create it with `skimo data fetch`)"
        )
    if len(off) < 2 or off[0] != 0 or np.any(np.diff(off) <= 0) or off[-1] != len(o):
        raise DataError(f"{where}: trajectory offsets are inconsistent with {len(o)} rows")
    if not (len(o) == len(a) == len(d)):
        raise DataError(f"{where}: observations/actions/dones row counts differ")
    if not (np.isfinite(o).all() and np.isfinite(a).all()):
        raise DataError(f"{where}: observations or actions contain NaN/inf")


def save_dataset(ds: Dataset, directory: str | os.PathLike[str], *, overwrite: bool = True) -> Path:
    """Write ``ds`` to ``directory`` atomically (built under a temp name, then renamed).

    The manifest gets counts, dimensions, length summary, format version and the sha256 of
    ``dataset.npz``. Returns the final directory.
    """
    _validate(ds, "dataset to save")
    directory = Path(directory)
    if directory.exists() and not overwrite:
        raise DataError(f"{directory} already exists (pass --force to replace it)")
    directory.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".tmp-{directory.name}.", dir=directory.parent))
    try:
        arrays = tmp / ARRAYS_FILE
        with open(arrays, "wb") as f:
            np.savez_compressed(
                f,
                observations=ds.observations.astype(np.float32, copy=False),
                actions=ds.actions.astype(np.float32, copy=False),
                dones=ds.dones.astype(np.uint8, copy=False),
                offsets=ds.offsets.astype(np.int64, copy=False),
            )
            f.flush()
            os.fsync(f.fileno())
        manifest = {
            "format": FORMAT_NAME,
            "format_version": FORMAT_VERSION,
            **ds.manifest,
            "num_trajectories": ds.num_trajectories,
            "num_steps": ds.num_steps,
            "obs_dim": ds.obs_dim,
            "action_dim": ds.action_dim,
            "lengths": length_summary(ds.lengths),
            "data_sha256": sha256_file(arrays),
            "created_at": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "skimo_version": __version__,
        }
        (tmp / MANIFEST_FILE).write_text(json.dumps(manifest, indent=2) + "\n", encoding="utf-8")
        backup = None
        if directory.exists():
            backup = directory.with_name(f".old-{directory.name}-{os.getpid()}")
            os.replace(directory, backup)
        os.replace(tmp, directory)
        if backup is not None:
            shutil.rmtree(backup, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return directory


def resolve_dataset_path(dataset: str | os.PathLike[str], data_dir: str | None = None) -> Path:
    """A dataset name (``maze``) under the data root, or a path to a dataset dir / npz."""
    p = Path(dataset).expanduser()
    if p.exists():
        return p.parent if p.is_file() and p.name == ARRAYS_FILE else p
    if os.sep in str(dataset) or str(dataset).endswith(".npz"):
        raise DataError(f"dataset path {p} does not exist")
    candidate = data_root(data_dir) / str(dataset)
    if not candidate.exists():
        raise DataError(
            f"no dataset '{dataset}' under {candidate.parent} "
            f"(create it with `skimo data fetch {dataset}` or pass --data-dir)"
        )
    return candidate


FETCHABLE = ("maze", "kitchen", "calvin")  # the names `skimo data fetch` creates


def _refetch_hint(directory: Path, manifest: dict[str, Any]) -> str:
    """The command that re-creates the dataset at ``directory`` (name, and root when not default)."""
    name = directory.name
    if name not in FETCHABLE:
        env = manifest.get("env")
        env = env if env in FETCHABLE else "<maze|kitchen|calvin>"
        return f"re-create it (e.g. `skimo data fetch {env} --force`) and point at the new copy"
    root = directory.parent
    try:
        default = root.resolve() == data_root().resolve()
    except OSError:
        default = False
    where = "" if default else f" --data-dir {shlex.quote(str(root))}"
    return f"re-create it with `skimo data fetch {name} --force{where}`"


def load_dataset(
    dataset: str | os.PathLike[str], data_dir: str | None = None, *, verify: bool = True
) -> Dataset:
    """Load and validate a dataset directory (or its name under the data root).

    ``verify`` checks ``dataset.npz`` against the manifest's sha256 first.
    """
    directory = resolve_dataset_path(dataset, data_dir)
    mpath, apath = directory / MANIFEST_FILE, directory / ARRAYS_FILE
    if not mpath.is_file() or not apath.is_file():
        raise DataError(
            f"{directory} is not a skimo dataset (needs {MANIFEST_FILE} and {ARRAYS_FILE}); "
            f"{_refetch_hint(directory, {})}"
        )
    try:
        manifest = json.loads(mpath.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as e:
        raise DataError(f"{mpath}: unreadable manifest ({e}); re-create the dataset") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT_NAME:
        raise DataError(f"{mpath}: not a {FORMAT_NAME} manifest")
    if int(manifest.get("format_version", -1)) > FORMAT_VERSION:
        raise DataError(
            f"{mpath}: format version {manifest.get('format_version')} is newer than this "
            f"skimo supports ({FORMAT_VERSION}); upgrade skimo"
        )
    if verify and manifest.get("data_sha256") and sha256_file(apath) != manifest["data_sha256"]:
        raise DataError(
            f"{apath}: sha256 does not match the manifest (corrupt or modified file); "
            f"{_refetch_hint(directory, manifest)}"
        )
    try:
        with np.load(apath, allow_pickle=False) as z:
            missing = [k for k in _REQUIRED if k not in z.files]
            if missing:
                raise DataError(f"{apath}: missing arrays {missing}")
            arrays = {k: z[k] for k in _REQUIRED}
    except DataError:
        raise
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as e:
        raise DataError(f"{apath}: corrupt or truncated archive ({e})") from None
    ds = Dataset(manifest=manifest, **arrays)
    _validate(ds, str(apath))
    for key, actual in (("obs_dim", ds.obs_dim), ("action_dim", ds.action_dim)):
        if key in manifest and int(manifest[key]) != actual:
            raise DataError(f"{apath}: {key} is {actual} but the manifest says {manifest[key]}")
    return ds


def cleanup_stale_temporaries(root: Path) -> None:
    """Remove ``.tmp-*`` leftovers of interrupted writes under ``root`` (best effort)."""
    if not root.is_dir():
        return
    for p in root.glob(".tmp-*"):
        with contextlib.suppress(OSError):
            shutil.rmtree(p) if p.is_dir() else p.unlink()
