"""Train a downstream learner offline on another checkpoint's replay and watch its critic
(docs/results.md, issue 17, "The data decide it"):

    python docs/analysis/offline_critic.py LEARNER_CKPT REPLAY_CKPT --updates 1000 \
        [--drop-near X Y --drop-min 20] [--every 250] [--seed 0] [--set rl.FIELD=VALUE ...]

The learner (model, policy, optimiser moments, alpha) comes from LEARNER_CKPT, the replay
from REPLAY_CKPT (both ``skimo train`` checkpoints of the same preset). Each update is the
downstream update on one mini-batch of ``rl.batch_size`` windows drawn from the fixed replay;
no environment steps, no new data. Every ``--every`` updates it prints, at the states where
the replay's successful episodes began their last skill, min Q for the executed skills, for the
task policy's and for uniform skills, and the value at rest near the goal. ``--drop-near``
removes the episodes with at least ``--drop-min`` states within half a cell of (X, Y).
``--set rl.FIELD=VALUE`` changes a field of the learner's RL config for the offline updates
(e.g. ``rl.actor_objective=h0``), so one learner can be compared under two readings.

An analysis script (not part of the package, no tests); it changes no file.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

from skimo_cli.engine.replay import EpisodeReplay
from skimo_cli.envs.maze import in_wall
from skimo_cli.errors import PresetError
from skimo_cli.presets.loader import apply_sets, preset_from_dict, preset_to_dict

sys.path.insert(0, str(Path(__file__).resolve().parent))
from maze_critic import load  # noqa: E402  (docs/analysis/maze_critic.py, beside this file)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("learner")
    ap.add_argument("replay")
    ap.add_argument("--updates", type=int, default=1000)
    ap.add_argument("--every", type=int, default=250)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--drop-near", type=float, nargs=2, default=None, metavar=("X", "Y"))
    ap.add_argument("--drop-min", type=int, default=20)
    ap.add_argument("--set", action="append", default=[], metavar="rl.FIELD=VALUE")
    args = ap.parse_args()
    torch.set_num_threads(1)
    learner, _, preset = load(args.learner)
    if args.set:  # the CLI's own --set parsing and schema checks, on the RL section only
        bad = [item for item in args.set if not item.strip().startswith("rl.")]
        if bad:
            raise SystemExit(f"--set {bad[0]}: expected rl.FIELD=VALUE (an RL config field)")
        try:
            learner.cfg = preset_from_dict(
                apply_sets(preset_to_dict(preset), args.set), source="--set"
            ).rl
        except PresetError as err:
            raise SystemExit(str(err).splitlines()[-1]) from None
        for item in args.set:
            field = item.strip()[3:].partition("=")[0].strip()
            print(f"rl.{field} = {getattr(learner.cfg, field)!r}")
    _, rck, _ = load(args.replay)
    full = EpisodeReplay(preset.env.obs_dim, preset.model.skill_dim, int(rck["replay"]["capacity"]))
    full.load_state_dict(rck["replay"])
    rep = EpisodeReplay(full.obs_dim, full.skill_dim, full.capacity)
    starts, skills, dropped = [], [], 0
    for e in range(full.num_episodes):
        ep = full.episode(e)
        if args.drop_near is not None:
            x, y = args.drop_near
            near = (np.abs(ep["obs"][:, 0] - x) < 0.5) & (np.abs(ep["obs"][:, 1] - y) < 0.5)
            if near.sum() >= args.drop_min:
                dropped += 1
                continue
        rep.add_episode(ep["obs"], ep["skills"], ep["rewards"], ep["dones"])
        if ep["rewards"].sum() > 0:
            starts.append(ep["obs"][-2])
            skills.append(ep["skills"][-1])
    x_s, z_s = torch.tensor(np.array(starts)), torch.tensor(np.array(skills))
    gx, gy = preset.env.goal
    near_goal = [
        (x, y)
        for x in np.arange(gx - 3, gx + 0.01, 0.5)
        for y in np.arange(gy - 3, gy + 1.01, 0.5)
        if not in_wall((x, y)) and np.hypot(x - gx, y - gy) > 2.05
    ]
    rest = torch.tensor([[x, y, 0.0, 0.0] for x, y in near_goal], dtype=torch.float32)
    g = torch.Generator().manual_seed(0)
    print(
        f"learner {args.learner}\nreplay {args.replay}: {rep.num_episodes} episodes "
        f"({dropped} dropped), {len(starts)} successful"
    )

    def report(k: int, extra: str = "") -> None:
        m, q = learner.model, learner.model.world.Q
        with torch.no_grad():
            h = m.encode(x_s)
            pi = learner.policy(h)
            q_exec = float(q(h, z_s).amin(0).mean())
            q_pi = np.mean([
                float(q(h, pi.transform(torch.randn(pi.loc.shape, generator=g))).amin(0).mean())
                for _ in range(4)
            ])  # fmt: skip
            q_uni = np.mean([
                float(q(h, torch.rand(z_s.shape, generator=g) * 2 - 1).amin(0).mean())
                for _ in range(4)
            ])  # fmt: skip
            hr = m.encode(rest)
            pr = learner.policy(hr)
            v = np.mean([
                float(q(hr, pr.transform(torch.randn(pr.loc.shape, generator=g))).amin(0).mean())
                for _ in range(4)
            ])  # fmt: skip
        print(
            f"update {k:5d}: Q executed {q_exec:6.1f}  Q policy {q_pi:6.1f}  Q uniform {q_uni:6.1f}"
            f"  value near the goal {v:6.1f} {extra}",
            flush=True,
        )

    rng = np.random.default_rng(args.seed)
    gen = torch.Generator().manual_seed(args.seed)
    cfg = learner.cfg
    report(0)
    t0, acc = time.time(), []
    for k in range(1, args.updates + 1):
        batch = {
            key: torch.from_numpy(v)
            for key, v in rep.sample(cfg.batch_size, cfg.planning_horizon, rng).items()
        }
        out = learner.update(batch, gen)
        acc.append((out["model/td_target"], out["model/consistency"]))
        if k % args.every == 0:
            td, c = np.mean(acc, 0)
            acc = []
            report(k, f"| TD {td:.1f}, consistency {c:.3f}, {(time.time() - t0) / k:.2f} s/update")


if __name__ == "__main__":
    main()
