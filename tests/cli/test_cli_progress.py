"""Progress of the training loops (issue 16 item 9): bar, count and ETA at 80 columns on a
terminal, the total from the start, plain periodic lines when the output is not a terminal."""

from __future__ import annotations

import re

import pytest
from rich.console import Console
from typer.testing import CliRunner

from skimo_cli.cli import common
from skimo_cli.cli.app import app
from skimo_cli.cli.common import LoopProgress

runner = CliRunner()
LONG_INFO = "total 4.95  recon 2.9  consistency 0.113  bc 0.383  prior_kl 1.06  " * 2
CLOCK = r"(?:\d+|-):(?:\d\d|--):(?:\d\d|--)"  # elapsed or ETA (-:--:-- until known)


class FakeClock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def _terminal(width: int = 80) -> Console:
    return Console(width=width, force_terminal=True, record=True, color_system=None)


def _rendered(prog: LoopProgress, con: Console) -> list[str]:
    con.print(prog._prog.get_renderable())
    return con.export_text().splitlines()


def test_count_and_eta_survive_a_long_loss_text_at_80_columns():
    con = _terminal(80)
    prog = LoopProgress("pretrain", con)
    prog.start(0, 1000)
    prog.update(120, info=LONG_INFO)
    lines = _rendered(prog, con)
    bar = next(line for line in lines if line.startswith("pretrain"))
    assert "120/1000" in bar
    assert len(re.findall(CLOCK, bar)) == 2  # elapsed and ETA (or its placeholder)
    assert len(bar) <= 80
    info = next(line for line in lines if "recon" in line)  # the losses on their own line...
    assert len(info) <= 80 and info.endswith("…")  # ...cut first, at the console width


def test_nothing_shows_before_the_total_is_known():
    con = _terminal(80)
    prog = LoopProgress("pretrain", con)
    assert "/?" not in "\n".join(_rendered(prog, con))
    assert not any(line.startswith("pretrain") for line in _rendered(prog, con))
    prog.start(30, 200)  # a resumed run: the count starts where it stopped, of the full total
    assert any("30/200" in line for line in _rendered(prog, con))


def test_plain_lines_every_interval_with_rate_and_eta():
    con = Console(width=200, force_terminal=False, record=True)
    clock = FakeClock()
    prog = LoopProgress("pretrain", con, every_s=30.0)
    prog._time = clock
    with prog:
        prog.start(0, 100)
        for step in range(1, 101):
            clock.t += 1.0
            prog.update(step, info=f"total {1.0 / step:.3g}")
    lines = con.export_text().splitlines()
    counts = [int(re.match(r"pretrain (\d+)/100", line).group(1)) for line in lines]
    assert counts == [0, 30, 60, 90, 100]
    at_30 = lines[1]
    assert "(30%)" in at_30 and "1 steps/s" in at_30
    assert "ETA 0:01:10" in at_30 and "elapsed 0:00:30" in at_30
    assert at_30.endswith("total 0.0333")  # the key losses at the end of the line
    assert "ETA 0:00:00" in lines[-1]


def test_plain_line_at_the_end_when_stopped_between_intervals():
    con = Console(width=200, force_terminal=False, record=True)
    clock = FakeClock()
    prog = LoopProgress("train", con, unit="env steps", every_s=30.0)
    prog._time = clock
    with prog:
        prog.start(0, 1000)
        clock.t += 5
        prog.update(50)  # Ctrl-C here: the last state is still reported
    lines = con.export_text().splitlines()
    assert lines[-1].startswith("train 50/1,000 (5%)  10 env steps/s")


def test_interval_from_the_environment(monkeypatch):
    monkeypatch.setenv(common.PROGRESS_SECONDS_ENV, "5")
    assert LoopProgress("x", Console(force_terminal=False)).every_s == 5.0
    monkeypatch.setenv(common.PROGRESS_SECONDS_ENV, "often")
    assert LoopProgress("x", Console(force_terminal=False)).every_s == 30.0
    monkeypatch.delenv(common.PROGRESS_SECONDS_ENV)
    assert LoopProgress("x", Console(force_terminal=False)).every_s == 30.0


