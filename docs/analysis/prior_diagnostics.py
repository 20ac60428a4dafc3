"""Skill diagnostics at several checkpoints of one pre-training run (issues 25 and 26).

For each requested step: the run's validation line at that step, then ``skimo eval
CHECKPOINT --policy prior`` (the pre-trained prior's skills decoded by pi^L, no RL) on each
goal overlay. Writes one JSON per (step, goal) under --out and prints a markdown table.

    python docs/analysis/prior_diagnostics.py RUN --steps 500,1000 --goals maze_near,maze_mid,- \\
        --episodes 20 --data-dir DATA --out docs/runs/issue26/prior
    python docs/analysis/prior_diagnostics.py RUN --steps 500 --goals - --episodes 20 \\
        --data-dir DATA --out ... --render 3     # Kitchen: videos of the first 3 episodes

``-`` as a goal means the run's own preset (the paper's goal for Maze, the task for Kitchen).
A skill file (.safetensors) may be given instead of RUN (then --steps is ignored).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from skimo_cli import api
from skimo_cli.runlog.metrics import read_metrics


def _val_at(run: Path, step: int) -> dict[str, float]:
    lines = [m for m in read_metrics(run) if m.get("phase") == "val" and m["step"] <= step]
    return lines[-1] if lines else {}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run")
    ap.add_argument("--steps", default="", help="comma-separated checkpoint steps")
    ap.add_argument("--goals", default="-", help="comma-separated goal overlays; - = the run's own")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--data-dir", default=None)
    ap.add_argument("--out", required=True)
    ap.add_argument("--render", type=int, default=0, help="also render this many episodes to MP4")
    ap.add_argument("--seed", type=int, default=None)
    a = ap.parse_args(argv)
    run = Path(a.run)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    if run.suffix == ".safetensors":
        targets = [(None, run)]
    else:
        steps = [int(s) for s in a.steps.split(",") if s]
        targets = [(s, run / "checkpoints" / f"step_{s:09d}.pt") for s in steps]
    rows = []
    for step, ckpt in targets:
        if not ckpt.is_file():
            print(f"skip: {ckpt} does not exist", file=sys.stderr)
            continue
        val = _val_at(run, step) if step is not None else {}
        for goal in a.goals.split(","):
            overlays = [] if goal == "-" else [goal]
            rep = api.evaluate(
                str(ckpt), episodes=a.episodes, policy="prior", overlays=overlays,
                data_dir=a.data_dir, seed=a.seed, out_dir=str(out / f"eval-{step}-{goal}"),
            )  # fmt: skip
            if a.render:
                video = api.evaluate(
                    str(ckpt), episodes=a.render, policy="prior", overlays=overlays,
                    data_dir=a.data_dir, seed=a.seed, render_offscreen=True,
                    out_dir=str(out / f"video-{step}-{goal}"),
                )  # fmt: skip
                rep["videos"] = video["videos"]
            rep["validation"] = val
            name = f"prior_step{step}_{goal if goal != '-' else 'own'}.json"
            (out / name).write_text(json.dumps(rep, indent=1, default=str) + "\n")
            lat = rep.get("latent_error") or {}
            row = {
                "step": rep.get("pretrain_step"),
                "goal": goal,
                "score": rep["score_mean"],
                "closest": rep.get("distance_min_mean"),
                "cells": (rep.get("coverage") or {}).get("cells_visited"),
                "reached_any": rep.get("reached_mean"),
                "reached": rep.get("reached_rates"),
                "env_prior": lat.get("env_prior"),
                "offline_posterior": lat.get("offline_posterior"),
                "val_bc": val.get("loss/bc"),
                "val_consistency": val.get("loss/consistency"),
                "val_prior_kl": val.get("loss/prior_kl"),
            }
            rows.append(row)
            print(json.dumps(row, default=str), flush=True)
    cols = list(rows[0]) if rows else []
    print("| " + " | ".join(cols) + " |")
    print("|" + "---|" * len(cols))
    for r in rows:
        cells = []
        for c in cols:
            v = r[c]
            if isinstance(v, float):
                cells.append(f"{v:.4g}")
            elif isinstance(v, dict):
                cells.append(", ".join(f"{k} {x:.0%}" for k, x in v.items() if x) or "-")
            else:
                cells.append("-" if v is None else str(v))
        print("| " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
