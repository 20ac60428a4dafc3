"""``skimo ablate``: a sweep over one preset field or Table 1 variants, resumable, in parallel."""

from __future__ import annotations

import sys
from typing import Any

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from skimo_cli import api
from skimo_cli.cli.common import err_console, guarded, out_console, print_json
from skimo_cli.errors import UsageError


def _split(text: str | None, option: str) -> list[str] | None:
    """``1,3,10`` -> ``["1", "3", "10"]``; an empty value (``1,,5``) is refused, not dropped."""
    if text is None:
        return None
    parts = [x.strip() for x in text.split(",")]
    empty = [i for i, v in enumerate(parts, 1) if not v]
    if empty:
        where = ", ".join(str(i) for i in empty)
        raise UsageError(
            f"{option} {text!r}: value {where} of {len(parts)} is empty; give comma-separated "
            "values without empty ones, e.g. 1,3,10"
        )
    return parts


def _plan_table(plan: Any, rows: list[dict[str, Any]]) -> Table:
    what = plan.param or "variants"
    table = Table(title=f"sweep {plan.preset_name}: {what} -> {plan.out}", title_justify="left")
    for col in ("cell", "steps", "pre-training", "state"):
        table.add_column(col, overflow="fold")
    for r in rows:
        state = r["state"] + (f" [dim]({r['note']})[/]" if r.get("note") else "")
        pre = r["pretraining"] if r["kind"] == "train" else "-"
        table.add_row(r["id"], f"{r['steps']:,}", pre, state)
    return table


def _result_table(summary: dict[str, Any]) -> Table:
    table = Table(title="final performance (mean ± std over seeds)", title_justify="left")
    for col in ("group", "seeds", "finished", "env steps", "score (EMA 0.99)", "eval score"):
        table.add_column(col, overflow="fold")

    def pm(m: Any, s: Any) -> str:
        return "-" if m is None else f"{m:.3f} ± {s:.3f}"

    for r in summary["report"]["rows"]:
        table.add_row(
            r["group"], str(r["seeds"]), f"{r['finished']}/{r['seeds']}", f"{r['steps_max']:,}",
            pm(r["score_ema_mean"], r["score_ema_std"]), pm(r["eval_mean"], r["eval_std"]),
        )  # fmt: skip
    return table


