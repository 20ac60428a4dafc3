"""The SkiMo Maze task (algorithm.md §9) on gymnasium-robotics' PointMaze physics.

Frames
------
Everything public is in the **original D4RL frame** (``maze2d-randMaze0S40``), the frame of the
official datasets and of SkiMo's normalisation (position/40 − 0.5, algorithm.md §6.4):

* the layout (``assets/maze40_layout.txt``, 42×42 with the border, ``#`` wall) is indexed
  ``walls[i, j]`` with i = text line, j = character column; D4RL's qpos x follows i, y follows j;
* the wall box of cell (i, j) is centred at world (i + 1, j + 1) and the particle body sits at
  qpos + (1.2, 1.2) (§9.2), so the ball centre is in cell ``floor(qpos + 0.7)``
  (:func:`cell_of`) and the geometric centre of cell (i, j) is qpos (i − 0.2, j − 0.2);
* observation ``[x, y, vx, vy]`` = D4RL ``[qpos, qvel]`` (§6.3); action: 2-D force in [−1, 1]
  (gear 100) along D4RL x and y.

The simulation itself is gymnasium-robotics' ``PointMazeEnv`` model built with this layout
(environments.md "Maze"): cell (i, j) is centred at ``(j − 20.5, 20.5 − i)`` there, and the two
frames map exactly by ``x_gr = y − 20.3``, ``y_gr = 20.3 − x`` and, for velocities and
actions, ``(vx_gr, vy_gr) = (vy, −vx)`` (inverse: ``x = 20.3 − y_gr``, ``y = x_gr + 20.3``,
``(vx, vy) = (−vy_gr, vx_gr)``). The conversion helpers below are the only place that knows it.

Physics (§9.5): timestep 0.01 s, Euler, frame_skip 1, damping 1, frictionless contacts. Each
step clips the action to [−1, 1], then clips qvel to ±5 per axis and writes it back, then runs
one ``mj_step`` — gymnasium-robotics' ``PointEnv.step`` and D4RL's ``MazeEnv.step`` do exactly
this, in this order, so an *observed* speed may exceed 5 by one step's acceleration (≤ 0.24)
in both. :class:`MazePhysics` replays ``PointEnv.step`` without gymnasium's wrappers (it skips the
``mj_forward`` inside ``set_state``, which changes nothing that ``mj_step`` reads, and
``mj_rnePostConstraint``, which only fills diagnostic fields); a unit test checks bit-equality.
"""

from __future__ import annotations

import collections
import contextlib
import functools
import io
import math
import os
from collections.abc import Sequence
from importlib import resources
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from skimo_cli.envs.gl import make_renderer, mujoco_import_error

try:
    import mujoco
except Exception as _exc:  # a MUJOCO_GL naming a missing library breaks the import itself
    raise mujoco_import_error(_exc) from _exc

LAYOUT_RESOURCE = "maze40_layout.txt"
FRAME_OFFSET = 20.3  # D4RL <-> gymnasium-robotics translation (environments.md "Frames")
CELL_OFFSET = 0.7  # ball centre cell = floor(qpos + 0.7)  (§9.2: body at +1.2, walls at +1)
START_POS = (10.0, 24.0)  # §9.3
START_RAND_RANGE = 2.0  # §9.3: START_POS + U(-2, 2)^2
GOAL_POS = (18.0, 8.0)  # §9.3
SUCCESS_RADIUS = 2.0  # §9.4 (this fork; stock D4RL uses 0.5)
SUCCESS_REWARD = 100.0  # §9.4: 1 x 100
MAX_EPISODE_STEPS = 2000  # §9.4
VELOCITY_CLIP = 5.0  # §9.5
WALL_HEIGHT = 0.4

Vec2 = Sequence[float] | np.ndarray  # a D4RL-frame (x, y) pair


# --------------------------------------------------------------------------- layout and frames


@functools.lru_cache(maxsize=1)
def load_layout() -> tuple[str, ...]:
    """The 42 layout rows (``#`` wall, ``O``/``G`` free) from package data (§9.1)."""
    resource = resources.files("skimo_cli.envs").joinpath("assets").joinpath(LAYOUT_RESOURCE)
    text = resource.read_text("utf-8")
    rows = tuple(line.strip() for line in text.splitlines() if line.strip())
    if len(rows) != 42 or any(len(r) != 42 for r in rows):
        raise ValueError(f"{LAYOUT_RESOURCE}: expected 42 rows of 42 characters")
    return rows


