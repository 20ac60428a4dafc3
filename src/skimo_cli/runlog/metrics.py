"""``metrics.jsonl``: one JSON object per logged step, with stable names.

Each line is ``{"step": int, "phase": "train" | "val", <name>: float, ...}``. The file is
appended to and flushed after every line, so a killed run keeps everything logged so far. On
``--resume`` the lines past the checkpoint's step are dropped first (:meth:`truncate_after`),
so a resumed run's file is identical to an uninterrupted run's.
"""

from __future__ import annotations

import gzip
import json
import math
import os
from pathlib import Path
from typing import Any

from skimo_cli.fsutil import atomic_write_text

METRICS_FILE = "metrics.jsonl"
ARCHIVED_METRICS_FILE = "metrics.jsonl.gz"  # an archived run (docs/runs/): read-only


def _clean(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)
    return v


class MetricsWriter:
    def __init__(self, run: Path) -> None:
        self.path = Path(run) / METRICS_FILE
        self._fh = open(self.path, "a", encoding="utf-8")  # noqa: SIM115 - closed in close()

    def write(self, record: dict[str, Any]) -> None:
        self._fh.write(json.dumps({k: _clean(v) for k, v in record.items()}) + "\n")
        self._fh.flush()

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.flush()
            os.fsync(self._fh.fileno())
            self._fh.close()

    def __enter__(self) -> MetricsWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @staticmethod
    def truncate_after(run: Path, step: int) -> None:
        """Keep only complete lines with ``step <= step`` (atomic rewrite)."""
        path = Path(run) / METRICS_FILE
        if not path.exists():
            return
        kept = []
        for line in path.read_text(encoding="utf-8").splitlines():
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue  # a line cut by a kill
            if int(rec.get("step", 0)) <= step:
                kept.append(line)
        atomic_write_text(path, "".join(f"{line}\n" for line in kept))


def read_metrics(run: Path) -> list[dict[str, Any]]:
    """The run's records; a run archived without checkpoints may keep ``metrics.jsonl.gz``.

    docs/runs/ holds such archives of the study runs (config, manifest, summary and the
    gzipped metrics), so ``skimo report docs/runs/...`` redraws their figures.
    """
    path = Path(run) / METRICS_FILE
    archived = path.with_name(ARCHIVED_METRICS_FILE)
    if path.exists():
        text = path.read_text(encoding="utf-8")
    elif archived.exists():
        text = gzip.decompress(archived.read_bytes()).decode("utf-8")
    else:
        return []
    out = []
    for line in text.splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out
