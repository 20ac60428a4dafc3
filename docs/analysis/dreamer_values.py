"""Where do a Dreamer learner's values and imagined skills go? The measurements of
docs/results.md (issue 27, "SPiRL+Dreamer on maze_near"), for any checkpoints of a run with
``rl.algorithm: dreamer`` (Dreamer, SPiRL+Dreamer):

    python docs/analysis/dreamer_values.py RUN_OR_CKPT [RUN_OR_CKPT ...] [--steps 8]

For each checkpoint: windows of ``dreamer.sequence_length`` transitions from the checkpoint's
own replay (four per stored episode: at its start, 30 %, 60 % and 90 %), filtered by the RSSM
(posterior states), then rolled forward in imagination, once with the actor's sampled skills
(as the actor and critic updates do) and once with the frozen prior's skills. Printed per
imagined step: the mean |action| (skills lie in (-1, 1)), the stochastic state's mean |.| and
std, the critic's value V and the reward head's R. A value that *rises* along the actor's
rollouts while R stays at 0 is the sign of a critic bootstrapping on its own over-estimates:
with no reward a consistent value falls by gamma per step. Also printed: the acted skills'
mean |z| after the warm-up and the share of skill dimensions beyond 0.95, and the maze cells
(Maze only) the replay visited.

An analysis script (not part of the package, no tests): it reads checkpoints written by
``skimo train`` and uses only the package's public classes.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from skimo_cli.engine.checkpoint import load_checkpoint
from skimo_cli.engine.dreamer import DreamerLearner
from skimo_cli.presets import preset_from_dict


def load(target: str) -> tuple[DreamerLearner, dict, object]:
    ck = load_checkpoint(Path(target))
    preset = preset_from_dict(ck["preset"], source=ck["path"])
    shell = {"kind": "pretrain", "path": ck["path"], "preset": ck["preset"],
             "state": {"model": ck["state"]["model"]}}  # fmt: skip
    learner = DreamerLearner.from_pretrained(shell, preset, "cpu")
    learner.load_state_dict(ck["state"])
    return learner, ck, preset


def windows(replay: dict, length: int) -> tuple[torch.Tensor, torch.Tensor]:
    """obs [W, length, od] and skills [W, length - 1, A] from the flat episode replay."""
    obs = torch.as_tensor(np.asarray(replay["obs"]), dtype=torch.float32)
    skills = torch.as_tensor(np.asarray(replay["skills"]), dtype=torch.float32)
    o_at = s_at = 0
    xs, zs = [], []
    for n in (int(n) for n in replay["lengths"]):
        for frac in (0.0, 0.3, 0.6, 0.9):
            t = min(int(frac * n), n - (length - 1))
            if t >= 0:
                xs.append(obs[o_at + t : o_at + t + length])
                zs.append(skills[s_at + t : s_at + t + length - 1])
        o_at, s_at = o_at + n + 1, s_at + n  # an episode stores n + 1 observations
    return torch.stack(xs), torch.stack(zs)


@torch.no_grad()
def report(target: str, steps: int) -> None:
    learner, ck, preset = load(target)
    nets, g = learner.nets, torch.Generator().manual_seed(0)
    x_raw, z = windows(ck["replay"], preset.dreamer.sequence_length)
    x = learner.model.preprocess(x_raw)
    prev = torch.cat([z.new_zeros(z.shape[0], 1, z.shape[-1]), z], dim=1)
    posts, _ = nets.rssm.observe(nets.encoder(x), prev, g)
    f = posts.feat()
    print(f"{ck['path']} (env step {ck['step']}, {x.shape[0]} windows)")
    print(f"  real states: |stoch mean| {posts.mean.abs().mean():.2f}  std {posts.std.mean():.3f}  "
          f"V {nets.critic(f).mean():.1f}  R {nets.reward(f).mean():.4f}")  # fmt: skip
    h_prior = learner.frozen.encode(x.reshape(-1, x.shape[-1]))
    for who in ("actor", "prior"):
        state = posts.flatten()
        for k in range(steps):
            if who == "actor":
                a = nets.actor(state.feat()).rsample(g)
            else:  # the prior's skills at the window's real states (it has no imagined input)
                a = learner.frozen(h_prior).rsample(g)
            state = nets.rssm.imagine_step(state, a, g)
            ff = state.feat()
            print(f"  {who} skills, imagined step {k + 1}: |a| {a.abs().mean():.2f}  "
                  f"|stoch mean| {state.mean.abs().mean():.2f}  std {state.std.mean():.3f}  "
                  f"V {nets.critic(ff).mean():.1f}  R {nets.reward(ff).mean():.4f}")  # fmt: skip
    acted = np.abs(np.asarray(ck["replay"]["skills"]))
    warm = preset.rl.warmup_steps // max(1, preset.model.skill_horizon)
    if acted.shape[0] > warm:
        late = acted[warm:]
        print(f"  acted skills after the warm-up: mean |z| {late.mean():.2f}, "
              f"{(late > 0.95).mean():.0%} of the dimensions beyond 0.95 "
              f"(warm-up: mean |z| {acted[:warm].mean():.2f})")  # fmt: skip
    if preset.env.kind == "maze":
        pos = np.asarray(ck["replay"]["obs"])[:, :2]
        print(f"  maze cells visited: {len(set(map(tuple, np.floor(pos).astype(int))))}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("targets", nargs="+", help="run directories or checkpoint files")
    ap.add_argument("--steps", type=int, default=8, help="imagined steps (default 8)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    for t in args.targets:
        report(t, args.steps)


if __name__ == "__main__":
    main()
