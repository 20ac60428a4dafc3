"""Behaviour of the Maze task (algorithm.md §9.2-9.5) and of the GL selection."""

from __future__ import annotations

import contextlib
import io
import platform
import warnings

import numpy as np
import pytest

import skimo_cli.envs  # noqa: F401  (selects MUJOCO_GL, registers skimo/Maze-v0)
from skimo_cli.envs import gl
from skimo_cli.errors import EnvironmentSetupError

gym = pytest.importorskip("gymnasium")
try:
    from skimo_cli.envs import maze
except EnvironmentSetupError as _err:  # e.g. MUJOCO_GL=osmesa without libOSMesa
    maze = None  # type: ignore[assignment]
    _SKIP_REASON = _err.message
else:
    _SKIP_REASON = ""


needs_maze = pytest.mark.skipif(maze is None, reason=_SKIP_REASON)


def sim(test):
    """Mark a test that builds MuJoCo; skip it when mujoco cannot even be imported."""
    return pytest.mark.mujoco(needs_maze(test))


# --------------------------------------------------------------------------- pure helpers


@needs_maze
def test_layout_grid_counts():
    walls = maze.maze_grid()
    assert walls.shape == (42, 42)
    assert walls.sum() == 582 and (~walls).sum() == 1182  # environments.md
    assert walls[0].all() and walls[-1].all() and walls[:, 0].all() and walls[:, -1].all()
    assert not walls[10, 24] and not walls[18, 8]  # start and goal cells are free (§9.1)
    assert len(maze.free_cells()) == 1182
    i, j = 16, 20  # the isolated free cell
    assert not walls[i, j]
    assert walls[i - 1, j] and walls[i + 1, j] and walls[i, j - 1] and walls[i, j + 1]


@needs_maze
def test_frame_conversion_hand_case():
    # D4RL start (10, 24) <-> gymnasium-robotics (3.7, 10.3); goal (18, 8) <-> (-12.3, 2.3)
    np.testing.assert_allclose(maze.d4rl_to_gr_pos((10, 24)), (3.7, 10.3), atol=1e-12)
    np.testing.assert_allclose(maze.d4rl_to_gr_pos((18, 8)), (-12.3, 2.3), atol=1e-12)
    np.testing.assert_allclose(maze.gr_to_d4rl_pos((3.7, 10.3)), (10, 24), atol=1e-12)
    np.testing.assert_allclose(maze.d4rl_to_gr_vec((1.0, 0.0)), (0.0, -1.0))
    np.testing.assert_allclose(maze.gr_to_d4rl_vec((0.0, -1.0)), (1.0, 0.0))
    # gymnasium-robotics puts cell (i, j)'s centre at (j - 20.5, 20.5 - i): D4RL (i-0.2, j-0.2)
    np.testing.assert_allclose(maze.d4rl_to_gr_pos((10 - 0.2, 24 - 0.2)), (24 - 20.5, 20.5 - 10))


@needs_maze
def test_cell_of_uses_ball_centre():
    assert maze.cell_of((10.0, 24.0)) == (10, 24)
    assert maze.cell_of((9.8, 23.8)) == (10, 24)  # geometric centre of cell (10, 24)
    assert maze.cell_of((9.29, 24.0)) == (9, 24)
    assert maze.cell_of((9.31, 24.0)) == (10, 24)
    assert maze.cell_of((10.29, 24.0)) == (10, 24) and maze.cell_of((10.31, 24.0)) == (11, 24)
    assert maze.in_wall((-5.0, 3.0))  # off the grid
    assert maze.in_wall((8.0, 23.0))  # row 8, columns 22-25 are wall (§9.3)


# --------------------------------------------------------------------------- the env


@pytest.fixture(scope="module")
def env():
    if maze is None:
        pytest.skip(_SKIP_REASON)
    e = maze.MazeEnv()
    yield e
    e.close()


@sim
def test_start_distribution(env):
    env.reset(seed=123)
    starts = np.array([env.reset()[1]["start_pos"] for _ in range(600)])
    assert (starts[:, 0] >= 8).all() and (starts[:, 0] <= 12).all()
    assert (starts[:, 1] >= 22).all() and (starts[:, 1] <= 26).all()
    assert not any(maze.in_wall(p) for p in starts)
    # covers the free part of the box: x up to row 12's wall (x < 11.3), y over all of it
    assert starts[:, 0].min() < 8.5 and starts[:, 0].max() > 11.0
    assert starts[:, 1].min() < 22.3 and starts[:, 1].max() > 25.7
    for qx in ((8, 10), (10, 12)):
        for qy in ((22, 24), (24, 26)):
            inside = (
                (starts[:, 0] >= qx[0])
                & (starts[:, 0] < qx[1])
                & (starts[:, 1] >= qy[0])
                & (starts[:, 1] < qy[1])
            )
            assert inside.sum() > 30


