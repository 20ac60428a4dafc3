"""Helpers shared by the benchmark scripts (machine description, matmul peak, worker runs, JSON).

Imported as ``from _bench import ...``: the scripts run as ``python benchmarks/X.py``, so
``sys.path[0]`` is this folder. Nothing here imports torch at module level (``maze.py`` does
not need it).
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import time
from pathlib import Path

NOTE = "other processes may share the cores during the measurement"


def cpu_model() -> str:
    """The CPU's model name from ``/proc/cpuinfo``, else ``platform.processor()``."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def machine_info(threads: int | list[int]) -> dict:
    """The host and torch build; ``threads``: the torch thread count(s) the benchmark used."""
    import torch

    return {
        "cpu": cpu_model(),
        "logical_cpus": os.cpu_count(),
        "torch_threads": threads,
        "torch": torch.__version__,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "mkl": torch.backends.mkl.is_available(),
        "mkldnn": torch.backends.mkldnn.is_available(),
    }


def matmul_rate(a, b, reps: int, out=None) -> list[float]:
    """GFLOP/s of ``reps`` timed square matmuls (same threads as the benchmark): ``a @ b``, or
    ``torch.mm(a, b, out=out)`` when ``out`` is given."""
    import torch

    size = a.shape[0]
    rates = []
    for _ in range(reps):
        if out is None:
            t = time.perf_counter()
            a @ b
        else:
            t = time.perf_counter()
            torch.mm(a, b, out=out)
        rates.append(2 * size**3 / (time.perf_counter() - t) / 1e9)
    return rates


def matmul_peak(a, b, reps: int = 3, out=None) -> float:
    """Best GFLOP/s of :func:`matmul_rate`."""
    return max(matmul_rate(a, b, reps, out))


def run_worker(cmd: list[str]) -> dict:
    """Run one ``--worker`` subprocess and parse the JSON on the last line of its stdout."""
    proc = subprocess.run(cmd, capture_output=True, text=True, check=True)
    return json.loads(proc.stdout.strip().splitlines()[-1])


def make_report(machine: dict, load_before, results: list, **extra) -> dict:
    """The JSON report: machine, load average before and now, the shared note, ``extra``, results."""
    return {
        "machine": machine,
        "load_average_before": load_before,
        "load_average_after": os.getloadavg(),
        "note": NOTE,
        **extra,
        "results": results,
    }


def write_report(out: str | Path, report: dict) -> None:
    """Write ``report`` as indented JSON to ``out`` (creating its folder); ``''`` skips."""
    if out:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
