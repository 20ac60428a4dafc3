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
from importlib import metadata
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


def package_version(dist: str) -> str | None:
    """The installed version of distribution ``dist``, or None."""
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def host_info(**extra) -> dict:
    """CPU, core counts, platform and Python, plus ``extra`` (e.g. package versions)."""
    try:
        usable: int | None = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count()
    return {
        "cpu_model": cpu_model(),
        "cpu_count": os.cpu_count(),
        "usable_cores": usable,
        "platform": platform.platform(),
        "python": platform.python_version(),
        **extra,
    }


def time_steps(env, actions, *, reset_when_done: bool = True) -> float:
    """Seconds to step ``env`` through ``actions`` after ``env.reset(seed=0)``, resetting at
    episode ends (``reset_when_done``) or never (an unwrapped env that does not end)."""
    env.reset(seed=0)
    t = time.perf_counter()
    for a in actions:
        out = env.step(a)
        if reset_when_done and (out[2] or out[3]):
            env.reset()
    return time.perf_counter() - t


def time_resets(env, count: int, *, seeded: bool = False) -> float:
    """Seconds for ``count`` resets of ``env`` (seeds 0..count-1 with ``seeded``)."""
    t = time.perf_counter()
    for i in range(count):
        env.reset(seed=i) if seeded else env.reset()
    return time.perf_counter() - t


def machine_info(threads: int | list[int]) -> dict:
    """The host and torch build; ``threads``: the torch thread count(s) the benchmark used."""
    import torch

    from skimo_cli.engine import native

    return {
        "cpu": cpu_model(),
        "logical_cpus": os.cpu_count(),
        "torch_threads": threads,
        "torch": torch.__version__,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "mkl": torch.backends.mkl.is_available(),
        "mkldnn": torch.backends.mkldnn.is_available(),
        "native_kernels": native.status(),  # engine/native.py: on, or off and why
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


def print_rows(rows: list[tuple[str, str]]) -> None:
    """Print (label, value) rows with the labels padded to one width."""
    width = max(len(k) for k, _ in rows)
    for k, v in rows:
        print(f"{k:<{width}}  {v}")


def train_job(tmp, episode_length: int, name: str, preset_name: str = "maze"):
    """A downstream ``TrainRun`` on a Table 2 preset (Maze: N = 10; Kitchen: N = 3) with random
    weights (speed does not depend on them) in the folder ``tmp``: its schedules at their end
    (full planning horizon, past warm-up), the warm-up burst done, no evaluation, checkpoint or
    plan log due. What ``train.py`` and ``threads.py`` time."""
    import torch

    from skimo_cli.engine.loops.downstream import TrainRun
    from skimo_cli.engine.world_model import build_model
    from skimo_cli.presets import load_preset, preset_to_dict
    from skimo_cli.runlog.rundir import create_run_dir

    preset = load_preset(
        preset_name, [], [f"env.episode_length={episode_length}", "rl.total_steps=100000000"]
    )
    model = build_model(preset)
    payload = {
        "kind": "pretrain",
        "path": "<random init>",
        "preset": preset_to_dict(preset),
        "state": {"model": model.state_dict()},
    }
    run = create_run_dir(Path(tmp), preset, name, seed=0, device="cpu", argv=[])
    job = TrainRun(preset, payload, run, device=torch.device("cpu"), seed=0)
    job.env_step = job.schedule_step = preset.rl.warmup_steps + preset.cem.horizon_decay_steps
    job.next_eval = job.next_checkpoint = job.next_plan_log = 10**12
    # the steady state: the warm-up's make-up burst (rl.warmup_update_burst, 1,000 updates at
    # Maze sizes, once per run) would otherwise land in the timed episode and decide the rate
    job.burst_done = True
    return preset, job
