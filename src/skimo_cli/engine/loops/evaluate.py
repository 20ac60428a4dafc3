"""Evaluation episodes: no exploration noise (CEM without noise, pi^L deterministic).

:func:`run_episodes` is shared by the periodic evaluation of the training loop and by
``skimo eval``; the latter can also render every frame offscreen into MP4 videos and MCAP.
"""

from __future__ import annotations

import base64
import contextlib
import io
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from skimo_cli.engine.agent import SkiMoAgent
from skimo_cli.envs.factory import env_spec


def subtask_flags(info: dict[str, Any]) -> dict[str, int]:
    """``subtask/<name>``: 0/1 per subtask from an episode's last ``info["subtasks"]``.

    Kitchen and CALVIN report there which subtasks were completed in the required order
    (algorithm.md §5: per-subtask flags are logged next to the return); Maze has none.
    """
    flags = info.get("subtasks")
    if not isinstance(flags, dict):
        return {}
    return {f"subtask/{name}": int(bool(v)) for name, v in flags.items()}


class Reached:
    """Subtasks an episode brings to their goal in *any* order (Kitchen's ``info["at_goal"]``),
    beside the in-order credit of ``info["subtasks"]``: which, in the order first reached, and
    so the first one. Subtasks already at their goal at reset are not counted.

    ``undone``: subtasks that left their goal again after the reward credited them (a door that
    swung back): the observation then looks as before the subtask, but doing it again pays
    nothing, since the credit is not part of the observation (issue 25's planner diagnosis)."""

    def __init__(self, info: dict[str, Any]) -> None:
        at = info.get("at_goal")
        self.active = isinstance(at, dict)
        self.initial = {k for k, v in at.items() if v} if isinstance(at, dict) else set()
        self.order: list[str] = []
        self.undone: list[str] = []

    def see(self, info: dict[str, Any]) -> None:
        if not self.active:
            return
        at = info.get("at_goal", {})
        for name, v in at.items():
            if v and name not in self.initial and name not in self.order:
                self.order.append(name)
        for name, credited in (info.get("subtasks") or {}).items():
            if credited and not at.get(name, True) and name not in self.undone:
                self.undone.append(name)

    def record(self) -> dict[str, Any]:
        if not self.active:
            return {}
        return {
            "reached": list(self.order),
            "reached_count": len(self.order),
            "first_reached": self.order[0] if self.order else None,
            "undone": list(self.undone),
            "undone_count": len(self.undone),
        }


def run_episodes(
    agent: SkiMoAgent,
    env: Any,
    preset: Any,
    episodes: int,
    *,
    seed: int,
    generator: torch.Generator,
    schedule_step: int,
    on_step: Callable[[int, int, np.ndarray, np.ndarray, float, bool, np.ndarray], None]
    | None = None,
    sample_skills: bool = False,
) -> list[dict[str, Any]]:
    """Run ``episodes`` evaluation episodes (episode i reset with ``seed + i``).

    ``on_step(episode, t, obs, action, reward, done, skill)`` is called after every env step.
    ``sample_skills``: skills are samples of the agent's policy, as in warm-up (``skimo eval
    --policy prior``: the pre-trained skill prior's own samples), instead of the evaluation
    choice (CEM without noise, or the policy's mode).
    Returns per-episode ``{"episode", "reset_seed", "return", "score", "length", "success"}``
    plus, for tasks made of subtasks, ``subtask/<name>`` flags (:func:`subtask_flags`; in-order credit),
    for Kitchen the subtasks brought to their goal in any order (``reached``,
    ``reached_count``, ``first_reached``), and for tasks
    with a goal distance (Maze) ``distance_final`` and ``distance_min`` over the episode.
    """
    spec = env_spec(preset)
    big_h = preset.model.skill_horizon
    warm = preset.cem.warm_start or getattr(agent, "recurrent", False)  # Dreamer's RSSM state
    results = []
    for i in range(episodes):
        obs, info = env.reset(seed=seed + i)
        done, ret, t, prev_mean = False, 0.0, 0, None
        d_min = info.get("distance")
        reach = Reached(info)
        while not done:
            z, prev_mean, _ = agent.choose_skill(
                obs, env_step=0 if sample_skills else preset.rl.warmup_steps,
                schedule_step=schedule_step, prev_mean=prev_mean if warm else None,
                explore=sample_skills, generator=generator,
            )  # fmt: skip
            z_np = z.cpu().numpy()
            for j in range(big_h):
                action = agent.act(obs, z, j)
                obs, reward, terminated, truncated, info = env.step(action)
                ret += float(reward)
                done = bool(terminated or truncated)
                if d_min is not None and "distance" in info:
                    d_min = min(d_min, float(info["distance"]))
                reach.see(info)
                if on_step is not None:
                    on_step(i, t, obs, action, float(reward), done, z_np)
                t += 1
                if done:
                    break
        results.append(
            {
                "episode": i,
                "reset_seed": seed + i,  # env.reset(seed=...) of this episode: replays its start
                "return": ret,
                "score": spec.score_scale * ret,
                "length": t,
                "success": bool(info.get("success", False)),
                **subtask_flags(info),
                **reach.record(),
                **(
                    {"distance_final": float(info["distance"]), "distance_min": float(d_min)}
                    if d_min is not None and "distance" in info
                    else {}
                ),
            }
        )
    return results


