"""`skimo ablate` / `skimo report` end to end on tiny cells: idempotence, resume, hand-made
directories, failures, reports, the local / ray executors and the issue's acceptance command."""

from __future__ import annotations

import csv
import json
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from skimo_cli import api
from skimo_cli.cli.app import app
from skimo_cli.engine.loops.downstream import TrainHooks
from skimo_cli.errors import UsageError
from skimo_cli.presets import load_preset
from skimo_cli.runlog.metrics import read_metrics
from skimo_cli.runlog.rundir import create_run_dir
from skimo_cli.sweep.plan import LIVE_WINDOW_S, read_sweep

from .test_pretrain_loop import _fake_maze_data

runner = CliRunner()
pytestmark = pytest.mark.mujoco

# tiny cells: 4 pre-training steps, 2 episodes of 100 env steps, one update round, one eval
BASE = [
    "pretrain.batch_size=8", "pretrain.log_every=2", "pretrain.val_every=4",
    "pretrain.checkpoint_every=4", "pretrain.num_skills=2", "model.kl_samples=4",
    "env.episode_length=100", "rl.warmup_steps=100", "rl.env_steps_per_update=100",
    "rl.eval_every=200", "rl.checkpoint_every=100", "rl.batch_size=8", "rl.plan_log_every=100",
    "cem.num_samples=16", "cem.num_elites=4", "cem.num_policy_trajs=2", "cem.horizon_decay_steps=200",
]  # fmt: skip
SWEEP = {"presets": ["maze", "debug"], "param": "N", "values": ["1", "2"], "seeds": 1, "steps": 200}


def _ablate(out, data, **kw):
    args = {**SWEEP, "sets": BASE, "pretrain_steps": 4, "executor": "inline", "jobs": 2}
    args.update(kw)
    if args.get("pretrained"):
        args.pop("pretrain_steps")
    return api.ablate(out=str(out), data_dir=str(data), device="cpu", **args)


def _metrics(run):
    return [{k: v for k, v in m.items() if not k.startswith("time/")} for m in read_metrics(run)]


def _run_dirs(out):
    return sorted(p.relative_to(out) for p in Path(out).glob("*/*/*/*/*-train-seed*")) + sorted(
        p.relative_to(out) for p in Path(out).glob("pretrain/*/*/*-pretrain")
    )


def _cell_run(out, cell_id):
    return next(c for c in read_sweep(out)["cells"] if c["id"] == cell_id)["run"]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    _fake_maze_data(root)
    return root


@pytest.fixture(scope="module")
def swept(tmp_path_factory, data):
    out = tmp_path_factory.mktemp("sweep") / "N"
    return out, _ablate(out, data)


