"""End-to-end downstream-RL speed (Maze, or Kitchen with ``--preset kitchen``): env steps/s after
warm-up at the full planning horizon.

Also the update's FLOP floor (``benchmarks/rl_update.py``'s count) and the update time against
it at the one-thread matmul peak (the issue states its targets "on 2 cores" against "the peak"
of this host, ~150 GFLOP/s, its one-thread peak) and at this run's thread count.

Runs the real training loop (``TrainRun``: CEM plan every H steps, the frozen low-level policy,
MCAP logging, update rounds of 10 mini-batches every 500 env steps) on the Table 2 Maze (or
Kitchen) preset with randomly initialised networks (speed does not depend on the weights), the
schedule set to its end (Maze N = 10, Kitchen N = 3), the env step past warm-up and the
warm-up's make-up burst done (a run does it once). The first episode (``--steps`` long) fills
the replay (plans only); the second one includes the update rounds. Prints a table, writes JSON.

    python benchmarks/train.py [--steps 2000] [--threads 2] [--preset maze|kitchen]
                               [--out benchmarks/results/train.json]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))
# Runs as `python benchmarks/train.py`, so sys.path[0] is benchmarks/ and `_bench` imports.
from _bench import NOTE, machine_info, matmul_rate, train_job, write_report  # noqa: E402
from rl_update import update_flops  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--steps", type=int, default=2000, help="env steps per measured episode (episode length)"
    )
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--preset", choices=["maze", "kitchen"], default="maze")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "train.json"))
    ap.add_argument(
        "--json", action="store_true", help="also print the result as one JSON line (last)"
    )
    args = ap.parse_args(argv)

    import torch

    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        preset, job = train_job(tmp, args.steps, "bench-train", args.preset)
        t0 = time.perf_counter()
        job.run_until(job.env_step + args.steps)  # episode 1: plans only (replay still empty)
        t1 = time.perf_counter()
        updates_before = job.updates
        job.run_until(job.env_step + args.steps)  # episode 2: plans + update rounds
        t2 = time.perf_counter()
        n_updates = job.updates - updates_before
        # a separate timing of updates on the filled replay: the median of 20, each timed alone
        # (batch sampling excluded), so a busy moment of the shared host does not decide it
        batch_rng = job.rng
        times = []
        for _ in range(20):
            b = {
                k: torch.from_numpy(v)
                for k, v in job.replay.sample(
                    preset.rl.batch_size, preset.rl.planning_horizon, batch_rng
                ).items()
            }
            tu = time.perf_counter()
            job.learner.update(b, job.update_gen)
            times.append(time.perf_counter() - tu)
        update_ms = statistics.median(times) * 1e3
    plans = args.steps / preset.model.skill_horizon
    # The update's FLOP floor (benchmarks/rl_update.py's count) at the one-thread matmul peak,
    # the "peak" of this 2-core host (~150 GFLOP/s there), and at this run's threads.
    gflop = sum(update_flops(preset).values())
    a, bm = torch.randn(2048, 2048), torch.randn(2048, 2048)
    peaks = {}
    for thr in sorted({1, args.threads}):
        torch.set_num_threads(thr)
        matmul_rate(a, bm, 2)
        peaks[thr] = max(max(matmul_rate(a, bm, 3)) for _ in range(3))
    torch.set_num_threads(args.threads)
    res = {
        "preset": args.preset,
        "planning_horizon": preset.rl.planning_horizon,
        "episode_steps": args.steps,
        "plans_only_env_steps_per_s": args.steps / (t1 - t0),
        "plans_only_ms_per_skill": (t1 - t0) / plans * 1e3,
        "with_updates_env_steps_per_s": args.steps / (t2 - t1),
        "updates_in_episode": n_updates,
        "batch_size": preset.rl.batch_size,
        "update_ms": update_ms,
        "update_gflop": gflop,
        "one_thread_peak_gflops": peaks[1],
        "update_x_floor_one_thread_peak": update_ms / (gflop / peaks[1] * 1e3),
        "peak_gflops_at_these_threads": peaks[args.threads],
        "update_x_floor_these_threads": update_ms / (gflop / peaks[args.threads] * 1e3),
        "threads": args.threads,
    }
    print(f"{'case':<42} {'value':>10}")
    for k, v in res.items():
        fmt = ">10.2f" if "x_floor" in k else ">10.1f"
        print(f"{k:<42} {v:{fmt}}" if isinstance(v, float) else f"{k:<42} {v!s:>10}")
    report = {
        "benchmark": "train",
        "machine": machine_info(args.threads),
        "load_average": os.getloadavg(),
        "note": NOTE,
        "results": [res],
    }
    if args.out:
        write_report(args.out, report)
    if args.json:
        import json

        print(json.dumps(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
