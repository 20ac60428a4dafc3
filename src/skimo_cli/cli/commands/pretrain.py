"""``skimo pretrain``: skills, skill prior and skill dynamics from offline data (Algorithm 1)."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import typer
from rich.table import Table

from skimo_cli import api
from skimo_cli.cli.common import (
    THREADS_HELP,
    err_console,
    graceful_stop,
    guarded,
    loop_progress,
    out_console,
    print_json,
    set_threads,
)

SHOWN = ("loss/total", "loss/recon", "loss/consistency", "loss/bc", "loss/prior_kl")


def _short(metrics: dict[str, float]) -> str:
    return "  ".join(f"{k.split('/')[-1]} {metrics[k]:.3g}" for k in SHOWN if k in metrics)


@guarded
def pretrain(
    preset: list[str] = typer.Option(
        [],
        "--preset",
        "-p",
        help="Base preset, then overlays in order: --preset maze --preset debug.",
    ),
    set_: list[str] = typer.Option(
        [], "--set", "-s", help="Override one preset field: a.b=value (repeatable)."
    ),
    steps: int | None = typer.Option(
        None,
        "--steps",
        help="Pre-training steps (default: pretrain.steps of the preset; each is minibatches_per_step updates).",
    ),
    seed: int | None = typer.Option(
        None, "--seed", help="Random seed (default: the preset's seed)."
    ),
    device: str = typer.Option("auto", "--device", help="auto, cpu or cuda."),
    data_dir: str | None = typer.Option(
        None, "--data-dir", help="Data root (default: $SKIMO_DATA_DIR, else ~/.cache/skimo/data)."
    ),
    runs_dir: str | None = typer.Option(
        None, "--runs-dir", help="Runs root (default: $SKIMO_RUNS_DIR, else ./runs)."
    ),
    resume: str | None = typer.Option(
        None,
        "--resume",
        help="Continue the run in this directory exactly where its last checkpoint left it, on its "
        "recorded dataset; --steps and --set of log/validation/checkpoint cadence apply, other "
        "changes are refused.",
    ),
    threads: int | None = typer.Option(None, "--threads", help=THREADS_HELP),
    json_: bool = typer.Option(False, "--json", help="Print the run summary as JSON."),
) -> None:
    """Pre-train SkiMo's skills and skill dynamics on the preset's offline dataset."""
    con = err_console()
    with (
        graceful_stop() as should_stop,
        loop_progress("pretrain", con) as prog,
    ):
        from skimo_cli.engine.loops.hooks import PretrainHooks

        def on_start(run: Path, job: Any) -> None:
            con.print(f"[dim]run directory: {run}[/]")
            prog.start(job.step, job.preset.pretrain.steps)

        def on_step(step: int, total: int, metrics: dict[str, float]) -> None:
            prog.update(step, total, info=_short(metrics))

        def on_validation(step: int, metrics: dict[str, float]) -> None:
            pos = metrics.get("pred/pos_error_final")
            extra = (
                f", open-loop position error after N skills {pos:.3f}" if pos is not None else ""
            )
            prog.print(f"[dim]step {step}: val {_short(metrics)}{extra}[/]")

        set_threads(threads)
        summary = api.pretrain(
            presets=list(preset), sets=list(set_), steps=steps, seed=seed, device=device,
            data_dir=data_dir, runs_dir=runs_dir, resume=resume, argv=list(sys.argv),
            hooks=PretrainHooks(on_step=on_step, on_validation=on_validation, should_stop=should_stop),
            on_start=on_start,
        )  # fmt: skip
    if json_:
        print_json(summary)
        return
    table = Table(title="pre-training", title_justify="left", show_header=False)
    table.add_column("key", style="bold")
    table.add_column("value", overflow="fold")
    status = "finished" if summary["finished"] else "stopped early (resume with --resume)"
    rows = [
        ("run", summary["run"]),
        ("status", status),
        (
            "steps",
            f"{summary['step']:,} of {summary['total_steps']:,} ({summary['updates']:,} updates)",
        ),
        ("train", _short(summary["train"])),
        ("validation", _short(summary["val"])),
        ("checkpoint", summary["checkpoint"]),
        ("MCAP", ", ".join(summary["mcap"])),
    ]
    if "pred/pos_error_final" in summary["val"]:
        rows.insert(
            5, ("open-loop pos. error (N skills)", f"{summary['val']['pred/pos_error_final']:.3f}")
        )
    if summary.get("plot"):
        rows.append(("plot", summary["plot"]))
    if summary.get("resume_changes"):
        changed = summary["resume_changes"]
        rows.append(
            ("changed on resume", ", ".join(f"{k} {a} -> {b}" for k, (a, b) in changed.items()))
        )
    for k, v in rows:
        table.add_row(k, v)
    out_console().print(table)