@guarded
def ablate(
    preset: list[str] = typer.Option(
        [],
        "--preset",
        "-p",
        help="Required: the base preset (maze, kitchen, misaligned_kitchen, calvin), then "
        "overlays in order: --preset maze --preset debug.",
    ),
    param: str | None = typer.Option(
        None,
        "--param",
        help="The preset field to sweep (a.b path) or an alias: H = model.skill_horizon, "
        "N = rl.planning_horizon, skill_dim, joint_training, use_cem, freeze_model.",
    ),
    values: str | None = typer.Option(
        None, "--values", help="Comma-separated values of --param: 1,5,10."
    ),
    variant: str | None = typer.Option(
        None,
        "--variant",
        help="Comma-separated Table 1 variants or Fig. 4 methods instead of --param: skimo, "
        "no-joint-training, no-cem, sac, single-step-dynamics, frozen-model, spirl.",
    ),
    seeds: int = typer.Option(1, "--seeds", help="Train seeds 0..K-1 of every value."),
    steps: int | None = typer.Option(
        None,
        "--steps",
        help="Env steps per train cell (default: rl.total_steps). Train cells only: give "
        "--pretrain-steps too for a short sweep.",
    ),
    pretrain_steps: int | None = typer.Option(
        None,
        "--pretrain-steps",
        help="Steps of each pre-training the sweep runs (default: pretrain.steps; --steps "
        "leaves them unchanged).",
    ),
    pretrained: str | None = typer.Option(
        None,
        "--pretrained",
        help="Use this pre-training run (or checkpoint) for every value that shares one.",
    ),
    set_: list[str] = typer.Option(
        [], "--set", "-s", help="Override one preset field for every cell: a.b=value."
    ),
    executor: str = typer.Option("local", "--executor", help="local (processes here) or ray."),
    jobs: int = typer.Option(
        1, "--jobs", "-j", help="Cells run at once (torch threads = cores // jobs)."
    ),
    address: str | None = typer.Option(
        None, "--address", help="Ray cluster address for --executor ray (default: start Ray here)."
    ),
    out: str | None = typer.Option(
        None,
        "--out",
        help="Sweep directory (default: <runs>/ablate/<preset>-<param>-<UTC time>; the same "
        "command again continues the newest one of the same plan).",
    ),
    device: str = typer.Option("auto", "--device", help="auto, cpu or cuda."),
    data_dir: str | None = typer.Option(
        None, "--data-dir", help="Data root (default: $SKIMO_DATA_DIR, else ~/.cache/skimo/data)."
    ),
    runs_dir: str | None = typer.Option(
        None,
        "--runs-dir",
        help="Runs root for the default --out (default: $SKIMO_RUNS_DIR, else ./runs).",
    ),
    dry_run: bool = typer.Option(False, "--dry-run", help="Print the plan and stop."),
    json_: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
) -> None:
    """Ablate one preset field or Table 1 variants: every (value, seed) a resumable cell, then a report."""
    con = err_console()
    progress: dict[str, Any] = {}

    def on_plan(plan: Any, info: dict[str, Any]) -> None:
        (con if json_ else out_console()).print(_plan_table(plan, info["rows"]))
        pre = [r for r in info["rows"] if r["kind"] == "pretrain" and r["state"] != "done"]
        if steps is not None and pretrain_steps is None and pre:
            most = max(r["steps"] for r in pre)
            con.print(
                f"[yellow]note:[/] --steps {steps:,} sets the train cells only; the "
                f"{len(pre)} pre-training cell(s) run {most:,} steps each (pretrain.steps): "
                "give --pretrain-steps N for a short sweep",
                highlight=False,
            )

    prog = Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TextColumn("{task.fields[info]}"),
        console=con,
        disable=not con.is_terminal,
    )

    def on_event(kind: str, data: dict[str, Any]) -> None:
        if kind == "threads":
            con.print(
                f"[dim]{data['cells']} cell(s) to run, {data['jobs']} at a time "
                f"({data['executor']}), {data['threads']} torch thread(s) each[/]"
            )
            progress["all"] = prog.add_task("cells", total=data["cells"], info="")
            return
        spec = data.get("spec", {})
        if kind == "start":
            progress[data["id"]] = prog.add_task(
                data["id"], total=spec.get("total"), info="starting"
            )
        elif kind == "progress" and data["id"] in progress:
            prog.update(progress[data["id"]], completed=data["step"], info=data["info"])
        elif kind == "end":
            res = data["result"]
            task = progress.pop(data["id"], None)
            if task is not None:
                prog.remove_task(task)
            if "all" in progress:
                prog.advance(progress["all"])
            status = res.get("status")
            color = {"done": "green", "failed": "red", "stopped": "yellow"}.get(status, "white")
            why = f": {res['error']}" if res.get("error") else ""
            prog.console.print(f"[{color}]{data['id']}: {status}[/]{why}", highlight=False)

    with prog:
        summary = api.ablate(
            presets=list(preset), sets=list(set_), param=param, values=_split(values, "--values"),
            variants=_split(variant, "--variant"), seeds=seeds, steps=steps, pretrain_steps=pretrain_steps,
            pretrained=pretrained, executor=executor, jobs=jobs, address=address, out=out,
            device=device, data_dir=data_dir, runs_dir=runs_dir, dry_run=dry_run,
            argv=list(sys.argv), on_plan=on_plan, on_event=on_event,
        )  # fmt: skip
    if json_:
        print_json(summary)
    elif not dry_run:
        oc = out_console()
        if summary.get("report"):
            oc.print(_result_table(summary))
            for name, path in summary["report"]["files"].items():
                oc.print(f"{name}: {path}")
        oc.print(
            f"sweep: {summary['out']}/sweep.json ({summary['skipped']} finished before, {summary['ran']} run now)"
        )
    if not dry_run and summary.get("failed"):
        for f in summary["failed"]:
            con.print(f"[bold red]error:[/] cell {f['id']} failed: {f['error']}", highlight=False)
        con.print(
            f"[bold red]error:[/] {len(summary['failed'])} cell(s) failed (recorded in "
            f"{summary['out']}/sweep.json); fix and re-run the same command to retry them",
            highlight=False,
        )
        raise typer.Exit(summary["failed"][0]["exit_code"])
    if not dry_run and summary.get("stopped"):
        con.print("[yellow]stopped cells resume when the same command runs again[/]")