@functools.lru_cache(maxsize=1)
def _walls() -> np.ndarray:
    arr = np.array([[c == "#" for c in row] for row in load_layout()], dtype=bool)
    arr.setflags(write=False)
    return arr


def maze_grid() -> np.ndarray:
    """The 42×42 bool wall grid, ``walls[i, j]`` (a fresh writable copy)."""
    return _walls().copy()


def free_cells(walls: np.ndarray | None = None) -> np.ndarray:
    """All free cells as an int64 array [N, 2] of (i, j), row-major order (1,182 for the maze).

    Includes the isolated cell (16, 20), which no path reaches (environments.md).
    """
    grid = _walls() if walls is None else np.asarray(walls, dtype=bool)
    return np.argwhere(~grid).astype(np.int64)


def cell_of(pos: Vec2) -> tuple[int, int]:
    """The cell (i, j) containing the ball centre at D4RL position ``pos`` (§9.2)."""
    return (math.floor(float(pos[0]) + CELL_OFFSET), math.floor(float(pos[1]) + CELL_OFFSET))


def in_wall(pos: Vec2, walls: np.ndarray | None = None) -> bool:
    """True when the ball centre at D4RL ``pos`` lies in a wall cell or outside the grid."""
    grid = _walls() if walls is None else walls
    i, j = cell_of(pos)
    if not (0 <= i < grid.shape[0] and 0 <= j < grid.shape[1]):
        return True
    return bool(grid[i, j])


def path_steps(a: Vec2, b: Vec2, walls: np.ndarray | None = None) -> int | None:
    """Steps of the shortest 4-connected path through free cells from the cell of ``a`` to the
    cell of ``b`` (None when unreachable): start centre (10, 24) to the paper's goal (18, 8) is
    34, to ``maze_mid``'s (18, 18) 20, to ``maze_near``'s (16, 24) 12."""
    grid = _walls() if walls is None else walls
    src, dst = cell_of(a), cell_of(b)
    if in_wall(a, grid) or in_wall(b, grid):
        return None
    dist = {src: 0}
    queue = collections.deque([src])
    while queue:
        c = queue.popleft()
        if c == dst:
            return dist[c]
        for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            n = (c[0] + di, c[1] + dj)
            inside = 0 <= n[0] < grid.shape[0] and 0 <= n[1] < grid.shape[1]
            if inside and not grid[n] and n not in dist:
                dist[n] = dist[c] + 1
                queue.append(n)
    return None


def d4rl_to_gr_pos(pos: Vec2) -> np.ndarray:
    """D4RL position (x, y) -> gymnasium-robotics (y − 20.3, 20.3 − x)."""
    return np.array([float(pos[1]) - FRAME_OFFSET, FRAME_OFFSET - float(pos[0])])


def gr_to_d4rl_pos(pos: Vec2) -> np.ndarray:
    """gymnasium-robotics position (x, y) -> D4RL (20.3 − y, x + 20.3)."""
    return np.array([FRAME_OFFSET - float(pos[1]), float(pos[0]) + FRAME_OFFSET])


def d4rl_to_gr_vec(vec: Vec2) -> np.ndarray:
    """D4RL velocity/action (vx, vy) -> gymnasium-robotics (vy, −vx)."""
    return np.array([float(vec[1]), -float(vec[0])])


def gr_to_d4rl_vec(vec: Vec2) -> np.ndarray:
    """gymnasium-robotics velocity/action (vx, vy) -> D4RL (−vy, vx)."""
    return np.array([-float(vec[1]), float(vec[0])])


@functools.lru_cache(maxsize=1)
def maze_xml() -> str:
    """MJCF text of gymnasium-robotics' PointMaze built with the 40×40 layout (cached).

    ``PointMazeEnv(maze_map=..., continuing_task=False, reset_target=False)`` writes the model to
    a temporary file that it never removes; we read it and remove it. The XML is handed to
    worker processes so they need not import gymnasium-robotics (whose import prints an
    unrelated Adroit notice on stderr, silenced here).
    """
    with contextlib.redirect_stderr(io.StringIO()):
        from gymnasium_robotics.envs.maze.point_maze import PointMazeEnv

    maze_map = [[1 if c == "#" else 0 for c in row] for row in load_layout()]
    env = PointMazeEnv(maze_map=maze_map, continuing_task=False, reset_target=False)
    path = Path(env.tmp_xml_file_path)
    try:
        return path.read_text(encoding="utf-8")
    finally:
        env.close()
        with contextlib.suppress(OSError):
            os.unlink(path)