def subtask_summary(results: list[dict[str, Any]]) -> dict[str, Any]:
    """Over episodes with subtasks: each subtask's in-order credit rate (``subtask_rates``)
    and, where reported, its any-order rate (``reached_rates``), the mean number reached in
    any order, how often each subtask was the first one reached (``first_reached``,
    ``none`` for episodes that reached none) and the share of episodes in which a credited
    subtask left its goal again (``undone_rate``)."""
    if not results:
        return {}
    out: dict[str, Any] = {}
    names = sorted({k.split("/", 1)[1] for r in results for k in r if k.startswith("subtask/")})
    if names:
        out["subtask_rates"] = {
            n: float(np.mean([r.get(f"subtask/{n}", 0) for r in results])) for n in names
        }
    if all("reached" in r for r in results):
        seen = sorted({n for r in results for n in r["reached"]} | set(names))
        out["reached_mean"] = float(np.mean([r["reached_count"] for r in results]))
        out["reached_rates"] = {
            n: float(np.mean([n in r["reached"] for r in results])) for n in seen
        }
        first: dict[str, int] = {}
        for r in results:
            key = r["first_reached"] or "none"
            first[key] = first.get(key, 0) + 1
        out["first_reached"] = dict(sorted(first.items(), key=lambda kv: -kv[1]))
    if all("undone" in r for r in results):
        out["undone_rate"] = float(np.mean([r["undone_count"] > 0 for r in results]))
    return out


def summarize(results: list[dict[str, Any]], score_name: str) -> dict[str, Any]:
    scores = np.array([r["score"] for r in results], dtype=float)
    return {
        "episodes": len(results),
        score_name: float(scores.mean()),
        "score_mean": float(scores.mean()),
        "score_std": float(scores.std()),
        "return_mean": float(np.mean([r["return"] for r in results])),
        "length_mean": float(np.mean([r["length"] for r in results])),
        **{
            f"{key}_mean": float(np.mean([r[key] for r in results]))
            for key in ("distance_final", "distance_min")
            if results and all(key in r for r in results)
        },
        **subtask_summary(results),
    }


def compressed_image(
    frame: np.ndarray, timestamp_ns: int, frame_id: str = "camera"
) -> dict[str, Any]:
    """A ``foxglove.CompressedImage`` JSON message (PNG, base64 data)."""
    import imageio.v3 as iio

    buf = io.BytesIO()
    iio.imwrite(buf, frame, extension=".png")
    return {
        "timestamp": {"sec": timestamp_ns // 1_000_000_000, "nsec": timestamp_ns % 1_000_000_000},
        "frame_id": frame_id,
        "format": "png",
        "data": base64.b64encode(buf.getvalue()).decode("ascii"),
    }


COMPRESSED_IMAGE_SCHEMA = {
    "type": "object",
    "title": "foxglove.CompressedImage",
    "properties": {
        "timestamp": {
            "type": "object",
            "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}},
        },
        "frame_id": {"type": "string"},
        "format": {"type": "string"},
        "data": {"type": "string", "contentEncoding": "base64"},
    },
}


class VideoWriter:
    """MP4 through imageio-ffmpeg, written to a temporary name and renamed on close."""

    def __init__(self, path: Path, fps: int) -> None:
        import imageio.v2 as imageio

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.tmp = self.path.with_name(f".tmp-{self.path.name}")
        self._writer = imageio.get_writer(
            str(self.tmp), fps=fps, format="FFMPEG", codec="libx264", macro_block_size=1
        )
        self.frames = 0

    def add(self, frame: np.ndarray) -> None:
        self._writer.append_data(frame)
        self.frames += 1

    def close(self) -> Path:
        self._writer.close()
        self.tmp.replace(self.path)
        return self.path

    def abort(self) -> None:
        """Stop writing and delete the unfinished file (after a failure; never raises)."""
        with contextlib.suppress(Exception):
            self._writer.close()
        with contextlib.suppress(OSError):
            self.tmp.unlink()
