"""Checkpoints are verified on load: flipped bytes, corrupt pickles and truncations are refused."""

from __future__ import annotations

import pickle
import struct
import zipfile

import pytest
import torch
from typer.testing import CliRunner

from skimo_cli.cli.app import app
from skimo_cli.engine.checkpoint import load_checkpoint, save_checkpoint
from skimo_cli.errors import CheckpointError

runner = CliRunner()


def _run(tmp_path, steps=(1, 2)):
    run = tmp_path / "run"
    w = torch.arange(1000, dtype=torch.float32)
    files = [
        save_checkpoint(run, {"step": s, "kind": "train", "state": {"w": w * s}}) for s in steps
    ]
    return run, files[-1]


def _member_data_offset(raw: bytes, info: zipfile.ZipInfo) -> int:
    """Where a stored member's bytes start: after its local header, name and extra field."""
    name_len, extra_len = struct.unpack(
        "<HH", raw[info.header_offset + 26 : info.header_offset + 30]
    )
    return info.header_offset + 30 + name_len + extra_len


def _flip(file, member_suffix: str, at: int = 100) -> None:
    raw = bytearray(file.read_bytes())
    with zipfile.ZipFile(file) as zf:
        info = next(i for i in zf.infolist() if i.filename.endswith(member_suffix))
    raw[_member_data_offset(bytes(raw), info) + min(at, info.file_size - 1)] ^= 0xFF
    file.write_bytes(bytes(raw))


def _rewrite_pickle(file, make_payload) -> None:
    """Replace ``data.pkl`` by ``make_payload(old)`` with a correct CRC: only the unpickler can
    refuse it."""
    with zipfile.ZipFile(file) as zf:
        members = {i.filename: zf.read(i) for i in zf.infolist()}
    with zipfile.ZipFile(file, "w", zipfile.ZIP_STORED) as zf:
        for name, data in members.items():
            zf.writestr(name, make_payload(data) if name.endswith("data.pkl") else data)


def test_intact_checkpoint_loads(tmp_path):
    run, file = _run(tmp_path)
    ck = load_checkpoint(run, kind="train")
    assert ck["path"] == str(file) and torch.equal(ck["state"]["w"], torch.arange(1000.0) * 2)


def test_a_checkpoint_gets_the_permissions_of_an_ordinary_file(tmp_path):
    import os

    old = os.umask(0o022)
    try:
        _run_dir, file = _run(tmp_path)
    finally:
        os.umask(old)
    assert file.stat().st_mode & 0o777 == 0o644  # not mkstemp's 0600


def test_flipped_tensor_bytes_are_refused_with_the_path_named(tmp_path):
    run, file = _run(tmp_path)
    _flip(file, "/data/0")
    # torch alone reads the damaged tensor without complaint: the CRC check is what refuses it
    assert not torch.equal(
        torch.load(file, weights_only=True)["state"]["w"], torch.arange(1000.0) * 2
    )
    with pytest.raises(CheckpointError) as err:
        load_checkpoint(run)
    msg = err.value.message
    assert str(file) in msg and "CRC" in msg and "data/0" in msg and "\n" not in msg
    assert "step_000000001.pt" in msg  # the previous checkpoint is offered
    res = runner.invoke(app, ["eval", str(file)])
    assert res.exit_code == 6
    assert str(file) in res.stderr and "CRC" in res.stderr
    assert "Traceback" not in res.output and len(res.stderr.strip().splitlines()) == 1


def test_flipped_pickle_bytes_are_refused(tmp_path):
    run, file = _run(tmp_path, steps=(1,))
    _flip(file, "data.pkl", at=5)
    with pytest.raises(CheckpointError, match="data.pkl fails its CRC check") as err:
        load_checkpoint(file)
    assert str(file) in err.value.message and "weights_only" not in err.value.message


class _Evil:
    def __reduce__(self):
        return (print, ("this must never run",))


@pytest.mark.parametrize(
    "payload",
    [lambda _old: pickle.dumps(_Evil(), protocol=2), lambda old: old[:40] + b"\x00garbage"],
    ids=["foreign-global", "garbage"],
)
def test_corrupt_pickle_never_mentions_weights_only(tmp_path, payload, capsys):
    run, file = _run(tmp_path, steps=(1,))
    _rewrite_pickle(file, payload)
    with pytest.raises(pickle.UnpicklingError, match="weights_only"):  # what torch would say
        torch.load(file, weights_only=True)
    with pytest.raises(CheckpointError) as err:
        load_checkpoint(file)
    msg = err.value.message
    assert str(file) in msg and "refused" in msg and "weights_only" not in msg
    res = runner.invoke(app, ["eval", str(run)])
    assert res.exit_code == 6 and str(file) in res.stderr
    assert "weights_only" not in res.output and "this must never run" not in res.output
    assert "this must never run" not in capsys.readouterr().out


def test_truncated_checkpoint_is_refused(tmp_path):
    run, file = _run(tmp_path)
    file.write_bytes(file.read_bytes()[:-300])
    with pytest.raises(CheckpointError, match="unreadable checkpoint, corrupt or truncated") as err:
        load_checkpoint(run)
    assert str(file) in err.value.message


def test_not_a_zip_is_refused(tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="unreadable checkpoint") as err:
        load_checkpoint(bad)
    assert str(bad) in err.value.message and "re-create it" in err.value.message
