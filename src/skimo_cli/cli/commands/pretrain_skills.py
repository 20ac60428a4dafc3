"""``skimo pretrain export`` and ``skimo pretrain shipped``: skill files (``engine.skillfile``).

A skill file is a pre-training in one pickle-free ``safetensors`` file: weights, the resolved
preset, the dataset's sha256, step, updates and the last validation figures, optionally the
optimiser state for continuing elsewhere (``skimo pretrain --resume FILE``). ``--pretrained
FILE`` takes one wherever a pre-training run or checkpoint is taken.
"""

from __future__ import annotations

import typer
from rich.table import Table

from skimo_cli import api
from skimo_cli.cli.common import guarded, out_console, print_json


def _fmt(v: object) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)


@guarded
def export(
    target: str = typer.Argument(
        ...,
        metavar="RUN_OR_CHECKPOINT",
        help="A pre-training run directory (its newest checkpoint), one of its checkpoint .pt "
        "files, or a skill file (to re-export it, e.g. without the optimiser state).",
    ),
    out: str = typer.Option(..., "--out", "-o", help="The skill file to write (FILE.safetensors)."),
    with_optimizer: bool = typer.Option(
        False,
        "--with-optimizer",
        help="Also store the optimiser states, random generators and metrics accumulator, so "
        "`skimo pretrain --resume FILE` continues the pre-training exactly (about 2-3x larger).",
    ),
    force: bool = typer.Option(False, "--force", help="Replace FILE if it exists."),
    json_: bool = typer.Option(False, "--json", help="Print the result as JSON."),
) -> None:
    """Export a pre-training as a skill file (safetensors: no code runs when it is loaded)."""
    result = api.pretrain_export(target, out=out, with_optimizer=with_optimizer, force=force)
    if json_:
        print_json(result)
        return
    table = Table(title="skill file", title_justify="left", show_header=False)
    table.add_column("key", style="bold")
    table.add_column("value", overflow="fold")
    val = result["validation"]
    shown = ("loss/bc", "loss/consistency", "loss/prior_kl", "pred/pos_error_final")
    rows = [
        ("file", result["path"]),
        ("size", f"{result['bytes'] / 1e6:.1f} MB, {result['tensors']} tensors"),
        ("from", result["source"]),
        ("preset", " + ".join([result["preset"], *result["overlays"]])),
        ("step", f"{result['step']:,} ({result['updates']:,} updates)"),
        ("dataset sha256", str(result["dataset_sha256"])),
        ("validation", "  ".join(f"{k.split('/')[-1]} {_fmt(val[k])}" for k in shown if k in val) or "-"),
        ("optimiser state", "yes: skimo pretrain --resume FILE continues it" if result["with_optimizer"] else "no (weights only)"),
        ("sha256", result["sha256"]),
    ]  # fmt: skip
    for k, v in rows:
        table.add_row(k, v)
    out_console().print(table)


@guarded
def shipped(json_: bool = typer.Option(False, "--json", help="Print the list as JSON.")) -> None:
    """List the pre-trained skill files that ship with skimo, with how each was made.

    `skimo train --preset ENV` uses the one that fits when no pre-training run of ENV exists.
    """
    result = api.shipped_skills()
    if json_:
        print_json(result)
        return
    table = Table(title=f"shipped skills ({result['folder']})", title_justify="left")
    for col in ("name", "preset", "updates", "validation", "prior (--policy prior)", "status"):
        table.add_column(col, overflow="fold")
    for e in result["skills"]:
        val = e.get("validation") or {}
        v = "  ".join(
            f"{k.split('/')[-1]} {_fmt(val[k])}"
            for k in ("loss/bc", "loss/consistency", "loss/prior_kl")
            if k in val
        )
        prior = "; ".join(
            f"{goal}: {p.get('score_mean', 0):.2f} subtasks, {p['reached_mean']:.2f} in any order"
            if "reached_mean" in p else f"{goal}: {p.get('successes')}/{p.get('episodes')}"
            for goal, p in (e.get("prior_eval") or {}).items()
        )  # fmt: skip
        table.add_row(
            e["name"], str(e.get("preset_label", "")), f"{e.get('updates', '?'):,}"
            if isinstance(e.get("updates"), int) else "?", v or "-", prior or "-",
            "ok" if e["ok"] else f"[red]{e['problem']}[/]",
        )  # fmt: skip
    if not result["skills"]:
        table.add_row("-", "-", "-", "-", "-", "none shipped")
    out_console().print(table)
