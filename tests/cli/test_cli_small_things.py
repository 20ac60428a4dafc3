"""Issue 16 item 10: help texts, early argument errors (before torch loads), flags without
``<bool>``, empty sweep values, the pre-training pick and its mismatch message."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import textwrap

import pytest
import typer
import yaml
from typer.testing import CliRunner

from skimo_cli import api
from skimo_cli.cli.app import app
from skimo_cli.errors import CheckpointError
from skimo_cli.presets import load_preset, preset_to_dict
from skimo_cli.presets.compare import mismatch_message, pretrained_mismatch

runner = CliRunner()


def _help(args: list[str]) -> str:
    res = runner.invoke(app, [*args, "--help"], env={"COLUMNS": "120"})
    assert res.exit_code == 0, res.output
    return res.output


def _command_paths() -> list[list[str]]:
    """Every command and group of the app, as argument lists."""
    root = typer.main.get_command(app)
    paths: list[list[str]] = []

    def walk(cmd: object, path: list[str]) -> None:
        paths.append(path)
        for name, sub in getattr(cmd, "commands", {}).items():
            walk(sub, [*path, name])

    walk(root, [])
    return paths


def test_flags_show_no_bool_type_in_any_help():
    paths = _command_paths()
    assert ["pretrain"] in paths and ["data", "fetch"] in paths and len(paths) > 10
    for path in paths:
        text = _help(path)
        assert "<bool>" not in text, f"skimo {' '.join(path)} --help shows <bool>"
    pretrain = _help(["pretrain"])
    assert re.search(r"--json\s+Print", pretrain)  # the flag, then its help: no type between
    assert re.search(r"--steps\s+<int>", pretrain)  # options taking a value keep their type


def test_ablate_help_says_a_base_preset_is_required_and_what_steps_covers():
    text = " ".join(_help(["ablate"]).split())
    assert "Required: the base preset" in text
    assert "give --pretrain-steps too" in text.replace("│ ", "")


def test_ablate_without_a_preset_is_a_one_line_error():
    res = runner.invoke(app, ["ablate", "--param", "N", "--values", "1,3", "--dry-run"])
    assert res.exit_code == 2
    assert res.stderr.strip().splitlines() == [
        "error: skimo ablate needs a base preset: --preset maze|kitchen|misaligned_kitchen|"
        "calvin (then overlays: --preset debug ...)"
    ]


@pytest.mark.parametrize(
    ("values", "where"),
    [("1,,5", "value 2 of 3"), (",3", "value 1 of 2"), ("1,3,", "value 3 of 3")],
)
def test_empty_sweep_values_are_refused_naming_the_position(tmp_path, values, where):
    res = runner.invoke(
        app,
        ["ablate", "--preset", "maze", "--param", "N", "--values", values, "--dry-run",
         "--runs-dir", str(tmp_path / "runs")],
    )  # fmt: skip
    assert res.exit_code == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and f"--values '{values}': {where} is empty" in lines[0]
    assert not (tmp_path / "runs").exists()


def test_empty_variant_is_refused_too():
    res = runner.invoke(app, ["ablate", "--preset", "maze", "--variant", "skimo,,no-cem"])
    assert res.exit_code == 2 and "--variant 'skimo,,no-cem': value 2 of 3 is empty" in res.stderr


def test_ablate_steps_without_pretrain_steps_says_what_the_pretraining_runs(tmp_path):
    from tests.integration.test_pretrain_loop import _fake_maze_data

    _fake_maze_data(tmp_path / "data")
    common = ["ablate", "--preset", "maze", "--param", "N", "--values", "1,3", "--dry-run",
              "--data-dir", str(tmp_path / "data"), "--runs-dir", str(tmp_path / "runs")]  # fmt: skip
    res = runner.invoke(app, [*common, "--steps", "100"])
    assert res.exit_code == 0, res.output
    note = " ".join(res.stderr.split())
    assert "--steps 100 sets the train cells only" in note
    assert "1 pre-training cell(s) run 200,000 steps each" in note and "--pretrain-steps" in note
    both = runner.invoke(app, [*common, "--steps", "100", "--pretrain-steps", "20"])
    assert both.exit_code == 0 and "train cells only" not in both.stderr


def test_data_fetch_help_does_not_offer_generate_for_calvin():
    text = " ".join(_help(["data", "fetch"]).replace("│", "").split())
    assert "Maze and Kitchen only; CALVIN has no generator" in text


# ----------------------------------------------------------------------------- fast errors
FAST = textwrap.dedent(
    """
    import json, sys
    from typer.testing import CliRunner
    from skimo_cli.cli.app import app
    out = {"after_import": "torch" in sys.modules}
    for args in json.loads(sys.argv[1]):
        res = CliRunner().invoke(app, args)
        out[" ".join(args)] = [res.exit_code, "torch" in sys.modules, res.stderr.strip()]
    print(json.dumps(out))
    """
)


def test_argument_errors_come_before_torch_loads(tmp_path):
    cases = [
        ["pretrain", "--bogus"],
        ["pretrain", "--preset", "nope"],
        ["pretrain", "--preset", "maze", "--set", "model.hidden_dim=true"],
        ["pretrain", "--preset", "maze", "--data-dir", str(tmp_path / "none")],
        ["pretrain", "--preset", "maze", "--device", "tpu"],
        ["pretrain", "--resume", str(tmp_path)],
        ["pretrain", "--threads", "0"],
        ["train", "--preset", "nope"],
        ["train", "--preset", "maze", "--device", "tpu"],
        # maze + debug: no shipped skills fit it, so no run means "pre-train first"
        ["train", "--preset", "maze", "--preset", "debug", "--runs-dir", str(tmp_path / "runs")],
        ["train", "--preset", "maze", "--pretrained", str(tmp_path / "gone")],
        ["train", "--resume", str(tmp_path)],
        ["eval", str(tmp_path / "gone")],
        ["eval", str(tmp_path), "--policy", "best"],
        ["ablate", "--param", "N", "--values", "1"],
        ["ablate", "--preset", "maze", "--param", "N", "--values", "1", "--device", "tpu"],
        ["data", "fetch", "calvin", "--source", "generate"],
        ["report", str(tmp_path / "gone")],
        ["logs", "check", str(tmp_path / "gone")],
    ]
    res = subprocess.run(
        [sys.executable, "-c", FAST, json.dumps(cases)],
        capture_output=True, text=True, timeout=120,
        env={"OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin", "HOME": str(tmp_path),
             "SKIMO_DATA_DIR": str(tmp_path / "data")},
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out.pop("after_import") is False  # the CLI itself never imports torch
    for args, (code, torch_loaded, err) in out.items():
        assert code != 0, f"skimo {args} succeeded"
        assert not torch_loaded, f"skimo {args} imported torch before failing: {err}"
        assert len(err.splitlines()) >= 1


def test_cli_import_does_not_load_torch():
    res = subprocess.run(
        [sys.executable, "-X", "importtime", "-c", "import skimo_cli.cli.app"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    modules = {line.split("|")[-1].strip() for line in res.stderr.splitlines() if "|" in line}
    assert "typer" in modules and "torch" not in modules


# ----------------------------------------------------------------------------- pre-training pick
def _fake_pretrain_run(root, name, overlays=(), sets=(), finished=True):
    run = root / "maze" / f"{name}-pretrain"
    run.mkdir(parents=True)
    preset = load_preset("maze", list(overlays), list(sets))
    (run / "config.yaml").write_text(yaml.safe_dump(preset_to_dict(preset)), encoding="utf-8")
    (run / "summary.json").write_text(json.dumps({"finished": finished}), encoding="utf-8")
    return run


def test_find_pretrained_takes_the_newest_compatible_run(tmp_path):
    full = _fake_pretrain_run(tmp_path, "20260101-000000")
    _fake_pretrain_run(tmp_path, "20260102-000000", overlays=["debug"])  # newer, incompatible
    _fake_pretrain_run(tmp_path, "20260103-000000", finished=False)  # newest, not finished
    want = load_preset("maze")
    assert api.find_pretrained("maze", str(tmp_path), want) == full
    # a task overlay changes no model field: the same pre-training serves it
    assert api.find_pretrained("maze", str(tmp_path), load_preset("maze", ["maze_near"])) == full
    debug = api.find_pretrained("maze", str(tmp_path), load_preset("maze", ["debug"]))
    assert debug.name == "20260102-000000-pretrain"


def test_find_pretrained_names_every_run_skipped_and_why(tmp_path):
    _fake_pretrain_run(tmp_path, "20260101-000000", overlays=["debug"])
    _fake_pretrain_run(tmp_path, "20260102-000000", sets=["model.skill_dim=7"])
    with pytest.raises(CheckpointError) as e:
        api.find_pretrained("maze", str(tmp_path), load_preset("maze"))
    msg = e.value.message
    assert "\n" not in msg and "fits maze" in msg
    assert "20260101-000000-pretrain (maze + debug: model." in msg
    assert "20260102-000000-pretrain (maze: model.skill_dim: 7 != 10)" in msg
    assert msg.index("20260102") < msg.index("20260101")  # newest first
    assert "--pretrained RUN_DIR" in msg


def test_mismatch_message_names_the_overlays_fields_and_the_fix():
    theirs = preset_to_dict(load_preset("maze", ["debug"]))
    ours = preset_to_dict(load_preset("maze"))
    problems = pretrained_mismatch(theirs, ours)
    assert "model.hidden_dim: 32 != 128" in problems
    msg = mismatch_message("runs/x/step_1.pt", theirs, ours, problems)
    assert msg.startswith("runs/x/step_1.pt was pre-trained with maze + debug: model.")
    assert "another preset" not in msg
    assert msg.endswith(
        "give --preset maze --preset debug or another pre-training (--pretrained RUN)"
    )
    same = preset_to_dict(load_preset("maze", [], ["model.skill_dim=7"]))
    msg = mismatch_message("x.pt", same, ours, pretrained_mismatch(same, ours))
    assert "pre-trained with maze: model.skill_dim: 7 != 10" in msg and "--set" in msg


def test_train_against_a_debug_pretraining_says_which_fields_differ(tmp_path):
    from tests.integration.test_pretrain_loop import TINY, _fake_maze_data

    _fake_maze_data(tmp_path / "data")
    pre = runner.invoke(app, ["pretrain", *TINY, "--steps", "2", "--data-dir", str(tmp_path / "data"),
                              "--runs-dir", str(tmp_path / "runs"), "--json"])  # fmt: skip
    assert pre.exit_code == 0, pre.output
    run = json.loads(pre.stdout)["run"]
    res = runner.invoke(app, ["train", "--preset", "maze", "--pretrained", run])
    assert res.exit_code == 6
    line = res.stderr.strip()
    assert "\n" not in line and "was pre-trained with maze + debug: " in line
    assert "model.hidden_dim" in line and "give --preset maze --preset debug" in line
    auto = runner.invoke(app, ["train", "--preset", "maze", "--runs-dir", str(tmp_path / "runs")])
    assert auto.exit_code == 6
    assert "skipped " + run.split("/")[-1] + " (maze + debug: " in auto.stderr


def test_a_stop_request_says_where_the_loop_stops(capsys):
    """SIGTERM sets the stop flag (the loop checkpoints there) and names where it stops:
    `skimo train` stops at the episode's end, which can be long, so it says so."""
    import os
    import signal

    from skimo_cli.cli.common import graceful_stop

    before = signal.getsignal(signal.SIGTERM)
    with graceful_stop("this episode") as should_stop:
        assert not should_stop()
        os.kill(os.getpid(), signal.SIGTERM)
        assert should_stop()
    assert "stopping after this episode (checkpoint + logs)" in capsys.readouterr().err
    assert signal.getsignal(signal.SIGTERM) is before  # the previous handler is back
