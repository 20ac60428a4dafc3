"""Maze data generation (algorithm.md §9.6): planner, controller, determinism, manifest."""

from __future__ import annotations

import collections

import numpy as np
import pytest

from skimo_cli.data.formats import from_trajectories
from skimo_cli.data.maze_coverage import maze_cell_coverage
from skimo_cli.errors import DataError, EnvironmentSetupError, UsageError

try:
    from skimo_cli.data import generate_maze as G
    from skimo_cli.envs import maze
except EnvironmentSetupError as _err:  # mujoco cannot be imported (bad MUJOCO_GL)
    pytest.skip(_err.message, allow_module_level=True)

TINY = ["#######", "#.....#", "#.#.#.#", "#.....#", "###.###", "#####.#", "#######"]


def _grid(rows):
    return np.array([[c == "#" for c in r] for r in rows], dtype=bool)


def _literal_q(walls, target, iterations, gamma=0.99):
    """Q-iteration written out cell by cell (the reference for GridPlanner.q_values)."""
    h, w = walls.shape
    q = np.zeros((h, w, 5))
    for _ in range(iterations):
        v = q.max(axis=2)
        new = np.zeros_like(q)
        for i in range(h):
            for j in range(w):
                if walls[i, j]:
                    continue
                for a, (di, dj) in enumerate(G.GRID_ACTIONS):
                    ni, nj = i + di, j + dj
                    if walls[ni, nj]:
                        ni, nj = i, j
                    new[i, j, a] = float((ni, nj) == target) + gamma * v[ni, nj]
        q = new
    return q[~walls]


def _bfs_greedy(walls, start, target):
    """BFS distances to the target, then the first action (in GRID_ACTIONS order) that
    strictly decreases them: the path Q-iteration must produce when it converged."""
    dist = {target: 0}
    queue = collections.deque([target])
    while queue:
        c = queue.popleft()
        for di, dj in G.GRID_ACTIONS[1:]:
            n = (c[0] + di, c[1] + dj)
            if not walls[n] and n not in dist:
                dist[n] = dist[c] + 1
                queue.append(n)
    if start not in dist:
        return None
    path, c = [], start
    while c != target:
        c = next(
            (c[0] + di, c[1] + dj)
            for di, dj in G.GRID_ACTIONS[1:]
            if dist.get((c[0] + di, c[1] + dj), 1 << 30) == dist[c] - 1
        )
        path.append(c)
    return path


# --------------------------------------------------------------------------- planner


def test_planner_tiny_grid_tie_breaking():
    planner = G.GridPlanner(_grid(TINY))
    # (1,1) -> (3,3): right-first and down-first paths tie; (0,+1) precedes (+1,0)
    assert planner.plan((1, 1), (3, 3)) == [(1, 2), (1, 3), (2, 3), (3, 3)]
    # (3,5) -> (1,1): up (-1,0) and left (0,-1) tie at the start; left comes first
    assert planner.plan((3, 5), (1, 1)) == [(3, 4), (3, 3), (3, 2), (3, 1), (2, 1), (1, 1)]
    assert planner.plan((1, 1), (4, 3)) == [(1, 2), (1, 3), (2, 3), (3, 3), (4, 3)]
    assert planner.plan((1, 1), (1, 1)) == []
    assert planner.plan((1, 1), (5, 5)) is None  # (5,5) is isolated
    assert planner.plan((0, 0), (1, 1)) is None  # wall start
    assert planner.plan((1, 1), (3, 3), max_cells=2) == [(1, 2), (1, 3)]
    assert planner.plan((1, 1), (3, 5), iterations=3) is None  # 6 moves away: value still 0


def test_q_values_equal_literal_q_iteration():
    walls = _grid(TINY)
    planner = G.GridPlanner(walls)
    for target, iters in (((3, 3), 200), ((1, 5), 7), ((4, 3), 1)):
        np.testing.assert_array_equal(
            planner.q_values(target, iters), _literal_q(walls, target, iters)
        )


def test_planner_equals_bfs_on_the_maze():
    walls = maze.maze_grid()
    planner = G.GridPlanner(walls)
    free = maze.free_cells()
    rng = np.random.default_rng(0)
    for _ in range(25):
        s, t = (tuple(int(v) for v in free[k]) for k in rng.integers(len(free), size=2))
        expected = [] if s == t else _bfs_greedy(walls, s, t)
        assert planner.plan(s, t) == expected
    assert planner.plan((16, 20), (1, 1)) is None and planner.plan((1, 1), (16, 20)) is None


# --------------------------------------------------------------------------- trajectories


@pytest.fixture(scope="module")
def small():
    return G.generate_maze_dataset(8, seed=11)


def _same(a, b):
    return all(
        np.array_equal(getattr(a, k), getattr(b, k))
        for k in ("observations", "actions", "dones", "offsets")
    )


