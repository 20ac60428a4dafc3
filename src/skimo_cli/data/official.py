"""The official SkiMo offline datasets: download, safe loading and conversion.

The official files (``maze.gz``, ``kitchen.gz``, ``calvin.gz`` on Google Drive) are
gzip-compressed pickles of a list of dicts ``{"obs": float32 [T, d], "actions": float32 [T, a],
"dones": [T]}``. A pickle can run arbitrary code when loaded, so they are only ever read with
:class:`RestrictedUnpickler`, which admits the handful of globals NumPy arrays, dtypes and
scalars need and refuses everything else.

:func:`convert_official` applies the loading rules of algorithm.md §6.2 and returns a
:class:`~skimo_cli.data.formats.Dataset` in the project's own pickle-free format:

* skip a trajectory whose ``obs`` is shorter than its ``dones``;
* calvin keeps ``obs[:, :21]``;
* force ``dones[-1] = 1``;
* split a trajectory after every interior ``done = 1`` (each piece ends with ``done = 1``).
"""

from __future__ import annotations

import builtins
import collections
import contextlib
import gzip
import importlib
import io
import os
import pickle
import zlib
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from skimo_cli.data.download import ProgressCallback, download, gdrive_url
from skimo_cli.data.formats import Dataset, from_trajectories
from skimo_cli.errors import DataError, UsageError
from skimo_cli.fsutil import sha256_file

OFFICIAL_FILE_IDS: dict[str, str] = {
    "maze": "1GWo8Vr8Xqj7CfJs7TaDsUA6ELno4grKJ",
    "kitchen": "1Fym9prOt5Cu_I73F20cdd3lXZPhrvEsd",
    "calvin": "1g4ONf_3cNQtrZAo2uFa_t5MOopSr2DNY",
}
"""Google Drive file ids of the official SkiMo data files."""

EXPECTED_DIMS: dict[str, tuple[int, int]] = {
    "maze": (4, 2),
    "kitchen": (30, 9),
    "calvin": (21, 7),
}
"""(obs_dim, action_dim) of each environment's data after conversion."""

DEFAULT_ALTERNATIVES = "use `--from FILE` with a copy of the file, or `--source generate`"
"""What a failed download tells the user to do instead."""

TRAJECTORY_KEYS = ("obs", "actions", "dones")
_REFUSAL = "(only numpy arrays, lists, dicts and scalars are allowed)"


# --------------------------------------------------------------------------- safe unpickling


def _numpy_core_module(submodule: str) -> Any:
    """``numpy._core.<submodule>`` (NumPy >= 2), else ``numpy.core.<submodule>`` (NumPy 1.x).

    Resolved directly so that a NumPy 1.x path in a pickle never touches the deprecated
    ``numpy.core`` shim of NumPy 2.
    """
    try:
        return importlib.import_module(f"numpy._core.{submodule}")
    except ImportError:  # NumPy 1.x
        return importlib.import_module(f"numpy.core.{submodule}")


def _latin1_encode(obj: Any, encoding: str = "utf-8", errors: str = "strict") -> bytes:
    """The only use of ``_codecs.encode`` in NumPy pickles of protocol <= 2: str -> bytes.

    Pickles of protocol 0-2 written by Python 3 store ``bytes`` as ``_codecs.encode(text,
    "latin1")``; anything else (other codecs, non-str input) is refused.
    """
    if (
        not isinstance(obj, str)
        or encoding.lower().replace("-", "").replace("_", "") not in ("latin1", "iso88591")
        or errors != "strict"
    ):
        raise pickle.UnpicklingError(f"unexpected _codecs.encode call with encoding {encoding!r}")
    return obj.encode("latin-1")


