"""``skimo presets list|show|validate``."""

from __future__ import annotations

import typer
import yaml
from rich.syntax import Syntax
from rich.table import Table

from skimo_cli import api
from skimo_cli.cli.common import guarded, out_console, print_json

app = typer.Typer(
    help="List, show and validate presets (Table 2 of the paper, one per environment).",
    no_args_is_help=True,
)


@app.command("list")
@guarded
def list_(
    json_: bool = typer.Option(False, "--json", help="Print JSON instead of a table."),
) -> None:
    """List the shipped base presets and overlays."""
    data = api.presets_list()
    if json_:
        print_json(data)
        return
    con = out_console()
    for kind in ("presets", "overlays"):
        table = Table(title=kind.capitalize(), title_justify="left")
        table.add_column("name", style="bold cyan")
        table.add_column("description")
        for entry in data[kind]:
            table.add_row(entry["name"], entry["description"])
        con.print(table)
    con.print("Stack overlays with [bold]--preset[/]: skimo presets show maze --preset debug")


@app.command("show")
@guarded
def show(
    name: str = typer.Argument(
        ..., help="Base preset name (maze, kitchen, misaligned_kitchen, calvin) or a YAML path."
    ),
    preset: list[str] = typer.Option(
        [], "--preset", "-p", help="Overlay to stack on top, in order (repeatable)."
    ),
    set_: list[str] = typer.Option(
        [], "--set", "-s", help="Override one field: a.b=value (repeatable)."
    ),
    json_: bool = typer.Option(False, "--json", help="Print the resolved preset as JSON."),
) -> None:
    """Print the fully resolved preset (base + overlays + --set)."""
    data = api.presets_show(name, list(preset), list(set_))
    if json_:
        print_json(data)
        return
    out_console().print(
        Syntax(yaml.safe_dump(data, sort_keys=False), "yaml", background_color="default")
    )


@app.command("validate")
@guarded
def validate(
    file: str = typer.Argument(
        ..., help="A preset YAML file (a base preset, or an overlay with 'overlay: true')."
    ),
    json_: bool = typer.Option(
        False, "--json", help="Print the resolved preset as JSON when valid."
    ),
) -> None:
    """Validate a preset file: one line per problem (field path, value, rule); exit code 2 if invalid."""
    data = api.presets_validate(file)
    if json_:
        print_json({"valid": True, "preset": data})
    else:
        out_console().print(f"[green]valid[/]: {file} (preset '{data['name']}')")
