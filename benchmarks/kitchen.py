"""Kitchen benchmarks: env step/reset rate and offscreen render rate (fast and default visuals).

Run ``python benchmarks/kitchen.py [--quick] [--out benchmarks/results/kitchen.json]``. Prints a
table and writes the numbers and the machine as JSON. Rendering is measured at the Kitchen
preset's evaluation size (``eval.render_size``, 256) with the settings ``skimo eval`` uses
(shadows, reflections and multisampling off) and, on a few frames only, with MuJoCo's defaults
(environments.md: about 30 frames/s versus 1 frame/s on llvmpipe).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

try:
    import skimo_cli  # noqa: F401
except ImportError:  # running from a checkout without installing: use its src/
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

import numpy as np

# Runs as `python benchmarks/X.py`, so sys.path[0] is benchmarks/ and `_bench` imports.
from _bench import NOTE, print_rows, time_resets, time_steps, write_report
from maze import machine_info

import skimo_cli.envs  # noqa: F401  (MUJOCO_GL selection + registration, before mujoco)


def bench_env(steps: int, resets: int) -> dict:
    import gymnasium as gym

    env = gym.make("skimo/Kitchen-v0")
    actions = np.random.default_rng(0).uniform(-1, 1, (steps, 9)).astype(np.float32)
    step_s = time_steps(env, actions)
    raw = env.unwrapped
    raw_s = time_steps(raw, actions, reset_when_done=False)
    # gymnasium-robotics' FrankaKitchen itself (what skimo's env wraps): the wrapper's cost
    inner = raw.kitchen
    t = time.perf_counter()
    for a in actions:
        inner.step(a.astype(np.float64))
    inner_s = time.perf_counter() - t
    reset_s = time_resets(env, resets)
    env.close()
    return {
        "steps": steps,
        "steps_per_s": steps / step_s,
        "unwrapped_steps_per_s": steps / raw_s,
        "franka_kitchen_steps_per_s": steps / inner_s,
        "resets": resets,
        "resets_per_s": resets / reset_s,
    }


def bench_render(frames: int, size: int, fast: bool) -> dict:
    import gymnasium as gym

    from skimo_cli.errors import EnvironmentSetupError

    env = gym.make(
        "skimo/Kitchen-v0", render_mode="rgb_array", width=size, height=size, fast_render=fast
    )
    env.reset(seed=0)
    try:
        env.render()  # context creation, not timed
    except EnvironmentSetupError as e:
        env.close()
        return {"size": size, "fast": fast, "frames_per_s": None, "skipped": e.message}
    rng = np.random.default_rng(0)
    t = time.perf_counter()
    for _ in range(frames):
        env.step(rng.uniform(-1, 1, 9).astype(np.float32))
        env.render()
    elapsed = time.perf_counter() - t
    env.close()
    return {"size": size, "fast": fast, "frames": frames, "frames_per_s": frames / elapsed}


def main(argv: list[str] | None = None) -> int:
    from skimo_cli.presets import load_preset

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer steps and frames")
    parser.add_argument("--out", default="benchmarks/results/kitchen.json", help="JSON output path")
    args = parser.parse_args(argv)
    steps, resets, fast_frames, slow_frames = (
        (500, 200, 20, 2) if args.quick else (3_000, 1_000, 100, 5)
    )
    size = load_preset("kitchen").eval.render_size
    load_before = os.getloadavg()
    result = {
        "benchmark": "kitchen",
        "quick": args.quick,
        "created_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "machine": machine_info(),
        "env": bench_env(steps, resets),
        "render": [bench_render(fast_frames, size, True), bench_render(slow_frames, size, False)],
        "load_average_before": load_before,
        "load_average_after": os.getloadavg(),
        "note": NOTE,
    }
    m, e = result["machine"], result["env"]
    rows = [
        ("machine", f"{m['cpu_model']} ({m['usable_cores']} cores), Python {m['python']}"),
        (
            "versions",
            f"mujoco {m['mujoco']}, gymnasium {m['gymnasium']}, "
            f"gymnasium-robotics {m['gymnasium_robotics']}",
        ),
        ("env steps/s (gym.make)", f"{e['steps_per_s']:,.0f}"),
        ("env steps/s (unwrapped)", f"{e['unwrapped_steps_per_s']:,.0f}"),
        ("FrankaKitchen steps/s (inner)", f"{e['franka_kitchen_steps_per_s']:,.0f}"),
        ("resets/s", f"{e['resets_per_s']:,.0f}"),
        ("load average before / after", f"{load_before[0]:.1f} / {os.getloadavg()[0]:.1f}"),
    ]
    for r in result["render"]:
        label = "fast: no shadows/reflections/MSAA" if r["fast"] else "MuJoCo defaults"
        value = (
            f"{r['frames_per_s']:.2f} ({r['frames']} frames)"
            if r["frames_per_s"]
            else f"skipped: {r.get('skipped')}"
        )
        rows.append((f"render fps {size}x{size} {label} ({m['gl']['backend']})", value))
    print_rows(rows)
    write_report(args.out, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
