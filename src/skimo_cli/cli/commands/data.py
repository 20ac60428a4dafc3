"""``skimo data fetch|info``: offline task-agnostic datasets."""

from __future__ import annotations

from enum import Enum

import typer
from rich.table import Table

from skimo_cli import api
from skimo_cli.cli.common import err_console, guarded, out_console, print_json, progress_bar

app = typer.Typer(
    help="Fetch, import, generate and inspect the offline task-agnostic datasets.",
    no_args_is_help=True,
)

DATA_DIR_HELP = "Data root (default: $SKIMO_DATA_DIR, else ~/.cache/skimo/data)."


class DatasetName(str, Enum):
    maze = "maze"
    kitchen = "kitchen"
    calvin = "calvin"


class Source(str, Enum):
    official = "official"
    generate = "generate"


@app.command("fetch")
@guarded
def fetch(
    dataset: DatasetName = typer.Argument(..., help="Which dataset: maze, kitchen or calvin."),
    source: Source | None = typer.Option(
        None,
        "--source",
        help="official: download the authors' file (Google Drive). generate: build it here "
        "(Maze and Kitchen only; CALVIN has no generator). Default: convert an already "
        "downloaded official copy if present, else generate (Maze, Kitchen).",
    ),
    from_file: str | None = typer.Option(
        None,
        "--from",
        help="Import a local file or directory (the official gzip-pickle file; see docs/data.md "
        "for the other formats each dataset accepts) instead of downloading.",
    ),
    episodes: int | None = typer.Option(
        None,
        "--episodes",
        help="Trajectories to generate (generate only; default: the generator's size, "
        "3,046 for Maze and 603 for Kitchen as in the paper).",
    ),
    seed: int = typer.Option(0, "--seed", help="Seed of the generator (same seed, same data)."),
    jobs: int = typer.Option(1, "--jobs", "-j", help="Worker processes for generation."),
    data_dir: str | None = typer.Option(None, "--data-dir", help=DATA_DIR_HELP),
    force: bool = typer.Option(False, "--force", help="Replace an existing dataset."),
    json_: bool = typer.Option(
        False, "--json", help="Print the resulting dataset summary as JSON."
    ),
) -> None:
    """Create a dataset under the data root in skimo's own (pickle-free) format."""
    con = err_console()
    unit = "bytes" if source is Source.official else ""
    label = "downloading" if source is Source.official else "trajectories"
    with progress_bar(label, None if unit else episodes, unit=unit) as update:
        summary = api.data_fetch(
            dataset.value,
            source=source.value if source else None,
            from_file=from_file,
            episodes=episodes,
            seed=seed,
            jobs=jobs,
            data_dir=data_dir,
            force=force,
            progress=update,
            on_stage=lambda msg: con.print(f"[dim]{msg}[/]"),
        )
    if json_:
        print_json(summary)
        return
    if summary["status"] == "exists":
        con.print(
            f"[yellow]{summary['path']} already exists[/] ({summary['num_trajectories']} trajectories); "
            "pass --force to rebuild it"
        )
    _render_summary(summary)


@app.command("info")
@guarded
def info(
    dataset: str = typer.Argument(
        ..., help="A dataset name under the data root (maze, kitchen, calvin) or a path."
    ),
    data_dir: str | None = typer.Option(None, "--data-dir", help=DATA_DIR_HELP),
    json_: bool = typer.Option(False, "--json", help="Print JSON."),
) -> None:
    """Counts, lengths, dimensions, source and (Maze) cell coverage of a dataset."""
    summary = api.data_info(dataset, data_dir)
    if json_:
        print_json(summary)
        return
    _render_summary(summary)


def _source_line(src: object) -> str:
    if not isinstance(src, dict):
        return str(src)
    kind = src.get("kind", "?")
    if kind == "generate":
        frac = src.get("reached_goal_fraction")
        reached = f", {100 * frac:.1f}% reached their goal" if isinstance(frac, float) else ""
        return f"generated here (seed {src.get('seed')}, {src.get('episodes_requested')} requested{reached})"
    where = src.get("url") or src.get("file") or ""
    digest = str(src.get("sha256") or "")[:12]
    return f"{kind} {where}" + (f" (sha256 {digest}…)" if digest else "")


