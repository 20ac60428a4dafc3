"""Where does a Maze critic put its value? The measurements of docs/results.md (issue 17, "Why
seed 2 failed"), for any downstream Maze checkpoints:

    python docs/analysis/maze_critic.py RUN_OR_CKPT [RUN_OR_CKPT ...] [--ground-truth] [--figure F.png]

For each checkpoint, at the state where each successful episode's last skill started (from
the checkpoint's own replay), the critic min(Q1, Q2)(E(s), z) for the skill that was executed,
for samples of the task policy pi, of the frozen prior, of uniform skills, and for the executed
skill plus Gaussian noise. ``--ground-truth`` also runs those skills in the simulator from the
same states (position and velocity restored) and reports how often they reach the goal.
``--figure`` draws the value at rest over the start-to-goal region and the replay's density.

An analysis script (not part of the package, no tests): it reads checkpoints written by
``skimo train`` on the Maze and uses only the package's public classes.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from skimo_cli.engine.checkpoint import load_checkpoint
from skimo_cli.engine.rl_learner import RLLearner
from skimo_cli.envs.maze import MazeEnv, in_wall, maze_grid
from skimo_cli.presets import preset_from_dict


def load(target: str):
    ck = load_checkpoint(Path(target))
    preset = preset_from_dict(ck["preset"], source=ck["path"])
    shell = {"kind": "pretrain", "path": ck["path"], "preset": ck["preset"],
             "state": {"model": ck["state"]["model"]}}  # fmt: skip
    learner = RLLearner.from_pretrained(shell, preset, torch.device("cpu"))
    learner.load_state_dict(ck["state"])
    return learner, ck, preset


def last_skill_starts(replay: dict) -> tuple[torch.Tensor, torch.Tensor]:
    """States where each successful episode's last skill began, and that skill."""
    obs, skills, rewards = replay["obs"], replay["skills"], replay["rewards"]
    o = t = 0
    states, zs = [], []
    for k in replay["lengths"]:
        if float(rewards[t : t + k].sum()) > 0:
            states.append(obs[o + k - 1])
            zs.append(skills[t + k - 1])
        o, t = o + k + 1, t + k
    return torch.stack(states), torch.stack(zs)


def in_env(learner, preset, states: np.ndarray, skills: torch.Tensor) -> float:
    """Fraction of (state, skill) pairs whose H decoded steps reach the goal."""
    env = MazeEnv(goal=tuple(preset.env.goal), start=tuple(preset.env.start))
    m, hits = learner.model, 0
    for s, z in zip(states, skills, strict=True):
        env.set_state(s[:2].tolist(), s[2:].tolist())
        o = np.asarray(s, np.float32)
        for _ in range(preset.model.skill_horizon):
            with torch.no_grad():
                a = m.ll_act(m.encode_ll(torch.as_tensor(o)[None]), z[None])[0].numpy()
            o, _, done, _, _ = env.step(a)
            o = np.asarray(o, np.float32)
            if done:
                hits += 1
                break
    return hits / len(states)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("targets", nargs="+", help="train run directories or checkpoint files")
    ap.add_argument("--ground-truth", action="store_true", help="also run the skills in the env")
    ap.add_argument("--figure", default=None, help="write value and replay maps to this PNG")
    ap.add_argument("--samples", type=int, default=8, help="skills drawn per state and source")
    args = ap.parse_args()
    torch.set_num_threads(1)
    g = torch.Generator().manual_seed(0)
    loaded = []
    for target in args.targets:
        learner, ck, preset = load(target)
        m, q = learner.model, learner.model.world.Q
        x, z_exec = last_skill_starts(ck["replay"])
        loaded.append((target, learner, ck, preset))
        with torch.no_grad():
            h = m.encode(x)
            pi = learner.policy(h)
            prior = learner.frozen(learner.frozen.encode(m.preprocess(x)))
            row = {"executed": float(q(h, z_exec).amin(0).mean())}
            for name, dist in (("pi", pi), ("prior", prior), ("uniform", None)):
                vals = []
                for _ in range(args.samples):
                    if dist is None:
                        z = torch.rand(z_exec.shape, generator=g) * 2 - 1
                    else:
                        z = dist.transform(torch.randn(dist.loc.shape, generator=g))
                    vals.append(float(q(h, z).amin(0).mean()))
                row[name] = float(np.mean(vals))
            for s in (0.1, 0.2, 0.4):
                noisy = (z_exec + s * torch.randn(z_exec.shape, generator=g)).clamp(-1, 1)
                row[f"executed+N(0,{s})"] = float(q(h, noisy).amin(0).mean())
        print(f"{target}: {len(x)} successful episodes; min Q at their last skill's start state:")
        print("  " + ", ".join(f"{k} {v:.1f}" for k, v in row.items()))
        if args.ground_truth:
            xs = x.numpy()
            with torch.no_grad():
                zp = pi.transform(torch.randn(pi.loc.shape, generator=g))
                zr = prior.transform(torch.randn(prior.loc.shape, generator=g))
            print(
                f"  in the simulator from the same states: executed {in_env(learner, preset, xs, z_exec):.2f}, "
                f"one pi sample {in_env(learner, preset, xs, zp):.2f}, "
                f"one prior sample {in_env(learner, preset, xs, zr):.2f} reach the goal"
            )
    if args.figure:
        figure(loaded, args.figure, g)


