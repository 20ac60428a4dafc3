"""Thread defaults (issue 16): OpenMP workers that sleep, `--threads N`, and the manifest."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
from typer.testing import CliRunner

from skimo_cli.cli.app import app

runner = CliRunner()


def _policy_seen(env_extra: dict[str, str], code: str) -> str:
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    env.update(env_extra)
    out = subprocess.run(
        [sys.executable, "-c", code + "; import os; print(os.environ.get('OMP_WAIT_POLICY'))"],
        capture_output=True, text=True, check=True, env=env,
    )  # fmt: skip
    return out.stdout.strip().splitlines()[-1]


def test_package_selects_passive_wait_policy_only_when_unset():
    assert _policy_seen({}, "import skimo_cli") == "PASSIVE"
    assert _policy_seen({"OMP_WAIT_POLICY": "ACTIVE"}, "import skimo_cli") == "ACTIVE"
    # torch already loaded: its OpenMP runtime has read the environment, so nothing is set
    assert _policy_seen({}, "import torch, skimo_cli") == "None"


def test_threads_option_sets_torch_and_is_validated(monkeypatch):
    import torch

    from skimo_cli import JOB_THREADS_ENV
    from skimo_cli.cli.common import set_threads

    before = torch.get_num_threads()
    monkeypatch.delenv(JOB_THREADS_ENV, raising=False)
    try:
        set_threads(1)
        assert torch.get_num_threads() == 1 and os.environ[JOB_THREADS_ENV] == "1"
    finally:
        torch.set_num_threads(before)
    res = runner.invoke(app, ["pretrain", "--preset", "maze", "--threads", "0"])
    assert res.exit_code == 2 and "--threads must be at least 1" in res.stderr


def test_manifest_records_threads(tmp_path):
    import torch

    from skimo_cli.presets import load_preset
    from skimo_cli.runlog.rundir import create_run_dir, read_manifest

    run = create_run_dir(tmp_path, load_preset("maze", ["debug"]), "pretrain", seed=0, device="cpu")
    threads = read_manifest(run)["host"]["threads"]
    assert threads["torch_threads"] == torch.get_num_threads()
    assert threads["OMP_WAIT_POLICY"] == os.environ.get("OMP_WAIT_POLICY")


@pytest.mark.parametrize("command", ["pretrain", "train", "eval"])
def test_long_running_commands_offer_threads(command):
    res = runner.invoke(app, [command, "--help"])
    assert res.exit_code == 0 and "--threads" in res.output
