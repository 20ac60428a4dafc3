"""How much of the maze a dataset visits (the coverage check of algorithm.md §9.6).

Deliberately light: it reads the layout from package data and never imports mujoco or
gymnasium, so ``skimo data info`` stays fast. An observation's cell is the cell containing the
ball centre, ``floor(qpos + 0.7)`` in the D4RL frame (§9.2; the same rule as
:func:`skimo_cli.envs.maze.cell_of`).
"""

from __future__ import annotations

from importlib import resources
from typing import Any

import numpy as np

from skimo_cli.data.formats import Dataset
from skimo_cli.errors import DataError

_CELL_OFFSET = 0.7


def maze_walls() -> np.ndarray:
    """The 42x42 wall grid (True = wall) of the shipped layout, without importing mujoco."""
    resource = resources.files("skimo_cli").joinpath("envs").joinpath("assets")
    text = resource.joinpath("maze40_layout.txt").read_text("utf-8")
    rows = [line.strip() for line in text.splitlines() if line.strip()]
    return np.array([[c == "#" for c in row] for row in rows], dtype=bool)


def maze_cell_coverage(dataset: Dataset) -> dict[str, Any]:
    """Free cells visited by any observation of a maze dataset (obs[:, :2] = D4RL position).

    Returns ``cells_visited`` (free cells with at least one observation), ``free_cells``
    (1,182), ``fraction`` (= visited / free) and ``outside`` (observations whose centre is in a
    wall cell or off the grid; 0 for physical data). Raises DataError for a dataset whose
    observations are not at least 2-D.
    """
    obs = np.asarray(dataset.observations)
    if obs.ndim != 2 or obs.shape[1] < 2:
        raise DataError(f"maze coverage needs observations [S, >=2], got shape {obs.shape}")
    return cell_coverage(obs[:, :2])


def cell_coverage(positions: Any) -> dict[str, Any]:
    """:func:`maze_cell_coverage` of positions ``[S, 2]`` (D4RL coordinates), e.g. the paths of
    evaluation episodes (``skimo eval --policy prior``)."""
    obs = np.asarray(positions).reshape(-1, 2)
    walls = maze_walls()
    h, w = walls.shape
    cells = np.floor(obs[:, :2].astype(np.float64) + _CELL_OFFSET).astype(np.int64)
    inside = (cells[:, 0] >= 0) & (cells[:, 0] < h) & (cells[:, 1] >= 0) & (cells[:, 1] < w)
    cells = cells[inside]
    in_free = ~walls[cells[:, 0], cells[:, 1]]
    visited = np.zeros_like(walls)
    visited[cells[in_free, 0], cells[in_free, 1]] = True
    n_free = int((~walls).sum())
    n_visited = int(visited.sum())
    return {
        "cells_visited": n_visited,
        "free_cells": n_free,
        "fraction": n_visited / n_free,
        "outside": int((~inside).sum() + (~in_free).sum()),
    }