@sim
def test_reset_returns_one_zero_action_step(env):
    obs, info = env.reset(seed=5)
    physics = maze.MazePhysics()
    physics.set_state(info["start_pos"], (0.0, 0.0))
    before = physics.observation()
    np.testing.assert_array_equal(before[2:], 0.0)
    physics.step(0.0, 0.0)
    np.testing.assert_array_equal(physics.observation(), obs)
    assert obs.dtype == np.float64 and obs.shape == (4,)
    assert info["success"] is False and info["distance"] == pytest.approx(
        np.hypot(obs[0] - 18, obs[1] - 8)
    )
    obs2, info2 = env.reset(options={"start_pos": (10.0, 24.0)})
    np.testing.assert_allclose(obs2[:2], (10.0, 24.0))  # free space, at rest: stays put
    np.testing.assert_array_equal(info2["start_pos"], (10.0, 24.0))
    with pytest.raises(ValueError, match="unknown reset options"):
        env.reset(options={"goal": (1, 1)})
    with pytest.raises(ValueError, match="wall"):
        env.reset(options={"start_pos": (8.0, 23.0)})


@sim
def test_goal_radius_2(env):
    env.reset(seed=0)
    env.set_state((18.0 - 1.9, 8.0))  # distance 1.9, free cells (16..18, 8), at rest
    obs, reward, terminated, truncated, info = env.step(np.zeros(2, dtype=np.float32))
    assert info["distance"] == pytest.approx(1.9, abs=1e-9)
    assert reward == 100.0 and terminated and not truncated and info["success"] is True
    env.reset(seed=0)
    env.set_state((18.0 - 2.1, 8.0))
    obs, reward, terminated, truncated, info = env.step(np.zeros(2, dtype=np.float32))
    assert info["distance"] == pytest.approx(2.1, abs=1e-9)
    assert reward == 0.0 and not terminated and info["success"] is False


@sim
def test_goal_and_start_from_the_preset():
    from skimo_cli.envs.factory import make_env
    from skimo_cli.presets import load_preset

    env = make_env(load_preset("maze", ["maze_near"]))
    try:
        base = env.unwrapped
        np.testing.assert_array_equal(base.goal, (16.0, 24.0))
        obs, info = env.reset(seed=0)
        assert info["distance"] == pytest.approx(np.hypot(obs[0] - 16, obs[1] - 24))
        base.set_state((16.0 - 1.9, 24.0))  # within 2 of the near goal: success there
        _, reward, terminated, _, info = env.step(np.zeros(2, dtype=np.float32))
        assert reward == 100.0 and terminated and info["success"] is True
        base.set_state((18.0 - 1.9, 8.0))  # the paper's goal is no goal here
        _, reward, terminated, _, _ = env.step(np.zeros(2, dtype=np.float32))
        assert reward == 0.0 and not terminated
    finally:
        env.close()
    moved = maze.MazeEnv(start=(18.0, 8.0), start_range=0.0)
    _, info = moved.reset(seed=1)
    np.testing.assert_array_equal(info["start_pos"], (18.0, 8.0))
    for kwargs in ({"goal": (0.0, 0.0)}, {"start": (1.0, 0.0)}):
        with pytest.raises(ValueError, match="wall"):
            maze.MazeEnv(**kwargs)


@needs_maze
def test_path_steps():
    assert maze.path_steps((10, 24), (10, 24)) == 0
    assert maze.path_steps((10, 24), (16, 24)) == 12
    assert maze.path_steps((10, 24), (18, 18)) == 20
    assert maze.path_steps((10, 24), (18, 8)) == 34
    assert maze.path_steps((10, 24), (16, 20)) is None  # the isolated free cell
    assert maze.path_steps((10, 24), (0, 0)) is None  # a wall


@sim
def test_time_limit_2000_truncates():
    made = gym.make("skimo/Maze-v0")
    assert made.spec.max_episode_steps == 2000
    made.reset(seed=1)
    zero = np.zeros(2, dtype=np.float32)
    for _ in range(1999):
        _, _, terminated, truncated, _ = made.step(zero)
        assert not terminated and not truncated
    _, _, terminated, truncated, _ = made.step(zero)
    assert truncated and not terminated
    made.close()
    direct = maze.MazeEnv(max_episode_steps=3)  # the class enforces it too
    direct.reset(seed=1)
    assert [direct.step(zero)[3] for _ in range(3)] == [False, False, True]


