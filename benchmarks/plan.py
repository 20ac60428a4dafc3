"""Benchmark one CEM plan (Algorithm 2, ``skimo_cli.engine.planner.cem_plan``).

    python benchmarks/plan.py [--quick] [--out benchmarks/results/plan.json]
                              [--presets maze kitchen calvin] [--threads N] [--no-plain]

For Maze (N = 10), Kitchen (N = 3) and CALVIN (N = 1, hidden 256) at their full Table 2 sizes
(512 samples + 25 policy trajectories, 6 iterations, 64 elites), each in a fresh subprocess,
with the schedule at its end (full horizon) and random weights (the cost does not depend on
them), it reports after warm-up plans:

* ms per plan (median and best, wall clock; the per-thread CPU time too, since other
  processes may share the cores) for the fused evaluator (``PlannerModel.from_model``) and,
  for reference, the plain evaluator (the same plan through the modules' own forward, which
  is how an eager implementation such as the official one computes it);
* the FLOPs of one plan, counted from the layer sizes, 2 per multiply-add of every matmul:
  ``nominal`` = iterations x C x (n (D + R) + Q + pi) + N_pi x n x (pi + D + R), i.e. every
  candidate's full rollout plus the policy trajectories' generation; ``executed`` = what the
  fused evaluator multiplies (policy trajectories' D and R once, step 0 on the shared h_0, D's
  last layer composed into the next first layer, bias rows included). Element-wise work
  (ELU, tanh, LayerNorm, sampling, top-k) is not counted;
* the machine's fp32 matmul peak: best GFLOP/s of ``torch.mm`` on 2048 x 2048 with the same
  thread count, measured right before each timed set of plans (the host's speed drifts);
* the floor = nominal FLOPs / peak, and the ratio = plan time / floor, per set (the set's
  median time against the peak measured just before it); the table shows the median and
  the best set.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

# Runs as `python benchmarks/X.py`, so sys.path[0] is benchmarks/ and `_bench` imports.
from _bench import machine_info, make_report, matmul_peak, run_worker, write_report

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

PEAK_SIZE = 2048


# ------------------------------------------------------------------------------------------------
# Analytic FLOPs (multiply-adds; x2 at the end)


def _mlp(sizes: list[int], *, bias_rows: bool = False) -> int:
    extra = 1 if bias_rows else 0
    return sum((i + extra) * o for i, o in zip(sizes[:-1], sizes[1:], strict=True))


def plan_flops(preset, horizon: int) -> dict[str, int]:
    """FLOPs of one plan: ``nominal`` and ``executed`` (see the module docstring)."""
    m, cem = preset.model, preset.cem
    d_h, u, z, nl = m.state_embed_dim, m.hidden_dim, m.skill_dim, m.num_layers
    s, p, it, n = cem.num_samples, cem.num_policy_trajs, cem.iterations, horizon
    c = s + p
    hid = [u] * (nl - 1)
    dyn = _mlp([d_h + z, *hid, d_h])
    rew = _mlp([d_h + z, *hid, 1])
    pi = _mlp([d_h, *hid, 2 * z])
    nominal = it * c * (n * (dyn + rew) + 2 * rew + pi) + p * n * (pi + dyn + rew)

    # The fused evaluator (packed [W^T | b] weights: +1 input row per layer).
    hidden_pair = 2 * (nl - 2) * u * (u + 1)  # D's and R's hidden layers (stacked bmm)
    step0 = (2 * u + 1) * (1 + z) + hidden_pair + (u + 1)
    step = (2 * u + 1) * z + (2 * u + 1) * (u + 1) + hidden_pair + (u + 1)
    d_last = d_h * (u + 1)
    gauss = step0 + (n - 1) * step + d_last
    pi_x = _mlp([d_h, *hid, 2 * z], bias_rows=True)
    q_x = 2 * _mlp([d_h + z, *hid, 1], bias_rows=True)
    dyn_x = _mlp([d_h + z, *hid, d_h], bias_rows=True)
    rew_x = _mlp([d_h + z, *hid, 1], bias_rows=True)
    executed = it * (s * gauss + c * (pi_x + q_x)) + p * n * (pi_x + dyn_x + rew_x)
    return {"nominal": 2 * nominal, "executed": 2 * executed}


# ------------------------------------------------------------------------------------------------
# Measurement (one preset per subprocess)


def _time_plans(plan, reps: int) -> tuple[list[float], list[float]]:
    wall, cpu = [], []
    for _ in range(reps):
        t, c = time.perf_counter(), time.thread_time()
        plan()
        cpu.append(time.thread_time() - c)
        wall.append(time.perf_counter() - t)
    return wall, cpu


def worker(name: str, sets: int, reps: int, warmup: int, threads: int, plain: bool) -> dict:
    import torch

    from skimo_cli.engine.device import fused_enabled
    from skimo_cli.engine.planner import PlannerModel, cem_plan, planning_schedule
    from skimo_cli.engine.world_model import build_model
    from skimo_cli.presets import load_preset

    torch.set_num_threads(threads)
    preset = load_preset(name, [])
    cem, rl = preset.cem, preset.rl
    end = max(cem.horizon_decay_steps, cem.std_decay_steps)
    schedule = planning_schedule(cem, rl, end)
    model = build_model(preset)
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        h0 = model.encode(torch.randn(preset.env.obs_dim, generator=g))
    flops = plan_flops(preset, schedule.horizon)
    a, b = torch.randn(PEAK_SIZE, PEAK_SIZE), torch.randn(PEAK_SIZE, PEAK_SIZE)
    out = torch.empty(PEAK_SIZE, PEAK_SIZE)
    matmul_peak(a, b, 2, out=out)  # warm-up

    # "fused": what a run plans with (the plain evaluator under SKIMO_FUSED=0, for the
    # switch's A/B in native_ab.py); "plain": the modules' own forward, always
    variants = {"fused": PlannerModel.from_model(model, model.prior)}
    if fused_enabled():
        assert variants["fused"].fused is not None, "the fused evaluator does not cover this preset"
    if plain:
        variants["plain"] = PlannerModel.from_model(model, model.prior, fused=False)
    result: dict = {
        "preset": name,
        "planning_horizon": schedule.horizon,
        "env_step": end,
        "hidden_dim": preset.model.hidden_dim,
        "state_embed_dim": preset.model.state_embed_dim,
        "candidates": cem.num_samples + cem.num_policy_trajs,
        "iterations": cem.iterations,
        "gflop_nominal": flops["nominal"] / 1e9,
        "gflop_executed": flops["executed"] / 1e9,
    }
    for key, fns in variants.items():

        def plan(fns=fns):
            cem_plan(fns, h0, None, schedule, cem, rl.gamma, g, explore=True)

        for _ in range(warmup):
            plan()
        peaks, walls, cpus, ratios = [], [], [], []
        for _ in range(sets if key == "fused" else max(1, sets // 2)):
            peak = matmul_peak(a, b, out=out)  # right before each timed set
            wall, cpu = _time_plans(plan, reps)
            peaks.append(peak)
            walls += wall
            cpus += cpu
            ratios.append(statistics.median(wall) / (flops["nominal"] / (peak * 1e9)))
        best_peak = max(peaks)
        result[key] = {
            "ms_per_plan": [1e3 * t for t in walls],
            "cpu_ms_per_plan": [1e3 * t for t in cpus],
            "median_ms": 1e3 * statistics.median(walls),
            "min_ms": 1e3 * min(walls),
            "median_cpu_ms": 1e3 * statistics.median(cpus),
            "matmul_peak_gflops_per_set": peaks,
            "matmul_peak_gflops": best_peak,
            "floor_ms": 1e3 * flops["nominal"] / (best_peak * 1e9),
            "ratio_per_set": ratios,
            "ratio_median": statistics.median(ratios),
            "ratio_best": min(ratios),
            "ratio_min_time_best_peak": min(walls) / (flops["nominal"] / (best_peak * 1e9)),
            "achieved_gflops_executed": flops["executed"] / statistics.median(walls) / 1e9,
        }
    return result


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="2 sets of 3 timed plans per preset")
    ap.add_argument(
        "--out",
        default=str(ROOT / "benchmarks" / "results" / "plan.json"),
        help="write the JSON here ('' to skip)",
    )
    ap.add_argument("--presets", nargs="+", default=["maze", "kitchen", "calvin"])
    ap.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch threads for the plans and the peak (default 1: a plan is a chain of small "
        "matmuls, and on a shared 2-core host 2 threads stall on each other's time slices)",
    )
    ap.add_argument("--no-plain", action="store_true", help="skip the plain-evaluator reference")
    ap.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    sets, reps, warmup = (2, 3, 2) if args.quick else (5, 5, 3)
    if args.worker:
        res = worker(args.worker, sets, reps, warmup, args.threads, not args.no_plain)
        print(json.dumps(res))
        return 0

    results = []
    load_before = os.getloadavg()
    for name in args.presets:
        cmd = [sys.executable, __file__, "--worker", name, "--threads", str(args.threads)]
        cmd += ["--quick"] if args.quick else []
        cmd += ["--no-plain"] if args.no_plain else []
        results.append(run_worker(cmd))
    report = make_report(
        machine_info(args.threads),
        load_before,
        results,
        flops="2 per multiply-add of every matmul; nominal = iterations x C x (n (D + R) + "
        "Q + pi) + N_pi x n x (pi + D + R); executed = what the fused evaluator multiplies",
    )
    head = (
        f"{'preset':8s} {'N':>2s} {'eval':6s} {'ms med':>7s} {'ms min':>7s} {'cpu ms':>7s} "
        f"{'GFLOP':>6s} {'exec':>5s} {'peak':>5s} {'floor':>6s} {'ratio':>6s} {'best':>5s}"
    )
    print(head)
    for r in results:
        for key in ("fused", "plain"):
            if key not in r:
                continue
            v = r[key]
            print(
                f"{r['preset']:8s} {r['planning_horizon']:2d} {key:6s} {v['median_ms']:7.1f} "
                f"{v['min_ms']:7.1f} {v['median_cpu_ms']:7.1f} {r['gflop_nominal']:6.2f} "
                f"{r['gflop_executed']:5.2f} {v['matmul_peak_gflops']:5.0f} {v['floor_ms']:6.1f} "
                f"{v['ratio_median']:6.2f} {v['ratio_best']:5.2f}"
            )
    print(
        "GFLOP: nominal per plan (exec: what the fused evaluator multiplies); peak: best 2048^2 "
        "fp32 torch.mm GFLOP/s on the same threads; floor = GFLOP / peak; ratio: plan time / "
        "floor per timed set, median (best) over the sets, each against the peak measured "
        "just before it."
    )
    print(f"load average before {load_before}, after {report['load_average_after']}")
    write_report(args.out, report)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
