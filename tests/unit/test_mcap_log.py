"""MCAP logs: topics and counts read back, metadata + attachment present, kill-survival,
flushing, the killed-file report, cutting the logs at a checkpoint."""

from __future__ import annotations

import contextlib
import shutil
import time

import numpy as np
from mcap.exceptions import EndOfFile
from mcap.reader import NonSeekingReader, make_reader
from mcap.records import Attachment, Header, Metadata
from mcap.stream_reader import StreamReader

from skimo_cli.runlog.mcap_log import (
    McapLog,
    check_mcap,
    cut_logs,
    line_strip_scene,
    next_log_path,
    read_messages,
)


def test_round_trip_topics_counts_metadata(tmp_path):
    path = tmp_path / "log.mcap"
    with McapLog(path, manifest={"seed": 3, "preset": "maze"}, config_yaml="seed: 3\n") as log:
        for i in range(50):
            log.log("/real/step", {"step": i, "state": np.arange(4.0) * i}, log_time_ns=i)
        log.scene(
            "/maze/paths",
            line_strip_scene([("real", [(0, 0), (1, 2)], (0, 0, 1, 1))], 7),
            log_time_ns=7,
        )
    report = check_mcap(path)
    assert report["ok"] and report["messages"] == 51
    assert report["topics"] == {"/real/step": 50, "/maze/paths": 1}
    msgs = list(read_messages(path))
    steps = [m for t, _s, m, _ in msgs if t == "/real/step"]
    assert steps[10]["state"] == [0.0, 10.0, 20.0, 30.0]
    scene = next(m for t, s, m, _ in msgs if s == "foxglove.SceneUpdate")
    line = scene["entities"][0]["lines"][0]
    assert line["points"][1] == {"x": 1.0, "y": 2.0, "z": 0.0}
    with open(path, "rb") as f:
        reader = make_reader(f)
        meta = list(reader.iter_metadata())
        atts = list(reader.iter_attachments())
    assert meta[0].name == "skimo.run" and meta[0].metadata["seed"] == "3"
    assert atts[0].name == "config.yaml" and atts[0].data == b"seed: 3\n"


def _as_killed(log, tmp_path, name="killed.mcap"):
    """The file as a SIGKILL would leave it now: what the writer handed to the OS, no summary."""
    copy = tmp_path / name
    shutil.copy(log.path, copy)
    return copy


def _steps(path):
    return [m["step"] for _t, _s, m, _ in read_messages(path) if "step" in m]


def test_header_manifest_and_preset_are_on_disk_at_once(tmp_path):
    log = McapLog(tmp_path / "log.mcap", manifest={"seed": 3}, config_yaml="seed: 3\n")
    copy = _as_killed(log, tmp_path)
    records = []
    with open(copy, "rb") as f, contextlib.suppress(EndOfFile):
        records.extend(StreamReader(f).records)
    assert isinstance(records[0], Header)
    assert any(isinstance(r, Metadata) and r.metadata["seed"] == "3" for r in records)
    assert any(isinstance(r, Attachment) and r.data == b"seed: 3\n" for r in records)
    report = check_mcap(copy)
    assert not report["ok"] and not report["closed"] and report["messages"] == 0
    assert "not closed cleanly" in report["problem"]
    log.close()


def test_a_log_without_messages_is_removed_on_close(tmp_path):
    path = tmp_path / "empty.mcap"
    McapLog(path, manifest={}, config_yaml="").close()
    assert not path.exists()


def test_messages_reach_the_file_within_the_flush_interval(tmp_path):
    # without a time-based flush the messages stay in the chunk in memory ...
    held = McapLog(tmp_path / "held.mcap", manifest={}, config_yaml="", flush_seconds=None)
    for i in range(5):
        held.log("/x", {"step": i}, log_time_ns=i)
    time.sleep(0.6)
    assert _steps(_as_killed(held, tmp_path, "held-copy.mcap")) == []
    held.close()
    # ... with one, every message older than the interval is in the file
    log = McapLog(tmp_path / "log.mcap", manifest={}, config_yaml="", flush_seconds=0.2)
    for i in range(5):
        log.log("/x", {"step": i}, log_time_ns=i)
    time.sleep(0.6)
    copy = _as_killed(log, tmp_path)
    assert _steps(copy) == [0, 1, 2, 3, 4]
    read = []
    with open(copy, "rb") as f, contextlib.suppress(EndOfFile):  # the mcap library's own reader
        read.extend(NonSeekingReader(f, validate_crcs=True).iter_messages(log_time_order=False))
    assert len(read) == 5  # then the end of the file, where the summary would begin
    log.close()
    assert check_mcap(log.path)["ok"]


