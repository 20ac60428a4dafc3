"""Do the hand-written kernels pay on this machine? (issue 28 item 1)

Interleaved A/B of a switch, on against off, for the costs the training loops are made of: the
pre-training update (``benchmarks/pretrain.py``'s worker), the downstream update
(``benchmarks/rl_update.py``), one CEM plan (``benchmarks/plan.py``) and the end-to-end
downstream loop (``benchmarks/train.py``: Maze at N = 10 with update rounds, seconds per env
step), each in its own fresh subprocess, rounds alternating the order (A B, B A, ...). Reports
the median time per setting and the ratio off/on (> 1: the switch's code makes it faster), with
the CPU model. The issue keeps hand-written code only where the end-to-end loop it serves is
>= 1.2x faster with it.

``--switch native`` (default): ``SKIMO_NATIVE=1`` (``engine/_native.c`` through ctypes) against
``=0`` (the same algebra in PyTorch ops). ``--switch fused``: ``SKIMO_FUSED=1`` (the planner's
fused evaluator, the modules' fused autograd functions) against ``=0`` (plain PyTorch ops and
autograd); the native kernels stay as the environment sets them. ``--against SRC``: this
checkout's code ("on") against another checkout's ``src/`` folder ("off", e.g. a
``git worktree`` of the previous main), the same benchmark scripts timing both; "off / on" > 1
then says this checkout is faster.

    python benchmarks/native_ab.py [--switch native|fused | --against SRC] [--rounds 3]
                                   [--threads 1] [--cases ...]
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
    "train loop, maze N=10": ("train.py", ["--steps", "1000", "--out", "", "--json"], "with_updates_env_steps_per_s"),
    "train loop, kitchen N=3": ("train.py", ["--preset", "kitchen", "--steps", "1000", "--out", "", "--json"], "with_updates_env_steps_per_s"),
}  # fmt: skip
SWITCHES = {"native": "SKIMO_NATIVE", "fused": "SKIMO_FUSED"}


def _seconds(result: dict, field: str) -> float:
    """The value at dotted ``field`` of a worker's JSON, in seconds (``*_ms`` fields in ms,
    ``*_per_s`` rates inverted: seconds per unit)."""
    value = result
    for part in field.split("."):
        value = value[part]
    if field.endswith("_per_s"):
        return 1.0 / float(value)
    return float(value) / (1000 if field.endswith("_ms") else 1)


# Runs a benchmark script with another checkout's package: importing skimo_cli from SRC first
# makes every later ``skimo_cli.*`` import resolve inside that package (its __path__), whatever
# the script then puts on sys.path.
_AGAINST = (
    "import os, runpy, sys; src, script = sys.argv[1], sys.argv[2]; "
    "sys.path[:0] = [os.path.dirname(script), src]; import skimo_cli; "
    "sys.argv = sys.argv[2:]; runpy.run_path(script, run_name='__main__')"
)


def run(
    case: str, native: bool, threads: int, switch: str = "native", against: str | None = None
) -> dict:
    script, args, field = CASES[case]
    path = str(ROOT / "benchmarks" / script)
    if against is not None:  # "on": this checkout; "off": the package under ``against``
        env = dict(os.environ)
        head = [sys.executable, path] if native else [sys.executable, "-c", _AGAINST, against, path]
    else:
        env = {**os.environ, SWITCHES[switch]: "1" if native else "0"}
        head = [sys.executable, path]
    cmd = [*head, *args, "--threads", str(threads)]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if proc.returncode != 0:
        raise SystemExit(f"{case}: {' '.join(cmd[:3])} ... failed:\n{proc.stderr[-2000:]}")
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    if against is not None and not native:
        res["package"] = against
    return {"case": case, "native": native, "seconds": _seconds(res, field), "raw": res}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    ap.add_argument("--switch", choices=list(SWITCHES), default="native")  # "tree": --against
    ap.add_argument(
        "--against",
        default=None,
        metavar="SRC",
        help="A/B this checkout against the skimo_cli package in SRC (another checkout's src/)",
    )
    ap.add_argument("--out", default=None, help="default: benchmarks/results/<switch>_ab.json")
    a = ap.parse_args(argv)
    if a.against is not None:
        if not (Path(a.against) / "skimo_cli" / "__init__.py").is_file():
            ap.error(f"--against {a.against}: no skimo_cli package there (give a checkout's src/)")
        a.switch = "tree"
    load_before = os.getloadavg()
    results = []
    for r in range(a.rounds):
        for case in a.cases:
            for native in (True, False) if r % 2 == 0 else (False, True):
                got = run(case, native, a.threads, a.switch, a.against)
                results.append(got)
                side = ("this" if native else "base") if a.against else ("on " if native else "off")
                print(f"round {r} {case:26s} {a.switch}={side} {got['seconds'] * 1000:9.1f} ms", flush=True)  # fmt: skip
    table = []
    for case in a.cases:
        on = [x["seconds"] for x in results if x["case"] == case and x["native"]]
        off = [x["seconds"] for x in results if x["case"] == case and not x["native"]]
        table.append({"case": case, "on_ms": 1000 * statistics.median(on),
                      "off_ms": 1000 * statistics.median(off),
                      "off_over_on": statistics.median(off) / statistics.median(on)})  # fmt: skip
    print(f"\n{'case':26s} {a.switch + ' on':>10s} {'off':>10s} {'off/on':>7s}")
    for t in table:
        print(f"{t['case']:26s} {t['on_ms']:9.1f}ms {t['off_ms']:9.1f}ms {t['off_over_on']:7.3f}")
    extra = {"against": str(Path(a.against).resolve())} if a.against else {}
    report = make_report(
        machine_info([a.threads]), load_before, results, table=table, switch=a.switch, **extra
    )
    write_report(a.out or str(ROOT / "benchmarks" / "results" / f"{a.switch}_ab.json"), report)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
