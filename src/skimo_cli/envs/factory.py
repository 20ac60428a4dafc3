"""The one place that builds an environment from a preset (``gym.make``).

The preset is never mutated: facts the caller needs (dimensions, episode length, the metric
that counts as the task score) come back in :class:`EnvSpec`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from skimo_cli.errors import EnvironmentSetupError


@dataclass(frozen=True)
class EnvSpec:
    gym_id: str
    obs_dim: int
    action_dim: int
    episode_length: int
    score_name: str  # "success" (Maze), "subtasks" (Kitchen, CALVIN), "return" (control)
    score_scale: float  # episode return x score_scale = score (Maze: 1/100)
    control_dt: float  # seconds per env step: the MCAP log clock, so Foxglove plays in real time

    @property
    def log_ns_per_step(self) -> int:
        return int(round(self.control_dt * 1e9))


# Control period of each environment kind: Maze timestep 0.01 s with frame_skip 1 (algorithm.md
# §9.5); FrankaKitchen 0.002 s x frame_skip 40 = 0.08 s; CALVIN 30 Hz control (docs/calvin.md);
# Gymnasium's Pendulum-v1 dt 0.05 s.
CONTROL_DT = {
    "maze": 0.01,
    "kitchen": 0.08,
    "misaligned_kitchen": 0.08,
    "calvin": 1.0 / 30.0,
    "control": 0.05,
}
SCORE_NAMES = {"maze": "success", "control": "return"}  # the others: "subtasks"


def env_spec(preset: Any) -> EnvSpec:
    env = preset.env
    maze = env.kind == "maze"
    return EnvSpec(
        gym_id=env.gym_id,
        obs_dim=env.obs_dim,
        action_dim=env.action_dim,
        episode_length=env.episode_length,
        score_name=SCORE_NAMES.get(env.kind, "subtasks"),
        score_scale=0.01 if maze else 1.0,
        control_dt=CONTROL_DT[env.kind],
    )


def require_env(preset: Any, command: str = "this command") -> None:
    """Fail at once, before any heavy work, if the preset's simulator is not installed.

    Only CALVIN's simulator is optional (calvin_env, docs/calvin.md); nothing is imported to check.
    """
    if preset.env.kind == "calvin":
        from skimo_cli.envs.calvin import require_calvin

        require_calvin(f"{command} on preset '{preset.name}'")


def make_env(preset: Any, *, render_mode: str | None = None, render_size: int | None = None) -> Any:
    """``gym.make(preset.env.gym_id)`` with the preset's episode length and render settings."""
    import gymnasium as gym

    require_env(preset, f"building {preset.env.gym_id}")

    import skimo_cli.envs  # noqa: F401  (registers the ids, selects MUJOCO_GL first)

    env_cfg = preset.env
    kwargs: dict[str, Any] = {}
    if env_cfg.kind == "maze":  # the task's goal and start region (None: the paper's)
        for key in ("goal", "start", "start_range"):
            if getattr(env_cfg, key, None) is not None:
                kwargs[key] = getattr(env_cfg, key)
    if render_mode is not None:
        kwargs["render_mode"] = render_mode
        if render_size is not None:
            kwargs["width"] = kwargs["height"] = render_size
    if env_cfg.gym_id not in gym.registry:
        raise EnvironmentSetupError(
            f"environment {env_cfg.gym_id} is not available in this installation "
            f"(preset '{preset.name}'); see docs/install.md"
        )
    try:
        env = gym.make(env_cfg.gym_id, max_episode_steps=env_cfg.episode_length, **kwargs)
    except TypeError as e:
        raise EnvironmentSetupError(f"cannot build {env_cfg.gym_id}: {e}") from None
    if env_cfg.kind == "control":  # the flat methods act in [-1, 1] (tanh policies, CEM clamp)
        env = _unit_actions(env)
    if hasattr(env.unwrapped, "max_episode_steps"):
        env.unwrapped.max_episode_steps = env_cfg.episode_length  # its own limit follows the preset
    space = env.observation_space.shape
    if space is None or space[-1] != env_cfg.obs_dim:
        raise EnvironmentSetupError(
            f"{env_cfg.gym_id} observes {space}, but preset '{preset.name}' says obs_dim {env_cfg.obs_dim}"
        )
    return env


def _unit_actions(env: Any) -> Any:
    """``env`` with its Box action space rescaled to [-1, 1] (Pendulum-v1's torque is [-2, 2])."""
    import numpy as np
    from gymnasium.spaces import Box
    from gymnasium.wrappers import RescaleAction

    space = env.action_space
    if not isinstance(space, Box):
        raise EnvironmentSetupError(f"{env.spec.id if env.spec else env}: needs a Box action space")
    if np.all(space.low == -1.0) and np.all(space.high == 1.0):
        return env
    shape = space.shape
    return RescaleAction(env, np.full(shape, -1.0, np.float32), np.full(shape, 1.0, np.float32))
