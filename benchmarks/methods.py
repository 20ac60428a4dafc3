"""What each of Fig. 4's methods costs per env step here, and what 200k env steps would take.

    python benchmarks/methods.py [--preset maze --preset maze_near] [--reps 3] [--out benchmarks/results/methods.json]

For each method (SkiMo, SPiRL, SPiRL+TD-MPC, SPiRL+Dreamer, TD-MPC, Dreamer, as the presets
define them): the median time of one high-level decision (a CEM plan, or the actor) and of one
update on a synthetic batch of the method's own shape, on one thread, from freshly built networks;
then ``updates per env step * update + decisions per env step * decision`` and the hours 200k
env steps would need for those two alone (env stepping and logging not included, so the real loop
is a little slower). The environment is never built.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))
sys.path.insert(0, str(ROOT / "benchmarks"))
from _bench import machine_info, make_report, write_report  # noqa: E402

METHODS = {
    "skimo": [],
    "spirl": ["spirl"],
    "spirl_tdmpc": ["spirl_tdmpc"],
    "spirl_dreamer": ["spirl_dreamer"],
    "tdmpc": ["tdmpc"],
    "dreamer": ["dreamer"],
}


def _median(fn, reps: int) -> float:
    fn()  # warm
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def method_cost(base: str, overlays: list[str], method: list[str], reps: int) -> dict:
    import numpy as np
    import torch

    from skimo_cli.engine.methods import build_agent, build_learner
    from skimo_cli.engine.rl_learner import scratch_payload
    from skimo_cli.engine.world_model import build_model
    from skimo_cli.presets import load_preset, preset_to_dict

    p = load_preset(base, [*overlays, *method], [])
    if p.model.low_level == "primitive":
        payload = scratch_payload(p)
    else:
        payload = {"kind": "pretrain", "preset": preset_to_dict(p),
                   "state": {"model": build_model(p).state_dict()}}  # fmt: skip
    learner = build_learner(payload, p, "cpu")
    agent = build_agent(learner, p, torch.device("cpu"))
    g = torch.Generator().manual_seed(0)
    b, n, z, od = p.rl.batch_size, learner.window, p.model.skill_dim, p.env.obs_dim
    batch = {"obs": torch.rand(b, n + 1, od, generator=g) * 30 + 5,
             "skills": torch.rand(b, n, z, generator=g) * 2 - 1,
             "rewards": torch.zeros(b, n), "dones": torch.zeros(b, n)}  # fmt: skip
    update_s = _median(lambda: learner.update_tensors(batch, g), reps)
    obs = np.full(od, 10.0, np.float32)
    step = 10**7  # past warm-up, the planning schedules at their end

    def decide():
        agent.choose_skill(obs, env_step=step, schedule_step=step, prev_mean=None,
                           explore=True, generator=g)  # fmt: skip

    decision_s = _median(decide, reps)
    ups = p.rl.minibatches_per_update / p.rl.env_steps_per_update
    decs = 1.0 / p.model.skill_horizon
    per_step = ups * update_s + decs * decision_s
    return {
        "method": "+".join(method) or "skimo",
        "presets": [base, *overlays, *method],
        "decision_s": decision_s,
        "update_s": update_s,
        "updates_per_env_step": ups,
        "decisions_per_env_step": decs,
        "s_per_env_step": per_step,
        "hours_per_200k": per_step * 200_000 / 3600,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", action="append", default=None, help="base preset, then overlays")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "methods.json"))
    a = ap.parse_args(argv)
    import os

    import torch

    torch.set_num_threads(1)
    presets = a.preset or ["maze", "maze_near"]
    load = os.getloadavg()
    results = [
        method_cost(presets[0], presets[1:], METHODS[m], a.reps) for m in a.methods.split(",")
    ]
    print("| method | decision (ms) | update (ms) | updates / env step | decisions / env step "
          "| ms / env step | h per 200k |")  # fmt: skip
    print("|---|---|---|---|---|---|---|")
    for r in results:
        print(f"| {r['method']} | {1e3 * r['decision_s']:.0f} | {1e3 * r['update_s']:.0f} | "
              f"{r['updates_per_env_step']:g} | {r['decisions_per_env_step']:g} | "
              f"{1e3 * r['s_per_env_step']:.1f} | {r['hours_per_200k']:.1f} |")  # fmt: skip
    write_report(a.out, make_report(machine_info(1), load, results, presets=presets))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