def _safe_globals() -> dict[tuple[str, str], Any]:
    multiarray = _numpy_core_module("multiarray")
    numeric = _numpy_core_module("numeric")
    table: dict[tuple[str, str], Any] = {
        ("numpy", "ndarray"): np.ndarray,
        ("numpy", "dtype"): np.dtype,
        ("_codecs", "encode"): _latin1_encode,
        ("collections", "OrderedDict"): collections.OrderedDict,
    }
    for core in ("numpy.core", "numpy._core"):  # NumPy 1.x writes numpy.core, 2.x numpy._core
        table[(f"{core}.multiarray", "_reconstruct")] = multiarray._reconstruct
        table[(f"{core}.multiarray", "scalar")] = multiarray.scalar
        table[(f"{core}.numeric", "_frombuffer")] = numeric._frombuffer
    for module in ("builtins", "__builtin__"):  # protocols <= 2 spell builtins "__builtin__"
        for name in ("set", "frozenset", "complex", "bytearray"):
            table[(module, name)] = getattr(builtins, name)
    return table


class RestrictedUnpickler(pickle.Unpickler):
    """An unpickler that only rebuilds NumPy arrays, dtypes, scalars and plain containers.

    Lists, dicts, tuples, strings, numbers, bools and None need no globals at all. The globals
    admitted are exactly those NumPy's own pickles reference, in NumPy 1.x (``numpy.core``) and
    2.x (``numpy._core``) spelling, for protocols 0 to 5. Any other global -- ``os.system``,
    ``builtins.eval``, ``subprocess.Popen``, a class of some package -- raises DataError before
    anything is called.
    """

    _allowed: dict[tuple[str, str], Any] | None = None

    def __init__(self, file: Any, *, source: str = "<pickle>") -> None:
        # latin1 lets NumPy arrays pickled by Python 2 load; Python 3 pickles are unaffected.
        super().__init__(file, encoding="latin1")
        self.source = source

    def find_class(self, module: str, name: str) -> Any:
        allowed = type(self)._allowed
        if allowed is None:
            allowed = type(self)._allowed = _safe_globals()
        try:
            return allowed[(module, name)]
        except KeyError:
            shown = "builtins" if module == "__builtin__" else module  # protocol <= 2 spelling
            raise DataError(
                f"{self.source}: refusing to unpickle {shown}.{name} {_REFUSAL}"
            ) from None

    def persistent_load(self, pid: Any) -> Any:
        raise DataError(f"{self.source}: refusing to unpickle a persistent reference {_REFUSAL}")


def restricted_loads(data: bytes, *, source: str = "<pickle>") -> Any:
    """Unpickle ``data`` with :class:`RestrictedUnpickler`; every failure is a DataError."""
    try:
        return RestrictedUnpickler(io.BytesIO(data), source=source).load()
    except DataError:
        raise
    except (pickle.UnpicklingError, EOFError) as e:
        raise DataError(f"{source}: not a valid pickle ({_one_line(e)})") from None
    except Exception as e:  # NumPy rebuilding arrays from bad state: ValueError, TypeError...
        raise DataError(
            f"{source}: corrupt pickle contents ({type(e).__name__}: {_one_line(e)})"
        ) from None


# --------------------------------------------------------------------------- loading


def load_official_file(path: str | os.PathLike[str]) -> list[dict[str, np.ndarray]]:
    """Read an official SkiMo ``.gz`` file safely and check its structure.

    Returns one dict per trajectory with ``obs`` float32 [T, d], ``actions`` float32 [T, a]
    and ``dones`` uint8 [T'] (lengths are not reconciled here; that is
    :func:`convert_official`'s job). Raises DataError naming the file -- and the trajectory
    index and field where it applies -- for a missing, non-gzip, truncated or corrupt file, an
    unsafe or invalid pickle, a wrong top-level type, missing keys, non-numeric or non-finite
    values, wrong ranks or dimensions that differ between trajectories.
    """
    path = Path(path)
    if not path.is_file():
        what = "is a directory, not a file" if path.is_dir() else "does not exist"
        raise DataError(f"{path} {what} (pass the official SkiMo .gz data file)")
    try:
        with open(path, "rb") as raw:
            magic = raw.read(2)
    except OSError as e:
        raise DataError(f"{path}: cannot read it ({e.strerror or e})") from None
    if magic != b"\x1f\x8b":
        raise DataError(
            f"{path}: not a gzip file (the official SkiMo data files are gzip-compressed "
            "pickles such as maze.gz)"
        )
    try:
        with gzip.open(path, "rb") as f:
            obj = RestrictedUnpickler(f, source=str(path)).load()
            while f.read(1 << 20):  # drain to the end so gzip checks its CRC and length
                pass
    except DataError:
        raise
    except (EOFError, zlib.error, gzip.BadGzipFile) as e:
        raise DataError(
            f"{path}: truncated or corrupt gzip data ({_one_line(e)}); the file is incomplete "
            "or damaged, get a fresh copy"
        ) from None
    except pickle.UnpicklingError as e:
        raise DataError(f"{path}: not a valid pickle ({_one_line(e)})") from None
    except OSError as e:
        raise DataError(f"{path}: cannot read it ({_one_line(e)})") from None
    except Exception as e:  # NumPy rebuilding arrays from bad state: ValueError, TypeError...
        raise DataError(
            f"{path}: corrupt pickle contents ({type(e).__name__}: {_one_line(e)})"
        ) from None
    return _check_structure(obj, str(path))


