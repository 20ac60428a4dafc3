"""Run the cells of a sweep: one cell function, two executors (``local`` and ``ray``).

:func:`run_cell` does one cell from a plain JSON-able spec: it re-checks the cell's directory,
skips a finished run, resumes an unfinished one or starts a fresh one through
:func:`skimo_cli.jobs.pretrain` / :func:`skimo_cli.jobs.train`, and records how it ended in
``<cell dir>/cell.json``. Every error becomes a ``failed`` result (with its message and exit
code); nothing propagates, so one bad cell never stops the others.

* ``local``: each cell in its own spawned process, ``jobs`` at a time;
* ``ray``: each cell as a Ray task (``ray.init()`` with this machine's cores, or
  ``ray.init(address=...)`` for a cluster whose nodes share OUT's filesystem).

Both run the same :func:`run_cell` with the same spec -- torch threads included, ``max(1,
cores // jobs)`` -- so they write identical run directories for the same seeds. Pre-training
cells run before the train cells that need them; a train cell whose pre-training failed is
recorded as failed without running. Progress is read from each running cell's
``metrics.jsonl`` (the files are the interface, so it works for Ray tasks too).
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import os
import signal
import socket
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

from skimo_cli.errors import EnvironmentSetupError, PresetError, SkimoError, UsageError
from skimo_cli.sweep.plan import (
    CELL_FILE,
    EXTERNAL,
    NONE,
    Plan,
    PretrainCell,
    TrainCell,
    cell_runs,
    find_cell_run,
    inspect_cell,
)

Event = Callable[[str, dict[str, Any]], None]
EXECUTORS = ("local", "ray")
_STOP = {"stop": False}  # set by SIGINT/SIGTERM in a cell process: stop after this episode/step


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def threads_per_cell(cores: int, jobs: int) -> int:
    """Torch threads of one cell: the cores shared by the cells that run at once."""
    return max(1, int(cores) // max(1, int(jobs)))


# ----------------------------------------------------------------------------- cell specs
def cell_spec(
    plan: Plan,
    cell: PretrainCell | TrainCell,
    *,
    threads: int,
    device: str,
    data_dir: str | None,
    argv: list[str],
) -> dict[str, Any]:
    """Everything :func:`run_cell` needs, as plain data with absolute paths."""
    out = plan.out.resolve()
    base, overlays = plan.spec["presets"][0], plan.spec["presets"][1:]
    spec: dict[str, Any] = {
        "id": cell.id,
        "kind": cell.kind,
        "label": cell.label,
        "seed": cell.seed,
        "presets": [base, *overlays],
        "sets": list(cell.sets),
        "steps": cell.steps,
        "total": cell.total,
        "expect": cell.expect,
        "runs_dir": str(out / cell.runs_dir),
        "device": device,
        "data_dir": str(Path(data_dir).expanduser().resolve()) if data_dir else None,
        "threads": threads,
        "argv": list(argv),
        "cwd": os.getcwd(),
        "pretrained": None,
        "pretraining": None,
    }
    if isinstance(cell, TrainCell):
        if cell.pretraining == EXTERNAL:
            assert plan.external is not None
            spec["pretrained"] = plan.external["checkpoint"]
        elif cell.pretraining == NONE:
            spec["pretraining"] = {"id": NONE}  # a flat method: trains from scratch
        else:
            pre = next(p for p in plan.pretrainings if p.id == cell.pretraining)
            spec["pretraining"] = {
                "id": pre.id,
                "label": pre.label,
                "runs_dir": str(out / pre.runs_dir),
                "expect": pre.expect,
            }
    return spec


def _as_cell(spec: dict[str, Any]) -> PretrainCell | TrainCell:
    if spec["kind"] == "pretrain":
        return PretrainCell(
            spec["id"], spec["label"], spec["runs_dir"], spec["sets"], spec["steps"], spec["expect"]
        )
    return TrainCell(
        spec["id"], spec["label"], int(spec["seed"]), spec["runs_dir"], spec["sets"], spec["steps"],
        spec["expect"], EXTERNAL if spec["pretrained"] else str((spec["pretraining"] or {}).get("id")),
    )  # fmt: skip


def _write_status(runs_dir: Path, record: dict[str, Any]) -> None:
    from skimo_cli.fsutil import atomic_write_json

    atomic_write_json(runs_dir / CELL_FILE, record)


def _error_text(e: SkimoError) -> str:
    lines = e.problems if isinstance(e, PresetError) and e.problems else [e.message]
    return "; ".join(line.strip() for line in lines if line.strip())


# ----------------------------------------------------------------------------- the cell
def run_cell(spec: dict[str, Any]) -> dict[str, Any]:
    """Run one cell to its end; returns (and writes to cell.json) how it ended. Never raises."""
    os.chdir(spec["cwd"])  # relative paths in hand-made runs' manifests resolve as they were made
    runs_dir = Path(spec["runs_dir"])
    runs_dir.mkdir(parents=True, exist_ok=True)
    base = {
        "id": spec["id"],
        "kind": spec["kind"],
        "pid": os.getpid(),
        "host": socket.gethostname(),
        "threads": spec["threads"],
        "started_at": _now(),
    }
    _write_status(runs_dir, {**base, "status": "running"})
    t0 = time.perf_counter()
    try:
        import torch

        torch.set_num_threads(int(spec["threads"]))
        result = _run_cell(spec, runs_dir)
    except SkimoError as e:
        result = {"status": "failed", "error": _error_text(e), "exit_code": e.exit_code}
    except OSError as e:  # read-only or full disk...: the same one line as at the CLI
        from skimo_cli.errors import from_os_error

        err = from_os_error(e, elsewhere="--out DIR or --runs-dir DIR", where=str(runs_dir))
        result = {"status": "failed", "error": _error_text(err), "exit_code": err.exit_code}
    except KeyboardInterrupt:  # inline Ctrl-C or a cancelled Ray task: record, then go on up
        _write_status(
            runs_dir, {**base, "status": "stopped", "error": "interrupted", "ended_at": _now()}
        )
        raise
    except Exception as e:  # noqa: BLE001 - a bug in one cell must not stop the sweep
        result = {
            "status": "failed",
            "error": f"{type(e).__name__}: {e}",
            "exit_code": 1,
            "traceback": traceback.format_exc(),
        }
    record = {**base, **result, "seconds": round(time.perf_counter() - t0, 3), "ended_at": _now()}
    _write_status(runs_dir, record)
    return record


def _run_cell(spec: dict[str, Any], runs_dir: Path) -> dict[str, Any]:
    from skimo_cli import jobs  # the engine entry points (not the CLI door: no import circle)

    cell = _as_cell(spec)
    state = inspect_cell(runs_dir, cell, check_live=False)
    if state.status == "done":
        return {"status": "done", "run": state.run, "step": state.step, "skipped": True}
    resume = state.run if state.status == "resume" else None
    should_stop = lambda: _STOP["stop"]  # noqa: E731
    if spec["kind"] == "pretrain":
        from skimo_cli.engine.loops.pretrain import PretrainHooks

        hooks = PretrainHooks(should_stop=should_stop)
        if resume is not None:
            summary = jobs.pretrain(presets=[], sets=[], device=spec["device"], data_dir=spec["data_dir"],
                                   resume=resume, argv=spec["argv"], hooks=hooks)  # fmt: skip
        else:
            summary = jobs.pretrain(
                presets=spec["presets"], sets=spec["sets"], steps=spec["steps"], device=spec["device"],
                data_dir=spec["data_dir"], runs_dir=str(runs_dir), argv=spec["argv"], hooks=hooks,
            )  # fmt: skip
        out = {"status": "done" if summary["finished"] else "stopped", "run": summary["run"],
               "step": summary["step"]}  # fmt: skip
        return {**out, "resumed": resume is not None}
    from skimo_cli.engine.loops.downstream import TrainHooks

    train_hooks = TrainHooks(should_stop=should_stop)
    if resume is not None:
        res = jobs.train(
            presets=[],
            sets=[],
            device=spec["device"],
            resume=resume,
            argv=spec["argv"],
            hooks=train_hooks,
        )
    else:
        pretrained = spec["pretrained"]
        if pretrained is None and spec["pretraining"]["id"] != NONE:
            pre = spec["pretraining"]
            pcell = PretrainCell(pre["id"], pre["label"], pre["runs_dir"], [], None, pre["expect"])
            pretrained = str(find_cell_run(Path(pre["runs_dir"]), pcell))
        res = jobs.train(
            presets=spec["presets"], sets=spec["sets"], pretrained=pretrained, seed=spec["seed"],
            steps=spec["steps"], device=spec["device"], runs_dir=str(runs_dir), argv=spec["argv"],
            hooks=train_hooks,
        )  # fmt: skip
    (summary,) = res["runs"]
    return {
        "status": "done" if summary["finished"] else "stopped",
        "run": summary["run"],
        "step": summary["step"],
        "score_recent": summary.get("score_recent_mean"),
        "eval_score": (summary.get("eval") or {}).get("score"),
        "resumed": resume is not None,
    }


def _process_entry(spec: dict[str, Any]) -> None:
    """Entry point of a spawned cell process: Ctrl-C / SIGTERM stop it cleanly (checkpoint)."""

    def handler(_signum: int, _frame: Any) -> None:
        _STOP["stop"] = True

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    run_cell(spec)


# ----------------------------------------------------------------------------- progress
class MetricsTail:
    """Follows the newest run's metrics.jsonl of one running cell (new lines only)."""

    def __init__(self, spec: dict[str, Any]) -> None:
        self.spec = spec
        self.cell = _as_cell(spec)
        self.run: Path | None = None
        self.offset = 0
        self.inode: int | None = None
        self.step = 0
        self.info = ""
        self.episodes = 0

    def poll(self) -> tuple[int, str]:
        runs = cell_runs(Path(self.spec["runs_dir"]), self.cell)
        if runs and runs[-1] != self.run:
            self.run, self.offset, self.inode = runs[-1], 0, None
        if self.run is None:
            return self.step, self.info
        path = self.run / "metrics.jsonl"
        try:
            st = path.stat()
        except OSError:
            return self.step, self.info
        if st.st_ino != self.inode or st.st_size < self.offset:  # rewritten on resume
            self.inode, self.offset = st.st_ino, 0
        with open(path, "rb") as f:
            f.seek(self.offset)
            chunk = f.read()
        end = chunk.rfind(b"\n")
        if end < 0:
            return self.step, self.info
        self.offset += end + 1
        for line in chunk[: end + 1].decode("utf-8", "replace").splitlines():
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue
            self._take(rec)
        return self.step, self.info

    def _take(self, rec: dict[str, Any]) -> None:
        self.step = max(self.step, int(rec.get("step", 0)))
        phase = rec.get("phase")
        if self.spec["kind"] == "pretrain":
            if phase == "train" and isinstance(rec.get("loss/total"), (int, float)):
                self.info = f"loss {rec['loss/total']:.3g}"
        elif phase == "episode":
            self.episodes = int(rec.get("episode", self.episodes))
            self.info = f"episodes {self.episodes}  score {float(rec.get('score', 0.0)):.2f}"
        elif phase == "eval" and isinstance(rec.get("eval/score"), (int, float)):
            self.info += f"  eval {rec['eval/score']:.2f}"


