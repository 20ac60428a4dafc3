"""``skimo eval``: success rate / completed subtasks of a trained checkpoint."""

from __future__ import annotations

import typer
from rich.table import Table

from skimo_cli import api
from skimo_cli.cli.common import guarded, out_console, print_json


@guarded
def eval_(
    target: str = typer.Argument(
        ..., help="A `skimo train` run directory or one of its checkpoints."
    ),
    episodes: int | None = typer.Option(
        None, "--episodes", "-n", help="Episodes (default: eval.episodes of the preset)."
    ),
    render_offscreen: bool = typer.Option(
        False,
        "--render-offscreen",
        help="Render every frame headless: MP4 videos and camera frames in MCAP.",
    ),
    seed: int | None = typer.Option(None, "--seed", help="Seed of the evaluation episodes."),
    device: str = typer.Option("auto", "--device", help="auto, cpu or cuda."),
    json_: bool = typer.Option(False, "--json", help="Print the results as JSON."),
) -> None:
    """Evaluate a trained agent without exploration noise."""
    report = api.evaluate(
        target, episodes=episodes, render_offscreen=render_offscreen, seed=seed, device=device
    )
    if json_:
        print_json(report)
        return
    con = out_console()
    table = Table(title=f"evaluation of {report['checkpoint']}", title_justify="left")
    for col in ("episode", "return", report["metric"], "length"):
        table.add_column(col)
    for r in report["per_episode"]:
        table.add_row(
            str(r["episode"]), f"{r['return']:.1f}", f"{r['score']:.2f}", str(r["length"])
        )
    con.print(table)
    con.print(
        f"{report['metric']}: {report['score_mean']:.3f} ± {report['score_std']:.3f} over {report['episodes']} episodes"
    )
    if report["videos"]:
        con.print(
            f"videos: {report['out_dir']} ({len(report['videos'])} MP4), MCAP: {report['mcap']}"
        )
    con.print(f"results: {report['out_dir']}/eval.json")