def _render_summary(s: dict) -> None:
    con = out_console()
    table = Table(title=f"dataset {s['name']}", title_justify="left", show_header=False)
    table.add_column("key", style="bold")
    table.add_column("value", overflow="fold")
    src = s.get("source") or {}
    lengths = s["lengths"]
    rows = [
        ("path", s["path"]),
        ("env", str(s.get("env"))),
        (
            "source",
            ", ".join(f"{k}={v}" for k, v in src.items()) if isinstance(src, dict) else str(src),
        ),
        ("trajectories", f"{s['num_trajectories']:,}"),
        ("steps", f"{s['num_steps']:,}"),
        ("obs / action dim", f"{s['obs_dim']} / {s['action_dim']}"),
        (
            "length min / median / mean / max",
            f"{lengths['min']} / {lengths['median']:.0f} / {lengths['mean']:.1f} / {lengths['max']}",
        ),
        ("≥ 101 steps", f"{100 * s['trajectories_ge_101_steps']:.1f}%"),
    ]
    if "maze_coverage" in s:
        cov = s["maze_coverage"]
        rows.append(
            (
                "maze cells visited",
                f"{cov['cells_visited']} of {cov['free_cells']} free ({100 * cov['fraction']:.1f}%)",
            )
        )
    ks = s.get("kitchen_subtasks")
    if isinstance(ks, dict):
        rows.append(("subtasks per trajectory", f"{ks['mean_subtasks_per_trajectory']:.2f} (mean)"))
    rows.append(("sha256", str(s.get("data_sha256"))))
    for k, v in rows:
        table.add_row(k, v)
    con.print(table)
    if isinstance(ks, dict):
        _render_kitchen_subtasks(ks)
    hist = s["length_histogram"]
    peak = max(hist["counts"]) or 1
    con.print("[bold]length histogram[/]")
    for i, c in enumerate(hist["counts"]):
        lo, hi = hist["edges"][i], hist["edges"][i + 1]
        con.print(f"  {lo:7.0f}–{hi:<7.0f} {'█' * max(1 if c else 0, round(30 * c / peak))} {c}")


def _render_kitchen_subtasks(ks: dict) -> None:
    """Per-subtask counts (and generator success rates) and the subtask transition matrix."""
    con = out_console()
    tr = ks["transitions"]
    cols = tr["columns"]
    per = Table(title="subtasks", title_justify="left")
    per.add_column("subtask")
    per.add_column("trajectories completing it", justify="right")
    rates = ks.get("success_rate") or {}
    if rates:
        per.add_column("scripted success (attempts)", justify="right")
    for t in cols:
        row = [t, f"{ks['trajectories_completing'].get(t, 0):,}"]
        if rates:
            r, n = rates.get(t), (ks.get("attempts") or {}).get(t, 0)
            row.append(f"{100 * r:.1f}% ({n:,})" if isinstance(r, (int, float)) else f"- ({n})")
        per.add_row(*row)
    con.print(per)
    mat = Table(title="subtask transitions (row: from, column: to)", title_justify="left")
    mat.add_column("from")
    short = {t: "".join(w[0] for w in t.split()) if " " in t else t[:6] for t in cols}
    for t in cols:
        mat.add_column(short[t], justify="right")
    for name, counts in zip(tr["rows"], tr["counts"], strict=True):
        mat.add_row(name, *(str(c) if c else "·" for c in counts))
    con.print(mat)
    con.print("  " + ", ".join(f"{v} = {k}" for k, v in short.items()))
    seqs = ks.get("task_sequences")
    if isinstance(seqs, dict):
        n = seqs["trajectories"]
        tab = Table(
            title=f"the paper's task orders in the {n:,} trajectories (prefix of length k)",
            title_justify="left",
        )
        tab.add_column("task")
        tab.add_column("counted as")
        for k in range(1, 5):
            tab.add_column(f"k={k}" + (" (full)" if k == 4 else ""), justify="right")
        for name in ("kitchen", "misaligned"):
            row = seqs[name]
            label = f"{name}: " + " → ".join(row["tasks"])
            for key, what in (
                ("from_start", "first k subtasks"),
                ("in_order", "in order, others between"),
                ("credited", "in-order reward ≥ k"),
            ):
                tab.add_row(label if key == "from_start" else "", what,
                            *(f"{row[key][str(k)]:,}" for k in range(1, 5)))  # fmt: skip
        con.print(tab)
