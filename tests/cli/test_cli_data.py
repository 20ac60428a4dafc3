"""`skimo data fetch|info` end to end: generate, import, offline download, bad inputs."""

from __future__ import annotations

import gzip
import json
import pickle
import time

import numpy as np
import pytest
from typer.testing import CliRunner

from skimo_cli.cli.app import app

runner = CliRunner()
pytestmark = pytest.mark.mujoco


def _official_file(path, obs_dim=4, act_dim=2, n=3):
    rng = np.random.default_rng(0)
    trajs = []
    for i in range(n):
        T = 120 + i
        trajs.append(
            {
                "obs": rng.normal(size=(T, obs_dim)).astype(np.float32),
                "actions": rng.uniform(-1, 1, (T, act_dim)).astype(np.float32),
                "dones": np.zeros(T, dtype=np.float32),
            }
        )
    with gzip.open(path, "wb") as f:
        pickle.dump(trajs, f, protocol=4)
    return path


def test_generate_then_info(tmp_path):
    root = tmp_path / "d"
    res = runner.invoke(
        app,
        [
            "data",
            "fetch",
            "maze",
            "--episodes",
            "12",
            "--seed",
            "3",
            "--data-dir",
            str(root),
            "--json",
        ],
    )
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out["status"] == "created" and out["how"] == "generate" and out["num_trajectories"] == 12
    assert out["obs_dim"] == 4 and out["action_dim"] == 2 and out["source"]["seed"] == 3
    assert 0 < out["maze_coverage"]["cells_visited"] <= out["maze_coverage"]["free_cells"] == 1182
    info = runner.invoke(app, ["data", "info", "maze", "--data-dir", str(root), "--json"])
    assert info.exit_code == 0 and json.loads(info.stdout)["data_sha256"] == out["data_sha256"]
    # the same seed gives the same bytes
    again = runner.invoke(
        app,
        [
            "data",
            "fetch",
            "maze",
            "--episodes",
            "12",
            "--seed",
            "3",
            "--data-dir",
            str(root),
            "--force",
            "--json",
        ],
    )
    assert json.loads(again.stdout)["data_sha256"] == out["data_sha256"]
    # without --force an existing dataset is kept and reported
    keep = runner.invoke(
        app, ["data", "fetch", "maze", "--episodes", "5", "--data-dir", str(root), "--json"]
    )
    assert keep.exit_code == 0 and json.loads(keep.stdout)["status"] == "exists"
    human = runner.invoke(app, ["data", "info", "maze", "--data-dir", str(root)])
    assert human.exit_code == 0 and "maze cells visited" in human.stdout


def test_import_official_file(tmp_path):
    f = _official_file(tmp_path / "maze.gz")
    res = runner.invoke(
        app,
        ["data", "fetch", "maze", "--from", str(f), "--data-dir", str(tmp_path / "d"), "--json"],
    )
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert (
        out["how"] == "file"
        and out["num_trajectories"] == 3
        and out["num_steps"] == 120 + 121 + 122
    )
    assert out["source"]["kind"] == "file" and len(out["source"]["sha256"]) == 64


def test_import_wrong_dimension_is_exit_3(tmp_path):
    f = _official_file(tmp_path / "kitchen.gz", obs_dim=30, act_dim=9)
    res = runner.invoke(
        app, ["data", "fetch", "maze", "--from", str(f), "--data-dir", str(tmp_path / "d")]
    )
    assert res.exit_code == 3 and "maze data needs 4" in res.stderr
    assert not (tmp_path / "d" / "maze").exists()


def test_import_malicious_pickle_refused(tmp_path):
    class Evil:
        def __reduce__(self):
            return (eval, ("open('pwned', 'w')",))

    f = tmp_path / "evil.gz"
    with gzip.open(f, "wb") as fh:
        pickle.dump([Evil()], fh)
    res = runner.invoke(
        app, ["data", "fetch", "maze", "--from", str(f), "--data-dir", str(tmp_path / "d")]
    )
    assert res.exit_code == 3 and "refusing to unpickle" in res.stderr
    assert not (tmp_path / "pwned").exists()


def test_official_offline_fails_fast_naming_url_and_alternatives(tmp_path):
    t0 = time.monotonic()
    res = runner.invoke(
        app, ["data", "fetch", "kitchen", "--source", "official", "--data-dir", str(tmp_path / "d")]
    )
    assert time.monotonic() - t0 < 30
    assert res.exit_code == 4
    assert "127.0.0.1:9" in res.stderr and "--from" in res.stderr and "generate" in res.stderr


def test_generate_without_a_generator_explains(tmp_path):
    res = runner.invoke(
        app, ["data", "fetch", "calvin", "--source", "generate", "--data-dir", str(tmp_path / "d")]
    )
    # a usage error (exit 2), one line, before anything is looked at or created
    assert res.exit_code == 2 and "--from PATH" in res.stderr and "--source official" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and "'calvin'" in res.stderr
    assert not (tmp_path / "d").exists()


def test_from_unrecognised_path_names_the_formats(tmp_path):
    junk = tmp_path / "junk.txt"
    junk.write_text("not a dataset")
    res = runner.invoke(
        app, ["data", "fetch", "maze", "--from", str(junk), "--data-dir", str(tmp_path / "d")]
    )
    assert res.exit_code == 3 and "junk.txt" in res.stderr and "gzip-pickle" in res.stderr
    assert not (tmp_path / "d" / "maze").exists()


@pytest.mark.parametrize(
    ("args", "code", "needle"),
    [
        (["data", "fetch", "maze", "--episodes", "0"], 2, "--episodes must be positive"),
        (["data", "fetch", "maze", "--jobs", "0"], 2, "--jobs must be positive"),
        (["data", "fetch", "maze", "--from", "x.gz", "--source", "generate"], 2, "exclusive"),
        (["data", "fetch", "maze", "--from", "/nonexistent/maze.gz"], 3, "/nonexistent/maze.gz"),
        (["data", "info", "maze"], 3, "skimo data fetch maze"),
        (["data", "info", "/nonexistent/dir/"], 3, "does not exist"),
    ],
)
def test_bad_inputs(args, code, needle, tmp_path):
    res = runner.invoke(
        app,
        [*args, "--data-dir", str(tmp_path / "empty")]
        if args[1] == "fetch" or args[2] == "maze"
        else args,
    )
    assert res.exit_code == code, res.output
    assert needle in res.stderr


def test_info_on_corrupt_dataset(tmp_path):
    root = tmp_path / "d"
    assert (
        runner.invoke(
            app, ["data", "fetch", "maze", "--episodes", "3", "--data-dir", str(root)]
        ).exit_code
        == 0
    )
    arr = root / "maze" / "dataset.npz"
    arr.write_bytes(arr.read_bytes()[:-50])
    res = runner.invoke(app, ["data", "info", "maze", "--data-dir", str(root)])
    assert res.exit_code == 3 and "sha256 does not match" in res.stderr
