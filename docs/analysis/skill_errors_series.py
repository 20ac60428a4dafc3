"""The skill dynamics' errors on posterior and prior skills over a pre-training's checkpoints
(issue 26 item 4: does the error on prior skills keep growing, and why?).

For each checkpoint ``step_*.pt`` of RUN (every ``--every``-th one, or ``--steps``): the
measurements of :func:`skimo_cli.engine.diagnostics.skill_latent_errors` on fixed validation
windows (latent errors, their ratio to the latent's spread, decoded position errors in cells,
how far skills move, the prior samples' distance to the posterior skills) and the run's
validation line and skill statistics at that step. Writes JSON lines and prints a table.

    python docs/analysis/skill_errors_series.py RUN --data-dir DATA --every 100 \\
        --out docs/runs/issue26/skill_errors.jsonl
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from skimo_cli.data.formats import load_dataset
from skimo_cli.engine.checkpoint import load_checkpoint
from skimo_cli.engine.diagnostics import skill_latent_errors
from skimo_cli.engine.replay import WindowSampler, split_indices
from skimo_cli.engine.world_model import build_model
from skimo_cli.envs.factory import make_env
from skimo_cli.presets import preset_from_dict
from skimo_cli.runlog.metrics import read_metrics

SHOWN = (
    "target_var", "offline_posterior", "offline_posterior_rel", "env_posterior_same_start_rel",
    "env_prior_same_start_rel", "env_prior_mode_same_start_rel", "env_posterior_pos_error",
    "env_prior_pos_error", "env_prior_mode_pos_error", "decoder_pos_error", "env_posterior_moved",
    "env_prior_moved",
    "posterior_nn_distance", "prior_nn_distance", "prior_error_distance_spearman",
    "env_prior_near_rel", "env_prior_far_rel",
)  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run")
    ap.add_argument("--data-dir", required=True)
    ap.add_argument("--every", type=int, default=1, help="every k-th checkpoint")
    ap.add_argument("--steps", default="", help="comma-separated steps instead of --every")
    ap.add_argument("--windows", type=int, default=64)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", required=True)
    ap.add_argument("--plot", default=None, help="also draw the series into this PNG")
    ap.add_argument("--from-jsonl", nargs="*", default=None, help="plot these files only (no runs)")
    a = ap.parse_args(argv)
    if a.from_jsonl:
        rows = [json.loads(line) for f in a.from_jsonl for line in Path(f).read_text().splitlines()]
        plot(sorted(rows, key=lambda r: r["updates"]), a.plot or a.out)
        return 0
    run = Path(a.run)
    files = sorted((run / "checkpoints").glob("step_*.pt"))
    if a.steps:
        wanted = {int(s) for s in a.steps.split(",")}
        files = [f for f in files if int(f.stem.split("_")[1]) in wanted]
    else:
        files = files[:: a.every]
    vals = {m["step"]: m for m in read_metrics(run) if m.get("phase") == "val"}
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    rows = []
    with out.open("w", encoding="utf-8") as f:
        for file in files:
            ckpt = load_checkpoint(file, kind="pretrain")
            preset = preset_from_dict(ckpt["preset"], source=str(file))
            model = build_model(preset)
            model.load_state_dict(ckpt["state"]["model"])
            model.eval()
            ds = load_dataset(Path(a.data_dir) / preset.env.dataset)
            _, val_idx = split_indices(ds.num_trajectories, preset.pretrain.val_fraction)
            windows = WindowSampler(ds, val_idx, preset.window_length, name="diag").fixed(
                a.windows, a.seed
            )
            env = make_env(preset)
            try:
                rep = skill_latent_errors(
                    model, env, {k: torch.from_numpy(v) for k, v in windows.items()},
                    rho=preset.pretrain.rho, seed=a.seed,
                    generator=torch.Generator().manual_seed(a.seed),
                )  # fmt: skip
            finally:
                env.close()
            step = int(ckpt["step"])
            val = vals.get(step, {})
            rep.update(step=step, updates=int(ckpt["state"]["num_updates"]))
            for k in (
                "skill/posterior_std",
                "skill/prior_std",
                "loss/prior_kl",
                "loss/consistency",
            ):
                if k in val:
                    rep[f"val/{k}"] = val[k]
            f.write(json.dumps(rep) + "\n")
            f.flush()
            rows.append(rep)
            print(json.dumps({k: rep.get(k) for k in ("step", *SHOWN)}), flush=True)
    if a.plot:
        plot(rows, a.plot)
    cols = ["step", "updates", *SHOWN, "val/skill/posterior_std", "val/skill/prior_std"]
    print("| " + " | ".join(cols) + " |")
    print("|" + "---|" * len(cols))
    for r in rows:
        print("| " + " | ".join(f"{r[c]:.4g}" if isinstance(r.get(c), float) else str(r.get(c, "-")) for c in cols) + " |")  # fmt: skip
    return 0


def plot(rows: list[dict], path: str) -> None:
    """Three panels over updates: the latent's spread and the absolute prior-skill error; the
    errors relative to the spread; the decoded position errors in cells."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = [r["updates"] for r in rows]
    fig, ax = plt.subplots(1, 3, figsize=(15, 4), dpi=110)
    ax[0].plot(x, [r["target_var"] for r in rows], "k-o", ms=3, label="latent spread (target_var)")
    ax[0].plot(
        x,
        [r.get("env_prior", float("nan")) for r in rows],
        "C3-o",
        ms=3,
        label="prior skill, env (absolute)",
    )
    ax[0].plot(
        x,
        [r["offline_posterior"] for r in rows],
        "C0-o",
        ms=3,
        label="posterior skill, offline (absolute)",
    )
    ax[0].set_yscale("log")
    ax[0].set_title("absolute latent errors grow with the latent")
    for key, lab, c in (
        ("offline_posterior_rel", "posterior, offline", "C0"),
        ("env_posterior_same_start_rel", "posterior, env", "C2"),
        ("env_prior_same_start_rel", "prior sample, env", "C3"),
        ("env_prior_mode_same_start_rel", "prior mode, env", "C1"),
    ):
        ax[1].plot(x, [r.get(key, float("nan")) for r in rows], "-o", color=c, ms=3, label=lab)
    ax[1].set_title("errors relative to the latent spread")
    for key, lab, c in (
        ("env_posterior_pos_error", "posterior skill", "C2"),
        ("env_prior_pos_error", "prior sample", "C3"),
        ("decoder_pos_error", "decoder floor O(E(s))", "k"),
        ("env_prior_moved", "distance a skill moves", "C7"),
    ):
        ax[2].plot(x, [r.get(key, float("nan")) for r in rows], "-o", color=c, ms=3, label=lab)
    ax[2].set_title("one-skill prediction, decoded (maze cells)")
    for a in ax:
        a.set_xlabel("pre-training updates")
        a.grid(color="lightgray", linestyle="--")
        a.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