def _check_structure(obj: Any, where: str) -> list[dict[str, np.ndarray]]:
    if not isinstance(obj, (list, tuple)):
        raise DataError(
            f"{where}: holds a {type(obj).__name__}, expected a list of trajectory dicts with "
            "keys obs/actions/dones"
        )
    if not obj:
        raise DataError(f"{where}: holds an empty list (no trajectories)")
    out: list[dict[str, np.ndarray]] = []
    first: tuple[int, int, int] | None = None  # (index, obs_dim, action_dim)
    for i, tr in enumerate(obj):
        if not isinstance(tr, dict):
            raise DataError(
                f"{where}: trajectory {i} is a {type(tr).__name__}, expected a dict with keys "
                "obs/actions/dones"
            )
        missing = [k for k in TRAJECTORY_KEYS if k not in tr]
        if missing:
            present = ", ".join(sorted(map(str, tr))) or "none"
            raise DataError(
                f"{where}: trajectory {i} lacks key(s) {', '.join(missing)} (has {present})"
            )
        obs = _matrix(tr["obs"], where, i, "obs")
        actions = _matrix(tr["actions"], where, i, "actions")
        dones = _flags(tr["dones"], where, i)
        if len(obs) and len(actions):
            if first is None:
                first = (i, obs.shape[1], actions.shape[1])
            else:
                j, obs_dim, act_dim = first
                if obs.shape[1] != obs_dim:
                    raise DataError(
                        f"{where}: trajectory {i} has obs dim {obs.shape[1]}, but trajectory "
                        f"{j} has {obs_dim}"
                    )
                if actions.shape[1] != act_dim:
                    raise DataError(
                        f"{where}: trajectory {i} has action dim {actions.shape[1]}, but "
                        f"trajectory {j} has {act_dim}"
                    )
        out.append({"obs": obs, "actions": actions, "dones": dones})
    return out


def _numeric_array(value: Any, where: str, i: int, key: str) -> np.ndarray:
    try:
        arr = np.asarray(value)
    except (ValueError, TypeError) as e:
        raise DataError(
            f"{where}: trajectory {i} '{key}' is not an array ({_one_line(e)})"
        ) from None
    if arr.dtype.kind not in "biuf":
        raise DataError(f"{where}: trajectory {i} '{key}' has dtype {arr.dtype}, expected numbers")
    return arr


def _matrix(value: Any, where: str, i: int, key: str) -> np.ndarray:
    """``value`` as float32 [T, dim]; an empty array of any shape becomes [0, 0]."""
    arr = _numeric_array(value, where, i, key)
    if arr.size == 0 and arr.ndim != 2:
        return np.zeros((0, 0), dtype=np.float32)
    if arr.ndim != 2:
        raise DataError(f"{where}: trajectory {i} '{key}' has shape {arr.shape}, expected [T, dim]")
    out = arr.astype(np.float32)
    if not np.isfinite(out).all():
        raise DataError(f"{where}: trajectory {i} '{key}' contains NaN or inf")
    return out