# ----------------------------------------------------------------------------- scheduling
class _Backend(Protocol):
    """What differs between executors: how a cell starts, ends and is stopped."""

    def launch(self, spec: dict[str, Any]) -> Any: ...

    def finished(self, handle: Any, spec: dict[str, Any]) -> dict[str, Any] | None: ...

    def stop(self, handles: list[Any], *, force: bool) -> None: ...

    def close(self) -> None: ...


def _crashed(spec: dict[str, Any], why: str) -> dict[str, Any]:
    """The result of a cell whose process died without recording how it ended."""
    rec = {
        "id": spec["id"],
        "kind": spec["kind"],
        "status": "failed",
        "error": why,
        "exit_code": 1,
        "ended_at": _now(),
    }
    _write_status(Path(spec["runs_dir"]), rec)
    return rec


class _LocalBackend:
    def __init__(self) -> None:
        import multiprocessing as mp

        self.ctx = mp.get_context("spawn")

    def launch(self, spec: dict[str, Any]) -> Any:
        runs_dir = Path(spec["runs_dir"])
        runs_dir.mkdir(parents=True, exist_ok=True)
        _write_status(runs_dir, {"id": spec["id"], "kind": spec["kind"], "status": "starting"})
        proc = self.ctx.Process(
            target=_process_entry, args=(spec,), name=f"skimo-cell {spec['id']}"
        )
        proc.start()
        return proc

    def finished(self, handle: Any, spec: dict[str, Any]) -> dict[str, Any] | None:
        if handle.is_alive():
            return None
        handle.join()
        rec = None
        with contextlib.suppress(OSError, json.JSONDecodeError):
            rec = json.loads((Path(spec["runs_dir"]) / CELL_FILE).read_text(encoding="utf-8"))
        if rec is None or rec.get("status") in ("starting", "running"):
            return _crashed(
                spec,
                f"the cell process ended with exit code {handle.exitcode} before recording a result",
            )
        return rec

    def stop(self, handles: list[Any], *, force: bool) -> None:
        for proc in handles:
            if proc.is_alive():
                (proc.kill if force else proc.terminate)()

    def close(self) -> None:
        pass


