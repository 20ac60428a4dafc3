"""``skimo train``: downstream RL with CEM planning in skill space (Algorithms 2-3)."""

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


def _pretrained_line(path: Path) -> str:
    """The one line naming the pre-training a run starts from (the shipped skills said so)."""
    if api.is_shipped(path):
        return (
            f"[yellow]no pre-training run of this preset here: using the skills shipped with skimo, "
            f"{path.name} (`skimo pretrain shipped`; --pretrained RUN or FILE uses another)[/]"
        )
    return f"[dim]pre-trained checkpoint: {path}[/]"


@guarded
def train(
    preset: list[str] = typer.Option(
        [],
        "--preset",
        "-p",
        help="Base preset, then overlays in order: --preset maze --preset debug.",
    ),
    pretrained: str | None = typer.Option(
        None,
        "--pretrained",
        help="Pre-training run directory or checkpoint (default: the newest finished pre-training run of the preset; with --resume: where the run's pre-trained checkpoint is now, if its own copy is gone).",
    ),
    seeds: int | None = typer.Option(
        None, "--seeds", help="Train seeds 0..K-1 as separate runs and summarise over them."
    ),
    seed: int | None = typer.Option(
        None, "--seed", help="Train this one seed (default: the preset's)."
    ),
    jobs: int = typer.Option(1, "--jobs", "-j", help="Seeds trained in parallel processes."),
    steps: int | None = typer.Option(
        None, "--steps", help="Env steps per run (default: rl.total_steps of the preset)."
    ),
    set_: list[str] = typer.Option(
        [], "--set", "-s", help="Override one preset field: a.b=value (repeatable)."
    ),
    device: str = typer.Option("auto", "--device", help="auto, cpu or cuda."),
    runs_dir: str | None = typer.Option(
        None, "--runs-dir", help="Runs root (default: $SKIMO_RUNS_DIR, else ./runs)."
    ),
    resume: str | None = typer.Option(
        None,
        "--resume",
        help="Continue the training run in this directory exactly; --steps and --set of "
        "eval/checkpoint cadence apply, other changes are refused.",
    ),
    threads: int | None = typer.Option(None, "--threads", help=THREADS_HELP),
    json_: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
) -> None:
    """Learn the downstream task in skill space with the pre-trained skill dynamics model."""
    con = err_console()
    with (
        graceful_stop("this episode") as should_stop,
        loop_progress("train", con, unit="env steps") as prog,
    ):
        from skimo_cli.engine.loops.hooks import TrainHooks

        state: dict[str, Any] = {"episodes": 0, "score": None, "loss": None}

        def info() -> str:
            score = "-" if state["score"] is None else f"{state['score']:.2f}"
            loss = "" if state["loss"] is None else f"  model loss {state['loss']:.3g}"
            return f"episodes {state['episodes']}  score {score}{loss}"

        def render(step: int) -> None:
            prog.update(step, info=info())

        def on_start(run: Path, job: Any) -> None:
            con.print(f"[dim]run directory: {run}[/]")
            prog.info = info()
            prog.start(job.env_step, job.preset.rl.total_steps)

        def on_episode(rec: dict[str, Any]) -> None:
            state["episodes"], state["score"] = rec["episode"], rec["score"]
            render(rec["step"])

        def on_update(step: int, m: dict[str, float]) -> None:
            state["loss"] = m.get("model/loss")
            render(step)

        def on_eval(step: int, m: dict[str, float]) -> None:
            prog.print(f"[dim]step {step:,}: evaluation score {m['score']:.3f}[/]")

        set_threads(threads)
        summary = api.train(
            presets=list(preset), sets=list(set_), pretrained=pretrained, seeds=seeds, seed=seed, jobs=jobs,
            steps=steps, device=device, runs_dir=runs_dir, resume=resume, argv=list(sys.argv),
            hooks=TrainHooks(on_episode=on_episode, on_update=on_update, on_eval=on_eval, should_stop=should_stop),
            on_start=on_start, on_pretrained=lambda p: con.print(_pretrained_line(p)),
        )  # fmt: skip
    if json_:
        print_json(summary)
        return
    table = Table(title=f"downstream RL ({summary['preset']})", title_justify="left")
    for col in (
        "seed",
        "status",
        "env steps",
        "episodes",
        "updates",
        "recent score",
        "eval score",
        "steps/s",
    ):
        table.add_column(col, overflow="fold")
    for r in summary["runs"]:
        table.add_row(
            str(r["seed"]), "finished" if r["finished"] else "stopped (--resume)",
            f"{r['step']:,}", str(r["episodes"]), f"{r['updates']:,}",
            "-" if r["score_recent_mean"] is None else f"{r['score_recent_mean']:.3f}",
            f"{r['eval']['score']:.3f}" if r.get("eval") else "-", f"{r['env_steps_per_s']:.1f}",
        )  # fmt: skip
    out_console().print(table)
    for r in summary["runs"]:
        out_console().print(f"seed {r['seed']}: {r['run']}")
        if r.get("resume_changes"):
            changed = ", ".join(f"{k} {a} -> {b}" for k, (a, b) in r["resume_changes"].items())
            out_console().print(f"changed on resume: {changed}")
    if "score_recent" in summary and len(summary["runs"]) > 1:
        sr = summary["score_recent"]
        out_console().print(
            f"over {len(summary['runs'])} seeds: recent score {sr['mean']:.3f} ± {sr['std']:.3f}"
        )
    if summary.get("report"):  # --seeds K: curves and final table over the seeds (docs/ablate.md)
        rep = summary["report"]
        if rep.get("error"):
            err_console().print(f"[yellow]no report: {rep['error']}[/]")
        else:
            out_console().print(f"report over the seeds: {rep['out']}")
