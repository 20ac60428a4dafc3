"""The sweep driver: plan, check the cells on disk, run what is left, record, report."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from skimo_cli.errors import UsageError
from skimo_cli.sweep import executors as ex
from skimo_cli.sweep import plan as sp


def plan_rows(plan: sp.Plan, states: dict[str, sp.CellState]) -> list[dict[str, Any]]:
    """One row per cell for display: what runs, from which pre-training, in which state."""
    rows = []
    for c in plan.all_cells():
        st = states[c.id]
        if isinstance(c, sp.TrainCell):
            pre = (
                (plan.external or {}).get("given", "--pretrained")
                if c.pretraining == sp.EXTERNAL
                else c.pretraining
            )
        else:
            pre = "used by " + ", ".join(c.used_by)
        state = {
            "done": "finished (skip)",
            "new": "new",
            "resume": f"resume at step {st.step:,}",
            "live": f"running elsewhere (step {st.step:,})",
        }[st.status]
        rows.append({
            "id": c.id, "kind": c.kind, "label": c.label, "seed": c.seed, "steps": c.total,
            "pretraining": pre, "state": state, "status": st.status, "run": st.run,
            "note": st.note if st.status == "new" else "",
        })  # fmt: skip
    return rows


def run_sweep(
    *,
    presets: list[str],
    sets: list[str],
    param: str | None,
    values: list[str] | None,
    variants: list[str] | None,
    seeds: int,
    steps: int | None,
    pretrain_steps: int | None,
    pretrained: str | None,
    executor: str,
    jobs: int,
    address: str | None,
    out: str | None,
    device: str,
    data_dir: str | None,
    runs_dir: str | None,
    dry_run: bool,
    argv: list[str] | None,
    on_plan: Callable[[sp.Plan, dict[str, Any]], None] | None,
    on_event: Callable[[str, dict[str, Any]], None] | None,
) -> dict[str, Any]:
    from skimo_cli.engine.device import check_device_name, resolve_device

    if jobs <= 0:
        raise UsageError(f"--jobs must be positive (got {jobs})")
    if executor not in (*ex.EXECUTORS, "inline"):
        raise UsageError(f"--executor {executor!r}: choose one of {', '.join(ex.EXECUTORS)}")
    if address is not None and executor != "ray":
        raise UsageError("--address is for --executor ray (a Ray cluster)")
    check_device_name(device)  # fail early on a bad --device (before torch loads)
    spec = sp.SweepSpec(
        presets=list(presets), sets=list(sets), param=param, values=values, variants=variants,
        seeds=seeds, steps=steps, pretrain_steps=pretrain_steps, pretrained=pretrained, out=out,
        runs_dir=runs_dir, data_dir=data_dir,
    )  # fmt: skip
    plan = sp.build_plan(spec)
    resolve_device(device)  # --device cuda without a GPU: before any cell starts
    states = sp.inspect_plan(plan)
    rows = plan_rows(plan, states)
    if on_plan is not None:
        on_plan(plan, {"rows": rows, "states": states})
    summary: dict[str, Any] = {"out": str(plan.out), "plan": rows, "dry_run": dry_run}
    if dry_run:
        return summary
    sp.refuse_live(states)
    argv = list(argv or [])
    emit = on_event or (lambda _e, _d: None)
    record: dict[str, dict[str, Any]] = {}
    results: dict[str, dict[str, Any]] = {}
    with sp.sweep_lock(plan.out):
        states = sp.inspect_plan(plan)  # again, now that no other driver can start
        sp.refuse_live(states)
        for c in plan.all_cells():
            st = states[c.id]
            record[c.id] = {"status": "done" if st.status == "done" else "pending", "run": st.run}
        sp.write_sweep(plan, record, argv=argv)
        backend = ex.make_backend(executor, address)
        try:
            threads = ex.threads_per_cell(ex.backend_cores(backend), jobs)
            todo = [c for c in plan.all_cells() if states[c.id].status != "done"]
            todo_ids = {c.id for c in todo}
            specs = [
                ex.cell_spec(plan, c, threads=threads, device=device, data_dir=data_dir, argv=argv)
                for c in todo
            ]
            deps: dict[str, str | None] = {
                c.id: c.pretraining
                for c in todo
                if isinstance(c, sp.TrainCell) and c.pretraining in todo_ids
            }

            def event(kind: str, data: dict[str, Any]) -> None:
                if kind == "start":
                    record[data["id"]] = {"status": "running", "run": None}
                    sp.write_sweep(plan, record, argv=argv)
                elif kind == "end":
                    res = data["result"]
                    record[data["id"]] = {
                        k: res.get(k)
                        for k in (
                            "status",
                            "run",
                            "step",
                            "error",
                            "exit_code",
                            "seconds",
                            "resumed",
                        )
                        if res.get(k) is not None
                    }
                    sp.write_sweep(plan, record, argv=argv)
                emit(kind, data)

            emit(
                "threads",
                {"threads": threads, "jobs": jobs, "executor": executor, "cells": len(specs)},
            )
            results = ex.run_specs(specs, deps, backend, jobs=jobs, on_event=event)
        finally:
            backend.close()
            sp.write_sweep(plan, record, argv=argv)
    failed = [
        {"id": cid, "error": r.get("error"), "exit_code": int(r.get("exit_code") or 1)}
        for cid, r in results.items()
        if r.get("status") == "failed"
    ]
    stopped = [cid for cid, r in results.items() if r.get("status") == "stopped"]
    summary.update(
        cells={cid: rec for cid, rec in record.items()},
        ran=len(results),
        skipped=sum(1 for c in plan.all_cells() if states[c.id].status == "done"),
        failed=failed,
        stopped=stopped,
        threads=threads,
    )
    if any(record[c.id]["status"] == "done" for c in plan.cells):
        from skimo_cli.sweep.report import write_report

        summary["report"] = write_report(plan.out)
    return summary
