"""CALVIN benchmarks: env steps/s without cameras, reset rate, static-camera render frames/s.

Run ``python benchmarks/calvin.py [--quick] [--out benchmarks/results/calvin.json]``. Needs the
optional calvin_env (docs/calvin.md); without it the script says so and exits with code 5.
Steps use random actions in [-1, 1] (random gripper), as an untrained policy would.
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
from _bench import NOTE, host_info, package_version, time_resets, time_steps, write_report

from skimo_cli.envs.calvin import CalvinEnv, missing_calvin_modules


def machine_info() -> dict:
    return host_info(
        pybullet=package_version("pybullet"),
        calvin_env=package_version("calvin_env"),
        numpy=np.__version__,
    )


def bench_steps(steps: int, resets: int) -> dict:
    t = time.perf_counter()
    env = CalvinEnv()
    build_s = time.perf_counter() - t
    actions = np.random.default_rng(0).uniform(-1, 1, (steps, 7)).astype(np.float32)
    step_s = time_steps(env, actions)
    reset_s = time_resets(env, resets, seeded=True)
    env.close()
    return {
        "build_seconds": round(build_s, 3),
        "steps": steps,
        "steps_per_s": round(steps / step_s, 1),
        "resets": resets,
        "resets_per_s": round(resets / reset_s, 1),
    }


def bench_render(size: int, frames: int) -> dict:
    env = CalvinEnv(render_mode="rgb_array", width=size, height=size)
    env.reset(seed=0)
    rng = np.random.default_rng(1)
    env.render()  # first frame outside the timing
    t = time.perf_counter()
    for _ in range(frames):
        env.render()
    render_s = time.perf_counter() - t
    t = time.perf_counter()
    for _ in range(frames):
        env.step(rng.uniform(-1, 1, 7))
        env.render()
    both_s = time.perf_counter() - t
    env.close()
    return {
        "size": size,
        "frames": frames,
        "render_fps": round(frames / render_s, 1),
        "step_and_render_per_s": round(frames / both_s, 1),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer steps and frames")
    parser.add_argument("--out", default="benchmarks/results/calvin.json", help="JSON ('' skips)")
    args = parser.parse_args()
    missing = missing_calvin_modules()
    if missing:
        print(f"calvin_env is not usable here (missing: {', '.join(missing)}); see docs/calvin.md")
        return 5
    steps, frames = (300, 20) if args.quick else (2000, 60)
    load_before = os.getloadavg()
    results = {"steps": bench_steps(steps, resets=20 if args.quick else 50)}
    # 200: calvin_env's static camera (SkiMo's screen size); 256: the eval preset's render_size
    results["render"] = [bench_render(s, frames) for s in (200, 256)]
    s = results["steps"]
    print(f"{'CALVIN scene D (no cameras)':<34} {s['steps_per_s']:>8.1f} steps/s")
    print(f"{'reset':<34} {s['resets_per_s']:>8.1f} /s   (build {s['build_seconds']} s)")
    for r in results["render"]:
        label = f"static camera {r['size']}x{r['size']}"
        print(
            f"{label:<34} {r['render_fps']:>8.1f} frames/s   "
            f"(step + render {r['step_and_render_per_s']:.1f}/s)"
        )
    report = {
        "machine": machine_info(),
        "load_average_before": load_before,
        "load_average_after": os.getloadavg(),
        "note": NOTE,
        "results": results,
    }
    write_report(args.out, report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
