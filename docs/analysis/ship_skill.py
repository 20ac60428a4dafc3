"""Put a pre-training into the package as a shipped skill file (issue 26 item 2).

Exports CHECKPOINT (weights only) to ``src/skimo_cli/skills/NAME.safetensors`` and records it in
``src/skimo_cli/skills/index.json`` with how it was made: the command line of the run, step and
updates, dataset sha256, the validation line and, from ``docs/analysis/prior_diagnostics.py``
JSON files (``--prior FILE``, repeatable), the ``--policy prior`` figures per goal.

    python docs/analysis/ship_skill.py runs/maze/<run>/checkpoints/step_000002000.pt --name maze \\
        --prior diag/maze/prior_step2000_maze_near.json --prior diag/maze/prior_step2000_own.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from skimo_cli import api
from skimo_cli.fsutil import atomic_write_json, sha256_file
from skimo_cli.jobs import SHIPPED_INDEX
from skimo_cli.presets.compare import preset_label

ROOT = Path(__file__).resolve().parents[2]
FOLDER = ROOT / "src" / "skimo_cli" / "skills"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoint")
    ap.add_argument("--name", required=True, help="file stem and index key, e.g. maze")
    ap.add_argument("--prior", action="append", default=[], help="prior_diagnostics.py JSON")
    a = ap.parse_args(argv)
    FOLDER.mkdir(parents=True, exist_ok=True)
    out = FOLDER / f"{a.name}.safetensors"
    made = api.pretrain_export(a.checkpoint, out=str(out), force=True)
    from skimo_cli.engine.skillfile import read_metadata

    meta = read_metadata(out)
    preset = json.loads(meta["preset"])
    source = json.loads(meta["source"])
    prior = {}
    for file in a.prior:
        rep = json.loads(Path(file).read_text(encoding="utf-8"))
        goal = "+".join(rep.get("overrides") or []) or f"{rep['preset']} task"
        eps = rep["per_episode"]
        entry = {
            "episodes": rep["episodes"],
            "score_mean": rep["score_mean"],
            "successes": sum(bool(e.get("success")) for e in eps),
        }
        for key in ("distance_min_mean", "reached_mean", "reached_rates"):
            if key in rep:
                entry[key] = rep[key]
        if rep.get("coverage"):
            entry["cells_visited"] = rep["coverage"]["cells_visited"]
        lat = rep.get("latent_error") or {}
        for key in ("env_prior", "env_prior_same_start_rel", "target_var", "offline_posterior"):
            if key in lat:
                entry[f"latent/{key}"] = lat[key]
        prior[goal] = entry
    index_file = FOLDER / SHIPPED_INDEX
    index = json.loads(index_file.read_text(encoding="utf-8")) if index_file.exists() else {}
    index.setdefault("skills", {})[a.name] = {
        "file": out.name,
        "sha256": sha256_file(out),
        "bytes": out.stat().st_size,
        "env": preset["env"]["dataset"],
        "preset_label": preset_label(preset),
        "preset": preset,
        "step": made["step"],
        "updates": made["updates"],
        "dataset_sha256": made["dataset_sha256"],
        "made_by": ["skimo", *(source.get("argv") or [])[1:]],  # the command, without the venv path
        "source_checkpoint": {k: source.get(k) for k in ("run", "checkpoint", "checkpoint_sha256")},
        "validation": made["validation"],
        "prior_eval": prior,
    }
    atomic_write_json(index_file, index)
    print(json.dumps({k: v for k, v in index["skills"][a.name].items() if k != "preset"}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