@pytest.mark.mujoco
def test_trajectory_invariants(small):
    assert small.num_trajectories == 8 and small.obs_dim == 4 and small.action_dim == 2
    assert small.observations.dtype == np.float32 and small.actions.dtype == np.float32
    walls = maze.maze_grid()
    for i in range(small.num_trajectories):
        tr = small.trajectory(i)
        n = len(tr["obs"])
        assert G.MIN_ACTIONS <= n <= G.MAX_STEPS
        assert tr["dones"][-1] == 1 and not tr["dones"][:-1].any()
        start = tr["obs"][0].astype(np.float64)
        cell = np.round(start[:2])
        assert np.abs(start[:2] - cell).max() <= G.POS_NOISE + 1e-6  # cell + U(+-0.1)
        assert not walls[maze.cell_of(start)]
        assert all(not walls[maze.cell_of(p)] for p in tr["obs"][:, :2])
        assert np.abs(tr["actions"]).max() <= 1.0
        assert np.abs(tr["obs"][:, 2:]).max() < 5.3  # qvel clipped to +-5 before each step
    src = small.manifest["source"]
    assert src["kind"] == "generate" and src["generator"] == G.GENERATOR_NAME
    assert src["generator_version"] == G.GENERATOR_VERSION
    assert src["seed"] == 11 and src["episodes_requested"] == 8
    assert src["attempted"] == 8 + sum(src["discarded"].values())
    assert src["reached_goal"] + src["timed_out"] == 8
    assert src["reached_goal_fraction"] == pytest.approx(src["reached_goal"] / 8)
    assert small.manifest["env"] == "maze"


@pytest.mark.mujoco
def test_reached_trajectories_end_on_the_target_cell():
    worker = G.TrajectoryWorker(maze.MazePhysics())
    hits = 0
    for index in range(6):
        res = G.generate_trajectory(worker, 3, index)
        if res.reached:
            hits += 1
            end = res.obs[-1, :2].astype(np.float64)
            assert np.linalg.norm(end - np.round(end)) <= G.SOLVE_THRESH + 1e-6
    assert hits >= 4  # ~94 % reach the goal (environments.md)


@pytest.mark.mujoco
def test_same_seed_same_data_any_jobs(small):
    again = G.generate_maze_dataset(8, seed=11)
    assert _same(small, again) and small.manifest == again.manifest
    calls = []
    parallel = G.generate_maze_dataset(
        8, seed=11, jobs=2, progress=lambda d, t: calls.append((d, t))
    )
    assert _same(small, parallel) and small.manifest == parallel.manifest
    assert calls[-1] == (8, 8) and [d for d, _ in calls] == sorted(d for d, _ in calls)
    other = G.generate_maze_dataset(3, seed=12)
    assert not np.array_equal(other.observations[:10], small.observations[:10])
    prefix = G.generate_maze_dataset(3, seed=11)  # trajectory k depends only on (seed, k)
    assert np.array_equal(prefix.observations, small.observations[: prefix.offsets[-1]])


@pytest.mark.mujoco
def test_timeouts_are_kept(monkeypatch):
    monkeypatch.setattr(G, "MAX_STEPS", 70)  # almost every path needs more than 70 steps
    ds = G.generate_maze_dataset(4, seed=0)
    assert ds.manifest["source"]["timed_out"] >= 3
    assert (ds.lengths <= 70).all() and (ds.lengths >= G.MIN_ACTIONS).all()
    for i in range(ds.num_trajectories):
        d = ds.trajectory(i)["dones"]
        assert d[-1] == 1 and d.sum() == 1


@pytest.mark.mujoco
def test_no_path_draws_are_discarded_and_counted():
    walls = maze.maze_grid()
    walls[21, :] = True  # split the maze in two: about half the draws have no path
    worker = G.TrajectoryWorker(maze.MazePhysics(), walls=walls)
    results = [G.generate_trajectory(worker, 0, k) for k in range(4)]
    assert sum(r.discarded["no_path"] for r in results) > 0
    for r in results:
        assert r.attempts == 1 + sum(r.discarded.values())
        rows = r.obs[[0, -1], 0]
        assert (rows < 21).all() or (rows > 21).all()  # start and end on the same side


@pytest.mark.mujoco
def test_gives_up_when_nothing_is_acceptable(monkeypatch):
    walls = np.ones((42, 42), dtype=bool)
    walls[[5, 9], [5, 9]] = False  # two isolated free cells: never a path
    worker = G.TrajectoryWorker(maze.MazePhysics(), walls=walls)
    monkeypatch.setattr(G, "MAX_ATTEMPTS", 5)
    with pytest.raises(DataError, match="no acceptable draw in 5 attempts"):
        G.generate_trajectory(worker, 0, 0)


def test_bad_arguments():
    with pytest.raises(UsageError):
        G.generate_maze_dataset(0)
    with pytest.raises(UsageError):
        G.generate_maze_dataset(5, jobs=0)
    with pytest.raises(UsageError):
        G.generate_maze_dataset(5, seed=-1)


# --------------------------------------------------------------------------- coverage


def test_coverage_counts_ball_centre_cells():
    obs = np.array([[10.0, 24.0, 0, 0], [10.2, 24.1, 0, 0], [9.75, 23.75, 0, 0], [18, 8, 0, 0]])
    ds = from_trajectories([{"obs": obs, "actions": np.zeros((4, 2)), "dones": [0, 0, 0, 1]}])
    cov = maze_cell_coverage(ds)
    assert cov == {"cells_visited": 2, "free_cells": 1182, "fraction": 2 / 1182, "outside": 0}
    assert {maze.cell_of(p) for p in obs[:, :2]} == {(10, 24), (18, 8)}
    bad = from_trajectories(
        [{"obs": np.zeros((2, 1)), "actions": np.zeros((2, 2)), "dones": [0, 1]}]
    )
    with pytest.raises(DataError):
        maze_cell_coverage(bad)


@pytest.mark.mujoco
def test_coverage_of_generated_data(small):
    cov = maze_cell_coverage(small)
    assert cov["outside"] == 0 and 20 < cov["cells_visited"] <= 1181
