"""What does CEM choose on Kitchen once its model knows only the first subtask? The measurement
of docs/results.md (issue 25, "Why the planner narrows"), for downstream Kitchen checkpoints:

    python docs/analysis/kitchen_planner.py CKPT [CKPT ...] [--episodes 5] [--json OUT.json]

Each checkpoint plays ``--episodes`` training-mode episodes (CEM with its exploration noise, at
the checkpoint's own schedule step). At every plan it records how many subtasks were done in
order so far and, for the skill CEM chose, its squared z-score under the frozen skill prior and
under the task policy (before the tanh; about 1 for their own samples), the share of its
dimensions at the clamp (|z| > 0.99), and the spread of the elites' planned returns (top minus
last elite), the best planned return G_max beside the discounted return that followed (per skill,
the planner's gamma; mean over plans, the others are medians), and the one-skill reward R and
critic min Q at the state for the chosen skill and for 64 samples of the task policy (mean), and
how often a subtask already credited is no longer at its goal when the plan is made ("undone":
the state then looks like one where its reward is still ahead, which it is not). Grouped by subtasks done so far: a chosen skill with a z-score far above 1 is one the
prior would not propose (the low-level policy saw few like it); a spread near 0 is a plan whose
model values all candidates alike.

An analysis script (not part of the package, no tests): it reads checkpoints written by
``skimo train`` on Kitchen and uses only the package's public classes.
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch

from skimo_cli.engine.checkpoint import load_checkpoint
from skimo_cli.engine.methods import build_agent, build_learner
from skimo_cli.envs.factory import make_env
from skimo_cli.presets import preset_from_dict


def load(target: str):
    ck = load_checkpoint(Path(target))
    preset = preset_from_dict(ck["preset"], source=ck["path"])
    shell = {"kind": "pretrain", "path": ck["path"], "preset": ck["preset"],
             "state": {"model": ck["state"]["model"]}}  # fmt: skip
    learner = build_learner(shell, preset, torch.device("cpu"))
    learner.load_state_dict(ck["state"])
    return learner, ck, preset


def zscore2(dist, z: torch.Tensor) -> float:
    """Mean over skill dims of ((atanh z - loc) / scale)^2: about 1 for the distribution's own
    samples, large for a skill far outside it (measured before the tanh, where the density
    has no Jacobian spikes at +-1)."""
    x = torch.atanh(z.clamp(-0.999999, 0.999999))
    u = (x - dist.loc.reshape(-1)) / dist.scale.reshape(-1)
    return float(u.square().mean())


def done_in_order(info: dict) -> int:
    return sum(bool(v) for v in (info.get("subtasks") or {}).values())


def undone(info: dict) -> float:
    """1 when a subtask already credited in order is no longer at its goal (the door swung back,
    the kettle moved off): the reward of doing it again is 0, but the state looks as before."""
    at, credited = info.get("at_goal") or {}, info.get("subtasks") or {}
    return float(any(v and not at.get(k, True) for k, v in credited.items()))


def measure(target: str, episodes: int, seed: int) -> dict:
    learner, ck, preset = load(target)
    agent = build_agent(learner, preset, torch.device("cpu"))
    step = int(ck.get("step", preset.rl.total_steps))
    env = make_env(preset)
    gen = torch.Generator().manual_seed(seed)
    rows: dict[int, list[dict]] = defaultdict(list)
    model, frozen, policy = learner.model, learner.frozen, learner.policy
    scores = []
    for ep in range(episodes):
        obs, info = env.reset(seed=seed + ep)
        done, prev, ret = False, None, 0.0
        episode: list[tuple[int, dict]] = []  # (subtasks done, row) per plan
        skill_rewards: list[float] = []
        while not done:
            k = done_in_order(info)
            z, prev, stats = agent.choose_skill(
                obs, env_step=step, schedule_step=step,
                prev_mean=prev if preset.cem.warm_start else None, explore=True, generator=gen,
            )  # fmt: skip
            with torch.no_grad():
                s = model.preprocess(torch.as_tensor(obs, dtype=torch.float32)[None])
                p = frozen(frozen.encode(s))
                pi = policy(model.encode(torch.as_tensor(obs, dtype=torch.float32)[None]))
                z2_prior = zscore2(p, z)
                z2_pi = zscore2(pi, z)
                near = float((z.abs() > 0.99).float().mean())
                pm = agent.planner_model
                h = model.encode(torch.as_tensor(obs, dtype=torch.float32)[None])
                zp = pi.rsample(gen, (64,)).reshape(64, -1)
                hp = h.expand(64, -1)
                q_chosen = float(pm.q_min(h, z[None]).reshape(-1)[0]) if pm else float("nan")
                r_chosen = float(pm.reward(h, z[None]).reshape(-1)[0]) if pm else float("nan")
                q_pol = float(pm.q_min(hp, zp).mean()) if pm else float("nan")
                r_pol = float(pm.reward(hp, zp).mean()) if pm else float("nan")
            er = stats.get("elite_returns")
            spread = float(er[0] - er[-1]) if er is not None else float("nan")
            episode.append((k, {"z2_prior": z2_prior, "z2_policy": z2_pi, "saturated": near, "undone": undone(info),
                            "R_chosen": r_chosen, "Q_chosen": q_chosen, "R_policy": r_pol, "Q_policy": q_pol,
                            "spread": spread,
                            "return_max": float(stats["return_max"]) if stats else float("nan")}))  # fmt: skip
            r_skill = 0.0
            for j in range(preset.model.skill_horizon):
                obs, r, term, trunc, info = env.step(agent.act(obs, z, j))
                ret += float(r)
                r_skill += float(r)
                done = bool(term or trunc)
                if done:
                    break
            skill_rewards.append(r_skill)
        # realised discounted return from each plan on (gamma per skill, as the planner's G)
        g, realised = 0.0, []
        for r_skill in reversed(skill_rewards):
            g = r_skill + preset.rl.gamma * g
            realised.append(g)
        for (k, row), g in zip(episode, reversed(realised), strict=True):
            rows[k].append({**row, "realised": g})
        scores.append(ret)
    out = {"checkpoint": target, "step": step, "episodes": episodes, "score_mean": float(np.mean(scores)),
           "by_done": {}}  # fmt: skip
    for k in sorted(rows):
        r = rows[k]
        out["by_done"][k] = {
            "plans": len(r),
            **{
                f: float(np.median([x[f] for x in r]))
                for f in r[0]
                if f not in ("realised", "undone")
            },
            "realised": float(np.mean([x["realised"] for x in r])),
            "undone": float(np.mean([x["undone"] for x in r])),
        }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("targets", nargs="+")
    ap.add_argument("--episodes", type=int, default=5)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    torch.set_num_threads(1)
    res = [measure(t, a.episodes, a.seed) for t in a.targets]
    for r in res:
        print(f"{r['checkpoint']} (step {r['step']}): {r['score_mean']:.2f} subtasks per episode")
        print(
            "  done  plans  z2 under prior  z2 under policy  saturated dims  spread  G_max  realised"
            "  R(chosen)  Q(chosen)  R(policy)  Q(policy)  undone"
        )
        for k, v in r["by_done"].items():
            print(f"  {k:>4}  {v['plans']:>5}  {v['z2_prior']:>14.1f}  {v['z2_policy']:>15.1f}"
                  f"  {v['saturated']:>14.2f}  {v['spread']:>6.3f}  {v['return_max']:>5.2f}  {v['realised']:>8.2f}"
                  f"  {v['R_chosen']:>9.2f}  {v['Q_chosen']:>9.2f}  {v['R_policy']:>9.2f}  {v['Q_policy']:>9.2f}  {v['undone']:>6.2f}")  # fmt: skip
    if a.json:
        a.json.write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
