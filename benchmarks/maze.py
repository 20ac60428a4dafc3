"""Maze benchmarks: env step/reset rate, offscreen render rate, data-generation rate.

Run ``python benchmarks/maze.py [--quick] [--out benchmarks/results/maze.json]``. Prints a table
and writes the numbers and the machine (CPU model, cores, Python, MuJoCo...) as JSON. The
generation rate is measured on a few hundred trajectories with 1 and 2 jobs and extrapolated to
the 3,046 of the full set (algorithm.md §9.6); ``--full-generation`` also times all 3,046.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

try:
    import skimo_cli  # noqa: F401
except ImportError:  # running from a checkout without installing: use its src/
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

import numpy as np

# Runs as `python benchmarks/X.py`, so sys.path[0] is benchmarks/ and `_bench` imports.
from _bench import host_info, package_version, print_rows, time_resets, time_steps, write_report

import skimo_cli.envs  # noqa: F401  (MUJOCO_GL selection + registration, before mujoco)
from skimo_cli.envs.gl import gl_status


def machine_info() -> dict:
    import mujoco

    return host_info(
        mujoco=mujoco.__version__,
        gymnasium=package_version("gymnasium"),
        gymnasium_robotics=package_version("gymnasium-robotics"),
        numpy=np.__version__,
        gl=gl_status(),
    )


def bench_env(steps: int, resets: int) -> dict:
    import gymnasium as gym

    env = gym.make("skimo/Maze-v0")
    actions = np.random.default_rng(0).uniform(-1, 1, (steps, 2)).astype(np.float32)
    step_s = time_steps(env, actions)
    raw = env.unwrapped
    raw_s = time_steps(raw, actions, reset_when_done=False)
    reset_s = time_resets(env, resets)
    env.close()
    return {
        "steps": steps,
        "steps_per_s": steps / step_s,
        "unwrapped_steps_per_s": steps / raw_s,
        "resets": resets,
        "resets_per_s": resets / reset_s,
    }


def bench_render(frames: int, size: int = 256) -> dict:
    import gymnasium as gym

    from skimo_cli.errors import EnvironmentSetupError

    env = gym.make("skimo/Maze-v0", render_mode="rgb_array", width=size, height=size)
    env.reset(seed=0)
    try:
        env.render()  # context creation, not timed
    except EnvironmentSetupError as e:
        env.close()
        return {"size": size, "frames_per_s": None, "skipped": e.message}
    rng = np.random.default_rng(0)
    t = time.perf_counter()
    for _ in range(frames):
        for _ in range(5):
            env.step(rng.uniform(-1, 1, 2).astype(np.float32))
        env.render()
    elapsed = time.perf_counter() - t
    env.close()
    return {"size": size, "frames": frames, "frames_per_s": frames / elapsed}


def bench_generation(episodes: int, jobs: int) -> dict:
    from skimo_cli.data.generate_maze import DEFAULT_EPISODES, generate_maze_dataset

    t = time.perf_counter()
    ds = generate_maze_dataset(episodes, seed=0, jobs=jobs)
    elapsed = time.perf_counter() - t
    rate = episodes / elapsed
    return {
        "jobs": jobs,
        "episodes": episodes,
        "seconds": elapsed,
        "trajectories_per_s": rate,
        "env_steps_per_s": ds.num_steps / elapsed,
        "mean_length": float(ds.lengths.mean()),
        "reached_goal_fraction": ds.manifest["source"]["reached_goal_fraction"],
        "extrapolated_s_for_3046": DEFAULT_EPISODES / rate,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer steps/frames/trajectories")
    parser.add_argument("--out", default="benchmarks/results/maze.json", help="JSON output path")
    parser.add_argument(
        "--full-generation", action="store_true", help="also time all 3,046 trajectories (jobs=2)"
    )
    args = parser.parse_args(argv)
    steps, resets, frames, episodes = (
        (20_000, 2_000, 30, 60) if args.quick else (100_000, 10_000, 100, 300)
    )
    result = {
        "benchmark": "maze",
        "quick": args.quick,
        "created_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "machine": machine_info(),
        "env": bench_env(steps, resets),
        "render": bench_render(frames),
        "generation": [bench_generation(episodes, 1), bench_generation(episodes, 2)],
    }
    if args.full_generation:
        result["generation_full"] = bench_generation(3046, 2)

    m, e, r = result["machine"], result["env"], result["render"]
    rows = [
        ("machine", f"{m['cpu_model']} ({m['usable_cores']} cores), Python {m['python']}"),
        ("versions", f"mujoco {m['mujoco']}, gymnasium {m['gymnasium']}"),
        ("env steps/s (gym.make)", f"{e['steps_per_s']:,.0f}"),
        ("env steps/s (unwrapped)", f"{e['unwrapped_steps_per_s']:,.0f}"),
        ("resets/s", f"{e['resets_per_s']:,.0f}"),
        (
            f"render fps {r['size']}x{r['size']} ({m['gl']['backend']})",
            f"{r['frames_per_s']:.1f}" if r["frames_per_s"] else f"skipped: {r.get('skipped')}",
        ),
    ]
    for g in result["generation"]:
        rows.append(
            (
                f"generation jobs={g['jobs']} ({g['episodes']} traj)",
                f"{g['trajectories_per_s']:.1f} traj/s, {g['env_steps_per_s']:,.0f} steps/s, "
                f"3,046 in ~{g['extrapolated_s_for_3046']:.0f} s",
            )
        )
    if "generation_full" in result:
        g = result["generation_full"]
        rows.append(("generation 3,046 jobs=2 (measured)", f"{g['seconds']:.1f} s"))
    print_rows(rows)
    write_report(args.out, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