def figure(loaded, out: str, g: torch.Generator) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap

    walls = maze_grid()
    grey = ListedColormap(["none", "#bbbbbb"])
    xs, ys = np.arange(2, 30.01, 0.25), np.arange(12, 36.01, 0.25)
    grid = torch.tensor([[x, y, 0, 0] for x in xs for y in ys], dtype=torch.float32)
    fig, ax = plt.subplots(2, len(loaded), figsize=(4.5 * len(loaded), 8.6), squeeze=False)
    for j, (target, learner, ck, preset) in enumerate(loaded):
        m = learner.model
        with torch.no_grad():
            h = m.encode(grid)
            pi = learner.policy(h)
            v = torch.stack([
                m.world.Q(h, pi.transform(torch.randn(pi.loc.shape, generator=g))).amin(0)
                for _ in range(8)
            ]).mean(0).numpy().reshape(len(xs), len(ys))  # fmt: skip
        for a, x in enumerate(xs):
            for b, y in enumerate(ys):
                if in_wall((x, y)):
                    v[a, b] = np.nan
        name = f"{Path(target).name[:40]}"
        im = ax[0, j].imshow(v.T, origin="lower", extent=[xs[0], xs[-1], ys[0], ys[-1]],
                             vmin=0, vmax=100)  # fmt: skip
        ax[0, j].set_title(f"{name}\nvalue: mean Q(E(s), z), z ~ pi, at rest", fontsize=9)
        obs = ck["replay"]["obs"].numpy()
        hist, _, _ = np.histogram2d(obs[:, 0], obs[:, 1], bins=[np.arange(-0.5, 42, 0.5)] * 2)
        im2 = ax[1, j].imshow(np.log10(1 + hist).T, origin="lower", extent=[-0.5, 41.5, -0.5, 41.5],
                              cmap="magma", vmin=0, vmax=3.5)  # fmt: skip
        ax[1, j].set_title(f"{name}\nreplay states per half cell", fontsize=9)
        gx, gy = preset.env.goal
        for r in (0, 1):
            a = ax[r, j]
            a.imshow(walls.T, origin="lower", extent=[-0.5, 41.5, -0.5, 41.5], cmap=grey,
                     interpolation="nearest")  # fmt: skip
            a.plot([gx], [gy], "r*", ms=14)
            a.add_patch(plt.Circle((gx, gy), 2, fill=False, color="r"))
            a.set_xlim(2, 30)
            a.set_ylim(12, 36)
    fig.colorbar(im, ax=ax[0, :].tolist(), shrink=0.8, label="value")
    fig.colorbar(im2, ax=ax[1, :].tolist(), shrink=0.8, label="log10(1 + count)")
    plt.savefig(out, dpi=72, bbox_inches="tight")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
