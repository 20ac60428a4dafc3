"""Do the hand-written native kernels pay on this machine? (issue 28 item 1)

Interleaved A/B of ``SKIMO_NATIVE=1`` (the default: ``engine/_native.c`` through ctypes) against
``SKIMO_NATIVE=0`` (the same algebra in PyTorch ops) for the three costs the training loops are
made of: the pre-training update (``benchmarks/pretrain.py``'s worker), the downstream update
(``benchmarks/rl_update.py``) and one CEM plan (``benchmarks/plan.py``, fused evaluator), each
in its own fresh subprocess, rounds alternating the order (A B, B A, ...). Reports the median
time per setting and the ratio off/on (> 1: the kernels make it faster), with the CPU model.
The issue keeps a kernel only where the end-to-end loop it serves is >= 1.2x faster with it.

    python benchmarks/native_ab.py [--rounds 3] [--threads 1] [--out benchmarks/results/native_ab.json]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from _bench import machine_info, make_report, write_report  # noqa: E402

CASES = {
    # name: (script, worker args, the result field holding seconds per unit)
    "pretrain update, maze": ("pretrain.py", ["--worker", "maze", "--quick"], "median_update_seconds"),
    "pretrain update, kitchen": ("pretrain.py", ["--worker", "kitchen", "--quick"], "median_update_seconds"),
    "rl update, maze": ("rl_update.py", ["--worker", "maze", "--quick"], "median_ms"),
    "rl update, kitchen": ("rl_update.py", ["--worker", "kitchen", "--quick"], "median_ms"),
    "plan, maze N=10": ("plan.py", ["--worker", "maze", "--quick", "--no-plain"], "fused.median_ms"),
    "plan, kitchen N=3": ("plan.py", ["--worker", "kitchen", "--quick", "--no-plain"], "fused.median_ms"),
}  # fmt: skip


def _seconds(result: dict, field: str) -> float:
    """The value at dotted ``field`` of a worker's JSON, in seconds (``*_ms`` fields in ms)."""
    value = result
    for part in field.split("."):
        value = value[part]
    return float(value) / (1000 if field.endswith("_ms") else 1)


def run(case: str, native: bool, threads: int) -> dict:
    script, args, field = CASES[case]
    env = {**os.environ, "SKIMO_NATIVE": "1" if native else "0"}
    cmd = [sys.executable, str(ROOT / "benchmarks" / script), *args, "--threads", str(threads)]
    proc = subprocess.run(cmd, capture_output=True, text=True, check=True, env=env)
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    return {"case": case, "native": native, "seconds": _seconds(res, field), "raw": res}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "native_ab.json"))
    a = ap.parse_args(argv)
    load_before = os.getloadavg()
    results = []
    for r in range(a.rounds):
        for case in a.cases:
            for native in (True, False) if r % 2 == 0 else (False, True):
                got = run(case, native, a.threads)
                results.append(got)
                print(f"round {r} {case:26s} native={'on ' if native else 'off'} {got['seconds'] * 1000:9.1f} ms", flush=True)  # fmt: skip
    table = []
    for case in a.cases:
        on = [x["seconds"] for x in results if x["case"] == case and x["native"]]
        off = [x["seconds"] for x in results if x["case"] == case and not x["native"]]
        table.append({"case": case, "on_ms": 1000 * statistics.median(on),
                      "off_ms": 1000 * statistics.median(off),
                      "off_over_on": statistics.median(off) / statistics.median(on)})  # fmt: skip
    print(f"\n{'case':26s} {'native on':>10s} {'off':>10s} {'off/on':>7s}")
    for t in table:
        print(f"{t['case']:26s} {t['on_ms']:9.1f}ms {t['off_ms']:9.1f}ms {t['off_over_on']:7.3f}")
    report = make_report(machine_info([a.threads]), load_before, results, table=table)
    write_report(a.out, report)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
