"""Benchmark one pre-training update (Eq. 5 forward + backward + Adam + target EMA).

    python benchmarks/pretrain.py [--quick] [--out benchmarks/results/pretrain.json]
                                  [--presets maze kitchen] [--threads 1 2]

For each preset at its full Table 2 sizes and batch (512) and each thread count (default 1 and
2; the target of issue 3 is stated against the ~150 GFLOP/s peak, which is this host's
1-thread peak), each measured in its own fresh subprocess, it reports:

* updates/s (median over the timed updates, after warm-up updates),
* peak RSS of that subprocess (``resource.getrusage``; includes torch's own ~300 MB),
* the FLOPs of one update, counted analytically from the layer sizes (below),
* the machine's fp32 matmul peak: best GFLOP/s of ``torch.mm`` on 2048x2048 with the same
  thread count, measured in the same subprocess right before each timed update,
* achieved FLOP/s = FLOPs / median update time, and that as a fraction of the best peak
  (``%peak``), plus the median over updates of each update's FLOP/s against the peak measured
  just before it (``%adj``; the host's speed drifts, so this pairs measurements in time).

What the FLOP count includes: every matmul of the update, 2*in*out per row per Linear forward;
backward 2*in*out per row for the weight gradient plus 2*in*out per row for the input gradient
wherever the input needs one (not for layers fed by observations or actions, and no backward
for the no-grad target encoder). LSTM: the input projection over all B*N*H steps, the
recurrent matmul over the H-1 steps that have a nonzero h (h_0 = 0 is skipped, as computed),
and the output Linear. Not counted: element-wise work (activations, LayerNorm, the MC-KL
over K samples, Adam), which is real time but no matmul FLOPs, so the fraction of peak is a
lower bound on hardware use. Other processes may share the cores while this runs; the JSON
records the load average before and after.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import sys
import time
from pathlib import Path

# Runs as `python benchmarks/X.py`, so sys.path[0] is benchmarks/ and `_bench` imports.
from _bench import machine_info, make_report, matmul_rate, run_worker, write_report

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))


# ------------------------------------------------------------------------------------------------
# Analytic FLOPs


def _mlp_layers(in_dim: int, hidden: int, out_dim: int, layers: int) -> list[tuple[int, int]]:
    dims = [in_dim] + [hidden] * (layers - 1) + [out_dim]
    return list(zip(dims[:-1], dims[1:], strict=True))


def _mlp(rows: int, shapes: list[tuple[int, int]], *, grad: bool, input_grad: bool) -> dict:
    fwd = sum(2 * i * o for i, o in shapes) * rows
    if not grad:
        return {"forward": fwd, "backward": 0}
    first = 2 * shapes[0][0] * shapes[0][1] * rows
    bwd = fwd + (fwd if input_grad else fwd - first)  # weight grads + input grads
    return {"forward": fwd, "backward": bwd}


def update_flops(preset) -> dict[str, dict[str, int]]:
    """Matmul FLOPs of one pre-training update, by component (see the module docstring)."""
    m, env, pt = preset.model, preset.env, preset.pretrain
    b, n, h = pt.batch_size, pt.num_skills, m.skill_horizon
    od, ad, u, dh, z, nl = (
        env.obs_dim,
        env.action_dim,
        m.hidden_dim,
        m.state_embed_dim,
        m.skill_dim,
        m.num_layers,
    )
    r_ll, r_skill, r_hl = b * n * h, b * n, b * (n + 1)
    enc = _mlp_layers(od, u, dh, m.state_encoder_layers)
    out: dict[str, dict[str, int]] = {
        "E^L (LL encoder, B*N*H states)": _mlp(r_ll, enc, grad=True, input_grad=False),
        "E_psi (B*(N+1) states)": _mlp(r_hl, enc, grad=True, input_grad=False),
        "E^- target (B*N states, no grad)": _mlp(b * n, enc, grad=False, input_grad=False),
        "D rollout (B*N)": _mlp(
            r_skill, _mlp_layers(dh + z, u, dh, nl), grad=True, input_grad=True
        ),
        "O decoder (B*(N+1))": _mlp(
            r_hl, _mlp_layers(dh, u, 2 * od, m.obs_decoder_layers), grad=True, input_grad=True
        ),
        "p prior (B*N)": _mlp(r_skill, _mlp_layers(dh, u, 2 * z, nl), grad=True, input_grad=True),
    }
    # pi^L: first layer split into the per-step e part and the per-skill z part.
    pil = _mlp_layers(dh + z, u, 2 * ad, nl)
    rest = _mlp(r_ll, pil[1:], grad=True, input_grad=True)
    e_part = _mlp(r_ll, [(dh, u)], grad=True, input_grad=True)
    z_part = _mlp(r_skill, [(z, u)], grad=True, input_grad=True)
    out["pi^L (B*N*H)"] = {k: rest[k] + e_part[k] + z_part[k] for k in rest}
    if m.skill_encoder == "mlp":
        shapes = _mlp_layers(h * ad + dh, m.skill_encoder_hidden_dim, 2 * z, nl)
        out["q MLP (B*N)"] = _mlp(r_skill, shapes, grad=True, input_grad=True)
    else:
        lu = m.skill_encoder_hidden_dim
        parts = [
            _mlp(r_ll, [(dh, 4 * lu)], grad=True, input_grad=True),  # e_j @ W_ih[e]
            _mlp(r_ll, [(ad, 4 * lu)], grad=True, input_grad=False),  # a_j @ W_ih[a]
            _mlp(b * n * (h - 1), [(lu, 4 * lu)], grad=True, input_grad=True),  # h @ W_hh
            _mlp(r_skill, [(lu, 2 * z)], grad=True, input_grad=True),  # output Linear
        ]
        out["q LSTM (B*N*H steps)"] = {k: sum(p[k] for p in parts) for k in ("forward", "backward")}
    return out


# ------------------------------------------------------------------------------------------------
# Measurement (one preset per subprocess)


def synthetic_batch(preset, generator):
    import torch

    b, t = preset.pretrain.batch_size, preset.window_length
    od, ad = preset.env.obs_dim, preset.env.action_dim
    obs = torch.randn(b, t, od, generator=generator)
    if preset.env.kind == "maze":
        obs = torch.cat([20 + 10 * obs[..., :2], obs[..., 2:]], -1)
    actions = torch.rand(b, t - 1, ad, generator=generator) * 2 - 1
    return {"obs": obs, "actions": actions}


def worker(name: str, overlays: list[str], warmup: int, timed: int, threads: int) -> dict:
    import torch

    from skimo_cli.engine import PretrainLearner, build_model
    from skimo_cli.presets import load_preset

    torch.set_num_threads(threads)
    preset = load_preset(name, overlays)
    a, b = torch.randn(2048, 2048), torch.randn(2048, 2048)
    matmul_rate(a, b, 3)  # warm-up
    learner = PretrainLearner(build_model(preset), preset)
    g = torch.Generator().manual_seed(0)
    batch = synthetic_batch(preset, g)
    for _ in range(warmup):
        learner.update(batch, g)
    flops = update_flops(preset)
    total = sum(v["forward"] + v["backward"] for v in flops.values())
    times, peaks = [], []
    for _ in range(timed):
        # The machine's speed drifts (shared host): measure the matmul peak right before each
        # timed update, so each update also has a fraction of the peak measured next to it.
        peaks.append(max(matmul_rate(a, b, 4)))
        t = time.perf_counter()
        learner.update(batch, g)
        times.append(time.perf_counter() - t)
    med = statistics.median(times)
    best_peak = max(peaks)
    return {
        "preset": name,
        "threads": threads,
        "overlays": overlays,
        "batch_size": preset.pretrain.batch_size,
        "num_skills": preset.pretrain.num_skills,
        "skill_horizon": preset.model.skill_horizon,
        "kl_samples": preset.model.kl_samples,
        "update_seconds": times,
        "median_update_seconds": med,
        "min_update_seconds": min(times),
        "updates_per_second": 1.0 / med,
        "gflop_per_update": total / 1e9,
        "gflop_breakdown": {k: (v["forward"] + v["backward"]) / 1e9 for k, v in flops.items()},
        "achieved_gflops": total / med / 1e9,
        "matmul_peak_gflops_per_update": peaks,
        "matmul_peak_gflops": best_peak,
        "matmul_peak_size": 2048,
        "fraction_of_peak": total / med / 1e9 / best_peak,
        "fraction_of_adjacent_peak_median": statistics.median(
            total / t / 1e9 / p for t, p in zip(times, peaks, strict=True)
        ),
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="1 warm-up + 2 timed updates per preset")
    ap.add_argument(
        "--out",
        default=str(ROOT / "benchmarks" / "results" / "pretrain.json"),
        help="write the JSON here",
    )
    ap.add_argument("--presets", nargs="+", default=["maze", "kitchen"])
    ap.add_argument(
        "--threads", type=int, nargs="+", default=[1, 2], help="torch thread counts to measure"
    )
    ap.add_argument("--overlays", nargs="*", default=[], help="preset overlays, e.g. official")
    ap.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    warmup, timed = (1, 2) if args.quick else (2, 9)
    if args.worker:
        print(json.dumps(worker(args.worker, args.overlays, warmup, timed, args.threads[0])))
        return 0

    results = []
    load_before = os.getloadavg()
    for name in args.presets:
        for threads in args.threads:
            cmd = [sys.executable, __file__, "--worker", name, "--threads", str(threads)]
            cmd += ["--quick"] if args.quick else []
            cmd += ["--overlays", *args.overlays] if args.overlays else []
            results.append(run_worker(cmd))
    report = make_report(machine_info(args.threads), load_before, results)
    header = (
        f"{'preset':10s} {'thr':>3s} {'upd/s':>6s} {'s/upd':>6s} {'GFLOP':>6s} {'GFLOP/s':>8s} "
        f"{'peak':>6s} {'%peak':>6s} {'%adj':>6s} {'RSS MiB':>8s}"
    )
    print(header)
    for r in results:
        print(
            f"{r['preset']:10s} {r['threads']:3d} {r['updates_per_second']:6.2f} "
            f"{r['median_update_seconds']:6.3f} "
            f"{r['gflop_per_update']:6.1f} {r['achieved_gflops']:8.1f} "
            f"{r['matmul_peak_gflops']:6.0f} {100 * r['fraction_of_peak']:5.1f}% "
            f"{100 * r['fraction_of_adjacent_peak_median']:5.1f}% {r['peak_rss_mib']:8.0f}"
        )
    print(
        "%peak: FLOPs / median update time / best 2048^2 matmul rate; %adj: median over updates "
        "of the same against the matmul rate measured just before that update."
    )
    print(f"load average before {load_before}, after {report['load_average_after']}")
    write_report(args.out, report)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