def test_sweep_runs_every_cell_and_reports(swept):
    out, s = swept
    assert s["ran"] == 3 and s["skipped"] == 0 and not s["failed"]
    doc = read_sweep(out)
    assert [c["id"] for c in doc["pretrainings"]] == ["pretrain/shared"]
    assert [(c["id"], c["status"]) for c in doc["cells"]] == [
        ("rl.planning_horizon=1/seed0", "done"),
        ("rl.planning_horizon=2/seed0", "done"),
    ]
    runs = _run_dirs(out)
    assert [str(r).split("/maze/")[0] for r in runs] == [
        "cells/rl.planning_horizon=1/seed0",
        "cells/rl.planning_horizon=2/seed0",
        "pretrain/shared",
    ]
    pre = next(out.glob("pretrain/shared/maze/*-pretrain"))
    for cell in doc["cells"]:
        manifest = json.loads((Path(cell["run"]) / "manifest.json").read_text())
        assert Path(manifest["pretrained"]).parent.parent == pre  # both from the shared one
        assert json.loads((out / cell["runs_dir"] / "cell.json").read_text())["status"] == "done"
    # the report: files exist and hold one series per value, read back from the CSVs
    files = s["report"]["files"]
    assert set(files) == {"curves_png", "curves_csv", "final_csv", "final_md", "windows_csv",
                          "windows_md", "coverage_png"}  # fmt: skip
    for f in files.values():
        assert Path(f).stat().st_size > 0
    with open(files["final_csv"]) as f:
        rows = list(csv.DictReader(f))
    assert [r["group"] for r in rows] == ["rl.planning_horizon=1", "rl.planning_horizon=2"]
    assert all(r["seeds"] == "1" and r["finished"] == "1" and r["steps_max"] == "200" for r in rows)
    assert all(r["eval_seeds"] == "1" and r["eval_mean"] != "" for r in rows)
    with open(files["curves_csv"]) as f:
        curve = list(csv.DictReader(f))
    assert {(r["group"], r["series"]) for r in curve} == {
        (g, s)
        for g in ("rl.planning_horizon=1", "rl.planning_horizon=2")
        for s in ("train", "eval")
    }
    train = [r for r in curve if r["group"] == "rl.planning_horizon=1" and r["series"] == "train"]
    assert float(train[0]["step"]) == 100 and float(train[-1]["step"]) == 200
    scores = [
        m["score"]
        for m in read_metrics(_cell_run(out, "rl.planning_horizon=1/seed0"))
        if m["phase"] == "episode"
    ]
    # EMA(0.99) started at the mean of the first 10 values (here: of both episodes)
    start = sum(scores) / len(scores)
    expected = 0.99 * (0.99 * start + 0.01 * scores[0]) + 0.01 * scores[1]
    assert float(train[-1]["mean"]) == pytest.approx(expected)
    assert "rl.planning_horizon=1 | 1 | 1/1 | 200 |" in Path(files["final_md"]).read_text()