class _InlineBackend:
    """Cells one after the other in this process (tests and debugging; no isolation)."""

    def launch(self, spec: dict[str, Any]) -> Any:
        import torch

        threads = torch.get_num_threads()
        try:
            return run_cell(spec)
        finally:
            torch.set_num_threads(threads)  # this process's own setting again

    def finished(self, handle: Any, spec: dict[str, Any]) -> dict[str, Any] | None:
        return handle

    def stop(self, handles: list[Any], *, force: bool) -> None:
        pass

    def close(self) -> None:
        pass


class _RayBackend:
    def __init__(self, address: str | None) -> None:
        try:
            import ray
        except ImportError:
            raise EnvironmentSetupError(
                "--executor ray needs Ray, an optional extra: pip install 'skimo[ray]' (or pip install ray)"
            ) from None
        import logging

        self.ray = ray
        self.owns = not ray.is_initialized()
        if self.owns:
            if address:
                _check_reachable(address)
            try:
                if address:
                    ray.init(address=address, log_to_driver=False, logging_level=logging.ERROR)
                else:  # "local": a new instance, never a cluster found in RAY_ADDRESS or
                    # /tmp/ray/ray_current_cluster (a stale file there made ray.init fail)
                    ray.init(address="local", num_cpus=os.cpu_count() or 1,
                             include_dashboard=False, log_to_driver=False,
                             logging_level=logging.ERROR)  # fmt: skip
            except Exception as e:  # noqa: BLE001 - Ray raises many kinds; all mean "no Ray here"
                where = f"the Ray cluster at {address}" if address else "a local Ray instance"
                raise EnvironmentSetupError(f"cannot start or reach {where}: {e}") from None
        # no retries: a failed cell is recorded, not repeated behind the user's back
        self.remote = ray.remote(max_retries=0)(run_cell)

    def cores(self) -> int:
        return int(self.ray.cluster_resources().get("CPU", os.cpu_count() or 1))

    def launch(self, spec: dict[str, Any]) -> Any:
        return self.remote.options(num_cpus=int(spec["threads"])).remote(spec)

    def finished(self, handle: Any, spec: dict[str, Any]) -> dict[str, Any] | None:
        ready, _ = self.ray.wait([handle], timeout=0)
        if not ready:
            return None
        try:
            return self.ray.get(handle)
        except self.ray.exceptions.TaskCancelledError:
            return {
                "id": spec["id"],
                "kind": spec["kind"],
                "status": "stopped",
                "error": "cancelled",
            }
        except self.ray.exceptions.RayError as e:
            return _crashed(
                spec, f"the Ray task failed: {type(e).__name__}: {str(e).splitlines()[0]}"
            )

    def stop(self, handles: list[Any], *, force: bool) -> None:
        for h in handles:
            with contextlib.suppress(Exception):  # already finished
                self.ray.cancel(h, force=force)

    def close(self) -> None:
        if self.owns:
            self.ray.shutdown()


