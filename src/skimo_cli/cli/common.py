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


def _flags_without_type() -> None:
    """Flags (``--json``, ``--force``, ``--help``) show no ``<bool>`` in ``--help``.

    typer's rich help panel (0.2x) prints every option's type, flags included, although a flag
    takes no value (its plain formatter leaves it out); the type column of a flag or counter is
    left empty here, for every command at once.
    """
    from typer.core import TyperOption

    original = getattr(TyperOption, "display_type_rich", None)
    if original is None or getattr(original, "_skimo_flags", False):
        return

    def display_type_rich(self: Any, ctx: Any) -> str | None:
        if getattr(self, "is_flag", False) or getattr(self, "count", False):
            return None
        return original(self, ctx)

    display_type_rich._skimo_flags = True  # type: ignore[attr-defined]
    TyperOption.display_type_rich = display_type_rich  # type: ignore[method-assign]


_flags_without_type()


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
def graceful_stop(after: str = "this step") -> Iterator[Callable[[], bool]]:
    """SIGINT/SIGTERM ask the loop to stop after the current step (a second Ctrl-C aborts).
    ``after`` names where the loop stops in the message (training: at the episode's end).

    Yields ``should_stop()``; the loop then writes its final checkpoint and closes its logs.
    """
    state = {"stop": False}
    con = err_console()

    def handler(signum: int, _frame: Any) -> None:
        if state["stop"] and signum == signal.SIGINT:
            raise KeyboardInterrupt
        state["stop"] = True
        con.print(f"[yellow]stopping after {after} (checkpoint + logs); Ctrl-C again to abort[/]")

    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield lambda: state["stop"]
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


PROGRESS_SECONDS_ENV = "SKIMO_PROGRESS_SECONDS"
PROGRESS_SECONDS_DEFAULT = 30.0


def _clock(seconds: float | None) -> str:
    if seconds is None or seconds != seconds or seconds == float("inf"):
        return "-:--:--"
    s = int(round(seconds))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


class _TwoLineProgress(Progress):
    """Bar, count and times on one line; each task's ``info`` on its own line below, cut with
    an ellipsis at the console width (so a long loss text never squeezes the count or ETA)."""

    def get_renderables(self) -> Iterator[Any]:
        from rich.text import Text

        yield self.make_tasks_table(self.tasks)
        for task in self.tasks:
            info = task.fields.get("info")
            if task.visible and info:
                yield Text("  " + str(info), no_wrap=True, overflow="ellipsis", style="dim")


class LoopProgress:
    """The progress display of a training loop (``with LoopProgress(...) as prog``).

    On a terminal: a live bar with the count, elapsed time and ETA, the ``info`` text (losses,
    scores) on a line of its own. Otherwise (nohup, CI, a log file) a plain line now and then:
    ``label step/total (pct)  rate  elapsed  ETA  info``, at :meth:`start`, at least every
    ``every_s`` seconds (default: ``$SKIMO_PROGRESS_SECONDS``, else 30; 0: every update) and
    at the end. Nothing shows before :meth:`start` gives the total (never ``0/?``).
    """

    def __init__(
        self, label: str, con: Console, *, unit: str = "steps", every_s: float | None = None
    ) -> None:
        import os
        import time

        self.label, self.con, self.unit = label, con, unit
        if every_s is None:
            raw = os.environ.get(PROGRESS_SECONDS_ENV, "")
            try:
                every_s = float(raw) if raw.strip() else PROGRESS_SECONDS_DEFAULT
            except ValueError:
                every_s = PROGRESS_SECONDS_DEFAULT
        self.every_s = max(0.0, every_s)
        self.live = con.is_terminal
        self._time = time.monotonic
        self._prog = _TwoLineProgress(
            TextColumn(f"[bold]{label}"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            console=con,
            disable=not self.live,
        )
        self._task = self._prog.add_task(label, total=None, info="", visible=False)
        self.done = 0
        self.total: int | None = None
        self.info = ""
        self._started: tuple[float, int] | None = None  # (time, step) at start
        self._last_line: tuple[float, int] | None = None

    def __enter__(self) -> LoopProgress:
        self._prog.__enter__()
        return self

    def __exit__(self, *exc: Any) -> None:
        self._prog.__exit__(*exc)
        last = self._last_line
        if self._started is not None and last is not None and last[1] != self.done:
            self._plain()

    @property
    def console(self) -> Console:
        return self._prog.console

    def start(self, done: int, total: int | None) -> None:
        """The loop begins at step ``done`` of ``total``: show the display from here."""
        self.done, self.total = done, total
        self._started = (self._time(), done)
        self._prog.reset(self._task, total=total, completed=done, visible=True)
        if not self.live:
            self._plain()

    def update(self, done: int, total: int | None = None, info: str | None = None) -> None:
        if self._started is None:
            self.start(0, total)
        self.done = done
        if total is not None:
            self.total = total
        if info is not None:
            self.info = info
        self._prog.update(self._task, completed=done, total=self.total, info=self.info)
        if not self.live:
            assert self._last_line is not None
            if self._time() - self._last_line[0] >= self.every_s or (
                self.total is not None and done >= self.total
            ):
                self._plain()

    def print(self, message: str) -> None:
        """A message above the live display (or a plain line)."""
        self.console.print(message, highlight=False)

    def line(self) -> str:
        """The plain progress line of the current state."""
        now = self._time()
        t0, s0 = self._started if self._started is not None else (now, self.done)
        elapsed = now - t0
        rate = (self.done - s0) / elapsed if elapsed > 0 and self.done > s0 else None
        if self.total:
            count = f"{self.done:,}/{self.total:,} ({100 * self.done / self.total:.0f}%)"
        else:
            count = f"{self.done:,}"
        eta = None
        if rate and self.total is not None:
            eta = max(0, self.total - self.done) / rate
        parts = [
            f"{self.label} {count}",
            f"{rate:.3g} {self.unit}/s" if rate else f"- {self.unit}/s",
            f"elapsed {_clock(elapsed)}",
            f"ETA {_clock(eta)}",
        ]
        if self.info:
            parts.append(self.info)
        return "  ".join(parts)

    def _plain(self) -> None:
        self._last_line = (self._time(), self.done)
        self.con.print(self.line(), markup=False, highlight=False, soft_wrap=True)


def loop_progress(label: str, con: Console, *, unit: str = "steps") -> LoopProgress:
    """The progress display of a training loop; see :class:`LoopProgress`."""
    return LoopProgress(label, con, unit=unit)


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
