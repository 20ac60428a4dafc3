"""Run directories: manifest and resolved config written before any work, never reused."""

from __future__ import annotations

import datetime as dt
import json

import yaml

from skimo_cli.presets import load_preset, preset_from_dict
from skimo_cli.runlog.rundir import CONFIG, MANIFEST, create_run_dir


def test_run_dir_contents(tmp_path):
    preset = load_preset("maze", ["debug"], ["seed=3"])
    now = dt.datetime(2026, 1, 2, 3, 4, 5, tzinfo=dt.timezone.utc)
    run = create_run_dir(
        tmp_path, preset, "pretrain", seed=3, device="cpu", argv=["skimo", "pretrain"], now=now
    )
    assert run == tmp_path / "maze" / "20260102-030405-pretrain"
    manifest = json.loads((run / MANIFEST).read_text())
    assert (
        manifest["command"] == "pretrain" and manifest["seed"] == 3 and manifest["device"] == "cpu"
    )
    assert manifest["argv"] == ["skimo", "pretrain"] and manifest["overlays"] == ["debug"]
    assert manifest["versions"]["torch"] and manifest["versions"]["skimo"]
    assert "git" in manifest
    from skimo_cli.engine import native

    assert manifest["host"]["native_kernels"] == native.status()  # on, or off and why
    # the config rebuilds the identical preset
    assert preset_from_dict(yaml.safe_load((run / CONFIG).read_text())) == preset
    # same second -> a new, suffixed directory
    run2 = create_run_dir(tmp_path, preset, "pretrain", seed=3, device="cpu", now=now)
    assert run2.name == "20260102-030405-pretrain-2"
    assert not list(run.glob(".tmp-*"))