def _flags(value: Any, where: str, i: int) -> np.ndarray:
    """``dones`` as uint8 [T] (non-zero means done); [T, 1] is accepted and flattened."""
    arr = _numeric_array(value, where, i, "dones")
    if arr.ndim == 2 and arr.shape[1] == 1:
        arr = arr[:, 0]
    if arr.ndim != 1:
        raise DataError(f"{where}: trajectory {i} 'dones' has shape {arr.shape}, expected [T]")
    if arr.dtype.kind == "f" and not np.isfinite(arr).all():
        raise DataError(f"{where}: trajectory {i} 'dones' contains NaN or inf")
    return (arr != 0).astype(np.uint8)


# --------------------------------------------------------------------------- conversion


def convert_official(
    trajectories: Iterable[dict[str, Any]], env: str, *, source: dict[str, Any]
) -> Dataset:
    """Apply the §6.2 loading rules to official-format trajectories and build a Dataset.

    ``source`` describes where the data came from (``kind`` "official" or "file", ``url`` or
    ``file``, ``sha256`` of the source file) and is stored in the manifest, together with the
    env and the counts of skipped, trimmed and split trajectories. The dimensions are checked
    against :data:`EXPECTED_DIMS` for ``env``; a file of another environment is a DataError
    that says which environment it looks like.
    """
    want_obs, want_act = _expected_dims(env)
    where = str(source.get("file") or source.get("url") or f"{env} data")
    counts = {
        "input_trajectories": 0,
        "skipped_empty": 0,
        "skipped_obs_shorter_than_dones": 0,
        "skipped_actions_shorter_than_dones": 0,
        "trimmed_to_dones_length": 0,
        "forced_final_done": 0,
        "split_trajectories": 0,
        "pieces_from_splits": 0,
    }
    source_obs_dim: int | None = None
    pieces: list[dict[str, np.ndarray]] = []
    for i, tr in enumerate(trajectories):
        counts["input_trajectories"] += 1
        obs = np.asarray(tr["obs"], dtype=np.float32)
        actions = np.asarray(tr["actions"], dtype=np.float32)
        dones = (np.asarray(tr["dones"]).reshape(-1) != 0).astype(np.uint8)
        if len(obs) == 0 or len(actions) == 0 or len(dones) == 0:
            counts["skipped_empty"] += 1
            continue
        if obs.ndim != 2 or actions.ndim != 2:
            raise DataError(
                f"{where}: trajectory {i} obs/actions have shapes {obs.shape} and "
                f"{actions.shape}, expected [T, dim]"
            )
        _check_dims(obs.shape[1], actions.shape[1], env, want_obs, want_act, where, i)
        source_obs_dim = obs.shape[1] if source_obs_dim is None else source_obs_dim
        steps = len(dones)
        if len(obs) < steps:  # the official rule: such a trajectory is invalid
            counts["skipped_obs_shorter_than_dones"] += 1
            continue
        if len(actions) < steps:
            counts["skipped_actions_shorter_than_dones"] += 1
            continue
        if len(obs) > steps or len(actions) > steps:  # e.g. an extra final observation
            counts["trimmed_to_dones_length"] += 1
        obs, actions = obs[:steps, :want_obs], actions[:steps]
        if not dones[-1]:
            counts["forced_final_done"] += 1
            dones[-1] = 1
        cuts = (np.flatnonzero(dones[:-1]) + 1).tolist()
        if cuts:
            counts["split_trajectories"] += 1
            counts["pieces_from_splits"] += len(cuts) + 1
        for a, b in zip([0, *cuts], [*cuts, steps], strict=True):
            if b > a:
                pieces.append({"obs": obs[a:b], "actions": actions[a:b], "dones": dones[a:b]})
    if not pieces:
        raise DataError(
            f"{where}: no usable trajectories among {counts['input_trajectories']} "
            f"({counts['skipped_empty']} empty, {counts['skipped_obs_shorter_than_dones']} with "
            f"obs shorter than dones, {counts['skipped_actions_shorter_than_dones']} with "
            "actions shorter than dones)"
        )
    counts["output_trajectories"] = len(pieces)
    manifest = {
        "env": env,
        "source": dict(source),
        "conversion": {
            "rules": "algorithm.md 6.2 (official SkiMo loading rules)",
            "source_obs_dim": source_obs_dim,
            **counts,
        },
    }
    return from_trajectories(pieces, manifest)


