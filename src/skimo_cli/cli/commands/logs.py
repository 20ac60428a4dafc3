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

    Exit code 0 when every file is sound, 3 when any is not. A file its writer never closed (a
    killed run) is recovered as far as it goes: the messages of its complete chunks, the last
    log time and step they reach, the bytes after them (`--resume` cuts such a file at the
    checkpoint and closes it).
    """
    report = api.logs_check(run)
    if json_:
        print_json(report)
    else:
        table = Table(title=f"MCAP files of {run}", title_justify="left")
        for col in ("file", "ok", "messages", "last step", "topics", "problem"):
            table.add_column(col, overflow="fold")
        for f in report["files"]:
            topics = ", ".join(f"{t} {n}" for t, n in sorted(f["topics"].items()))
            table.add_row(
                f["path"],
                "yes" if f["ok"] else "[red]no[/]",
                str(f["messages"]),
                "" if f["last_step"] is None else str(f["last_step"]),
                topics,
                f["problem"] or "",
            )
        out_console().print(table)
    if not report["ok"]:
        raise typer.Exit(3)
