"""Benchmark one downstream-RL update (Eq. 6 model step + Eq. 7 actor step + alpha + target EMA).

    python benchmarks/rl_update.py [--quick] [--out benchmarks/results/rl_update.json]
                                   [--cases maze kitchen ...] [--threads 1 2]

Each case runs in its own fresh subprocess at full Table 2 sizes (``rl.batch_size``: Maze 128,
N = 10; Kitchen 256, N = 3) on a synthetic batch, and reports the median ms per update, the
update's FLOPs counted analytically from the layer sizes, and the fp32 matmul peak (best
GFLOP/s of a 2048^2 ``torch.mm`` with the same threads) measured right before each timed
update; ``floor_ms`` = FLOPs / best peak, and ``x_floor`` = median time / floor (acceptance:
Maze within 2x). ``x_floor_one_thread_peak`` (column ``x 1thr``) reads the same median against
the *one-thread* peak, measured after the timed updates: the issue states its targets "on 2
cores" against "the peak" of this host, ~150 GFLOP/s, which is its one-thread matmul peak, so
a 2-thread row read that way is the issue's own definition; with one thread both agree.

FLOP count: every matmul of the update at 2*in*out per row per Linear forward; backward
2*in*out per row for each weight gradient that is needed plus 2*in*out per row for each input
gradient that is needed (none into observations, none into sg(h) inputs of the actor's first
layer; actor-side D and Q run with their parameters frozen, so only input gradients -- the fused
MLP and critic kernels skip the weight gradients of parameters without grad). Not counted:
element-wise work (activations, LayerNorm, the 100-sample MC-KLs, Adam), so the floor is a
lower bound. Other processes may share the cores (the JSON records the load average).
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
from _bench import machine_info, make_report, matmul_rate, run_worker, write_report

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

CASES = {
    "maze": ("maze", []),
    "kitchen": ("kitchen", []),
    "maze+official": ("maze", ["official"]),
}


def _shapes(in_dim: int, hidden: int, out_dim: int, layers: int) -> list[tuple[int, int]]:
    dims = [in_dim] + [hidden] * (layers - 1) + [out_dim]
    return list(zip(dims[:-1], dims[1:], strict=True))


def _cost(rows: int, shapes, *, weight_grad: bool, input_grad: bool, first_input_grad: bool):
    """(forward, backward) matmul FLOPs of an MLP over ``rows`` rows."""
    per = [2 * i * o * rows for i, o in shapes]
    fwd = sum(per)
    bwd = fwd if weight_grad else 0
    if input_grad:  # gradient into each layer's input (the first only if its input needs it)
        bwd += fwd - (0 if first_input_grad else per[0])
    elif weight_grad:  # weights of earlier layers need the gradient of later inputs
        bwd += fwd - per[0]
    return fwd, bwd


def update_flops(preset) -> dict[str, float]:
    """GFLOPs of one update by component."""
    m, env, rl = preset.model, preset.env, preset.rl
    b, n = rl.batch_size, rl.planning_horizon
    od, u, dh, z, nl = env.obs_dim, m.hidden_dim, m.state_embed_dim, m.skill_dim, m.num_layers
    enc = _shapes(od, u, dh, m.state_encoder_layers)
    dyn = _shapes(dh + z, u, dh, nl)
    pol = _shapes(dh, u, 2 * z, nl)
    head = _shapes(dh + z, u, 1, nl)  # one critic head (first Linear + MLP)
    train = not rl.freeze_model
    k = 2 if rl.reward_value_terms == "official" else 1
    out = {}
    out["E_psi (B(N+1), grad)"] = _cost(
        b * (n + 1), enc, weight_grad=train, input_grad=False, first_input_grad=False
    )
    out["E^- target (BN, no grad)"] = _cost(
        b * n, enc, weight_grad=False, input_grad=False, first_input_grad=False
    )
    out["E_frozen (B(N+1), no grad)"] = _cost(
        b * (n + 1), enc, weight_grad=False, input_grad=False, first_input_grad=False
    )
    out["D rollout (BN)"] = _cost(
        b * n, dyn, weight_grad=train, input_grad=train, first_input_grad=train
    )
    rq = _cost(k * b * n, head, weight_grad=True, input_grad=train, first_input_grad=train)
    out[f"R ({k}BN)"] = rq
    out[f"Q twin ({k}BN)"] = tuple(2 * x for x in rq)
    out["TD: pi (BN, no grad)"] = _cost(
        b * n, pol, weight_grad=False, input_grad=False, first_input_grad=False
    )
    out["TD: Q^- twin (BN, no grad)"] = tuple(
        2 * x
        for x in _cost(b * n, head, weight_grad=False, input_grad=False, first_input_grad=False)
    )
    if rl.prior_reg_critic:
        out["TD: p_frozen (BN)"] = _cost(
            b * n, pol, weight_grad=False, input_grad=False, first_input_grad=False
        )
    out["actor: pi(h_t) (BN)"] = _cost(
        b * n, pol, weight_grad=True, input_grad=False, first_input_grad=False
    )
    out["actor: p_frozen (BN)"] = _cost(
        b * n, pol, weight_grad=False, input_grad=False, first_input_grad=False
    )
    if rl.actor_objective == "imagined" and n > 1:
        r = b * (n - 1)
        out["actor: pi(h^_t), t>=1"] = _cost(
            r, pol, weight_grad=True, input_grad=True, first_input_grad=True
        )
        out["actor: D rollout (input grad)"] = _cost(
            r, dyn, weight_grad=False, input_grad=True, first_input_grad=True
        )
    out["actor: Q twin (BN, input grad)"] = tuple(
        2 * x for x in _cost(b * n, head, weight_grad=False, input_grad=True, first_input_grad=True)
    )
    return {key: (f + bw) / 1e9 for key, (f, bw) in out.items()}


def synthetic_batch(preset, generator):
    import torch

    b, n = preset.rl.batch_size, preset.rl.planning_horizon
    od, zd = preset.env.obs_dim, preset.model.skill_dim
    obs = torch.randn(b, n + 1, od, generator=generator)
    if preset.env.kind == "maze":
        obs = torch.cat([20 + 10 * obs[..., :2], obs[..., 2:]], -1)
    return {
        "obs": obs,
        "skills": torch.rand(b, n, zd, generator=generator) * 2 - 1,
        "rewards": torch.rand(b, n, generator=generator),
        "dones": (torch.rand(b, n, generator=generator) < 0.05).float(),
    }


def worker(case: str, warmup: int, timed: int, threads: int) -> dict:
    import torch

    from skimo_cli.engine.rl_learner import RLLearner
    from skimo_cli.engine.world_model import build_model
    from skimo_cli.presets import load_preset, preset_to_dict

    torch.set_num_threads(threads)
    name, overlays = CASES[case]
    preset = load_preset(name, overlays)
    model = build_model(preset)
    payload = {
        "kind": "pretrain",
        "preset": preset_to_dict(preset),
        "state": {"model": model.state_dict()},
    }
    learner = RLLearner.from_pretrained(payload, preset)
    g = torch.Generator().manual_seed(0)
    batch = synthetic_batch(preset, g)
    a, bm = torch.randn(2048, 2048), torch.randn(2048, 2048)
    matmul_rate(a, bm, 3)
    for _ in range(warmup):
        learner.update(batch, g)
    breakdown = update_flops(preset)
    total = sum(breakdown.values())
    times, peaks = [], []
    for _ in range(timed):
        peaks.append(max(matmul_rate(a, bm, 3)))
        t = time.perf_counter()
        learner.update(batch, g)
        times.append(time.perf_counter() - t)
    med, best = statistics.median(times), max(peaks)
    floor = total / best
    # The issue states the target against "the peak" of this 2-core host, ~150 GFLOP/s: its
    # one-thread matmul peak. Measured here too, so multi-thread rows can be read that way.
    torch.set_num_threads(1)
    peak_1t = max(max(matmul_rate(a, bm, 3)) for _ in range(3))
    if threads == 1:  # the same quantity: the best of both measurements
        peak_1t = max(peak_1t, best)
    torch.set_num_threads(threads)
    rl = preset.rl
    return {
        "case": case,
        "threads": threads,
        "preset": name,
        "overlays": overlays,
        "batch_size": rl.batch_size,
        "planning_horizon": rl.planning_horizon,
        "reward_value_terms": rl.reward_value_terms,
        "actor_objective": rl.actor_objective,
        "kl_samples": preset.model.kl_samples,
        "update_ms": [1e3 * t for t in times],
        "median_ms": 1e3 * med,
        "min_ms": 1e3 * min(times),
        "gflop_per_update": total,
        "gflop_breakdown": breakdown,
        "matmul_peak_gflops_per_update": peaks,
        "matmul_peak_gflops": best,
        "floor_ms": 1e3 * floor,
        "x_floor": med / floor,
        "x_floor_adjacent_median": statistics.median(
            t / (total / p) for t, p in zip(times, peaks, strict=True)
        ),
        "one_thread_peak_gflops": peak_1t,
        "x_floor_one_thread_peak": med / (total / peak_1t),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="2 warm-up + 5 timed updates per case")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "rl_update.json"))
    ap.add_argument("--cases", nargs="+", default=["maze", "kitchen"], choices=sorted(CASES))
    ap.add_argument(
        "--threads",
        type=int,
        nargs="+",
        default=None,
        help="torch thread counts to run each case at",
    )
    ap.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    warmup, timed = (2, 5) if args.quick else (5, 20)
    import torch

    thread_counts = args.threads or [torch.get_num_threads()]
    if args.worker:
        print(json.dumps(worker(args.worker, warmup, timed, thread_counts[0])))
        return 0
    load_before = os.getloadavg()
    results = []
    for threads in thread_counts:
        for case in args.cases:
            cmd = [sys.executable, __file__, "--worker", case, "--threads", str(threads)]
            cmd += ["--quick"] if args.quick else []
            results.append(run_worker(cmd))
    report = make_report(machine_info(thread_counts), load_before, results)
    print(
        f"{'case':22s} {'thr':>3s} {'B':>4s} {'N':>3s} {'GFLOP':>6s} {'peak':>6s} {'floor ms':>9s} "
        f"{'median ms':>10s} {'x floor':>8s} {'x adj':>6s} {'x 1thr':>6s}"
    )
    for r in results:
        print(
            f"{r['case']:22s} {r['threads']:3d} {r['batch_size']:4d} {r['planning_horizon']:3d} "
            f"{r['gflop_per_update']:6.2f} "
            f"{r['matmul_peak_gflops']:6.0f} {r['floor_ms']:9.1f} {r['median_ms']:10.1f} "
            f"{r['x_floor']:8.2f} {r['x_floor_adjacent_median']:6.2f} "
            f"{r['x_floor_one_thread_peak']:6.2f}"
        )
    print(f"load average before {load_before}, after {report['load_average_after']}")
    write_report(args.out, report)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
