"""The ``skimo`` application: builds the typer app and registers the commands (nothing else)."""

from __future__ import annotations

import typer

from skimo_cli import __version__
from skimo_cli.cli.commands import ablate as ablate_cmd
from skimo_cli.cli.commands import data, logs, presets, pretrain_import
from skimo_cli.cli.commands import eval as eval_cmd
from skimo_cli.cli.commands import pretrain as pretrain_cmd
from skimo_cli.cli.commands import report as report_cmd
from skimo_cli.cli.commands import train as train_cmd

app = typer.Typer(
    name="skimo",
    help="SkiMo: skill-based model-based RL (Shi, Lim & Lee, CoRL 2022) from the command line.",
    no_args_is_help=True,
    add_completion=True,
    pretty_exceptions_show_locals=False,
)
app.add_typer(data.app, name="data")
app.add_typer(presets.app, name="presets")
app.add_typer(logs.app, name="logs")
app.command("pretrain", cls=pretrain_import.PretrainCommand, epilog=pretrain_import.EPILOG)(
    pretrain_cmd.pretrain
)  # `skimo pretrain import CKPT` dispatches on its first argument
app.command("train")(train_cmd.train)
app.command("eval")(eval_cmd.eval_)
app.command("ablate")(ablate_cmd.ablate)
app.command("report")(report_cmd.report)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"skimo {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(
        False, "--version", callback=_version, is_eager=True, help="Print the version and exit."
    ),
) -> None:
    """SkiMo: skill-based model-based RL (Shi, Lim & Lee, CoRL 2022) from the command line."""


def main() -> None:
    app()


if __name__ == "__main__":
    main()
