"""skimo_cli.data.official: safe unpickling, file checks, the §6.2 conversion rules, fetch/import.

Every fixture file is a few tiny trajectories written into tmp_path; fetch_official runs
against a Drive-like server on 127.0.0.1.
"""

from __future__ import annotations

import gzip
import http.server
import io
import os
import pickle
import socket
import threading
import types
import urllib.parse
from pathlib import Path

import numpy as np
import pytest

from skimo_cli.data import download as dl
from skimo_cli.data import official as off
from skimo_cli.data.formats import load_dataset, save_dataset
from skimo_cli.errors import DataError, DownloadError, UsageError
from skimo_cli.fsutil import sha256_file


def _traj(steps: int, obs_dim: int, act_dim: int, dones=None, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    d = np.zeros(steps, dtype=np.float32) if dones is None else np.asarray(dones, np.float32)
    return {
        "obs": rng.standard_normal((steps, obs_dim)).astype(np.float32),
        "actions": rng.uniform(-1, 1, (steps, act_dim)).astype(np.float32),
        "dones": d,
    }


def _write_gz(path: Path, obj: object, protocol: int = pickle.HIGHEST_PROTOCOL) -> Path:
    path.write_bytes(gzip.compress(pickle.dumps(obj, protocol=protocol)))
    return path


class _Numpy1Pickler(pickle._Pickler):
    """Pickles NumPy 2 objects under NumPy 1.x module paths (``numpy.core.*``), as the official
    files (written with NumPy 1.x) spell them."""

    dispatch = pickle._Pickler.dispatch.copy()

    def save_global(self, obj, name=None):
        module = getattr(obj, "__module__", "") or ""
        if not module.startswith("numpy._core"):
            return super().save_global(obj, name)
        legacy = "numpy.core" + module[len("numpy._core") :]
        qualname = name or obj.__qualname__
        if self.proto >= 4:
            self.save(legacy)
            self.save(qualname)
            self.write(pickle.STACK_GLOBAL)
        else:
            self.write(pickle.GLOBAL + f"{legacy}\n{qualname}\n".encode())
        self.memoize(obj)
        return None

    dispatch[types.FunctionType] = save_global


def _numpy1_dumps(obj: object, protocol: int) -> bytes:
    buf = io.BytesIO()
    _Numpy1Pickler(buf, protocol=protocol).dump(obj)
    return buf.getvalue()


# --------------------------------------------------------------------------- safe unpickling


class _SystemPayload:
    def __init__(self, sentinel: Path) -> None:
        self.sentinel = sentinel

    def __reduce__(self):
        return (os.system, (f"touch {self.sentinel}",))


class _EvalPayload:
    def __init__(self, sentinel: Path) -> None:
        self.sentinel = sentinel

    def __reduce__(self):
        code = f"__import__('pathlib').Path({str(self.sentinel)!r}).write_text('pwned')"
        return (eval, (code,))


@pytest.mark.parametrize("payload_cls", [_SystemPayload, _EvalPayload])
@pytest.mark.parametrize("protocol", [0, 2, 4, 5])
def test_malicious_pickle_is_refused_and_never_runs(
    tmp_path: Path, payload_cls, protocol: int
) -> None:
    sentinel = tmp_path / "PWNED"
    data = [
        {"obs": np.zeros((2, 4), np.float32), "actions": payload_cls(sentinel), "dones": [0, 1]}
    ]
    path = _write_gz(tmp_path / "evil.gz", data, protocol)
    with pytest.raises(DataError) as err:
        off.load_official_file(path)
    msg = err.value.message
    assert msg.startswith(f"{path}: refusing to unpickle ")
    assert ("system" in msg) if payload_cls is _SystemPayload else ("builtins.eval" in msg)
    assert "only numpy arrays, lists, dicts and scalars are allowed" in msg
    assert not sentinel.exists()


def test_payload_inside_an_object_array_is_refused(tmp_path: Path) -> None:
    sentinel = tmp_path / "PWNED"
    arr = np.empty(1, dtype=object)
    arr[0] = _SystemPayload(sentinel)
    path = _write_gz(tmp_path / "evil.gz", [{"obs": arr, "actions": arr, "dones": arr}])
    with pytest.raises(DataError, match="refusing to unpickle"):
        off.load_official_file(path)
    assert not sentinel.exists()


@pytest.mark.parametrize(
    "global_ref",
    [
        b"subprocess\nPopen",
        b"builtins\ngetattr",
        b"numpy\nload",
        b"numpy.testing\nrun_module_suite",
    ],
)
def test_other_globals_are_refused(global_ref: bytes) -> None:
    data = b"c" + global_ref + b"\n(S'x'\ntR."
    with pytest.raises(DataError, match="refusing to unpickle"):
        off.restricted_loads(data, source="crafted")


def test_codecs_encode_is_only_latin1() -> None:
    data = b"c_codecs\nencode\n(Vabc\nVrot13\ntR."
    with pytest.raises(DataError):
        off.restricted_loads(data)
    assert off.restricted_loads(b"c_codecs\nencode\n(V\xe9\nVlatin1\ntR.") == b"\xe9"


def test_persistent_ids_are_refused() -> None:
    with pytest.raises(DataError, match="persistent reference"):
        off.restricted_loads(b"Pabc\n.")


@pytest.mark.parametrize("protocol", [0, 1, 2, 3, 4, 5])
@pytest.mark.parametrize("numpy1_paths", [False, True])
def test_legit_files_load(tmp_path: Path, protocol: int, numpy1_paths: bool) -> None:
    trajs = [
        _traj(5, 4, 2, dones=[0, 0, 0, 0, 1], seed=1),
        {
            "obs": np.arange(12, dtype=np.float64).reshape(3, 4),  # float64 is converted
            "actions": np.ones((3, 2), np.float32),
            "dones": np.array([False, False, True]),
        },
        {
            "obs": np.zeros((2, 4), np.float32),
            "actions": np.zeros((2, 2), np.float32),
            "dones": [np.float32(0.0), 1.0],
        },  # a list holding a NumPy scalar
    ]
    raw = _numpy1_dumps(trajs, protocol) if numpy1_paths else pickle.dumps(trajs, protocol)
    if numpy1_paths:
        assert b"numpy.core" in raw and b"numpy._core" not in raw
    path = tmp_path / "maze.gz"
    path.write_bytes(gzip.compress(raw))
    loaded = off.load_official_file(path)
    assert len(loaded) == 3
    np.testing.assert_array_equal(loaded[0]["obs"], trajs[0]["obs"])
    np.testing.assert_array_equal(loaded[1]["obs"], trajs[1]["obs"])
    for tr in loaded:
        assert tr["obs"].dtype == np.float32 and tr["actions"].dtype == np.float32
        assert tr["dones"].dtype == np.uint8
    assert loaded[1]["dones"].tolist() == [0, 0, 1] and loaded[2]["dones"].tolist() == [0, 1]


# --------------------------------------------------------------------------- broken files


def test_missing_file_and_directory(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="does not exist"):
        off.load_official_file(tmp_path / "nope.gz")
    with pytest.raises(DataError, match="is a directory"):
        off.load_official_file(tmp_path)


def test_not_gzip(tmp_path: Path) -> None:
    path = tmp_path / "maze.gz"
    path.write_bytes(pickle.dumps([_traj(3, 4, 2)]))  # a plain, uncompressed pickle
    with pytest.raises(DataError, match=r"maze\.gz: not a gzip file"):
        off.load_official_file(path)


@pytest.mark.parametrize("keep", [0.3, 0.7, -4])
def test_truncated_gzip(tmp_path: Path, keep: float) -> None:
    blob = gzip.compress(pickle.dumps([_traj(200, 30, 9, seed=s) for s in range(3)]))
    cut = int(len(blob) * keep) if keep > 0 else len(blob) + int(keep)  # -4: trailer damaged
    path = tmp_path / "kitchen.gz"
    path.write_bytes(blob[:cut])
    with pytest.raises(DataError) as err:
        off.load_official_file(path)
    assert str(path) in err.value.message and "truncated or corrupt" in err.value.message


def test_corrupt_crc(tmp_path: Path) -> None:
    blob = bytearray(gzip.compress(pickle.dumps([_traj(4, 4, 2)])))
    blob[-6] ^= 0xFF  # inside the CRC32 trailer
    path = tmp_path / "maze.gz"
    path.write_bytes(bytes(blob))
    with pytest.raises(DataError, match="truncated or corrupt"):
        off.load_official_file(path)


def test_gzip_of_garbage_is_not_a_pickle(tmp_path: Path) -> None:
    path = tmp_path / "maze.gz"
    path.write_bytes(gzip.compress(b"definitely not a pickle"))
    with pytest.raises(DataError, match=r"maze\.gz: "):
        off.load_official_file(path)


@pytest.mark.parametrize(
    ("obj", "message"),
    [
        ({"obs": 1}, "holds a dict, expected a list of trajectory dicts"),
        ([], "empty list"),
        ([_traj(2, 4, 2), 7], "trajectory 1 is a int"),
        (
            [{"obs": np.zeros((2, 4)), "actions": np.zeros((2, 2))}],
            "trajectory 0 lacks key(s) dones",
        ),
        (
            [{"obs": np.zeros(4), "actions": np.zeros((4, 2)), "dones": np.zeros(4)}],
            "trajectory 0 'obs' has shape (4,), expected [T, dim]",
        ),
        (
            [{"obs": np.array([["a"] * 4] * 2), "actions": np.zeros((2, 2)), "dones": [0, 1]}],
            "trajectory 0 'obs' has dtype <U1, expected numbers",
        ),
        (
            [{"obs": np.full((2, 4), np.nan), "actions": np.zeros((2, 2)), "dones": [0, 1]}],
            "trajectory 0 'obs' contains NaN or inf",
        ),
        (
            [{"obs": np.zeros((2, 4)), "actions": np.zeros((2, 2)), "dones": np.zeros((2, 2))}],
            "trajectory 0 'dones' has shape (2, 2), expected [T]",
        ),
        ([_traj(3, 4, 2), _traj(3, 5, 2)], "trajectory 1 has obs dim 5, but trajectory 0 has 4"),
        ([_traj(3, 4, 2), _traj(3, 4, 3)], "trajectory 1 has action dim 3, but trajectory 0 has 2"),
    ],
)
def test_wrong_structure(tmp_path: Path, obj: object, message: str) -> None:
    path = _write_gz(tmp_path / "maze.gz", obj)
    with pytest.raises(DataError) as err:
        off.load_official_file(path)
    assert err.value.message.startswith(f"{path}: ")
    assert message in err.value.message


# --------------------------------------------------------------------------- conversion rules


SOURCE = {"kind": "file", "file": "/data/x.gz", "sha256": "ab" * 32}


def test_convert_applies_the_rules_and_counts() -> None:
    trajs = [
        _traj(6, 4, 2, dones=[0, 1, 0, 0, 1, 0], seed=0),  # split -> 2 + 3 + 1, last forced
        {**_traj(3, 4, 2), "dones": np.zeros(5)},  # obs shorter than dones: skipped
        _traj(4, 4, 2, dones=[0, 0, 0, 1], seed=2),  # untouched
        _traj(3, 4, 2, dones=[1, 1, 0], seed=3),  # consecutive dones -> 1 + 1 + 1
    ]
    before = [t["dones"].copy() for t in trajs]
    ds = off.convert_official(trajs, "maze", source=SOURCE)
    assert ds.lengths.tolist() == [2, 3, 1, 4, 1, 1, 1]
    for i in range(ds.num_trajectories):
        d = ds.trajectory(i)["dones"]
        assert d[-1] == 1 and not d[:-1].any()
    np.testing.assert_array_equal(ds.observations[:6], trajs[0]["obs"])
    np.testing.assert_array_equal(ds.actions[6:10], trajs[2]["actions"])
    for t, b in zip(trajs, before, strict=True):
        np.testing.assert_array_equal(t["dones"], b)  # inputs not mutated
    conv = ds.manifest["conversion"]
    assert conv["input_trajectories"] == 4 and conv["output_trajectories"] == 7
    assert conv["skipped_obs_shorter_than_dones"] == 1
    assert conv["split_trajectories"] == 2 and conv["pieces_from_splits"] == 6
    assert conv["forced_final_done"] == 2
    assert ds.manifest["env"] == "maze" and ds.manifest["source"] == SOURCE


def test_convert_calvin_keeps_21_dims() -> None:
    tr = _traj(5, 24, 7)
    ds = off.convert_official([tr], "calvin", source=SOURCE)
    assert ds.obs_dim == 21 and ds.action_dim == 7
    np.testing.assert_array_equal(ds.observations, tr["obs"][:, :21])
    assert ds.manifest["conversion"]["source_obs_dim"] == 24
    assert ds.dones.tolist() == [0, 0, 0, 0, 1]


def test_convert_trims_an_extra_final_observation() -> None:
    tr = _traj(5, 30, 9)
    tr["actions"], tr["dones"] = tr["actions"][:4], tr["dones"][:4]
    ds = off.convert_official([tr], "kitchen", source=SOURCE)
    assert ds.num_steps == 4
    np.testing.assert_array_equal(ds.observations, tr["obs"][:4])
    assert ds.manifest["conversion"]["trimmed_to_dones_length"] == 1


def test_convert_skips_short_actions_and_empty() -> None:
    short_actions = {**_traj(5, 4, 2), "actions": np.zeros((3, 2), np.float32)}
    empty = {"obs": np.zeros((0, 0)), "actions": np.zeros((0, 0)), "dones": np.zeros(0)}
    ds = off.convert_official([short_actions, empty, _traj(2, 4, 2)], "maze", source=SOURCE)
    conv = ds.manifest["conversion"]
    assert conv["skipped_actions_shorter_than_dones"] == 1 and conv["skipped_empty"] == 1
    assert ds.num_trajectories == 1


@pytest.mark.parametrize(
    ("env", "traj", "message"),
    [
        ("maze", _traj(3, 30, 9), "has obs dim 30, but maze data needs 4 (it looks like kitchen"),
        ("kitchen", _traj(3, 4, 2), "has obs dim 4, but kitchen data needs 30 (it looks like maze"),
        ("calvin", _traj(3, 15, 7), "has obs dim 15, but calvin data needs at least 21"),
        ("kitchen", _traj(3, 30, 7), "has action dim 7, but kitchen data needs 9"),
        ("kitchen", _traj(3, 60, 9), "has obs dim 60, but kitchen data needs 30"),
    ],
)
def test_convert_wrong_dims(env: str, traj: dict, message: str) -> None:
    with pytest.raises(DataError) as err:
        off.convert_official([traj], env, source=SOURCE)
    assert err.value.message.startswith("/data/x.gz: trajectory 0 ")
    assert message in err.value.message


def test_convert_nothing_usable_and_unknown_env() -> None:
    with pytest.raises(DataError, match="no usable trajectories among 1"):
        off.convert_official([{**_traj(2, 4, 2), "dones": np.zeros(3)}], "maze", source=SOURCE)
    with pytest.raises(UsageError, match="choose one of maze, kitchen, calvin"):
        off.convert_official([_traj(2, 4, 2)], "antmaze", source=SOURCE)


# --------------------------------------------------------------------------- import / fetch


def test_import_official_file_round_trips_through_the_dataset_format(tmp_path: Path) -> None:
    path = _write_gz(
        tmp_path / "copy of kitchen.gz",
        [_traj(7, 30, 9, dones=[0, 0, 1, 0, 0, 0, 0], seed=s) for s in range(3)],
        protocol=2,
    )
    ds = off.import_official_file("kitchen", path)
    assert ds.manifest["source"] == {
        "kind": "file",
        "file": str(path.resolve()),
        "sha256": sha256_file(path),
    }
    assert ds.num_trajectories == 6 and ds.lengths.tolist() == [3, 4] * 3
    saved = load_dataset(save_dataset(ds, tmp_path / "data" / "kitchen"))
    assert saved.manifest["env"] == "kitchen" and saved.obs_dim == 30
    np.testing.assert_array_equal(saved.observations, ds.observations)


def test_import_wrong_env_file(tmp_path: Path) -> None:
    path = _write_gz(tmp_path / "kitchen.gz", [_traj(3, 30, 9)])
    with pytest.raises(DataError, match=r"kitchen\.gz: trajectory 0 has obs dim 30, but maze"):
        off.import_official_file("maze", path)


class _DriveHandler(http.server.BaseHTTPRequestHandler):
    """Serves ``/download?id=<id>``: Drive's confirmation form first, then the file."""

    def log_message(self, format: str, *args: object) -> None:
        pass

    def do_GET(self) -> None:
        query = dict(urllib.parse.parse_qsl(urllib.parse.urlsplit(self.path).query))
        self.server.requests.append(query)
        data = self.server.files.get(query.get("id", ""))
        if data is None:
            self.send_error(404)
            return
        if query.get("confirm") == "t":
            body, ctype = data, "application/octet-stream"
        else:
            body = (
                '<html><form id="download-form" action="/download" method="get">'
                f'<input type="hidden" name="id" value="{query["id"]}">'
                '<input type="hidden" name="export" value="download">'
                '<input type="hidden" name="confirm" value="t">'
                '<input type="hidden" name="uuid" value="u-1"></form></html>'
            ).encode()
            ctype = "text/html; charset=utf-8"
        self.send_response(200)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)


