"""`skimo data fetch kitchen --from` a Minari directory / D4RL file, then `skimo data info`."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from skimo_cli.cli.app import app
from tests.kitchen_fixtures import write_d4rl, write_minari

pytest.importorskip("h5py")
runner = CliRunner()


def _fetch(root, src, *extra):
    return runner.invoke(
        app, ["data", "fetch", "kitchen", "--from", str(src), "--data-dir", str(root), *extra]
    )


def test_fetch_minari_directory_then_info(tmp_path):
    ds_dir, _ = write_minari(tmp_path / "minari", (40, 35, 50))
    res = _fetch(tmp_path / "d", ds_dir, "--json")
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out["status"] == "created" and out["how"] == "file" and out["env"] == "kitchen"
    assert (out["num_trajectories"], out["num_steps"], out["obs_dim"], out["action_dim"]) == (
        3, 125, 30, 9,
    )  # fmt: skip
    assert out["source"]["kind"] == "minari" and len(out["source"]["sha256"]) == 64
    info = runner.invoke(
        app, ["data", "info", "kitchen", "--data-dir", str(tmp_path / "d"), "--json"]
    )
    assert info.exit_code == 0, info.output
    shown = json.loads(info.stdout)
    assert shown["data_sha256"] == out["data_sha256"] and shown["source"]["kind"] == "minari"
    # the paper's task orders are counted for imported data too (issue 25)
    seqs = shown["kitchen_subtasks"]["task_sequences"]
    assert seqs["trajectories"] == 3 and set(seqs) == {"trajectories", "kitchen", "misaligned"}
    for task in ("kitchen", "misaligned"):
        for how in ("from_start", "in_order", "credited"):
            counts = [seqs[task][how][str(k)] for k in range(1, 5)]
            assert counts == sorted(counts, reverse=True) and 0 <= counts[-1] <= counts[0] <= 3
    table = runner.invoke(app, ["data", "info", "kitchen", "--data-dir", str(tmp_path / "d")])
    assert table.exit_code == 0 and "kind=minari" in table.stdout and "30 / 9" in table.stdout
    assert "task orders" in table.stdout
    again = _fetch(tmp_path / "d", ds_dir)  # exists: kept, and said so
    assert again.exit_code == 0 and "already exists" in again.stderr


def test_fetch_d4rl_file_replaces_with_force(tmp_path):
    ds_dir, _ = write_minari(tmp_path / "minari")
    assert _fetch(tmp_path / "d", ds_dir).exit_code == 0
    path, _, _ = write_d4rl(tmp_path / "kitchen_mixed-v0.hdf5")
    res = _fetch(tmp_path / "d", path, "--force", "--json")
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out["source"]["kind"] == "d4rl-hdf5" and out["num_trajectories"] == 3
    assert out["lengths"]["min"] == 50 and out["lengths"]["max"] == 80


def test_bad_kitchen_files_exit_3_and_leave_nothing(tmp_path):
    ds_dir, _ = write_minari(tmp_path / "minari", metadata={"total_steps": 1})
    res = _fetch(tmp_path / "d", ds_dir)
    assert res.exit_code == 3 and "metadata.json says 1" in res.stderr
    errors = [line for line in res.stderr.splitlines() if line.startswith("error:")]
    assert "Traceback" not in res.output and len(errors) == 1 and "main_data.hdf5" in errors[0]
    assert not (tmp_path / "d" / "kitchen").exists()
    res = _fetch(tmp_path / "d", tmp_path / "minari")  # the Minari root, not one dataset
    assert res.exit_code == 3 and "not a recognised kitchen dataset" in res.stderr
    res = runner.invoke(
        app, ["data", "fetch", "maze", "--from", str(ds_dir), "--data-dir", str(tmp_path / "d")]
    )
    assert res.exit_code == 3 and "not a recognised maze dataset" in res.stderr