@sim
def test_action_frame_d4rl(env):
    env.reset(seed=0)
    env.set_state((10.0, 24.0))
    for _ in range(10):
        obs, *_ = env.step(np.array([1.0, 0.0], dtype=np.float32))
    assert obs[0] > 10.0 and obs[2] > 0 and obs[1] == pytest.approx(24.0, abs=1e-9)
    env.set_state((10.0, 24.0))
    for _ in range(10):
        obs, *_ = env.step(np.array([0.0, -1.0], dtype=np.float32))
    assert obs[1] < 24.0 and obs[3] < 0 and obs[0] == pytest.approx(10.0, abs=1e-9)
    # 10 steps of full force from rest: v = sum of 23.9*0.01 increments less damping
    assert 2.0 < -obs[3] < 2.4


@sim
def test_physics_bit_equal_to_gymnasium_robotics():
    with contextlib.redirect_stderr(io.StringIO()):
        from gymnasium_robotics.envs.maze.point_maze import PointMazeEnv
    grid = [[1 if c == "#" else 0 for c in row] for row in maze.load_layout()]
    ref = PointMazeEnv(maze_map=grid, continuing_task=False, reset_target=False)
    ref.reset(seed=0)
    physics = maze.MazePhysics()
    pos, vel = (10.0, 24.0), (0.3, -0.2)
    physics.set_state(pos, vel)
    ref.point_env.set_state(maze.d4rl_to_gr_pos(pos), maze.d4rl_to_gr_vec(vel))
    rng = np.random.default_rng(0)
    clipped = 0
    for t in range(400):
        # long pushes in one direction: hits walls and the +-5 velocity clip
        a = np.sign(np.sin([t / 40.0, t / 55.0])).astype(np.float32) * 1.5
        if t % 3 == 0:
            a = rng.uniform(-1.5, 1.5, 2).astype(np.float32)
        physics.step(float(a[0]), float(a[1]))
        out = ref.step(maze.d4rl_to_gr_vec(a).astype(np.float32))[0]["observation"]
        expect = np.concatenate([maze.gr_to_d4rl_pos(out[:2]), maze.gr_to_d4rl_vec(out[2:])])
        np.testing.assert_array_equal(physics.observation(), expect)
        clipped += bool(np.abs(physics.observation()[2:]).max() > 5.0)
    ref.close()
    assert clipped > 0  # the velocity clip was exercised


@sim
def test_env_checker_passes():
    from gymnasium.utils.env_checker import check_env

    made = gym.make("skimo/Maze-v0")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(made.unwrapped)
        check_env(made)
    made.close()
    # unbounded observations (as in D4RL) and "check the unwrapped env" are the only remarks
    expected = ("infinity", "different from the unwrapped version")
    unexpected = [str(w.message) for w in caught if not any(e in str(w.message) for e in expected)]
    assert unexpected == []


@sim
def test_seed_determinism():
    a, b = maze.MazeEnv(), maze.MazeEnv()
    acts = np.random.default_rng(0).uniform(-1, 1, (200, 2)).astype(np.float32)
    oa, _ = a.reset(seed=42)
    for _ in range(37):  # a different history before the seeded reset of `b`
        b.step(acts[0])
    ob, _ = b.reset(seed=42)
    np.testing.assert_array_equal(oa, ob)
    for act in acts:
        np.testing.assert_array_equal(a.step(act)[0], b.step(act)[0])
    assert not np.array_equal(a.reset(seed=43)[0], b.reset(seed=42)[0])


# --------------------------------------------------------------------------- rendering


def _render_or_skip(e):
    try:
        return e.render()
    except EnvironmentSetupError as err:
        pytest.skip(f"offscreen OpenGL unavailable: {err}")


def _patch(img, xy, half=1):
    """Pixels around a D4RL position in a square image: rows follow i (x), columns j (y)."""
    n = img.shape[0]
    r, c = int((xy[0] + 0.7) / 42 * n), int((xy[1] + 0.7) / 42 * n)
    return img[r - half : r + half + 1, c - half : c + half + 1].reshape(-1, 3).astype(int)


