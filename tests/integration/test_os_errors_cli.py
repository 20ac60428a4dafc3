"""Read-only and full disks at the CLI: one-line errors, exit 7, nothing half-written; eval --out.

Where the machine allows (root, ``mount``), real tmpfs mounts are used (a read-only one, a
64 KiB one that fills); everywhere the same failures are also injected as the OS reports them.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from skimo_cli.cli.app import app
from skimo_cli.engine.loops import evaluate as eval_loop

from .test_pretrain_loop import TINY, _fake_maze_data
from .test_train_loop import RL_TINY

runner = CliRunner()


@contextlib.contextmanager
def _tmpfs(path: Path, *, size_kb: int, read_only: bool = False):
    """A small tmpfs at ``path`` (skips the test where mounting is not allowed)."""
    if os.name != "posix" or os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("mounting a tmpfs needs root and mount(8)")
    path.mkdir(parents=True)
    opts = f"size={size_kb}k" + (",ro" if read_only else "")
    res = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(path)], capture_output=True, text=True
    )
    if res.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {res.stderr.strip()}")
    try:
        yield path
    finally:
        if subprocess.run(["umount", str(path)], capture_output=True).returncode != 0:
            subprocess.run(["umount", "-l", str(path)], capture_output=True)


def _refuse_mkdir_under(monkeypatch, root: Path, code: int) -> None:
    """Make every ``mkdir`` below ``root`` fail with ``code``, as a read-only disk would."""
    real = Path.mkdir

    def mkdir(self, *args, **kwargs):
        if self == root or root in self.parents:
            raise OSError(code, os.strerror(code), str(self))
        return real(self, *args, **kwargs)

    monkeypatch.setattr(Path, "mkdir", mkdir)


@contextlib.contextmanager
def _read_only_dir(how: str, path: Path, monkeypatch):
    if how == "tmpfs":
        with _tmpfs(path, size_kb=1024, read_only=True):
            yield path
    else:
        path.mkdir(parents=True)
        _refuse_mkdir_under(monkeypatch, path, errno.EROFS)
        yield path


def _one_error_line(res) -> str:
    assert "Traceback" not in res.output, res.output
    errors = [ln for ln in res.stderr.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1, res.stderr
    return errors[0]


@pytest.fixture
def data_root(tmp_path):
    _fake_maze_data(tmp_path / "data")
    return tmp_path / "data"


def _pretrain(data_root, runs, *extra):
    args = [
        "pretrain",
        *TINY,
        "--steps",
        "8",
        "--data-dir",
        str(data_root),
        "--runs-dir",
        str(runs),
    ]
    return runner.invoke(app, [*args, *extra])


@pytest.mark.parametrize("how", ["tmpfs", "injected"])
def test_read_only_runs_dir_is_one_line(tmp_path, data_root, monkeypatch, how):
    with _read_only_dir(how, tmp_path / "ro", monkeypatch) as ro:
        res = _pretrain(data_root, ro / "runs")
        assert res.exit_code == 7, res.output
        line = _one_error_line(res)
        assert str(ro / "runs") in line and "read-only file system (EROFS)" in line
        assert "--runs-dir DIR or SKIMO_RUNS_DIR" in line


def test_full_disk_is_one_line_tmpfs(tmp_path, data_root):
    with _tmpfs(tmp_path / "small", size_kb=64) as small:
        res = _pretrain(data_root, small / "runs")
        assert res.exit_code == 7, res.output
        line = _one_error_line(res)
        assert "no space left on the device (ENOSPC)" in line and str(small) in line
        assert "free some space there or write elsewhere (--runs-dir" in line
        leftovers = [p for p in small.rglob(".tmp-*")]
        assert leftovers == []  # nothing half-written under a temporary name either


def test_full_disk_injected_names_the_checkpoint(tmp_path, data_root, monkeypatch):
    real_save = torch.save

    def full_save(obj, f, *args, **kwargs):
        if isinstance(obj, dict) and obj.get("format") == "skimo-checkpoint":
            f.write(b"PK\x03\x04partial")
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))  # a write names no file
        return real_save(obj, f, *args, **kwargs)

    monkeypatch.setattr(torch, "save", full_save)
    res = _pretrain(data_root, tmp_path / "runs")
    assert res.exit_code == 7, res.output
    line = _one_error_line(res)
    assert "checkpoints/step_000000004.pt: no space left on the device (ENOSPC)" in line
    (ckdir,) = (tmp_path / "runs").rglob("checkpoints")
    assert list(ckdir.iterdir()) == []  # no partial checkpoint, no temporary, no latest


# ------------------------------------------------------------------------------------- eval


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("trained")
    _fake_maze_data(root / "data")
    pre = runner.invoke(app, ["pretrain", *TINY, "--steps", "4", "--data-dir", str(root / "data"),
                              "--runs-dir", str(root / "runs"), "--json"])  # fmt: skip
    assert pre.exit_code == 0, pre.output
    args = ["train", "--preset", "maze", "--preset", "debug", *TINY[4:], *RL_TINY,
            "--set", "rl.total_steps=200", "--pretrained", json.loads(pre.stdout)["run"],
            "--runs-dir", str(root / "runs"), "--json"]  # fmt: skip
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    return Path(json.loads(res.stdout)["runs"][0]["run"])


@pytest.mark.mujoco
def test_eval_out_puts_results_under_the_given_folder(tmp_path, trained):
    out = tmp_path / "evals"
    reports = []
    for _ in range(2):  # the same second twice: two folders, nothing overwritten
        res = runner.invoke(app, ["eval", str(trained), "-n", "1", "--out", str(out), "--json"])
        assert res.exit_code == 0, res.output
        reports.append(json.loads(res.stdout))
    dirs = [Path(r["out_dir"]) for r in reports]
    assert dirs[0] != dirs[1] and all(d.parent == out for d in dirs)
    assert all((d / "eval.json").is_file() for d in dirs)
    assert not (trained / "eval").exists()


@pytest.mark.mujoco
@pytest.mark.parametrize("how", ["tmpfs", "injected"])
def test_unwritable_eval_out_is_one_line(tmp_path, trained, monkeypatch, how):
    with _read_only_dir(how, tmp_path / "ro", monkeypatch) as ro:
        res = runner.invoke(app, ["eval", str(trained), "-n", "1", "--out", str(ro / "evals")])
        assert res.exit_code == 7, res.output
        line = _one_error_line(res)
        assert str(ro / "evals") in line and "read-only file system" in line
        assert "write elsewhere (--out DIR)" in line


@pytest.mark.mujoco
def test_failed_eval_removes_its_empty_folder(tmp_path, trained, monkeypatch):
    def full(*_args, **_kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(eval_loop, "run_episodes", full)
    before = set((trained / "eval").iterdir()) if (trained / "eval").exists() else set()
    res = runner.invoke(app, ["eval", str(trained), "-n", "1"])
    assert res.exit_code == 7, res.output
    line = _one_error_line(res)
    assert f"{trained / 'eval'}/" in line and "no space left" in line and "--out DIR" in line
    after = set((trained / "eval").iterdir()) if (trained / "eval").exists() else set()
    assert after == before  # the failed evaluation's eval/<time>/ is gone again
