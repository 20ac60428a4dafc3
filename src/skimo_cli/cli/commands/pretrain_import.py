"""``skimo pretrain import CKPT``: an official pre-trained checkpoint as a skimo pre-training run.

``skimo pretrain`` stays one command whose options start a pre-training run; a first argument
``import`` (or ``export``, ``shipped``: :mod:`.pretrain_skills`) hands the rest of the command
line to that sub-command instead
(:class:`PretrainCommand`, a click-level dispatch), so every existing ``skimo pretrain ...``
invocation parses exactly as before.
"""

from __future__ import annotations

import sys
from typing import Any

import typer
from rich.table import Table
from typer.core import TyperCommand

from skimo_cli import api
from skimo_cli.cli.common import err_console, guarded, out_console, print_json

SUBCOMMANDS = ("import", "export", "shipped")
EPILOG = (
    "Also: skimo pretrain import CKPT --preset ENV --preset official  -- turn the authors' "
    "pre-trained checkpoint into a pre-training run (skimo pretrain import --help); "
    "skimo pretrain export RUN --out FILE.safetensors  -- a skill file of a pre-training; "
    "skimo pretrain shipped  -- the skill files that ship with skimo."
)


@guarded
def import_(
    checkpoint: str = typer.Argument(
        ...,
        metavar="CKPT",
        help="The official checkpoint file, e.g. maze_ckpt_00000140000.pt (docs/reproduce.md).",
    ),
    preset: list[str] = typer.Option(
        [],
        "--preset",
        "-p",
        help="Base preset, then overlays: --preset maze --preset official (the official layer "
        "counts are needed).",
    ),
    set_: list[str] = typer.Option(
        [], "--set", "-s", help="Override one preset field: a.b=value (repeatable)."
    ),
    runs_dir: str | None = typer.Option(
        None, "--runs-dir", help="Runs root (default: $SKIMO_RUNS_DIR, else ./runs)."
    ),
    json_: bool = typer.Option(False, "--json", help="Print the result as JSON."),
) -> None:
    """Import the authors' pre-trained SkiMo checkpoint as a finished pre-training run.

    Loaded without running code from the file; every tensor is mapped and checked against the
    preset. Then: skimo train --pretrained RUN, skimo eval RUN --policy prior (docs/reproduce.md).
    """
    with err_console().status("importing the checkpoint"):
        result = api.pretrain_import(
            checkpoint, presets=list(preset), sets=list(set_), runs_dir=runs_dir,
            argv=list(sys.argv),
        )  # fmt: skip
    if json_:
        print_json(result)
        return
    table = Table(title="imported pre-training run", title_justify="left", show_header=False)
    table.add_column("key", style="bold")
    table.add_column("value", overflow="fold")
    rows = [
        ("run", result["run"]),
        ("source", result["source"]),
        ("sha256", result["sha256"]),
        ("official step", f"{result['step']:,}"),
        ("tensors", f"{result['tensors']} ({result['parameters']:,} numbers)"),
        ("not used", ", ".join(result["unused"]) or "-"),
        ("checkpoint", result["checkpoint"]),
        ("next", f"skimo train --pretrained {result['run']} --preset "
                 + " --preset ".join([result["preset"], *result["overlays"]])),
    ]  # fmt: skip
    for k, v in rows:
        table.add_row(k, v)
    out_console().print(table)


_commands: dict[str, Any] = {}


def sub_command(name: str) -> Any:
    """The click command of ``skimo pretrain NAME`` (built once, on first use)."""
    if name not in _commands:
        from skimo_cli.cli.commands import pretrain_skills

        func: Any = {"import": import_, "export": pretrain_skills.export,
                     "shipped": pretrain_skills.shipped}[name]  # fmt: skip
        sub = typer.Typer(add_completion=False, pretty_exceptions_show_locals=False)
        sub.command(name)(func)
        _commands[name] = typer.main.get_command(sub)
    return _commands[name]


class PretrainCommand(TyperCommand):
    """``skimo pretrain``, plus ``skimo pretrain import|export|shipped ...`` dispatched on the
    first argument.

    The parent group calls ``make_context`` and then ``ctx.command.invoke(ctx)``; for ``import``
    the context made is the import command's, so it parses and runs the rest of the line.
    """

    def make_context(
        self,
        info_name: str | None,
        args: list[str],
        parent: Any = None,
        **extra: Any,
    ) -> Any:  # typer's click Context (vendored as a private module)
        if args and args[0] in SUBCOMMANDS:
            name = f"{info_name} {args[0]}" if info_name else args[0]
            return sub_command(args[0]).make_context(name, list(args[1:]), parent=parent, **extra)
        return super().make_context(info_name, args, parent=parent, **extra)
