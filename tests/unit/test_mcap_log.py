"""MCAP logs: topics and counts read back, metadata + attachment present, kill-survival."""

from __future__ import annotations

import shutil

import numpy as np
from mcap.reader import make_reader

from skimo_cli.runlog.mcap_log import McapLog, check_mcap, line_strip_scene, read_messages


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


def test_killed_file_keeps_complete_chunks(tmp_path):
    path = tmp_path / "killed.mcap"
    log = McapLog(path, manifest={}, config_yaml="", chunk_size=4096)
    for i in range(3000):
        log.log("/real/step", {"step": i, "state": np.arange(4.0)}, log_time_ns=i)
    log._fh.flush()
    copy = tmp_path / "copy.mcap"  # the file as a SIGKILL would leave it: no summary
    shutil.copy(path, copy)
    log.close()
    report = check_mcap(copy)
    assert not report["ok"] and report["problem"]
    recovered = list(read_messages(copy))
    assert 2500 < len(recovered) < 3000
    assert [m["step"] for _t, _s, m, _ in recovered] == list(range(len(recovered)))


def test_corrupt_file_reported(tmp_path):
    path = tmp_path / "c.mcap"
    with McapLog(path, manifest={}, config_yaml="") as log:
        for i in range(100):
            log.log("/x", {"step": i}, log_time_ns=i)
    raw = bytearray(path.read_bytes())
    raw[len(raw) // 3] ^= 0xFF
    path.write_bytes(bytes(raw))
    assert not check_mcap(path)["ok"]