def _check_reachable(address: str) -> None:
    """A HOST:PORT address must accept a connection (Ray itself retries for minutes)."""
    import re

    m = re.fullmatch(r"(?:ray://)?\[?([^\]/]+?)\]?:(\d+)", address.strip())
    if m is None:
        return  # "auto", "local" or a form Ray resolves itself
    host, port = m.group(1), int(m.group(2))
    try:
        socket.create_connection((host, port), timeout=5).close()
    except OSError as e:
        raise EnvironmentSetupError(
            f"--address {address}: nothing answers at {host}:{port} ({e.strerror or e}); start the "
            "cluster's head (`ray start --head`) or check the address"
        ) from None


def make_backend(executor: str, address: str | None) -> _Backend:
    if executor == "local":
        if address:
            raise UsageError("--address is for --executor ray (a Ray cluster)")
        return _LocalBackend()
    if executor == "ray":
        return _RayBackend(address)
    if executor == "inline":
        return _InlineBackend()
    raise UsageError(f"--executor {executor!r}: choose one of {', '.join(EXECUTORS)}")


def backend_cores(backend: _Backend) -> int:
    return backend.cores() if isinstance(backend, _RayBackend) else (os.cpu_count() or 1)


def run_specs(
    specs: list[dict[str, Any]],
    deps: dict[str, str | None],
    backend: _Backend,
    *,
    jobs: int,
    on_event: Event | None = None,
    poll_s: float = 0.5,
) -> dict[str, dict[str, Any]]:
    """Run ``specs`` (in order, ``jobs`` at a time, each after its dependency) -> id -> result.

    ``deps[id]``: the id of the pre-training cell a train cell needs (None: nothing, or done
    before this sweep started). Ctrl-C asks every running cell to stop cleanly (checkpoint and
    logs), waits for them, then raises KeyboardInterrupt; a second Ctrl-C kills them.
    """
    emit = on_event or (lambda _e, _d: None)
    pending = list(specs)
    running: dict[str, tuple[Any, dict[str, Any], MetricsTail]] = {}
    results: dict[str, dict[str, Any]] = {}

    def _collect() -> None:
        for cid, (handle, spec, tail) in list(running.items()):
            res = backend.finished(handle, spec)
            if res is not None:
                step, _ = tail.poll()
                results[cid] = res
                del running[cid]
                emit("end", {"id": cid, "spec": spec, "result": res, "step": res.get("step", step)})

    try:
        while pending or running:
            for spec in list(pending):
                if len(running) >= jobs:
                    break
                dep = deps.get(spec["id"])
                if dep is not None and dep not in results:
                    continue
                pending.remove(spec)
                if dep is not None and results[dep].get("status") != "done":
                    why = results[dep].get("error") or results[dep].get("status")
                    res = {"id": spec["id"], "kind": spec["kind"], "status": "failed", "exit_code": 1,
                           "error": f"its pre-training {dep} did not finish ({why})"}  # fmt: skip
                    results[spec["id"]] = res
                    emit("end", {"id": spec["id"], "spec": spec, "result": res, "step": 0})
                    continue
                emit("start", {"id": spec["id"], "spec": spec})
                handle = backend.launch(spec)
                running[spec["id"]] = (handle, spec, MetricsTail(spec))
                _collect()  # the inline backend has already finished
            for cid, (_h, spec, tail) in running.items():
                step, info = tail.poll()
                emit("progress", {"id": cid, "spec": spec, "step": step, "info": info})
            _collect()
            if running:
                time.sleep(poll_s)
    except KeyboardInterrupt:
        backend.stop([h for h, _s, _t in running.values()], force=False)
        try:
            while running:
                _collect()
                time.sleep(poll_s)
        except KeyboardInterrupt:
            backend.stop([h for h, _s, _t in running.values()], force=True)
            for cid, (_h, spec, _t) in list(running.items()):
                results[cid] = _crashed(spec, "killed by a second Ctrl-C")
                emit("end", {"id": cid, "spec": spec, "result": results[cid], "step": 0})
        raise
    return results
