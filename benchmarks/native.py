"""Benchmark the native element-wise kernels (``skimo_cli.engine.native``) against PyTorch.

    python benchmarks/native.py [--out benchmarks/results/native.json] [--threads 1 2]

For the shapes the planner and the networks use, the best of 5 timed runs of many calls, in
microseconds per call and nanoseconds per value, with 1 and 2 torch threads:

* ELU in place on a [2, 128, 512] view of a [2, 129, 512] buffer (a Maze plan's stacked
  hidden activations) and on a contiguous [1280, 128] tensor (the downstream update's critic
  rows): the native kernel against PyTorch's clamp(x, 0, e^x - 1) in three passes (what the
  fallback runs) and against ``F.elu``;
* the ELU backward from its output, g * (1 + min(out, 0)), [1280, 128]: native against the
  two PyTorch passes of the fallback;
* LayerNorm + tanh of a feature-major [128, 512] activation (R's first layer in the planner):
  native against the seven PyTorch ops of the planner's fallback;
* the downstream update's kernels, each against the PyTorch path its caller runs without it:
  the Monte-Carlo KL's round trip and moments over K = 100 samples of [128, 10, 10] (the
  actor's KL, with the gradient statistics), the twin Q's input block (bias, LayerNorm,
  affine, tanh) forward + backward over 1,280 rows including its two matmuls, and the heads'
  in-place bias + ELU on [2, 1280, 128]; and the KL's noise, 1.28 M standard normals of one
  key (Philox4x32-10 + Box-Muller) against ``torch.randn``.

Each kernel is called directly, whatever the thread rule of ``native`` would choose; the table
says which one that rule picks. The JSON records the kernels' status line.

Two threads: a library that shares torch's OpenMP runtime (the status line ends "torch's
threads") splits each kernel over the team from 32 k elements on (``native.PARALLEL_MIN_ELEMS``),
so the two-thread rows time the kernels on both cores; all of them beat PyTorch's passes split
over the same cores. A library on one thread (no OpenMP) loses to those split passes for the
plain ELU kernels in isolation, which is why ``native`` then leaves big tensors to PyTorch.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from _bench import machine_info, make_report, run_worker, write_report

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))


def _best_us(fn, calls: int) -> float:
    for _ in range(max(10, calls // 20)):
        fn()
    best = float("inf")
    for _ in range(5):
        t = time.perf_counter()
        for _ in range(calls):
            fn()
        best = min(best, (time.perf_counter() - t) / calls)
    return best * 1e6


def worker(threads: int) -> dict:
    import torch
    import torch.nn.functional as F

    from skimo_cli.engine import native

    torch.set_num_threads(threads)
    lib = native.library()
    if lib is None:
        raise SystemExit(f"native kernels unavailable: {native.status()}")
    g = torch.Generator().manual_seed(0)
    zero = torch.zeros(())
    rows = []

    def add(case, numel, impl, us, picked):
        rows.append(
            {
                "case": case,
                "impl": impl,
                "us_per_call": us,
                "ns_per_value": 1e3 * us / numel,
                "numel": numel,
                "picked_by_rule": picked,
            }  # fmt: skip
        )

    # ELU on the planner's stacked view, and on contiguous critic rows
    buf = torch.randn(2, 129, 512, generator=g) * 2
    view = buf[:, :128]
    dense = torch.randn(1280, 128, generator=g) * 2
    for case, x in (("elu [2,128,512] view", view), ("elu [1280,128]", dense)):
        x0, tmp = x.clone(), torch.empty_like(x)
        lay = native._layout(x)
        numel = x.numel()
        rule = native._native_size_ok(numel)

        def nat(x=x, x0=x0, lay=lay):
            x.copy_(x0)
            lib.skimo_elu(x.data_ptr(), *lay)

        def three(x=x, x0=x0, tmp=tmp):
            x.copy_(x0)
            torch.exp(x, out=tmp).sub_(1.0)
            torch.clamp(x, min=zero, max=tmp, out=x)

        def felu(x=x, x0=x0):
            x.copy_(x0)
            F.elu_(x)

        def copy_only(x=x, x0=x0):
            x.copy_(x0)

        base = _best_us(copy_only, 2000)  # the reset copy, subtracted from each
        add(case, numel, "native", _best_us(nat, 2000) - base, rule)
        add(case, numel, "pytorch 3 passes", _best_us(three, 2000) - base, not rule)
        add(case, numel, "F.elu", _best_us(felu, 2000) - base, False)

    # ELU backward from the output
    out = F.elu(dense)
    grad = torch.randn(1280, 128, generator=g)
    dst = torch.empty_like(grad)
    numel = grad.numel()
    rule = native._native_size_ok(numel)
    add("elu backward [1280,128]", numel, "native",
        _best_us(lambda: lib.skimo_elu_grad(grad.data_ptr(), out.data_ptr(), dst.data_ptr(),
                                            numel), 2000), rule)  # fmt: skip

    def grad_torch():
        t = torch.clamp_max(out, 0.0, out=dst)
        torch.addcmul(grad, grad, t, out=t)

    add("elu backward [1280,128]", numel, "pytorch 2 passes", _best_us(grad_torch, 2000), not rule)

    # LayerNorm + tanh, feature-major [u, M]
    u, m = 128, 512
    y = torch.randn(u, m, generator=g)
    y -= y.mean(0)
    w, b = torch.rand(u, generator=g) + 0.5, torch.randn(u, generator=g)
    o, scr = torch.empty_like(y), torch.empty_like(y)
    w_col, b_full, eps = w[:, None] * u**0.5, b[:, None].expand(u, m).contiguous(), u * 1e-5
    w_s = (w * u**0.5).contiguous()
    eps_t = torch.tensor(eps)
    rule = native._native_size_ok(y.numel())
    add("layernorm+tanh [128,512]", y.numel(), "native",
        _best_us(lambda: native.try_ln_tanh(y, w_s, b, eps, o), 2000), rule)  # fmt: skip

    def ln_torch():
        torch.mul(y, y, out=scr)
        r = scr.sum(-2, keepdim=True).add_(eps_t).rsqrt_()
        torch.matmul(w_col, r, out=scr)
        torch.addcmul(b_full, y, scr, out=o).tanh_()

    add("layernorm+tanh [128,512]", y.numel(), "pytorch 7 ops", _best_us(ln_torch, 2000), not rule)

    # The RL update's kernels: each against the PyTorch path the same function runs without it
    from skimo_cli.engine import distributions, nets

    def without(name, fn):
        """fn() with native.<name> switched off (the PyTorch path of the caller)."""
        saved = getattr(native, name)
        setattr(native, name, lambda *a, **k: None if name.startswith("try_round") else False)
        try:
            return fn()
        finally:
            setattr(native, name, saved)

    # MC-KL round trip + moments, the actor's KL: K = 100 samples of [128, 10, 10], with grad
    k, shape = 100, (128, 10, 10)
    loc = (torch.rand(shape, generator=g) * 2 - 1) * 2
    scale = torch.rand(shape, generator=g) + 0.05
    loc.requires_grad_(True)
    noise = torch.randn(k, *shape, generator=g)
    center = loc.detach()
    numel = noise.numel()

    def moments():
        distributions._RoundTripMoments.apply(loc, scale, noise, center)

    simd = bool(lib.skimo_simd())
    add("mc-kl round trip [100,1280,10]", numel, "native", _best_us(moments, 50), simd)
    add("mc-kl round trip [100,1280,10]", numel, "pytorch ops",
        without("try_round_trip_moments", lambda: _best_us(moments, 50)), not simd)  # fmt: skip

    # the twin Q's input block: [1280, 138] -> 2 heads x 128, forward + backward (with the
    # block's two matmuls, which are the same either way)
    critic = nets.Critic(138, 128, 5, 2, "elu", generator=torch.Generator().manual_seed(1))
    xin = torch.randn(1280, 138, generator=g, requires_grad=True)
    gup = torch.randn(2, 1280, 128, generator=g)
    params = (critic.first.weight, critic.first.bias, critic.ln_weight, critic.ln_bias)

    def block():
        out = nets._CriticInput.apply(xin, *params)
        torch.autograd.backward(out, gup)

    def block_off():
        return without("try_critic_in_fwd", lambda: without("try_critic_in_bwd",
                                                            lambda: _best_us(block, 200)))  # fmt: skip

    add("critic input fwd+bwd [2,1280,128]", 2 * 1280 * 128, "native", _best_us(block, 200), True)
    add("critic input fwd+bwd [2,1280,128]", 2 * 1280 * 128, "pytorch ops", block_off(), False)

    # the heads' hidden layers: bias + ELU in place on the bmm output
    yb0 = torch.randn(2, 1280, 128, generator=g) * 2
    yb, bb = yb0.clone(), torch.randn(2, 1, 128, generator=g)
    rule = native._native_size_ok(yb.numel())
    base = _best_us(lambda: yb.copy_(yb0), 1000)

    def bias_nat():
        yb.copy_(yb0)
        lib.skimo_bias_elu(yb.data_ptr(), 2, 1280, 128, bb.data_ptr())

    def bias_torch():
        yb.copy_(yb0)
        native._torch_elu_(yb.add_(bb))

    add("bias+elu [2,1280,128]", yb.numel(), "native", _best_us(bias_nat, 1000) - base, rule)
    add("bias+elu [2,1280,128]", yb.numel(), "pytorch 4 passes",
        _best_us(bias_torch, 1000) - base, not rule)  # fmt: skip

    # the KL's noise: 1.28 M standard normals of a key against torch.randn (mt19937)
    knoise = torch.empty(100, 128, 10, 10)
    gen = torch.Generator().manual_seed(0)
    add("kl noise 1.28 M normals", knoise.numel(), "native",
        _best_us(lambda: native.try_kl_normal(12345, knoise), 20), True)  # fmt: skip
    add("kl noise 1.28 M normals", knoise.numel(), "torch.randn",
        _best_us(lambda: torch.randn(knoise.shape, generator=gen, out=knoise), 20), False)  # fmt: skip
    return {"threads": threads, "native_kernels": native.status(), "rows": rows}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "native.json"))
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--worker", type=int, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker is not None:
        print(json.dumps(worker(args.worker)))
        return 0
    load_before = os.getloadavg()
    results = [run_worker([sys.executable, __file__, "--worker", str(t)]) for t in args.threads]
    print(f"{'case':<34} {'impl':<18} {'thr':>3} {'us/call':>8} {'ns/value':>8}  rule picks")
    for res in results:
        for r in res["rows"]:
            print(
                f"{r['case']:<34} {r['impl']:<18} {res['threads']:>3} {r['us_per_call']:>8.1f} "
                f"{r['ns_per_value']:>8.3f}  {'yes' if r['picked_by_rule'] else ''}"
            )
    print(f"native kernels: {results[0]['native_kernels']}")
    write_report(args.out, make_report(machine_info(args.threads), load_before, results))
    if args.out:
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
