"""Pictures written next to the logs (matplotlib, Agg backend, atomic writes)."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from skimo_cli.fsutil import atomic_write_bytes


def _figure():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def maze_real_vs_imagined_png(
    path: Path,
    real_paths: list[np.ndarray],
    imagined_points: list[np.ndarray],
    walls: np.ndarray,
    title: str,
) -> Path:
    """Real Maze paths (every step) against the skill dynamics' open-loop prediction decoded
    at each skill boundary, over the maze walls (the style of the appendix's Fig. 10).

    ``real_paths[i]``: [T, 2] D4RL positions; ``imagined_points[i]``: [N + 1, 2]. The picture
    uses the plotting convention of the official maze figures (horizontal = y, vertical = x).
    """
    plt = _figure()
    fig, ax = plt.subplots(figsize=(6, 6), dpi=120)
    h, w = walls.shape
    # wall cell (i, j) spans qpos [i - 0.7, i + 0.3] x [j - 0.7, j + 0.3] (world = qpos + 1.2)
    ax.imshow(walls, cmap="Greys", origin="upper", extent=(-0.7, w - 0.7, h - 0.7, -0.7), alpha=0.6)
    colors = plt.cm.tab10(np.arange(len(real_paths)) % 10)
    for i, (real, imag) in enumerate(zip(real_paths, imagined_points, strict=True)):
        ax.plot(
            real[:, 1], real[:, 0], "-", color=colors[i], lw=1.5, label="real" if i == 0 else None
        )
        ax.plot(
            imag[:, 1], imag[:, 0], "o--", color=colors[i], ms=3, lw=1, alpha=0.8,
            label="imagined (skill dynamics)" if i == 0 else None,
        )  # fmt: skip
        ax.plot(real[0, 1], real[0, 0], "k^", ms=5)
    ax.set_xlim(-0.7, w - 0.7)
    ax.set_ylim(h - 0.7, -0.7)
    ax.set_aspect("equal")
    ax.set_xlabel("y")
    ax.set_ylabel("x")
    ax.set_title(title, fontsize=9)
    ax.legend(loc="lower left", fontsize=7)
    buf = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buf, format="png")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
    return path


def metric_curves_png(
    path: Path,
    records: list[dict],
    panels: list[tuple[str, list[str]]],
    *,
    x: str = "step",
    title: str = "",
) -> Path:
    """One panel per ``(title, [metric, ...])`` with the train and val series of each metric
    from ``metrics.jsonl`` records (train solid, val dashed)."""
    plt = _figure()
    fig, axes = plt.subplots(1, len(panels), figsize=(4 * len(panels), 3.2), dpi=110, squeeze=False)
    for ax, (panel_title, keys) in zip(axes[0], panels, strict=True):
        for key in keys:
            for phase, style in (("train", "-"), ("val", "--")):
                pts = [
                    (r[x], r[key])
                    for r in records
                    if r.get("phase") == phase and isinstance(r.get(key), (int, float))
                ]
                if pts:
                    xs, ys = zip(*pts, strict=True)
                    ax.plot(xs, ys, style, lw=1.2, label=f"{key} ({phase})")
        ax.set_title(panel_title, fontsize=9)
        ax.set_xlabel(x)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=6)
        else:
            ax.text(
                0.5,
                0.5,
                "not logged by this run",
                ha="center",
                va="center",
                transform=ax.transAxes,
                fontsize=8,
            )
        ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=10)
    buf = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buf, format="png")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
    return path


PRETRAIN_PANELS = [
    ("behaviour cloning", ["loss/bc"]),
    ("consistency (latent)", ["loss/consistency"]),
    ("KL terms", ["loss/prior_kl", "loss/encoder_kl"]),
    ("open-loop error after N skills", ["pred/pos_error_final", "pred/pos_error_static_final"]),
    ("latent open-loop error after N skills", ["pred/latent_mse_final"]),
]