@sim
@pytest.mark.render
def test_render_image_goal_agent_trail():
    moves = [(0.0, 1.0)] * 150 + [(1.0, 0.0)] * 150
    images = {}
    for trail in (400, 0):
        e = maze.MazeEnv(render_mode="rgb_array", width=210, height=210, trail_length=trail)
        e.reset(seed=0)
        for a in moves:
            obs, *_ = e.step(np.array(a, dtype=np.float32))
        images[trail] = _render_or_skip(e)
        e.close()
    img = images[400]
    assert img.shape == (210, 210, 3) and img.dtype == np.uint8
    assert not np.array_equal(img, images[0])  # the trail is drawn
    red = _patch(img, maze.GOAL_POS)
    assert ((red[:, 0] > 150) & (red[:, 0] > red[:, 1] + 60) & (red[:, 0] > red[:, 2] + 60)).any()
    green = _patch(img, obs[:2])
    assert ((green[:, 1] > 150) & (green[:, 1] > green[:, 0] + 60)).any()
    wide = maze.MazeEnv(render_mode="rgb_array", width=96, height=64)
    wide.reset(seed=0)
    assert _render_or_skip(wide).shape == (64, 96, 3)
    wide.close()
    with pytest.warns(UserWarning, match="render_mode"):
        assert maze.MazeEnv().render() is None  # no render_mode: nothing to draw


@sim
def test_render_reports_renderer_failure(monkeypatch):
    import mujoco

    def boom(*args, **kwargs):
        raise RuntimeError("eglInitialize failed\nmore details")

    monkeypatch.setattr(mujoco, "Renderer", boom)
    monkeypatch.setattr(gl, "_selection", gl.GLSelection("egl", "auto"))
    e = maze.MazeEnv(render_mode="rgb_array")
    e.reset(seed=0)
    with pytest.raises(EnvironmentSetupError) as info:
        e.render()
    msg = info.value.message
    assert "\n" not in msg and "eglInitialize failed" in msg and gl.EGL_HINT in msg


# --------------------------------------------------------------------------- GL selection


def test_gl_respects_user_setting(monkeypatch):
    monkeypatch.setattr(gl, "_selection", None)
    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    sel = gl.select_mujoco_gl()
    assert (sel.backend, sel.source) == ("osmesa", "environment")
    assert gl.select_mujoco_gl() is sel  # decided once


@pytest.mark.skipif(platform.system() != "Linux", reason="auto-selection is Linux only")
def test_gl_follows_pyopengl_platform(monkeypatch):
    monkeypatch.setattr(gl, "_selection", None)
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.setenv("PYOPENGL_PLATFORM", "osmesa")
    sel = gl.select_mujoco_gl()
    assert (sel.backend, sel.source) == ("osmesa", "environment")
    assert __import__("os").environ["MUJOCO_GL"] == "osmesa"


@pytest.mark.skipif(platform.system() != "Linux", reason="auto-selection is Linux only")
def test_gl_auto_selection_and_missing_gl_message(monkeypatch):
    monkeypatch.delenv("PYOPENGL_PLATFORM", raising=False)  # mujoco.egl sets it on import
    monkeypatch.setattr(gl, "_selection", None)
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.setattr(
        gl, "_loads", lambda names: "libOSMesa.so.8" if "libOSMesa.so" in names else None
    )
    assert gl.select_mujoco_gl().backend == "osmesa"

    monkeypatch.setattr(gl, "_selection", None)
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.setattr(gl, "_loads", lambda names: None)
    monkeypatch.setattr(gl.ctypes.util, "find_library", lambda name: None)
    sel = gl.select_mujoco_gl()
    assert sel.backend is None and "MUJOCO_GL" not in __import__("os").environ
    with pytest.raises(EnvironmentSetupError) as info:
        gl.require_offscreen_gl()
    msg = info.value.message
    assert "\n" not in msg
    assert "apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri" in msg
    assert "libosmesa6" in msg and "MUJOCO_GL=osmesa" in msg
    assert info.value.exit_code == 5


def test_mujoco_import_failure_message(monkeypatch):
    monkeypatch.setattr(gl, "_selection", gl.GLSelection("osmesa", "environment", "no OSMesa"))
    err = gl.mujoco_import_error(AttributeError("'NoneType' object has no attribute 'glGetError'"))
    assert isinstance(err, EnvironmentSetupError) and "\n" not in err.message
    assert "libosmesa6" in err.message and "unset MUJOCO_GL" in err.message


def test_gl_disabled_is_an_error(monkeypatch):
    monkeypatch.setattr(gl, "_selection", gl.GLSelection("disable", "environment"))
    with pytest.raises(EnvironmentSetupError, match="disabled"):
        gl.require_offscreen_gl()