def test_flush_every_n_messages_and_the_killed_file_report(tmp_path):
    log = McapLog(tmp_path / "log.mcap", manifest={}, config_yaml="", flush_seconds=None,
                  flush_messages=100)  # fmt: skip
    for i in range(250):
        log.log("/real/step", {"step": i, "state": np.arange(4.0)}, log_time_ns=i * 1000)
    copy = _as_killed(log, tmp_path)
    log.close()
    assert _steps(copy) == list(range(200))
    report = check_mcap(copy)
    assert not report["ok"] and not report["closed"]
    assert report["messages"] == 200 and report["topics"] == {"/real/step": 200}
    assert report["chunks"] == 2 and report["last_step"] == 199
    assert report["last_log_time_ns"] == 199_000 and report["unreadable_bytes"] == 0
    assert "200 messages recovered from 2 complete chunks" in report["problem"]
    # a kill in the middle of writing a chunk: the chunks before it are recovered
    with open(log.path, "rb") as f:
        second = make_reader(f).get_summary().chunk_indexes[1]
    at = second.chunk_start_offset + second.chunk_length // 2
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(copy.read_bytes()[:at])
    report = check_mcap(cut)
    assert report["messages"] == 100 and report["last_step"] == 99
    assert report["unreadable_bytes"] == at - second.chunk_start_offset
    assert _steps(cut) == list(range(100))
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    assert "0 bytes" in check_mcap(empty)["problem"]


def _write(path, steps, *, close=True):
    log = McapLog(path, manifest={"seed": 1}, config_yaml="a: 1\n", flush_seconds=None,
                  flush_messages=1)  # fmt: skip
    for i in steps:
        log.log("/pretrain/train", {"step": i}, log_time_ns=i)
        log.scene("/pretrain/paths", line_strip_scene([], i), log_time_ns=i)
    if close:
        log.close()
    return log


def test_cut_logs_ends_the_logs_at_the_checkpoint(tmp_path):
    logs = tmp_path / "logs"
    _write(logs / "pretrain-000.mcap", range(10))
    before = (logs / "pretrain-000.mcap").read_bytes()
    killed = _write(logs / "pretrain-001.mcap", range(10, 20), close=False)
    later = _write(logs / "pretrain-002.mcap", [], close=False)
    # the checkpoint was written after step 15 of file 001: 6 steps, 2 messages each
    cut_logs(logs, "pretrain", {"file": "pretrain-001.mcap", "messages": 12})
    killed._fh.close()
    later._fh.close()
    assert (logs / "pretrain-000.mcap").read_bytes() == before  # untouched
    assert not (logs / "pretrain-002.mcap").exists()  # started after the checkpoint
    report = check_mcap(logs / "pretrain-001.mcap")
    assert report["ok"] and report["messages"] == 12 and report["last_step"] == 15
    assert _steps(logs / "pretrain-001.mcap") == list(range(10, 16))
    with open(logs / "pretrain-001.mcap", "rb") as f:
        reader = make_reader(f)
        assert next(reader.iter_metadata()).metadata == {"seed": "1"}
        assert next(reader.iter_attachments()).data == b"a: 1\n"
    assert next_log_path(logs, "pretrain") == logs / "pretrain-002.mcap"
    # a position with no message in its file removes the file; no position changes nothing
    cut_logs(logs, "pretrain", {"file": "pretrain-001.mcap", "messages": 0})
    assert not (logs / "pretrain-001.mcap").exists()
    cut_logs(logs, "pretrain", None)
    assert (logs / "pretrain-000.mcap").read_bytes() == before
    assert next_log_path(logs, "pretrain") == logs / "pretrain-001.mcap"
    assert next_log_path(tmp_path / "none", "train") == tmp_path / "none" / "train-000.mcap"


def test_corrupt_file_reported(tmp_path):
    path = tmp_path / "c.mcap"
    with McapLog(path, manifest={}, config_yaml="") as log:
        for i in range(100):
            log.log("/x", {"step": i}, log_time_ns=i)
    raw = bytearray(path.read_bytes())
    raw[len(raw) // 3] ^= 0xFF
    path.write_bytes(bytes(raw))
    assert not check_mcap(path)["ok"]
