"""``skimo eval``: success rate / completed subtasks of a trained checkpoint, or the skill
diagnostics of a pre-training run (``--policy prior``)."""

from __future__ import annotations

import typer
from rich.table import Table

from skimo_cli import api
from skimo_cli.cli.common import THREADS_HELP, guarded, out_console, print_json, set_threads


@guarded
def eval_(
    target: str = typer.Argument(
        ...,
        help="A `skimo train` run directory or one of its checkpoints; or a `skimo pretrain` "
        "run (then its skill prior is run, see --policy).",
    ),
    policy: str = typer.Option(
        "auto",
        "--policy",
        help="agent: the trained agent (train runs); prior: skills sampled from the pre-trained "
        "skill prior and decoded by the low-level policy, no planning, no RL (pretrain runs: "
        "success, goal distance, coverage picture, the skill dynamics' latent errors); auto: "
        "the one the run holds.",
    ),
    presets: list[str] = typer.Option(
        [],
        "--preset",
        "-p",
        help="With --policy prior: overlays on the run's preset, e.g. --preset maze_near.",
    ),
    sets: list[str] = typer.Option(
        [],
        "--set",
        "-s",
        help="Override one preset field, a.b=value. With --policy prior any field; on a "
        "trained agent only how it acts: cem.* (e.g. cem.eval_selection=mean) or rl.use_cem.",
    ),
    data_dir: str | None = typer.Option(
        None,
        "--data-dir",
        help="With --policy prior: data root holding the pre-training dataset (for the latent "
        "errors; default: $SKIMO_DATA_DIR, else ./data).",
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
    out: str | None = typer.Option(
        None,
        "--out",
        help="Folder for the results: they go to OUT/<UTC time>/ (default: the run's eval/).",
    ),
    device: str = typer.Option("auto", "--device", help="auto, cpu or cuda."),
    threads: int | None = typer.Option(None, "--threads", help=THREADS_HELP),
    json_: bool = typer.Option(False, "--json", help="Print the results as JSON."),
) -> None:
    """Evaluate a trained agent without exploration noise, or a pre-trained skill prior."""
    set_threads(threads)
    report = api.evaluate(
        target,
        episodes=episodes,
        render_offscreen=render_offscreen,
        seed=seed,
        device=device,
        out_dir=out,
        policy=policy,
        overlays=presets,
        sets=sets,
        data_dir=data_dir,
    )
    if json_:
        print_json(report)
        return
    con = out_console()
    table = Table(title=f"evaluation of {report['checkpoint']}", title_justify="left")
    reached = "reached_mean" in report
    for col in ("episode", "return", report["metric"], "length") + (
        ("reached (any order)",) if reached else ()
    ):
        table.add_column(col)
    for r in report["per_episode"]:
        row = [str(r["episode"]), f"{r['return']:.1f}", f"{r['score']:.2f}", str(r["length"])]
        if reached:
            row.append(", ".join(r["reached"]) or "-")
        table.add_row(*row)
    con.print(table)
    con.print(
        f"{report['metric']}: {report['score_mean']:.3f} ± {report['score_std']:.3f} over {report['episodes']} episodes"
    )
    if reached:  # Kitchen: one line on what the skills do, in order and in any order
        rates = report["reached_rates"]
        top = ", ".join(
            f"{n} {rates[n]:.0%}" for n in sorted(rates, key=lambda n: -rates[n]) if rates[n] > 0
        )
        first = ", ".join(f"{n} {c}" for n, c in report["first_reached"].items())
        con.print(
            f"subtasks: {report['score_mean']:.2f} credited in order, {report['reached_mean']:.2f} "
            f"reached in any order per episode; reached: {top or 'none'}; first: {first}"
            + (f"; a credited subtask left its goal again in {report['undone_rate']:.0%} of "
               "episodes" if report.get("undone_rate") else "")
        )  # fmt: skip
    if "distance_min_mean" in report:
        cov = report.get("coverage")
        seen = (
            f"; the episodes visit {cov['cells_visited']} of {cov['free_cells']} free cells"
            if cov
            else ""
        )
        con.print(
            f"goal {report.get('goal')}: closest {report['distance_min_mean']:.2f}, "
            f"final {report['distance_final_mean']:.2f} (mean over episodes){seen}"
        )
    lat = report.get("latent_error")
    if isinstance(lat, dict) and "offline_posterior" in lat:
        con.print(
            "one-skill latent error (mean over dims of (D(E(s0), z) - E^-(s_H))^2): "
            f"offline, posterior skills {lat['offline_posterior']:.4g}; "
            + (
                f"env, posterior skills {lat['env_posterior']:.4g}; env, prior skills "
                f"{lat['env_prior']:.4g} (N-skill rho-sum {lat['env_prior_rho_sum']:.4g} vs "
                f"offline {lat['offline_posterior_rho_sum']:.4g})"
                if "env_prior" in lat
                else str(lat.get("env", ""))
            )
        )
    elif isinstance(lat, dict):
        con.print(f"latent errors: {lat.get('skipped')}")
    if report.get("coverage_png"):
        con.print(f"coverage: {report['coverage_png']}")
    if report["videos"]:
        con.print(
            f"videos: {report['out_dir']} ({len(report['videos'])} MP4), MCAP: {report['mcap']}"
        )
    con.print(f"results: {report['out_dir']}/eval.json")
