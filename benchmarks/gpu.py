"""The engine on a GPU (issue 28 item 3): a CEM plan, a downstream update, a pre-training update
and a downstream train loop, on ``--device`` (default cuda), with the same quantities as the CPU
benchmarks (median seconds per plan / update, env steps/s of the loop).

    python benchmarks/gpu.py [--device cuda] [--quick] [--loop-steps 20000] [--out benchmarks/results/gpu.json]

Timings synchronise the device before reading the clock (``torch.cuda.synchronize``), so they
include every kernel a call launched. The networks are randomly initialised (speed does not
depend on the weights); batches are synthetic, as in ``rl_update.py`` and ``pretrain.py``; the
train loop is the real ``TrainRun`` on the Table 2 Maze preset with the planning schedules at
their end (N = 10) and the env step past warm-up, as in ``train.py`` (its first 2,000-step
episode fills the replay, so updates start with the second). ``--device cpu`` runs the
same code on the CPU (how the script is checked on a machine without a GPU).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))
sys.path.insert(0, str(ROOT / "benchmarks"))
from _bench import machine_info, make_report, write_report  # noqa: E402


def _sync(device) -> None:
    import torch

    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _timed(fn, device, warmup: int, timed: int) -> list[float]:
    """Seconds per call. On CUDA the timed calls run under ``torch.cuda.set_sync_debug_mode
    ("error")``: a call that makes the host wait for the device (an ``.item()``, a ``float()``
    of a CUDA tensor, a blocking copy) fails the benchmark instead of being timed."""
    import torch

    for _ in range(warmup):
        fn()
    _sync(device)
    out = []
    for _ in range(timed):
        t = time.perf_counter()
        if device.type == "cuda":
            torch.cuda.set_sync_debug_mode("error")
        try:
            fn()
        finally:
            if device.type == "cuda":
                torch.cuda.set_sync_debug_mode("default")
        _sync(device)
        out.append(time.perf_counter() - t)
    return out


def plan_case(name: str, device, warmup: int, timed: int) -> dict:
    import torch

    from skimo_cli.engine.planner import PlannerModel, cem_plan, planning_schedule
    from skimo_cli.engine.world_model import build_model
    from skimo_cli.presets import load_preset

    preset = load_preset(name, [])
    cem, rl = preset.cem, preset.rl
    schedule = planning_schedule(cem, rl, max(cem.horizon_decay_steps, cem.std_decay_steps))
    model = build_model(preset).to(device)
    g = torch.Generator(device=device).manual_seed(0)  # the engine's generators: on the device
    with torch.no_grad():
        h0 = model.encode(torch.randn(preset.env.obs_dim, generator=g, device=device))
    fns = PlannerModel.from_model(model, model.prior)

    def plan() -> None:
        cem_plan(fns, h0, None, schedule, cem, rl.gamma, g, explore=True)

    times = _timed(plan, device, warmup, timed)
    return {
        "case": f"plan {name} N={schedule.horizon}",
        "median_s": statistics.median(times),
        "seconds": times,
    }


def rl_update_case(name: str, device, warmup: int, timed: int) -> dict:
    import torch
    from rl_update import synthetic_batch

    from skimo_cli.engine.rl_learner import RLLearner
    from skimo_cli.engine.world_model import build_model
    from skimo_cli.presets import load_preset, preset_to_dict

    preset = load_preset(name, [])
    model = build_model(preset)
    payload = {
        "kind": "pretrain",
        "preset": preset_to_dict(preset),
        "state": {"model": model.state_dict()},
    }
    learner = RLLearner.from_pretrained(payload, preset, device)
    batch = {
        k: v.to(device)
        for k, v in synthetic_batch(preset, torch.Generator().manual_seed(0)).items()
    }
    g = torch.Generator(device=device).manual_seed(0)
    times = _timed(lambda: learner.update_tensors(batch, g), device, warmup, timed)
    return {
        "case": f"rl update {name} B={preset.rl.batch_size}",
        "median_s": statistics.median(times),
        "seconds": times,
    }


def pretrain_update_case(name: str, device, warmup: int, timed: int) -> dict:
    import torch
    from pretrain import synthetic_batch

    from skimo_cli.engine.learner import PretrainLearner
    from skimo_cli.engine.world_model import build_model
    from skimo_cli.presets import load_preset

    preset = load_preset(name, [])
    learner = PretrainLearner(build_model(preset), preset, device)
    batch = {
        k: v.to(device)
        for k, v in synthetic_batch(preset, torch.Generator().manual_seed(0)).items()
    }
    g = torch.Generator(device=device).manual_seed(0)
    times = _timed(lambda: learner.update_tensors(batch, g), device, warmup, timed)
    return {
        "case": f"pretrain update {name} B={preset.pretrain.batch_size}",
        "median_s": statistics.median(times),
        "seconds": times,
    }


def loop_case(device, steps: int) -> dict:
    """The real downstream loop on Maze for ``steps`` env steps (episodes of 2,000 steps)."""

    from skimo_cli.engine.loops.downstream import TrainRun
    from skimo_cli.engine.world_model import build_model
    from skimo_cli.presets import load_preset, preset_to_dict
    from skimo_cli.runlog.rundir import create_run_dir

    preset = load_preset("maze", [], ["rl.total_steps=100000000"])
    model = build_model(preset)
    payload = {"kind": "pretrain", "path": "<random init>", "preset": preset_to_dict(preset),
               "state": {"model": model.state_dict()}}  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        run = create_run_dir(Path(tmp), preset, "gpu-bench", seed=0, device=str(device), argv=[])
        job = TrainRun(preset, payload, run, device=device, seed=0)
        job.env_step = job.schedule_step = preset.rl.warmup_steps + preset.cem.horizon_decay_steps
        job.next_eval = job.next_checkpoint = job.next_plan_log = 10**12
        start = job.env_step
        t = time.perf_counter()
        job.run_until(start + steps)
        _sync(device)
        seconds = time.perf_counter() - t
        done = job.env_step - start
    return {"case": f"train loop maze, {done:,} env steps", "seconds_total": seconds,
            "env_steps_per_s": done / seconds, "updates": job.updates}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--quick", action="store_true", help="fewer repetitions, a 2,000-step loop")
    ap.add_argument("--loop-steps", type=int, default=20_000)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "gpu.json"))
    a = ap.parse_args(argv)
    import torch

    device = torch.device(a.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        print(
            "benchmarks/gpu.py: no CUDA device here (give --device cpu to run the same code on the CPU)"
        )
        return 5
    warmup, timed = (1, 3) if a.quick else (3, 10)
    loop_steps = 2_000 if a.quick else a.loop_steps
    results = [
        plan_case("maze", device, warmup, timed),
        plan_case("kitchen", device, warmup, timed),
        rl_update_case("maze", device, warmup, timed),
        rl_update_case("kitchen", device, warmup, timed),
        pretrain_update_case("maze", device, warmup, timed),
        pretrain_update_case("kitchen", device, warmup, timed),
        loop_case(device, loop_steps),
    ]
    info = machine_info(torch.get_num_threads())
    info["device"] = str(device)
    if device.type == "cuda":
        info["gpu"] = torch.cuda.get_device_name(device)
    print(f"device {info.get('gpu', device)}")
    for r in results:
        if "median_s" in r:
            print(f"{r['case']:36s} {1000 * r['median_s']:9.1f} ms (median of {len(r['seconds'])})")
        else:
            print(
                f"{r['case']:36s} {r['env_steps_per_s']:9.1f} env steps/s ({r['seconds_total']:.0f} s, {r['updates']} updates)"
            )
    write_report(a.out, make_report(info, None, results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
