"""OS errors become one-line errors: what happened, which file, what to do; files are named."""

from __future__ import annotations

import errno
import os

import pytest
import torch

from skimo_cli import fsutil
from skimo_cli.engine.checkpoint import checkpoint_dir, save_checkpoint
from skimo_cli.errors import DownloadError, FileSystemError, from_os_error


@pytest.mark.parametrize(
    ("code", "what", "fix"),
    [
        (errno.ENOSPC, "no space left on the device (ENOSPC)", "free some space there or write"),
        (errno.EROFS, "read-only file system (EROFS)", "write elsewhere (--runs-dir DIR)"),
        (errno.EACCES, "permission denied (EACCES)", "check its permissions or write elsewhere"),
        (errno.EDQUOT, "disk quota exceeded (EDQUOT)", "free some space there"),
    ],
)
def test_os_error_message_names_what_where_and_fix(code, what, fix):
    err = from_os_error(
        OSError(code, os.strerror(code), "/x/runs/maze"), elsewhere="--runs-dir DIR"
    )
    assert isinstance(err, FileSystemError) and err.exit_code == 7
    assert err.message.startswith(f"/x/runs/maze: {what}; ")
    assert fix in err.message and "\n" not in err.message


def test_os_error_without_a_file_name_says_where_it_was_writing():
    err = from_os_error(OSError(errno.ENOSPC, "No space left on device"), where="/mnt/runs")
    assert err.message.startswith("writing under /mnt/runs: no space left on the device")
    assert "write somewhere else" in err.message  # no option to name: generic advice
    bare = from_os_error(OSError(errno.EIO, "Input/output error"))
    assert "did not name the file" in bare.message and "check the disk" in bare.message
    odd = from_os_error(OSError(errno.ELOOP, os.strerror(errno.ELOOP), "/a"))
    assert odd.message.startswith("/a: ") and "(ELOOP)" in odd.message


def test_rename_errors_name_both_paths():
    e = OSError(errno.EXDEV, os.strerror(errno.EXDEV), "/a/x", None, "/b/x")
    assert from_os_error(e).message.startswith("/a/x -> /b/x: ")


def test_network_errors_are_download_errors():
    err = from_os_error(ConnectionRefusedError(errno.ECONNREFUSED, "Connection refused"))
    assert isinstance(err, DownloadError) and err.exit_code == 4
    assert "check the connection" in err.message


def test_atomic_write_names_the_file_when_the_disk_fills(tmp_path, monkeypatch):
    def full(_fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))  # as a real write/fsync: no name

    monkeypatch.setattr(fsutil.os, "fsync", full)
    target = tmp_path / "manifest.json"
    with pytest.raises(OSError) as err:
        fsutil.atomic_write_json(target, {"a": 1})
    assert err.value.errno == errno.ENOSPC and err.value.filename == str(target)
    assert list(tmp_path.iterdir()) == []  # no temporary left, nothing under the final name


def test_atomic_write_names_the_final_file_not_its_temporary(tmp_path, monkeypatch):
    def refuse(*_a, **_k):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(tmp_path / ".tmp-x.json.abc"))

    monkeypatch.setattr(fsutil.tempfile, "mkstemp", refuse)
    with pytest.raises(OSError) as err:
        fsutil.atomic_write_text(tmp_path / "x.json", "{}")
    assert err.value.filename == str(tmp_path / "x.json")


def test_checkpoint_save_on_a_full_disk_names_the_checkpoint(tmp_path, monkeypatch):
    run = tmp_path / "run"
    save_checkpoint(run, {"step": 1, "kind": "train", "state": {}})

    def full_save(_obj, f):
        f.write(b"PK\x03\x04partial")
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(torch, "save", full_save)
    with pytest.raises(OSError) as err:
        save_checkpoint(run, {"step": 2, "kind": "train", "state": {}})
    assert err.value.filename == str(checkpoint_dir(run) / "step_000000002.pt")
    names = sorted(p.name for p in checkpoint_dir(run).iterdir())
    assert names == ["latest", "step_000000001.pt"]  # no temporary, latest untouched
    assert (checkpoint_dir(run) / "latest").read_text().strip() == "step_000000001.pt"