# --------------------------------------------------------------------------- physics


class MazePhysics:
    """The point mass in the maze, stepped directly with ``mujoco`` in the D4RL frame.

    Used by :class:`MazeEnv` and by the data generator (which needs no reward or termination).
    ``step`` follows §9.5 exactly (action clip, qvel clip ±5, one ``mj_step``).
    """

    def __init__(self, xml: str | None = None) -> None:
        self.model = mujoco.MjModel.from_xml_string(xml if xml is not None else maze_xml())
        self.data = mujoco.MjData(self.model)
        self.dt = float(self.model.opt.timestep)
        self.target_site_id = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, "target")

    def set_state(self, pos: Vec2, vel: Vec2 = (0.0, 0.0)) -> None:
        """Reset all simulation state, then place the ball at D4RL ``pos`` with ``vel``.

        ``mj_resetData`` first clears the solver warm start and time, so the next steps depend
        only on (pos, vel) — needed for seed determinism.
        """
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        d.qpos[0] = float(pos[1]) - FRAME_OFFSET
        d.qpos[1] = FRAME_OFFSET - float(pos[0])
        d.qvel[0] = float(vel[1])
        d.qvel[1] = -float(vel[0])
        mujoco.mj_forward(m, d)

    def step(self, ax: float, ay: float) -> None:
        """One physics step with D4RL-frame force (ax, ay) (§9.5 order: clip a, clip v, step)."""
        ax = -1.0 if ax < -1.0 else (1.0 if ax > 1.0 else ax)
        ay = -1.0 if ay < -1.0 else (1.0 if ay > 1.0 else ay)
        d = self.data
        qvel = d.qvel
        v0, v1 = qvel[0], qvel[1]
        if v0 > VELOCITY_CLIP or v0 < -VELOCITY_CLIP or v1 > VELOCITY_CLIP or v1 < -VELOCITY_CLIP:
            qvel[0] = min(max(v0, -VELOCITY_CLIP), VELOCITY_CLIP)
            qvel[1] = min(max(v1, -VELOCITY_CLIP), VELOCITY_CLIP)
        ctrl = d.ctrl
        ctrl[0] = ay
        ctrl[1] = -ax
        mujoco.mj_step(self.model, d)

    def state(self) -> tuple[float, float, float, float]:
        """(x, y, vx, vy) in the D4RL frame as Python floats (the generator's fast path)."""
        q, v = self.data.qpos, self.data.qvel
        return (FRAME_OFFSET - q[1], q[0] + FRAME_OFFSET, -v[1], v[0])

    def observation(self) -> np.ndarray:
        """Observation ``[x, y, vx, vy]`` float64 in the D4RL frame (§6.3)."""
        q, v = self.data.qpos, self.data.qvel
        return np.array((FRAME_OFFSET - q[1], q[0] + FRAME_OFFSET, -v[1], v[0]))

    def set_goal_marker(self, goal: Vec2) -> None:
        """Move gymnasium-robotics' ``target`` site (visual only) to the D4RL goal."""
        g = d4rl_to_gr_pos(goal)
        self.model.site_pos[self.target_site_id] = (g[0], g[1], WALL_HEIGHT / 2)


# --------------------------------------------------------------------------- the task


def _top_down_camera(model: mujoco.MjModel, aspect: float = 1.0) -> mujoco.MjvCamera:
    """Free camera showing the whole 42×42 maze from above (environments.md "Maze").

    Image rows follow D4RL x (layout row i, top to bottom), columns follow D4RL y (layout
    column j, left to right). ``fovy`` is vertical, so an image taller than wide (``aspect`` =
    width / height < 1) moves the camera back to keep the maze's width in view.
    """
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.lookat[:] = (0.0, 0.0, WALL_HEIGHT)
    cam.elevation = -90.0
    cam.azimuth = 90.0
    cam.distance = (
        21.0 / math.tan(math.radians(float(model.vis.global_.fovy)) / 2.0) / min(aspect, 1.0)
    )
    return cam


_IDENTITY = np.eye(3).reshape(-1)
_RGBA_TRAIL = np.array([0.3, 1.0, 1.0, 1.0], dtype=np.float32)
_RGBA_AGENT = np.array([0.1, 1.0, 0.2, 1.0], dtype=np.float32)
_RGBA_GOAL = np.array([0.9, 0.1, 0.1, 1.0], dtype=np.float32)
_RGBA_GOAL_REGION = np.array([1.0, 0.2, 0.2, 0.3], dtype=np.float32)