# ----------------------------------------------------------------------------- the commands
@pytest.fixture
def tiny_data(tmp_path):
    from tests.integration.test_pretrain_loop import _fake_maze_data

    root = tmp_path / "data"
    _fake_maze_data(root)
    return root


def _pretrain_args(tmp_path, data_root, steps=6):
    from tests.integration.test_pretrain_loop import TINY

    return ["pretrain", *TINY, "--steps", str(steps), "--data-dir", str(data_root),
            "--runs-dir", str(tmp_path / "runs")]  # fmt: skip


def test_pretrain_not_on_a_terminal_prints_plain_progress_lines(tmp_path, tiny_data, monkeypatch):
    monkeypatch.delenv(common.PROGRESS_SECONDS_ENV, raising=False)  # the default: every 30 s
    res = runner.invoke(app, _pretrain_args(tmp_path, tiny_data))
    assert res.exit_code == 0, res.output
    lines = [ln for ln in res.stderr.splitlines() if ln.startswith("pretrain ")]
    assert lines[0].startswith("pretrain 0/6 (0%)")  # at once, with the total
    assert lines[-1].startswith("pretrain 6/6 (100%)") and "steps/s" in lines[-1]
    assert "ETA" in lines[-1] and "recon" in lines[-1]
    assert len(lines) == 2  # a tiny run is shorter than the interval: start and end only
    assert "step 4: val" in res.stderr  # validation lines too

    every = runner.invoke(
        app, _pretrain_args(tmp_path, tiny_data), env={common.PROGRESS_SECONDS_ENV: "0"}
    )
    assert every.exit_code == 0, every.output
    counts = re.findall(r"^pretrain (\d+)/6 ", every.stderr, flags=re.M)
    assert counts == [str(i) for i in range(7)]


def test_pretrain_on_an_80_column_terminal_keeps_count_and_eta(tmp_path, tiny_data, monkeypatch):
    from skimo_cli.cli.commands import pretrain as pretrain_cmd

    con = _terminal(80)
    monkeypatch.setattr(pretrain_cmd, "err_console", lambda: con)
    res = runner.invoke(app, _pretrain_args(tmp_path, tiny_data))
    assert res.exit_code == 0, res.output
    text = con.export_text()
    assert "/?" not in text
    # the live display's frames follow one another on a line once cursor moves are stripped
    frames = [seg.split("\n")[0] for seg in re.split(r"(?=pretrain [━╸ ])", text)]
    bars = [f for f in frames if f.startswith("pretrain ")]
    assert bars and all(len(f) <= 80 for f in bars)
    assert all(re.search(r" \d/6 ", f) and len(re.findall(CLOCK, f)) == 2 for f in bars)
    assert "6/6" in bars[-1] and len(re.findall(CLOCK, bars[-1])) == 2
    assert not re.search(r"^pretrain \d+/6 \(", text, flags=re.M)  # no plain lines on a terminal


@pytest.mark.mujoco
def test_train_not_on_a_terminal_prints_plain_progress_lines(tmp_path, tiny_data):
    from tests.integration.test_pretrain_loop import TINY
    from tests.integration.test_train_loop import RL_TINY

    pre = runner.invoke(app, [*_pretrain_args(tmp_path, tiny_data, steps=4), "--json"])
    assert pre.exit_code == 0, pre.output
    args = ["train", "--preset", "maze", "--preset", "debug", *TINY[4:], *RL_TINY,
            "--runs-dir", str(tmp_path / "runs")]  # fmt: skip
    res = runner.invoke(app, args, env={common.PROGRESS_SECONDS_ENV: "0"})
    assert res.exit_code == 0, res.output
    lines = [ln for ln in res.stderr.splitlines() if ln.startswith("train ")]
    assert lines[0].startswith("train 0/400 (0%)")
    assert lines[-1].startswith("train 400/400 (100%)") and "env steps/s" in lines[-1]
    assert "episodes 4" in lines[-1] and "score" in lines[-1]
    assert "evaluation score" in res.stderr