def _expected_dims(env: str) -> tuple[int, int]:
    try:
        return EXPECTED_DIMS[env]
    except KeyError:
        raise UsageError(
            f"no official SkiMo data for env '{env}' (choose one of {', '.join(EXPECTED_DIMS)})"
        ) from None


def _check_dims(
    obs_dim: int, act_dim: int, env: str, want_obs: int, want_act: int, where: str, i: int
) -> None:
    """DataError unless the dims fit ``env`` (calvin: at least 21 obs dims, sliced later)."""
    obs_ok = obs_dim >= want_obs if env == "calvin" else obs_dim == want_obs
    if obs_ok and act_dim == want_act:
        return
    looks_like = [
        other
        for other, (o, a) in EXPECTED_DIMS.items()
        if other != env and a == act_dim and (obs_dim >= o if other == "calvin" else obs_dim == o)
    ]
    guess = f" (it looks like {looks_like[0]} data)" if looks_like else ""
    if not obs_ok:
        needs = f"at least {want_obs}" if env == "calvin" else str(want_obs)
        raise DataError(
            f"{where}: trajectory {i} has obs dim {obs_dim}, but {env} data needs {needs}{guess}"
        )
    raise DataError(
        f"{where}: trajectory {i} has action dim {act_dim}, but {env} data needs {want_act}{guess}"
    )


# --------------------------------------------------------------------------- entry points


def official_download_path(env: str, dest_dir: str | os.PathLike[str]) -> Path:
    """Where :func:`fetch_official` keeps the downloaded file: ``<dest_dir>/downloads/<env>.gz``."""
    _expected_dims(env)
    return Path(dest_dir) / "downloads" / f"{env}.gz"


def fetch_official(
    env: str,
    dest_dir: str | os.PathLike[str],
    *,
    force: bool = False,
    progress: ProgressCallback | None = None,
    timeout: float = 30.0,
    base_url: str | None = None,
    alternatives: str = DEFAULT_ALTERNATIVES,
) -> Dataset:
    """Download (resumably) the official file for ``env`` and convert it; the caller saves it.

    The file goes to ``<dest_dir>/downloads/<env>.gz``. An already complete download is reused
    unless ``force`` is set, in which case it and any partial ``.part`` file are deleted first.
    ``base_url`` (or ``$SKIMO_GDRIVE_BASE``) replaces the Google Drive host.
    """
    _expected_dims(env)
    file_id = OFFICIAL_FILE_IDS[env]
    url = gdrive_url(file_id, base_url=base_url)
    path = official_download_path(env, dest_dir)
    part = path.with_name(path.name + ".part")
    if force:
        for p in (path, part):
            with contextlib.suppress(FileNotFoundError):
                p.unlink()
    if path.is_file():
        digest = sha256_file(path)
    else:
        digest = download(url, path, timeout=timeout, progress=progress, alternatives=alternatives)
    try:
        trajectories = load_official_file(path)
    except DataError as e:
        raise DataError(f"{e.message} (run again with --force to download it anew)") from None
    source = {
        "kind": "official",
        "url": url,
        "file_id": file_id,
        "file": str(path),
        "sha256": digest,
    }
    return convert_official(trajectories, env, source=source)


def import_official_file(env: str, path: str | os.PathLike[str]) -> Dataset:
    """Convert a local copy of an official SkiMo file (``--from FILE``); the caller saves it.

    The manifest records the file's absolute path and sha256.
    """
    _expected_dims(env)
    path = Path(path).expanduser()
    trajectories = load_official_file(path)
    source = {"kind": "file", "file": str(path.resolve()), "sha256": sha256_file(path)}
    return convert_official(trajectories, env, source=source)


def _one_line(error: BaseException) -> str:
    return " ".join(str(error).split()) or type(error).__name__


__all__ = [
    "DEFAULT_ALTERNATIVES",
    "EXPECTED_DIMS",
    "OFFICIAL_FILE_IDS",
    "RestrictedUnpickler",
    "convert_official",
    "fetch_official",
    "import_official_file",
    "load_official_file",
    "official_download_path",
    "restricted_loads",
]