@pytest.fixture()
def drive(monkeypatch: pytest.MonkeyPatch, tmp_path: Path):
    """A Drive stand-in on 127.0.0.1 holding a small official-format maze file."""
    for var in ("http_proxy", "HTTP_PROXY", "all_proxy", "ALL_PROXY"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("no_proxy", "127.0.0.1,localhost")
    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _DriveHandler)
    srv.daemon_threads = True
    srv.requests = []
    blob = gzip.compress(
        pickle.dumps([_traj(6, 4, 2, dones=[0, 0, 0, 0, 0, 1], seed=s) for s in range(4)], 4)
    )
    srv.files = {off.OFFICIAL_FILE_IDS["maze"]: blob}
    srv.blob = blob
    monkeypatch.setenv(dl.GDRIVE_BASE_ENV, f"http://127.0.0.1:{srv.server_address[1]}")
    thread = threading.Thread(target=srv.serve_forever, args=(0.05,), daemon=True)
    thread.start()
    try:
        yield srv
    finally:
        srv.shutdown()
        srv.server_close()
        thread.join(timeout=5)


def test_fetch_official_downloads_converts_and_reuses(drive, tmp_path: Path) -> None:
    calls: list[tuple[int, int | None]] = []
    ds = off.fetch_official("maze", tmp_path, progress=lambda d, t: calls.append((d, t)))
    path = tmp_path / "downloads" / "maze.gz"
    assert path.read_bytes() == drive.blob and not path.with_name("maze.gz.part").exists()
    assert ds.num_trajectories == 4 and ds.obs_dim == 4 and ds.action_dim == 2
    src = ds.manifest["source"]
    assert src["kind"] == "official" and src["file_id"] == off.OFFICIAL_FILE_IDS["maze"]
    assert src["url"] == dl.gdrive_url(off.OFFICIAL_FILE_IDS["maze"])
    assert src["sha256"] == sha256_file(path) and src["file"] == str(path)
    assert len(drive.requests) == 2 and drive.requests[1]["confirm"] == "t"
    assert calls[-1] == (len(drive.blob), len(drive.blob))

    again = off.fetch_official("maze", tmp_path)  # a complete download is reused, no network
    assert len(drive.requests) == 2 and again.manifest["source"]["sha256"] == src["sha256"]

    off.fetch_official("maze", tmp_path, force=True)
    assert len(drive.requests) == 4


def test_fetch_official_corrupt_download_suggests_force(drive, tmp_path: Path) -> None:
    path = tmp_path / "downloads" / "maze.gz"
    path.parent.mkdir()
    path.write_bytes(drive.blob[:20])
    with pytest.raises(DataError, match=r"truncated or corrupt.*--force"):
        off.fetch_official("maze", tmp_path)
    assert off.fetch_official("maze", tmp_path, force=True).num_trajectories == 4


def test_fetch_official_offline_names_url_and_alternatives(monkeypatch, tmp_path: Path) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    monkeypatch.setenv(dl.GDRIVE_BASE_ENV, f"http://127.0.0.1:{port}")
    with pytest.raises(DownloadError) as err:
        off.fetch_official("calvin", tmp_path, timeout=5)
    msg = err.value.message
    assert off.OFFICIAL_FILE_IDS["calvin"] in msg and off.DEFAULT_ALTERNATIVES in msg
    assert not (tmp_path / "downloads" / "calvin.gz").exists()


def test_fetch_official_unknown_env(tmp_path: Path) -> None:
    with pytest.raises(UsageError, match="no official SkiMo data for env 'hopper'"):
        off.fetch_official("hopper", tmp_path)