def test_rerun_skips_every_finished_cell(swept, data):
    out, _ = swept
    before = _run_dirs(out)
    s = _ablate(out, data)
    assert s["ran"] == 0 and s["skipped"] == 3 and not s["failed"]
    assert _run_dirs(out) == before
    res = runner.invoke(
        app,
        ["ablate", "--preset", "maze", "--preset", "debug", *sum((["--set", x] for x in BASE), []),
         "--param", "N", "--values", "1,2", "--steps", "200", "--pretrain-steps", "4",
         "--out", str(out), "--data-dir", str(data), "--dry-run"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    assert res.stdout.count("finished (skip)") == 3


def test_hand_made_cells_are_recognised_and_resumed(swept, data, tmp_path):
    """The layout filled by hand with `skimo train --runs-dir OUT/cells/<label>/seed<k>` (one
    cell finished, one stopped half-way), no sweep.json: the sweep skips the first, resumes the
    second to exactly the run an uninterrupted sweep made, and writes sweep.json."""
    ref_out, _ = swept
    pre = str(next(ref_out.glob("pretrain/shared/maze/*-pretrain")))
    out = tmp_path / "hand"
    common = {
        "presets": ["maze", "debug"],
        "pretrained": pre,
        "seed": 0,
        "steps": 200,
        "device": "cpu",
    }
    api.train(
        sets=[*BASE, "rl.planning_horizon=1"],
        runs_dir=str(out / "cells/rl.planning_horizon=1/seed0"),
        **common,
    )
    half = api.train(
        sets=[*BASE, "rl.planning_horizon=2"], runs_dir=str(out / "cells/rl.planning_horizon=2/seed0"),
        hooks=TrainHooks(should_stop=lambda: True), **common,
    )["runs"][0]  # fmt: skip
    assert half["step"] == 100 and not half["finished"]
    assert read_sweep(out) is None
    rep = api.report(str(out))  # the layout alone (no sweep.json yet) is a sweep to report on
    assert [g["label"] for g in rep["groups"]] == ["rl.planning_horizon=1", "rl.planning_horizon=2"]
    before = _run_dirs(out)
    s = _ablate(out, data, pretrained=pre)
    assert not s["failed"] and s["ran"] == 1 and s["skipped"] == 1
    assert [r["state"] for r in s["plan"]] == ["finished (skip)", "resume at step 100"]
    assert _run_dirs(out) == before  # resumed in place, nothing new
    doc = read_sweep(out)
    assert doc["spec"]["pretrained"] == pre and doc["cells"][1]["resumed"] is True
    resumed = doc["cells"][1]["run"]
    assert (
        resumed == half["run"]
        and json.loads((Path(resumed) / "summary.json").read_text())["finished"]
    )
    assert _metrics(resumed) == _metrics(_cell_run(ref_out, "rl.planning_horizon=2/seed0"))
    assert _metrics(doc["cells"][0]["run"]) == _metrics(
        _cell_run(ref_out, "rl.planning_horizon=1/seed0")
    )


def test_a_run_of_another_preset_is_refused(data, tmp_path):
    out = tmp_path / "o"
    pre_cell = out / "pretrain" / "shared"
    other = load_preset("maze", ["debug"], [*BASE, "pretrain.steps=5"])
    create_run_dir(pre_cell, other, "pretrain", seed=0, device="cpu")
    with pytest.raises(UsageError) as e:
        _ablate(out, data)
    msg = e.value.message
    assert (
        "cell pretrain/shared" in msg and "pretrain.steps: 5 != 4" in msg and "another --out" in msg
    )
    assert read_sweep(out) is None and not (out / "cells").exists()


def test_a_run_written_by_another_process_is_not_resumed(data, tmp_path):
    out = tmp_path / "o"
    preset = load_preset("maze", ["debug"], [*BASE, "pretrain.steps=4"])
    run = create_run_dir(out / "pretrain" / "shared", preset, "pretrain", seed=0, device="cpu")
    (run / "metrics.jsonl").write_text('{"step": 2, "phase": "train"}\n')
    s = _ablate(out, data, dry_run=True)
    assert s["plan"][0]["state"] == "running elsewhere (step 2)"
    with pytest.raises(UsageError, match="may still be running"):
        _ablate(out, data)
    import os

    old = time.time() - LIVE_WINDOW_S - 5
    for p in run.iterdir():
        os.utime(p, (old, old))
    s = _ablate(out, data, dry_run=True)  # quiet long enough: a killed run, restarted beside it
    assert s["plan"][0]["state"] == "new" and "before its first checkpoint" in s["plan"][0]["note"]


def test_failed_cell_does_not_stop_the_others(data, tmp_path):
    """H = 70 needs 2 * 70 + 1-step windows, longer than every trajectory of the data: its
    pre-training fails at run time, its train cell is not started, H = 2 runs to the end. The
    local executor runs the cells in spawned processes, two at a time."""
    out = tmp_path / "o"
    res = runner.invoke(
        app,
        ["ablate", "--preset", "maze", "--preset", "debug", *sum((["--set", x] for x in BASE), []),
         "--param", "H", "--values", "2,70", "--steps", "100", "--pretrain-steps", "4", "--jobs", "2",
         "--out", str(out), "--data-dir", str(data), "--device", "cpu"],
    )  # fmt: skip
    assert res.exit_code == 3, res.output  # the DataError of the failed cell
    assert (
        "cell pretrain/model.skill_horizon=70 failed: no train trajectory has the 141 steps"
        in res.stderr
    )
    doc = read_sweep(out)
    status = {c["id"]: c["status"] for c in doc["pretrainings"] + doc["cells"]}
    assert status == {
        "pretrain/model.skill_horizon=2": "done",
        "pretrain/model.skill_horizon=70": "failed",
        "model.skill_horizon=2/seed0": "done",
        "model.skill_horizon=70/seed0": "failed",
    }
    failed = next(c for c in doc["cells"] if c["id"] == "model.skill_horizon=70/seed0")
    assert "its pre-training pretrain/model.skill_horizon=70 did not finish" in failed["error"]
    cell = json.loads((out / "pretrain/model.skill_horizon=70/cell.json").read_text())
    assert cell["status"] == "failed" and cell["exit_code"] == 3 and cell["threads"] >= 1
    assert not list((out / "pretrain/model.skill_horizon=70").glob("maze/*"))  # nothing half-made
    with open(out / "report" / "final.csv") as f:
        assert [r["group"] for r in csv.DictReader(f)] == ["model.skill_horizon=2"]


def test_report_on_a_folder_of_runs_and_on_one_run(swept, tmp_path):
    out, _ = swept
    rep = api.report(str(out / "cells"), out=str(tmp_path / "r"))
    assert [g["label"] for g in rep["groups"]] == ["rl.planning_horizon=1", "rl.planning_horizon=2"]
    one = _cell_run(out, "rl.planning_horizon=2/seed0")
    res = runner.invoke(app, ["report", one, "--json"])
    assert res.exit_code == 0, res.output
    rep = json.loads(res.stdout)
    assert rep["out"] == str(Path(one) / "report") and [g["label"] for g in rep["groups"]] == [
        "maze"
    ]
    assert Path(rep["files"]["coverage_png"]).is_file()
    res = runner.invoke(app, ["report", str(tmp_path / "r")])
    assert res.exit_code == 6 and "no train runs" in res.stderr


def test_train_seeds_ends_with_a_report(swept, tmp_path):
    out, _ = swept
    pre = str(next(out.glob("pretrain/shared/maze/*-pretrain")))
    res = api.train(presets=["maze", "debug"], sets=[*BASE, "rl.planning_horizon=2"], pretrained=pre,
                    seeds=2, steps=100, runs_dir=str(tmp_path), device="cpu")  # fmt: skip
    rep = res["report"]
    assert (
        Path(rep["out"]).name.endswith("-train-report")
        and Path(rep["out"]).parent == tmp_path / "maze"
    )
    assert len(rep["groups"]) == 1 and rep["rows"][0]["seeds"] == 2
    assert [Path(r).name[-5:] for r in rep["groups"][0]["runs"]] == ["seed0", "seed1"]
    assert Path(rep["files"]["curves_png"]).is_file()


@pytest.mark.slow
def test_local_and_ray_executors_write_identical_runs(data, tmp_path, monkeypatch):
    pytest.importorskip("ray", reason="the ray extra is not installed (pip install 'skimo[ray]')")
    # Without --address the executor starts its own instance: an address left in the
    # environment (or a stale /tmp/ray/ray_current_cluster, which once failed this test) is
    # not where it goes. 192.0.2.1 is TEST-NET-1, reachable nowhere.
    monkeypatch.setenv("RAY_ADDRESS", "192.0.2.1:1")
    outs = {}
    for executor in ("local", "ray"):
        outs[executor] = tmp_path / executor
        s = _ablate(outs[executor], data, values=["1"], seeds=2, executor=executor, jobs=2)
        assert not s["failed"] and s["ran"] == 3, s
    a, b = (read_sweep(outs[e]) for e in ("local", "ray"))
    assert [c["id"] for c in a["cells"]] == [c["id"] for c in b["cells"]]
    for ca, cb in zip(a["pretrainings"] + a["cells"], b["pretrainings"] + b["cells"], strict=True):
        ra, rb = Path(ca["run"]), Path(cb["run"])
        files_a = sorted(str(p.relative_to(ra)) for p in ra.rglob("*") if p.is_file())
        files_b = sorted(str(p.relative_to(rb)) for p in rb.rglob("*") if p.is_file())
        assert files_a == files_b
        assert _metrics(ra) == _metrics(rb) and _metrics(ra)
        assert (
            json.loads((ra / "manifest.json").read_text())["argv"]
            == json.loads((rb / "manifest.json").read_text())["argv"]
        )


@pytest.mark.slow
def test_issue_acceptance_command(data, tmp_path):
    """`skimo ablate --preset maze --preset debug --param H --values 1,5,10 --seeds 2` (here on
    the random-walk stand-in data; docs/ablate.md gives the wall time on the real data)."""
    out = tmp_path / "H"
    t0 = time.perf_counter()
    res = runner.invoke(
        app,
        ["ablate", "--preset", "maze", "--preset", "debug", "--param", "H", "--values", "1,5,10",
         "--seeds", "2", "--jobs", "2", "--out", str(out), "--data-dir", str(data), "--device", "cpu"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    print(f"acceptance sweep: {time.perf_counter() - t0:.0f} s")
    with open(out / "report" / "final.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["group"] for r in rows] == [f"model.skill_horizon={h}" for h in (1, 5, 10)]
    assert all(r["seeds"] == "2" and r["finished"] == "2" for r in rows)
    assert (out / "report" / "coverage.png").is_file() and (out / "report" / "curves.png").is_file()


@pytest.mark.slow
def test_ray_cluster_address(swept, data, tmp_path):
    """--address on a one-node Ray cluster started here (`ray start --head`): the cluster case of
    docs/ablate.md with this machine as its only node; the cells equal the inline sweep's."""
    pytest.importorskip("ray", reason="the ray extra is not installed (pip install 'skimo[ray]')")
    import os
    import signal
    import socket
    import subprocess
    import sys

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ray_cli = Path(sys.executable).with_name("ray")
    head = subprocess.Popen(
        [str(ray_cli), "start", "--head", "--block", f"--port={port}", "--num-cpus=2",
         "--include-dashboard=false", "--disable-usage-stats"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
    )  # fmt: skip
    try:
        deadline = time.time() + 120
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                assert time.time() < deadline and head.poll() is None, "the Ray head did not start"
                time.sleep(1)
        out = tmp_path / "cluster"
        s = _ablate(out, data, executor="ray", address=f"127.0.0.1:{port}", jobs=2)
        assert not s["failed"] and s["ran"] == 3, s
        ref_out, _ = swept
        for cid in ("rl.planning_horizon=1/seed0", "rl.planning_horizon=2/seed0"):
            assert _metrics(_cell_run(out, cid)) == _metrics(_cell_run(ref_out, cid))
    finally:
        os.killpg(head.pid, signal.SIGKILL)  # the head and every process it started
        head.wait(30)


@pytest.mark.slow
def test_ctrl_c_stops_the_cells_cleanly_and_the_same_command_resumes(data, tmp_path):
    """SIGINT to the process group (what Ctrl-C in a terminal sends): the running cell stops
    after its episode with a checkpoint, `skimo ablate` exits 130, and the same command resumes
    the cell in place."""
    import os
    import signal
    import subprocess
    import sys

    out = tmp_path / "o"
    cmd = [str(Path(sys.executable).with_name("skimo")), "ablate", "--preset", "maze", "--preset", "debug",
           *sum((["--set", x] for x in BASE), []), "--param", "N", "--values", "1", "--steps", "600",
           "--pretrain-steps", "4", "--jobs", "2", "--out", str(out), "--data-dir", str(data), "--device", "cpu"]  # fmt: skip
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True
    )
    deadline = time.time() + 300
    while not list(out.glob("cells/*/seed0/maze/*/checkpoints/latest")):
        assert proc.poll() is None and time.time() < deadline, proc.communicate()
        time.sleep(0.5)
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 130, err.decode()
    cell = read_sweep(out)["cells"][0]
    assert cell["status"] == "stopped", cell
    run = Path(cell["run"])
    summary = json.loads((run / "summary.json").read_text())
    assert not summary["finished"] and 100 <= summary["step"] < 600
    res = subprocess.run(cmd, capture_output=True, timeout=600)
    assert res.returncode == 0, res.stderr.decode()
    cell = read_sweep(out)["cells"][0]
    assert cell["status"] == "done" and cell["resumed"] is True and Path(cell["run"]) == run
    assert json.loads((run / "summary.json").read_text())["step"] >= 600
