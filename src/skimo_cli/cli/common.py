"""Shared CLI helpers: consoles, JSON output, error handling, progress bars."""

from __future__ import annotations

import functools
import json
import signal
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any, TypeVar

import typer
from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

from skimo_cli.errors import PresetError, SkimoError

F = TypeVar("F", bound=Callable[..., Any])


def out_console() -> Console:
    return Console(soft_wrap=True)


def err_console() -> Console:
    return Console(stderr=True, soft_wrap=True)


def print_json(obj: Any) -> None:
    """Machine-readable output on stdout (one JSON document)."""
    sys.stdout.write(json.dumps(obj, indent=2, default=str) + "\n")
    sys.stdout.flush()


# Where each command writes (its parameter, the option that moves it, the default root), for
# the "write elsewhere" advice of an OS error; commands not listed get generic advice.
_OUTPUT_OPTIONS: dict[str, tuple[str, str, str | None]] = {
    "pretrain": ("runs_dir", "--runs-dir DIR or SKIMO_RUNS_DIR", "runs"),
    "train": ("runs_dir", "--runs-dir DIR or SKIMO_RUNS_DIR", "runs"),
    "ablate": ("out", "--out DIR or --runs-dir DIR", "runs"),
    "eval": ("out", "--out DIR", None),
    "report": ("out", "--out DIR", None),
    "fetch": ("data_dir", "--data-dir DIR or SKIMO_DATA_DIR", "data"),
}


def os_error_to_skimo(e: OSError, command: str, params: dict[str, Any]) -> SkimoError:
    """Map an ``OSError`` escaping ``command`` (called with ``params``) to a one-line error."""
    from skimo_cli.errors import from_os_error

    spec = _OUTPUT_OPTIONS.get(command)
    if spec is None:
        return from_os_error(e)
    param, option, root = spec
    where = params.get(param)
    if where is None and root is not None:
        from skimo_cli.paths import data_root, runs_root

        if root == "runs":
            where = runs_root(params.get("runs_dir"))
        else:
            where = data_root(params.get("data_dir"))
    return from_os_error(e, elsewhere=option, where=None if where is None else str(where))


def guarded(fn: F) -> F:
    """Turn a :class:`SkimoError` into one line per problem on stderr and its exit code.

    An ``OSError`` (read-only or full disk, permissions...) becomes one such line too.
    """

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            try:
                return fn(*args, **kwargs)
            except OSError as e:  # typer passes every parameter by keyword
                raise os_error_to_skimo(e, fn.__name__.rstrip("_"), kwargs) from None
        except SkimoError as e:
            con = err_console()
            lines = e.problems if isinstance(e, PresetError) and e.problems else [e.message]
            for line in lines:
                con.print(f"[bold red]error:[/] {line}", markup=True, highlight=False)
            raise typer.Exit(e.exit_code) from None
        except KeyboardInterrupt:
            err_console().print("[yellow]interrupted[/]")
            raise typer.Exit(130) from None

    return wrapper  # type: ignore[return-value]


@contextmanager
def progress_bar(
    description: str, total: int | None, unit: str = ""
) -> Iterator[Callable[[int, int | None], None]]:
    """A rich progress bar on stderr; yields ``update(done, total)``. Static when not a TTY."""
    con = err_console()
    columns = [
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn() if unit != "bytes" else TextColumn("{task.completed:,.0f} B"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
    ]
    with Progress(*columns, console=con, disable=not con.is_terminal, transient=False) as prog:
        task = prog.add_task(description, total=total)

        def update(done: int, tot: int | None = None) -> None:
            if tot is not None:
                prog.update(task, total=tot)
            prog.update(task, completed=done)

        yield update


@contextmanager
def graceful_stop() -> Iterator[Callable[[], bool]]:
    """SIGINT/SIGTERM ask the loop to stop after the current step (a second Ctrl-C aborts).

    Yields ``should_stop()``; the loop then writes its final checkpoint and closes its logs.
    """
    state = {"stop": False}
    con = err_console()

    def handler(signum: int, _frame: Any) -> None:
        if state["stop"] and signum == signal.SIGINT:
            raise KeyboardInterrupt
        state["stop"] = True
        con.print("[yellow]stopping after this step (checkpoint + logs); Ctrl-C again to abort[/]")

    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield lambda: state["stop"]
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


def loop_progress(label: str, con: Console) -> Progress:
    """The progress display of a training loop: bar, count, times and a live ``info`` field."""
    columns = [
        TextColumn(f"[bold]{label}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        TextColumn("{task.fields[info]}"),
    ]
    return Progress(*columns, console=con, disable=not con.is_terminal)


THREADS_HELP = (
    "torch threads for this process (default: torch's, one per core; with --jobs: 1 per "
    "process). Recorded in the run's manifest."
)


def set_threads(threads: int | None) -> None:
    """``--threads N``: torch's intra-op threads here and in every ``--jobs`` worker."""
    if threads is None:
        return
    if threads < 1:
        from skimo_cli.errors import UsageError

        raise UsageError(f"--threads must be at least 1 (got {threads})")
    import os

    import torch

    from skimo_cli import JOB_THREADS_ENV

    torch.set_num_threads(threads)
    os.environ[JOB_THREADS_ENV] = str(threads)
