"""``skimo logs check``: verify every MCAP file of a run."""

from __future__ import annotations

import typer
from rich.table import Table

from skimo_cli import api
from skimo_cli.cli.common import guarded, out_console, print_json

app = typer.Typer(help="Inspect the MCAP logs of a run.", no_args_is_help=True)


@app.command("check")
@guarded
def check(
    run: str = typer.Argument(..., help="A run directory (every .mcap below it is checked)."),
    json_: bool = typer.Option(False, "--json", help="Print the per-file reports as JSON."),
) -> None:
    """Summary present, CRCs valid, message count = statistics, for every MCAP file of a run.

    Exit code 0 when every file is sound, 3 when any is not (e.g. a run killed before it could
    close its log: its complete chunks are still readable).
    """
    report = api.logs_check(run)
    if json_:
        print_json(report)
    else:
        table = Table(title=f"MCAP files of {run}", title_justify="left")
        for col in ("file", "ok", "messages", "topics", "problem"):
            table.add_column(col, overflow="fold")
        for f in report["files"]:
            topics = ", ".join(f"{t} {n}" for t, n in sorted(f["topics"].items()))
            table.add_row(
                f["path"],
                "yes" if f["ok"] else "[red]no[/]",
                str(f["messages"]),
                topics,
                f["problem"] or "",
            )
        out_console().print(table)
    if not report["ok"]:
        raise typer.Exit(3)
