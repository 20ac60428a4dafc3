"""Thread settings alone and beside a busy process: pre-training updates/s, downstream env steps/s.

    python benchmarks/threads.py [--updates 12] [--env-steps 1000] [--out benchmarks/results/threads.json]

Why (issue 16): with libgomp's default wait policy torch's idle OpenMP workers spin after every
parallel op; beside any other busy process the two cores are then fought over and training
ran 5-7x slower. skimo now sets ``OMP_WAIT_POLICY=PASSIVE`` when the user has not set it and
torch is not loaded yet (``skimo_cli/__init__.py``). This benchmark measures, each in a fresh
subprocess on the full Table 2 Maze sizes with random weights (speed does not depend on them):

* ``pretrain``: Eq. 5 updates per second (batch 512, windows of 101 steps), median of the
  timed updates after two warm-up updates;
* ``train``: env steps per second of the real downstream loop (``TrainRun``) at the full
  planning horizon N = 10, one episode of plans to fill the replay, then one timed with the
  update rounds (10 mini-batches every 500 env steps), as ``benchmarks/train.py`` does;

under these settings:

* ``skimo default``: no OpenMP variable set (the package selects PASSIVE);
* ``libgomp default``: torch imported before skimo, so skimo's default does not apply (the
  behaviour before issue 16: spinning workers);
* ``OMP_NUM_THREADS=1`` and ``OMP_WAIT_POLICY=PASSIVE`` set explicitly;

each alone and beside one busy process (a Python ``while True`` loop pinned to nothing), and
reports the default's ratio to the best of ``OMP_NUM_THREADS=1`` / ``PASSIVE`` in each case
(issue 16's acceptance: >= 80 % beside the busy process).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))
from _bench import machine_info, make_report, train_job, write_report  # noqa: E402

SETTINGS: dict[str, dict[str, str]] = {
    "skimo default": {},
    "libgomp default": {},  # torch first (see --torch-first)
    "OMP_NUM_THREADS=1": {"OMP_NUM_THREADS": "1"},
    "OMP_WAIT_POLICY=PASSIVE": {"OMP_WAIT_POLICY": "PASSIVE"},
}


def _pretrain_rate(updates: int) -> float:
    import torch

    from skimo_cli.engine.learner import PretrainLearner
    from skimo_cli.engine.world_model import build_model
    from skimo_cli.presets import load_preset

    preset = load_preset("maze")
    model = build_model(preset, seed=0)
    learner = PretrainLearner(model, preset, torch.device("cpu"))
    gen = torch.Generator().manual_seed(0)
    b, w = preset.pretrain.batch_size, preset.window_length
    batch = {
        "obs": torch.rand(b, w, preset.env.obs_dim) * 40.0,
        "actions": torch.rand(b, w - 1, preset.env.action_dim) * 2 - 1,
    }
    times = []
    for i in range(updates + 2):
        t = time.perf_counter()
        learner.update(batch, gen)
        if i >= 2:
            times.append(time.perf_counter() - t)
    return 1.0 / statistics.median(times)


def _train_rate(env_steps: int) -> float:
    with tempfile.TemporaryDirectory() as tmp:
        _preset, job = train_job(tmp, env_steps, "bench-threads")
        job.run_until(job.env_step + env_steps)  # plans only: fills the replay
        t = time.perf_counter()
        job.run_until(job.env_step + env_steps)  # plans + update rounds
        return env_steps / (time.perf_counter() - t)


def worker(args: argparse.Namespace) -> int:
    import importlib

    if args.torch_first:  # torch before skimo_cli: its OMP_WAIT_POLICY default is skipped
        importlib.import_module("torch")
    importlib.import_module("skimo_cli")  # otherwise first: it sets the default
    import torch

    rate = _pretrain_rate(args.updates) if args.case == "pretrain" else _train_rate(args.env_steps)
    out = {
        "rate": rate,
        "torch_threads": torch.get_num_threads(),
        "OMP_WAIT_POLICY": os.environ.get("OMP_WAIT_POLICY"),
    }
    print(json.dumps(out))
    return 0


def _measure(case: str, setting: str, args: argparse.Namespace) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("OMP_", "GOMP_"))}
    env.update(SETTINGS[setting])
    cmd = [sys.executable, __file__, "--worker", "--case", case]
    cmd += ["--updates", str(args.updates), "--env-steps", str(args.env_steps)]
    if setting == "libgomp default":
        cmd.append("--torch-first")
    proc = subprocess.run(cmd, capture_output=True, text=True, check=True, env=env)
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--updates", type=int, default=12, help="timed pre-training updates")
    ap.add_argument("--env-steps", type=int, default=1000, help="timed downstream env steps")
    ap.add_argument("--cases", nargs="+", default=["pretrain", "train"])
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "threads.json"))
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--case", default="pretrain", help=argparse.SUPPRESS)
    ap.add_argument("--torch-first", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        return worker(args)

    load_before = os.getloadavg()
    results = []
    for load in ("alone", "beside 1 busy process"):
        busy = None
        if load != "alone":
            busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
        try:
            for case in args.cases:
                for setting in SETTINGS:
                    got = _measure(case, setting, args)
                    results.append({"case": case, "load": load, "setting": setting, **got})
                    unit = "updates/s" if case == "pretrain" else "env steps/s"
                    print(f"{case:<9} {load:<22} {setting:<24} {got['rate']:8.2f} {unit}")
        finally:
            if busy is not None:
                busy.kill()
                busy.wait()
    ratios = []
    for case in args.cases:
        for load in ("alone", "beside 1 busy process"):
            rows = {
                r["setting"]: r["rate"] for r in results if r["case"] == case and r["load"] == load
            }
            best = max(rows["OMP_NUM_THREADS=1"], rows["OMP_WAIT_POLICY=PASSIVE"])
            ratio = rows["skimo default"] / best
            ratios.append({"case": case, "load": load, "default_over_best_of_1thread_passive": ratio,
                           "default_over_libgomp_default": rows["skimo default"] / rows["libgomp default"]})  # fmt: skip
            print(f"{case:<9} {load:<22} default / best(1 thread, PASSIVE) = {ratio:.2f}")
    report = make_report(machine_info(2), load_before, results, ratios=ratios)
    write_report(args.out, report)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