class MazeEnv(gym.Env):
    """SkiMo's Maze (``maze2d-randMaze0S40-ac``): reach (18, 8) from around (10, 24).

    ``goal``, ``start`` and ``start_range`` move the task (the preset's ``env.goal``,
    ``env.start``, ``env.start_range``; defaults: the paper's); a goal or start centre in a wall
    cell is a ValueError. Everything below is described for the defaults.

    * Observation ``[x, y, vx, vy]`` (float64, D4RL frame, see module docstring); action
      Box(−1, 1, (2,)) force along D4RL x and y (§6.3, §9.5).
    * Reset (§9.3): start = (10, 24) + U(−2, 2)², velocity 0, goal (18, 8). A start whose
      ball centre falls in a wall cell (≈ 26 % of draws: rows 8 and 12 of the box are partly
      wall) is **resampled**; the original let MuJoCo push such a ball out, but there the
      gymnasium-robotics and D4RL models disagree (wall heights differ, environments.md), so
      the accepted starts are uniform over the free part of [8, 12]×[22, 26]. After placing
      the ball, **one zero-action physics step** is taken and its observation returned; it does
      not count toward the time limit. ``reset(options={"start_pos": (x, y)})`` uses an exact
      start instead (then the same zero-action step; ValueError if its centre is in a wall).
    * Reward (§9.4): 100 and ``terminated`` when ‖pos − goal‖ ≤ 2.0 after the step, else 0.
    * Time limit (§9.4): ``truncated`` at step ``max_episode_steps`` (2000); enforced here and
      also declared at registration (``skimo/Maze-v0``) so ``spec.max_episode_steps`` says so.
    * ``info``: ``success`` (bool) and ``distance`` (to the goal); reset's info also has
      ``start_pos``, the placed start before the zero-action step.
    * ``render_mode="rgb_array"``: the whole maze from above with the goal region (radius 2),
      goal, agent and a trail of its last ``trail_length`` positions, drawn as extra geoms in
      the MuJoCo scene. Needs offscreen OpenGL (:mod:`skimo_cli.envs.gl`).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 100}

    def __init__(
        self,
        render_mode: str | None = None,
        width: int = 256,
        height: int = 256,
        max_episode_steps: int | None = MAX_EPISODE_STEPS,
        trail_length: int = 400,
        goal: Vec2 = GOAL_POS,
        start: Vec2 = START_POS,
        start_range: float = START_RAND_RANGE,
    ) -> None:
        goal_arr = np.asarray(goal, dtype=np.float64).reshape(2)
        start_arr = np.asarray(start, dtype=np.float64).reshape(2)
        if in_wall(goal_arr):
            raise ValueError(f"goal {tuple(goal_arr)} has its centre in a wall cell")
        if in_wall(start_arr):
            raise ValueError(f"start {tuple(start_arr)} has its centre in a wall cell")
        if not start_range >= 0:
            raise ValueError(f"start_range must be >= 0 (got {start_range})")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None")
        self.render_mode = render_mode
        self.width, self.height = int(width), int(height)
        self.max_episode_steps = max_episode_steps
        self.trail_length = max(int(trail_length), 0)
        self.goal = goal_arr
        self.start, self.start_range = start_arr, float(start_range)
        self.walls = _walls()
        self.physics = MazePhysics()
        self.physics.set_goal_marker(self.goal)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(4,), dtype=np.float64)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self._elapsed = 0
        self._record_trail = render_mode is not None and self.trail_length > 0
        self._trail = np.zeros((max(self.trail_length, 1), 2))
        self._trail_count = 0
        self._renderer: Any = None
        self._camera: mujoco.MjvCamera | None = None

    # -- helpers the data generator and tests use (D4RL frame) -----------------------------

    def set_state(self, pos: Vec2, vel: Vec2 = (0.0, 0.0)) -> np.ndarray:
        """Place the ball exactly at ``pos`` with velocity ``vel``; return the observation."""
        self.physics.set_state(pos, vel)
        obs = self.physics.observation()
        self._trail_count = 0
        self._push_trail(obs)
        return obs

    def cell_of(self, pos: Vec2) -> tuple[int, int]:
        """The cell containing the ball centre at ``pos`` (:func:`cell_of`)."""
        return cell_of(pos)

    def maze_grid(self) -> np.ndarray:
        """The 42×42 bool wall grid (copy)."""
        return maze_grid()

    def free_cells(self) -> np.ndarray:
        """Free cells [N, 2] (:func:`free_cells`)."""
        return free_cells(self.walls)

    # -- gymnasium API ---------------------------------------------------------------------

    def _sample_start(self) -> np.ndarray:
        while True:  # resample starts whose centre is in a wall cell (see class docstring)
            pos = self.start + self.np_random.uniform(-self.start_range, self.start_range, size=2)
            if not in_wall(pos, self.walls):
                return pos

    def _info(self, obs: np.ndarray) -> dict[str, Any]:
        dist = math.hypot(obs[0] - self.goal[0], obs[1] - self.goal[1])
        return {"success": dist <= SUCCESS_RADIUS, "distance": dist}

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        options = options or {}
        unknown = set(options) - {"start_pos"}
        if unknown:
            raise ValueError(f"unknown reset options {sorted(unknown)} (known: start_pos)")
        if options.get("start_pos") is not None:
            start = np.asarray(options["start_pos"], dtype=np.float64).reshape(2)
            if in_wall(start, self.walls):
                raise ValueError(f"start_pos {tuple(start)} has its centre in a wall cell")
        else:
            start = self._sample_start()
        self.set_state(start, (0.0, 0.0))
        self.physics.step(0.0, 0.0)  # §9.3: one zero-action step, not counted
        obs = self.physics.observation()
        self._elapsed = 0
        self._push_trail(obs)
        info = self._info(obs)
        info["start_pos"] = start
        return obs, info

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        self.physics.step(float(action[0]), float(action[1]))
        obs = self.physics.observation()
        self._elapsed += 1
        dist = math.hypot(obs[0] - self.goal[0], obs[1] - self.goal[1])
        success = dist <= SUCCESS_RADIUS
        truncated = self.max_episode_steps is not None and self._elapsed >= self.max_episode_steps
        if self._record_trail:
            self._push_trail(obs)
        return (
            obs,
            SUCCESS_REWARD if success else 0.0,
            success,
            truncated,
            {"success": success, "distance": dist},
        )

    # -- rendering -------------------------------------------------------------------------

    def _push_trail(self, obs: np.ndarray) -> None:
        if self._record_trail:
            self._trail[self._trail_count % self.trail_length] = (
                obs[1] - FRAME_OFFSET,
                FRAME_OFFSET - obs[0],
            )
            self._trail_count += 1

    def _trail_points(self, stride: int = 4) -> np.ndarray:
        """Recent positions (gymnasium-robotics frame), oldest first, every ``stride``-th."""
        n = min(self._trail_count, self.trail_length)
        if n == 0:
            return np.zeros((0, 2))
        idx = (self._trail_count - n + np.arange(n)) % self.trail_length
        return self._trail[idx[::-1][::stride][::-1]]

    def _add_geom(self, gtype: int, size: tuple, pos: tuple, rgba: np.ndarray) -> None:
        scn = self._renderer.scene
        if scn.ngeom >= scn.maxgeom:
            return
        mujoco.mjv_initGeom(
            scn.geoms[scn.ngeom],
            gtype,
            np.asarray(size, dtype=np.float64),
            np.asarray(pos, dtype=np.float64),
            _IDENTITY,
            rgba,
        )
        scn.ngeom += 1

    def render(self) -> np.ndarray | None:
        """An RGB frame (height, width, 3) uint8, or None when ``render_mode`` is None."""
        if self.render_mode is None:
            gym.logger.warn("MazeEnv.render() called without render_mode='rgb_array'")
            return None
        if self._renderer is None:
            self._renderer = make_renderer(self.physics.model, self.height, self.width)
            self._camera = _top_down_camera(self.physics.model, self.width / self.height)
        self._renderer.update_scene(self.physics.data, camera=self._camera)
        sphere = mujoco.mjtGeom.mjGEOM_SPHERE
        for x, y in self._trail_points():
            self._add_geom(sphere, (0.12, 0.12, 0.12), (x, y, 0.05), _RGBA_TRAIL)
        g = d4rl_to_gr_pos(self.goal)
        self._add_geom(
            mujoco.mjtGeom.mjGEOM_CYLINDER,
            (SUCCESS_RADIUS, SUCCESS_RADIUS, 0.005),
            (g[0], g[1], 0.02),
            _RGBA_GOAL_REGION,
        )
        self._add_geom(sphere, (0.35, 0.35, 0.35), (g[0], g[1], 0.1), _RGBA_GOAL)
        q = self.physics.data.qpos
        self._add_geom(sphere, (0.4, 0.4, 0.4), (q[0], q[1], 0.15), _RGBA_AGENT)
        return self._renderer.render()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        super().close()
