"""Skill diagnostics of a pre-trained model (issue 17): how well its skill dynamics predicts
what its skills do, on offline data and in the environment.

The consistency loss trains D so that D(E(s_0), z) matches the target encoding E^-(s_H) of the
state H steps later (algorithm.md §2.3). Pre-training sees that only on offline windows with
posterior skills z ~ q(z | a_{0:H}); downstream RL asks it on the environment's own states
reached by the decoder pi^L, with prior or planned skills. :func:`skill_latent_errors` measures
the same quantity, mean over latent dimensions of (D(E(s_0), z) - E^-(s_H))^2, in three places:

1. ``offline_posterior``: offline windows, z = the posterior mode of the window's actions
   (what validation reports, one skill);
2. ``env_posterior``: the same z decoded by pi^L in the environment from the window's first
   state (Maze: the state is set exactly), s_H is where the env ends up -- isolates how well
   the decoder reproduces the data, in latent and (``pos_error_vs_data``) Maze cells;
3. ``env_prior``: z sampled from the skill prior at the window's first state, decoded in the
   environment -- the skills of downstream warm-up.

It also reports the N-skill rho-weighted sum (the form of the downstream consistency term,
algorithm.md §3.2) for offline windows (posterior skills) and for chained prior skills in the
environment, so the downstream number can be read against both.

To tell *why* an error grows over a pre-training (issue 26), it adds

* ``target_var``: the latent scale, mean over dimensions of the variance of E^-(s) over the
  windows' states, and each error divided by it (``*_rel``): a latent that spreads out makes
  the squared error grow without any prediction getting worse;
* ``env_prior_mode``: the error for the prior's mode tanh(mu_p) instead of a sample, and the
  Maze position errors in cells of the decoded prediction O(D(E(s_0), z)) against where the
  skill really went, for posterior, prior-sampled and prior-mode skills
  (``*_pos_error``; ``decoder_pos_error`` is O(E(s)) against s itself, the floor), and how
  far each kind of skill moves the agent (``*_moved``);
* ``prior_nn_distance``: the distance of a prior sample to the nearest posterior skill of the
  windows, beside ``posterior_nn_distance``, the posterior skills' own nearest-neighbour
  distance: whether the prior's samples leave the skills D was trained on; and whether D's
  error on a prior sample grows with that distance (``prior_error_distance_spearman``, the
  rank correlation over windows, and ``env_prior_near_rel`` / ``env_prior_far_rel``, the
  relative error of the nearer and the farther half).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from skimo_cli.engine.world_model import SkiMoModel


def _latent_mse(model: SkiMoModel, h_pred: torch.Tensor, obs_next: torch.Tensor) -> torch.Tensor:
    """mean_d (h_pred - E^-(s'))^2 per row."""
    return (h_pred - model.encode_target(obs_next)).square().mean(-1)


def _run_skill(env: Any, model: SkiMoModel, obs: np.ndarray, z: torch.Tensor, big_h: int):
    """Decode skill ``z`` with pi^L for H env steps from ``obs``; the last obs and whether the
    episode ended (then fewer than H steps ran)."""
    for j in range(big_h):
        o = torch.as_tensor(np.asarray(obs, dtype=np.float32))[None]
        action = model.skill_action(o, z[None], j)[0].numpy()
        obs, _r, terminated, truncated, _info = env.step(action)
        if terminated or truncated:
            return obs, True
    return obs, False


def _decode_obs(model: SkiMoModel, h: torch.Tensor) -> np.ndarray:
    """O's mean for latents ``h``, in observation units (Maze: D4RL cells and velocity)."""
    mean, _std = model.decode(h)
    norm = model.normalizer
    return ((mean - norm.shift) / norm.scale if norm.enabled else mean).numpy()


def _set_start(env: Any, obs: np.ndarray, seed: int) -> np.ndarray | None:
    """Reset ``env`` and place it exactly at the offline state ``obs`` (Maze); None if the
    environment cannot be set to an arbitrary state."""
    base = env.unwrapped
    if not hasattr(base, "set_state") or len(obs) != 4:
        return None
    env.reset(seed=seed)
    return np.asarray(base.set_state(obs[:2], obs[2:4]), dtype=np.float64)


@torch.no_grad()
def skill_latent_errors(
    model: SkiMoModel,
    env: Any,
    windows: dict[str, torch.Tensor],
    *,
    rho: float,
    seed: int,
    generator: torch.Generator,
) -> dict[str, Any]:
    """The three one-skill latent errors (module docstring) on ``windows``.

    ``windows``: ``obs`` [B, N*H+1, obs_dim] and ``actions`` [B, N*H, A], offline (CPU).
    Returns means over windows (and their count) for each measurement.
    """
    big_h = model.skill_horizon
    obs, actions = windows["obs"].float(), windows["actions"].float()
    b, w, _ = obs.shape
    n = (w - 1) // big_h
    rho_t = rho ** torch.arange(n, dtype=torch.float32)

    # 1. offline, posterior skills: one skill, and the rho-weighted N-skill sum
    e = model.encode_ll(obs[:, : n * big_h]).reshape(b, n, big_h, -1)
    z_post = model.skill_posterior(actions.reshape(b, n, big_h, -1), e).mode  # [B, N, Z]
    h = model.encode(obs[:, 0])
    per_t = []
    for t in range(n):
        h = model.world.next(h, z_post[:, t])
        per_t.append(_latent_mse(model, h, obs[:, (t + 1) * big_h]))
    offline = torch.stack(per_t, dim=1)  # [B, N]
    target = model.encode_target(obs[:, ::big_h].reshape(-1, obs.shape[-1]))
    target_var = float(target.var(0).mean())
    out: dict[str, Any] = {
        "windows": int(b),
        "offline_posterior": float(offline[:, 0].mean()),
        "offline_posterior_rho_sum": float((offline * rho_t).sum(1).mean()),
        "target_var": target_var,
        "offline_posterior_rel": float(offline[:, 0].mean()) / max(target_var, 1e-12),
    }
    # where the prior's samples lie against the posterior skills D was trained on
    flat_post = z_post.reshape(-1, z_post.shape[-1])
    d_post = torch.cdist(flat_post, flat_post)
    d_post.fill_diagonal_(float("inf"))
    prior0 = model.skill_prior(model.encode(obs[:, 0]))
    z_prior0 = prior0.rsample(generator)  # [B, Z]
    out["posterior_nn_distance"] = float(d_post.min(1).values.mean())
    prior_nn = torch.cdist(z_prior0, flat_post).min(1).values  # [B]
    out["prior_nn_distance"] = float(prior_nn.mean())

    # 2. and 3. in the environment, from each window's first state
    env_post, env_prior, pos_err, chained = [], [], [], []
    kinds: dict[str, dict[str, list[float]]] = {
        k: {"err": [], "pos": [], "moved": []} for k in ("posterior", "prior", "prior_mode")
    }
    recon: list[float] = []  # O(E(s)) against s itself: the decoder's own floor, in cells
    for i in range(b):
        s0 = _set_start(env, obs[i, 0].numpy(), seed + i)
        if s0 is None:
            break
        h0 = model.encode(torch.as_tensor(s0, dtype=torch.float32)[None])
        s_h, _ = _run_skill(env, model, s0, z_post[i, 0], big_h)
        pred = model.world.next(h0, z_post[i, 0][None])
        env_post.append(float(_latent_mse(model, pred, torch.as_tensor(s_h, dtype=torch.float32)[None])))  # fmt: skip
        pos_err.append(float(np.linalg.norm(np.asarray(s_h[:2]) - obs[i, big_h, :2].numpy())))
        # one skill of each kind from s0: latent error, decoded position error, distance moved
        for kind, z in (
            ("posterior", z_post[i, 0]),
            ("prior", z_prior0[i]),
            ("prior_mode", prior0.mode[i]),
        ):
            s0 = _set_start(env, obs[i, 0].numpy(), seed + i)
            assert s0 is not None  # the same start as above, which could be set
            s_end, _ = _run_skill(env, model, s0, z, big_h)
            h_pred = model.world.next(h0, z[None])
            real = torch.as_tensor(s_end, dtype=torch.float32)[None]
            kinds[kind]["err"].append(float(_latent_mse(model, h_pred, real)))
            decoded = _decode_obs(model, h_pred)[0]
            kinds[kind]["pos"].append(float(np.linalg.norm(decoded[:2] - np.asarray(s_end[:2]))))
            kinds[kind]["moved"].append(float(np.linalg.norm(np.asarray(s_end[:2]) - s0[:2])))
            if kind == "posterior":
                own = _decode_obs(model, model.encode(real))[0]
                recon.append(float(np.linalg.norm(own[:2] - np.asarray(s_end[:2]))))
        s0 = _set_start(env, obs[i, 0].numpy(), seed + i)
        assert s0 is not None
        # prior skills, chained over N skills like a downstream window at the end of warm-up
        s, hp, total = s0, h0, 0.0
        for t in range(n):
            dist = model.skill_prior(model.encode(torch.as_tensor(s, dtype=torch.float32)[None]))
            zp = dist.rsample(generator)[0]
            s, ended = _run_skill(env, model, s, zp, big_h)
            hp = model.world.next(hp, zp[None])
            err = float(_latent_mse(model, hp, torch.as_tensor(s, dtype=torch.float32)[None]))
            if t == 0:
                env_prior.append(err)
            total += rho**t * err
            if ended:
                break
        chained.append(total)
    if env_post:
        out.update(
            {
                "env_posterior": float(np.mean(env_post)),
                "env_prior": float(np.mean(env_prior)),
                "env_prior_rho_sum": float(np.mean(chained)),
                "pos_error_vs_data": float(np.mean(pos_err)),
            }
        )
        for kind, got in kinds.items():
            err = float(np.mean(got["err"]))
            key = "env_posterior_same_start" if kind == "posterior" else f"env_{kind}_same_start"
            out[key] = err
            out[f"{key}_rel"] = err / max(target_var, 1e-12)
            out[f"env_{kind}_pos_error"] = float(np.mean(got["pos"]))
            out[f"env_{kind}_moved"] = float(np.mean(got["moved"]))
        out["decoder_pos_error"] = float(np.mean(recon))
        # does D's error on a prior sample grow with its distance from the posterior skills?
        errs = np.asarray(kinds["prior"]["err"])
        nn_dist = prior_nn[: len(errs)].numpy()
        if len(errs) >= 4:
            rank = lambda x: np.argsort(np.argsort(x))  # noqa: E731 - ranks for Spearman's rho
            out["prior_error_distance_spearman"] = float(
                np.corrcoef(rank(nn_dist), rank(errs))[0, 1]
            )
            near = nn_dist <= np.median(nn_dist)
            out["env_prior_near_rel"] = float(errs[near].mean()) / max(target_var, 1e-12)
            out["env_prior_far_rel"] = float(errs[~near].mean()) / max(target_var, 1e-12)
    else:
        out["env"] = "skipped: this environment cannot be set to an offline state"
    return out
