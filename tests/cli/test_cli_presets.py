"""The CLI end to end: presets commands, exit codes, JSON output, a torch-free --help."""

from __future__ import annotations

import json
import subprocess
import sys

from typer.testing import CliRunner

from skimo_cli.cli.app import app

runner = CliRunner()


def test_help_lists_only_built_groups():
    res = runner.invoke(app, ["--help"])
    assert res.exit_code == 0
    assert "data" in res.stdout and "presets" in res.stdout


def test_help_does_not_import_heavy_modules():
    code = (
        "import sys; from skimo_cli.cli.app import app; from typer.testing import CliRunner; "
        "r = CliRunner().invoke(app, ['--help']); assert r.exit_code == 0; "
        "heavy = [m for m in ('torch', 'gymnasium', 'mujoco', 'mcap', 'numpy') if m in sys.modules]; "
        "print(','.join(heavy))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""


def test_presets_list_json():
    res = runner.invoke(app, ["presets", "list", "--json"])
    assert res.exit_code == 0
    data = json.loads(res.stdout)
    assert [e["name"] for e in data["presets"]] == [
        "calvin",
        "kitchen",
        "maze",
        "misaligned_kitchen",
        "pendulum",
    ]


def test_presets_show_json_with_overlay_and_set():
    res = runner.invoke(
        app,
        ["presets", "show", "maze", "--preset", "official", "--set", "rl.batch_size=64", "--json"],
    )
    assert res.exit_code == 0, res.output
    data = json.loads(res.stdout)
    assert data["rl"]["batch_size"] == 64 and data["cem"]["init_std"] == 2.0
    assert data["overlays"] == ["official"] and data["model"]["hidden_dim"] == 128


def test_presets_show_yaml():
    res = runner.invoke(app, ["presets", "show", "calvin"])
    assert res.exit_code == 0 and "hidden_dim: 256" in res.stdout


def test_invalid_preset_exits_2_one_line_per_problem():
    res = runner.invoke(
        app, ["presets", "show", "maze", "--set", "rl.batch_size=0", "--set", "cem.num_elites=9999"]
    )
    assert res.exit_code == 2
    lines = [line for line in res.stderr.splitlines() if line.startswith("error:")]
    assert len(lines) == 2
    assert (
        "rl.batch_size" in res.stderr
        and "(got 0)" in res.stderr
        and "num_elites (9999)" in res.stderr
    )


def test_validate(tmp_path):
    ok = runner.invoke(app, ["presets", "validate", "presets/maze.yaml"])
    assert ok.exit_code == 0 and "valid" in ok.stdout
    bad = tmp_path / "bad.yaml"
    bad.write_text("overlay: true\nrl: {gamma: 3}\n")
    res = runner.invoke(app, ["presets", "validate", str(bad)])
    assert res.exit_code == 2 and "rl.gamma" in res.stderr
    missing = runner.invoke(app, ["presets", "validate", str(tmp_path / "nope.yaml")])
    assert missing.exit_code == 2 and "does not exist" in missing.stderr


def test_unknown_preset_name():
    res = runner.invoke(app, ["presets", "show", "mazee"])
    assert res.exit_code == 2 and "unknown preset 'mazee'" in res.stderr
