"""Write the golden fixtures of tests/golden/ from the *unmodified official SkiMo code*.

Run by hand, never in CI (tests/golden/README.md says how). It imports clvrai/skimo's
``skimo_agent`` and its ``rolf`` package (youngwoon/robot-learning, branch ``skimo``) from
checkouts given on the command line, builds the official ``SkiMoAgent`` at small sizes from the
official configuration files (algo defaults, then the environment's overrides, then the small
sizes), and writes for Maze and Kitchen:

* ``<env>_official.pt`` -- a checkpoint in the official file layout, exactly what rolf's
  ``Trainer._save_ckpt`` saves: ``{"step": N, "agent": agent.state_dict()}``;
* ``<env>_reference.npz`` -- the official modules' outputs for fixed inputs (pickle-free);
* ``<env>_pretrain.npz``, ``<env>_rl.npz``, ``<env>_cem.npz`` -- for fixed inputs and injected
  noise (``NoiseTape``, ``TorchRandnTape``): three pre-training updates, two downstream
  updates, three CEM plans (pickle-free; see ``pretrain_reference``, ``rl_reference``,
  ``cem_reference`` and README.md).

Nothing of the official code is changed or copied. The script only supplies what a Python 3.11
environment without the official code's full dependency set lacks:

* modules the official packages import at load time but SkiMo never calls (``wandb``, ``cv2``,
  ``torchvision``, ``tensorflow``, ``dmc2gym``, ``dm_control``, ``mpi4py``, ``moviepy``,
  ``psutil``, ``colorlog``) are replaced by inert stub modules;
* ``mpi4py.MPI.COMM_WORLD`` reports one process (rolf's optimiser step asks for the world
  size before it would all-reduce gradients);
* ``collections.MutableMapping`` (removed in Python 3.10; rolf imports it) is pointed at
  ``collections.abc.MutableMapping``;
* the pre-training dataset the agent's constructor loads is a tiny random one written to a
  temporary folder (no network tensor depends on it);
* the RL agent ``torch.load``s the checkpoint fixture itself: NumPy's array rebuilders are
  allowed for torch's weights-only loader (the default since torch 2.6, after the official
  code was written), the globals skimo's own loader allows.

The agent's weights are the official initialisation perturbed by seeded noise (so that biases,
LayerNorms and the EMA target are not trivially 0 / 1 / equal to the online model).
"""

from __future__ import annotations

import argparse
import collections
import collections.abc
import gzip
import importlib.abc
import importlib.machinery
import os
import pickle
import sys
import tempfile
import types
from pathlib import Path

import numpy as np
import torch

STUBBED = {
    "wandb", "cv2", "torchvision", "tensorflow", "dmc2gym", "dm_control", "mpi4py", "moviepy",
    "psutil", "colorlog",
}  # fmt: skip
SMALL = {"num_units": 16, "state_dim": 12, "lstm_units": 8}
ENVS = {"maze": {"obs": 4, "act": 2}, "kitchen": {"obs": 30, "act": 9}}
BATCH = 6
STEP = {"maze": 140_000, "kitchen": 85_000}
PRE_BATCH = 2  # pre-training windows per mini-batch (b1)
EXTREME = {"maze": 100.0, "kitchen": 30.0}  # (b1) the third update's observation scale
RL_BATCH = 3  # HL sequences per downstream mini-batch (b2)
CEM_SMALL = {"num_sample_traj": 48, "num_elites": 12}  # (b3); num_policy_traj stays 25
#: (b3) three env steps per env: two with the same planning length (the second plan is
#: warm-started from the first one's mean), then a longer one (no warm start, other std bound)
CEM_STEPS = {"maze": (150_000, 150_010, 400_000), "kitchen": (5_000, 5_010, 12_000)}


class _Stub(types.ModuleType):
    """A module whose every attribute is another stub (and callable): imported, never used."""

    __path__: list[str] = []

    def __getattr__(self, name: str) -> _Stub:
        if name.startswith("__"):
            raise AttributeError(name)
        return _Stub(f"{self.__name__}.{name}")

    def __call__(self, *args: object, **kwargs: object) -> _Stub:
        return _Stub(f"{self.__name__}()")


class _StubFinder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    def find_spec(self, name, path=None, target=None):  # noqa: ANN001
        if name.split(".")[0] in STUBBED:
            return importlib.machinery.ModuleSpec(name, self, is_package=True)
        return None

    def create_module(self, spec):  # noqa: ANN001
        return _Stub(spec.name)

    def exec_module(self, module):  # noqa: ANN001
        pass


def import_official(skimo_repo: Path, rolf_repo: Path):  # noqa: ANN201
    sys.meta_path.insert(0, _StubFinder())
    # one process: rolf's optimiser step asks MPI for the world size before syncing gradients
    world = types.SimpleNamespace(Get_size=lambda: 1, Get_rank=lambda: 0)
    mpi4py = _Stub("mpi4py")
    mpi4py.MPI = types.SimpleNamespace(COMM_WORLD=world, SUM=None)  # type: ignore[attr-defined]
    sys.modules["mpi4py"] = mpi4py
    collections.MutableMapping = collections.abc.MutableMapping  # type: ignore[attr-defined]
    sys.path[:0] = [str(rolf_repo), str(skimo_repo)]
    import skimo_agent  # the official module, unmodified

    return skimo_agent


def official_config(  # noqa: ANN201
    skimo_repo: Path, rolf_repo: Path, env: str, data_path: str, ckpt: Path | None = None
):
    """rolf common.yaml <- skimo algo/skimo.yaml <- skimo_<env>.yaml's ``rolf`` <- small sizes
    (phase ``pretrain``; with ``ckpt``, phase ``rl`` starting from that checkpoint)."""
    from omegaconf import OmegaConf

    def load(path: Path):  # noqa: ANN202
        cfg = OmegaConf.load(path)
        cfg.pop("defaults", None)
        return cfg

    common = load(rolf_repo / "rolf/config/algo/common.yaml")
    algo = load(skimo_repo / "config/algo/skimo.yaml")
    env_cfg = load(skimo_repo / f"config/skimo_{env}.yaml")
    cfg = OmegaConf.merge(common, algo, env_cfg.rolf)
    over = {**SMALL, "device": "cpu", "phase": "pretrain", "env": env, "is_train": True,
            "pretrain": {"data_path": data_path}}  # fmt: skip
    if ckpt is not None:
        over.update(phase="rl", pretrain_ckpt_path=str(ckpt))
    cfg = OmegaConf.merge(cfg, over)
    OmegaConf.resolve(cfg)
    return cfg


def tiny_dataset(path: Path, obs: int, act: int, rng: np.random.Generator) -> None:
    trajs = [
        {
            "obs": rng.normal(size=(120, obs)).astype(np.float32),
            "actions": rng.uniform(-1, 1, size=(120, act)).astype(np.float32),
            "dones": np.zeros(120, np.float32),
        }
        for _ in range(3)
    ]
    with gzip.open(path, "wb") as f:
        pickle.dump(trajs, f)


def build(skimo_agent, cfg, env: str, seed: int):  # noqa: ANN001, ANN201
    import gym

    dims = ENVS[env]
    ob_space = gym.spaces.Dict({"ob": gym.spaces.Box(-np.inf, np.inf, (dims["obs"],), np.float32)})
    ac_space = gym.spaces.Box(-1.0, 1.0, (dims["act"],), np.float32)
    torch.manual_seed(seed)
    agent = skimo_agent.SkiMoAgent(cfg, ob_space, ac_space)
    g = torch.Generator().manual_seed(seed + 1)
    with torch.no_grad():
        for p in agent.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=g))
    return agent


@torch.no_grad()
def reference(agent, cfg, env: str, seed: int) -> dict[str, np.ndarray]:  # noqa: ANN001
    """Outputs of the official modules for fixed inputs (official calls and heads)."""
    dims, big_h = ENVS[env], cfg.skill_horizon
    rng = np.random.default_rng(seed)
    if env == "maze":  # positions in the 40 x 40 maze, velocities within +-5
        obs = np.concatenate(
            [rng.uniform(0, 40, (BATCH, 2)), rng.uniform(-5, 5, (BATCH, 2))], -1
        ).astype(np.float32)
    else:
        obs = rng.normal(size=(BATCH, dims["obs"])).astype(np.float32)
    z = rng.uniform(-0.99, 0.99, (BATCH, cfg.skill_dim)).astype(np.float32)
    actions = rng.uniform(-0.99, 0.99, (BATCH, big_h, dims["act"])).astype(np.float32)
    seq = rng.normal(size=(BATCH, big_h, dims["obs"])).astype(np.float32)
    if env == "maze":
        seq = obs[:, None] + 0.1 * seq
    y = rng.uniform(-0.95, 0.95, (BATCH, cfg.skill_dim)).astype(np.float32)
    meta, skill = agent.meta_agent, agent.skill_agent
    for m in (meta, skill):
        m.eval()
    ob = {"ob": torch.from_numpy(obs)}
    o = meta.preprocess(ob)
    h = meta.model.encoder(o)
    h_target = meta.model_target.encoder(o)
    zt = torch.from_numpy(z)
    h_next, reward = meta.model.imagine_step(h, zt)
    q1, q2 = meta.model.critic(h, zt)
    dec = meta.decoder(h)["ob"]
    prior = meta.actor(h)
    e = skill.encoder(skill.preprocess(ob))
    ll_action = skill.actor.act(e, zt, deterministic=True)
    e_seq = skill.encoder(skill.preprocess({"ob": torch.from_numpy(seq)}))  # [B, H, d_h]
    a = torch.from_numpy(actions)
    if cfg.lstm:
        x = torch.cat([a, e_seq], -1).reshape(BATCH, 1, -1)
    else:
        x = torch.cat([a.reshape(BATCH, 1, -1), e_seq[:, None, 0]], -1)
    q = skill.skill_encoder(x)
    out = {
        "obs": obs, "z": z, "actions": actions, "seq_obs": seq, "y": y,
        "preprocessed": o["ob"], "h": h, "h_target": h_target, "h_next": h_next,
        "reward": reward, "q1": q1, "q2": q2,
        "decoder_mean": dec.base_dist.loc, "decoder_std": dec.base_dist.scale,
        "decoder_log_prob": dec.log_prob(o["ob"]),
        "prior_loc": prior.base_dist.base_dist.loc, "prior_scale": prior.base_dist.base_dist.scale,
        "prior_mode": prior.mode(), "prior_log_prob": prior.log_prob(torch.from_numpy(y)),
        "ll_embed": e, "ll_action": ll_action,
        "posterior_loc": q.base_dist.base_dist.loc[:, 0],
        "posterior_scale": q.base_dist.base_dist.scale[:, 0],
    }  # fmt: skip
    return {
        k: np.asarray(v.numpy() if torch.is_tensor(v) else v, np.float32) for k, v in out.items()
    }


class NoiseTape:
    """Injected noise: while active, every standard-normal draw of ``torch.distributions``
    (``Normal.rsample`` -- which ``TanhNormal.rsample`` and rolf's ``mc_kl`` reach) returns the
    next pre-drawn tensor of ``queue`` instead of a draw from torch's global generator. The
    shape of each call is checked, and every tensor must be consumed: the fixture then records
    exactly the noise the official code used, in the order it used it."""

    def __init__(self, queue: list[torch.Tensor]) -> None:
        self.queue = list(queue)

    def __enter__(self) -> NoiseTape:
        import torch.distributions.normal as normal_mod

        self._mod, self._orig = normal_mod, normal_mod._standard_normal

        def draw(shape, dtype, device):  # noqa: ANN001, ANN202
            if not self.queue:
                raise RuntimeError(f"unexpected noise draw of shape {tuple(shape)}")
            eps = self.queue.pop(0)
            if tuple(eps.shape) != tuple(shape):
                raise RuntimeError(f"noise draw of shape {tuple(shape)}, tape has {eps.shape}")
            return eps.to(dtype=dtype, device=device)

        normal_mod._standard_normal = draw
        return self

    def __exit__(self, *exc: object) -> None:
        self._mod._standard_normal = self._orig
        if not any(exc) and self.queue:
            raise RuntimeError(f"{len(self.queue)} injected noise tensors were not consumed")


def flat_state(agent) -> dict[str, np.ndarray]:  # noqa: ANN001
    """The official network tensors as ``{"meta_agent.model.<key>": array}`` (official names)."""
    sections = {"meta_agent": agent.meta_agent, "skill_agent": agent.skill_agent}
    mods = {"meta_agent": ("actor", "model", "model_target", "decoder"),
            "skill_agent": ("actor", "encoder", "skill_encoder")}  # fmt: skip
    out = {}
    for a, names in mods.items():
        for m in names:
            for k, v in getattr(sections[a], m).state_dict().items():
                out[f"{a}.{m}.{k}"] = v.detach().numpy().astype(np.float32)
    return out


def noise(shape: tuple[int, ...], g: torch.Generator) -> torch.Tensor:
    """N(0, I) noise rounded to float16 values (stored losslessly as float16: half the bytes)."""
    return torch.randn(shape, generator=g).half().float()


def pretrain_reference(agent, cfg, env: str, seed: int) -> dict[str, np.ndarray]:  # noqa: ANN001
    """(b1) Three official pre-training updates (``SkiMoAgent._pretrain``, joint training) on
    fixed windows with injected noise: the loss terms of each, the grad norm, and every network
    tensor after the third (the second made the EMA target update, target_update_freq = 2).
    The third update's windows are far out of the data's range (``EXTREME``), so that the
    Gaussian heads' log-std clip, the clip of KL(q || N(0, I)) at max_divergence and the
    grad-norm clip act.

    Noise per update, in the official code's order: eps_z [B, N, Z] (z ~ q by rsample), then
    eps_kl [K, B, N, Z] for mc_kl(q, TanhNormal(0, I)), then the *same* samples, transposed to
    the [K, N, B, Z] layout of the official call, for mc_kl(sg q, prior). Injecting one draw into
    both KLs is what skimo's engine does (both KLs sample from q, losses.py); the official code
    draws them independently, which is the same distribution but other numbers.
    """
    dims, big_h, n = ENVS[env], cfg.skill_horizon, cfg.n_skill
    cfg.pretrain.batch_size = PRE_BATCH  # _pretrain reshapes with it
    rng = np.random.default_rng(seed)
    g = torch.Generator().manual_seed(seed)
    out: dict[str, np.ndarray] = {}
    for m in (agent.meta_agent, agent.skill_agent):
        m.train()
    for it in range(3):
        steps = n * big_h + 1
        if it == 2:  # out of range: obs x EXTREME (Maze: in units of its normalisation)
            scale = np.array([40, 40, 10, 10]) / 3 if env == "maze" else 1.0
            obs = rng.normal(size=(PRE_BATCH, steps, dims["obs"])) * scale * EXTREME[env]
        elif env == "maze":  # a slow walk inside the 40 x 40 maze
            start = np.concatenate([rng.uniform(5, 35, (PRE_BATCH, 1, 2)),
                                    rng.uniform(-3, 3, (PRE_BATCH, 1, 2))], -1)  # fmt: skip
            obs = start + np.cumsum(rng.normal(0, 0.1, (PRE_BATCH, steps, 4)), 1)
        else:
            obs = rng.normal(size=(PRE_BATCH, steps, dims["obs"]))
        obs = obs.astype(np.float32)
        acts = rng.uniform(-0.99, 0.99, (PRE_BATCH, steps, dims["act"])).astype(np.float32)
        eps_z = noise((PRE_BATCH, n, cfg.skill_dim), g)
        eps_kl = noise((100, PRE_BATCH, n, cfg.skill_dim), g)
        batch = {"ob": torch.from_numpy(obs), "ac": torch.from_numpy(acts)}
        with NoiseTape([eps_z, eps_kl, eps_kl.transpose(1, 2).contiguous()]):
            info = agent._pretrain(batch)
        p = f"u{it}_"
        out.update({p + "obs": obs, p + "actions": acts[:, :-1],
                    p + "eps_z": eps_z.numpy().astype(np.float16),
                    p + "eps_kl": eps_kl.numpy().astype(np.float16)})  # fmt: skip
        for k in ("hl_actor_loss", "hl_model_loss", "ll_actor_loss", "ll_vae_kl_loss",
                  "vae_kl_div", "consistency_loss", "hl_recon_loss", "joint_grad_norm"):  # fmt: skip
            out[p + k] = np.asarray(info[k], np.float32)
    out.update({"after." + k: v for k, v in flat_state(agent).items()})
    return {k: v if v.dtype == np.float16 else np.asarray(v, np.float32) for k, v in out.items()}


def rl_reference(skimo_agent, cfg, env: str, seed: int) -> dict[str, np.ndarray]:  # noqa: ANN001
    """(b2) Two official downstream updates (``SkiMoAgent._update_network``: model step, actor
    step, alpha step where alpha is tuned, EMA target every 2nd update) of the RL agent built
    from the checkpoint fixture, on fixed HL sequences with injected noise: the loss terms of
    each and, after the second, the updated networks (model, its target, the policy) and log
    alpha.

    Noise per update, in the official code's order: for each skill t of the model step
    eps_next[:, t] (a' ~ pi(.|h_{t+1}) of the TD target) and a [K, B, Z] draw for the logged
    mc_kl(pi, prior) that no loss uses (prior_reg_critic is off; not stored); then for each t
    of the actor step eps_act[t] (a_t ~ pi(.|h_0)) and eps_kl[:, :, t] (mc_kl(pi(.|h_t),
    prior)).
    """
    dims, n, z_dim = ENVS[env], cfg.n_skill, cfg.skill_dim
    torch.manual_seed(seed)
    # the agent torch.load()s the checkpoint fixture; torch >= 2.6 loads weights-only by default,
    # which needs the NumPy array rebuilders of its ob_norm entries allowed (what skimo allows)
    from skimo_cli.engine.official_ckpt import _numpy_globals

    with torch.serialization.safe_globals(_numpy_globals()):
        agent = _make_agent(skimo_agent, cfg, env)
    rng = np.random.default_rng(seed)
    g = torch.Generator().manual_seed(seed)
    out: dict[str, np.ndarray] = {}
    for it in range(2):
        if env == "maze":
            obs = np.concatenate([rng.uniform(0, 40, (RL_BATCH, n + 1, 2)),
                                  rng.uniform(-5, 5, (RL_BATCH, n + 1, 2))], -1)  # fmt: skip
        else:
            obs = rng.normal(size=(RL_BATCH, n + 1, dims["obs"]))
        obs = obs.astype(np.float32)
        skills = rng.uniform(-0.99, 0.99, (RL_BATCH, n, z_dim)).astype(np.float32)
        rew = rng.uniform(0, 2, (RL_BATCH, n)).astype(np.float32)
        done = (rng.uniform(size=(RL_BATCH, n)) < 0.2).astype(np.float32)
        eps_next = noise((RL_BATCH, n, z_dim), g)
        eps_act = noise((n, RL_BATCH, z_dim), g)
        eps_kl = noise((100, RL_BATCH, n, z_dim), g)
        tape = []
        for t in range(n):
            tape += [eps_next[:, t].contiguous(), torch.randn(100, RL_BATCH, z_dim, generator=g)]
        for t in range(n):
            tape += [eps_act[t], eps_kl[:, :, t].contiguous()]
        batch = {"ob": {"ob": torch.from_numpy(obs)}, "ac": torch.from_numpy(skills),
                 "rew": torch.from_numpy(rew), "done": torch.from_numpy(done)}  # fmt: skip
        with NoiseTape(tape):
            info = agent._update_network(batch)
        p = f"u{it}_"
        out.update({p + "obs": obs, p + "skills": skills, p + "rewards": rew, p + "dones": done,
                    p + "eps_next": eps_next.numpy().astype(np.float16),
                    p + "eps_act": eps_act.numpy().astype(np.float16),
                    p + "eps_kl": eps_kl.numpy().astype(np.float16)})  # fmt: skip
        for k in ("model_loss", "consistency_loss", "reward_loss", "critic_loss", "value_target",
                  "actor_loss", "skill_prior_loss", "model_grad_norm", "actor_grad_norm",
                  "alpha", "alpha_loss"):  # fmt: skip
            out[p + k] = np.asarray(info[k], np.float32)
    meta = agent.meta_agent
    for m in ("model", "model_target", "actor"):
        for k, v in getattr(meta, m).state_dict().items():
            out[f"after.meta_agent.{m}.{k}"] = v.detach().numpy().astype(np.float32)
    out["after_log_alpha"] = agent.log_alpha.detach().numpy().astype(np.float32)
    return {k: v if v.dtype == np.float16 else np.asarray(v, np.float32) for k, v in out.items()}


def cem_reference(skimo_agent, cfg, env: str, seed: int) -> dict[str, np.ndarray]:  # noqa: ANN001
    """(b3) Official CEM plans (``SkiMoMetaAgent.act`` -> ``plan``, training mode) of the RL agent
    built from the checkpoint fixture, at the env steps ``CEM_STEPS`` (each sets the horizon and
    std schedules through ``set_step``), each plan warm-started from the previous one's mean.

    Noise per plan, in the official code's order: for each planning step j, pi[j] [P, Z] (the
    policy trajectories); for each CEM iteration i, sample[i] [n, S, Z] (``torch.randn``), then
    terminal[i] [C, Z] (a_n ~ pi(.|h_n) in ``estimate_value``); the elite draw
    ``np.random.choice`` from NumPy's global RandomState seeded with ``choice_seed`` (its one
    uniform, recorded as ``u``); then explore [Z] (``torch.randn_like``, the sigma_0 noise).
    """
    from omegaconf import OmegaConf

    cfg = OmegaConf.merge(cfg, CEM_SMALL)
    dims, z_dim = ENVS[env], cfg.skill_dim
    s, p = cfg.num_sample_traj, cfg.num_policy_traj
    torch.manual_seed(seed)
    from skimo_cli.engine.official_ckpt import _numpy_globals

    with torch.serialization.safe_globals(_numpy_globals()):
        agent = _make_agent(skimo_agent, cfg, env)
    meta = agent.meta_agent
    rng = np.random.default_rng(seed)
    g = torch.Generator().manual_seed(seed)
    if env == "maze":
        obs = np.array([10.0, 24.0, 0.5, -0.3], np.float32)  # the Maze start cell
    else:
        obs = rng.normal(size=dims["obs"]).astype(np.float32)
    out: dict[str, np.ndarray] = {}
    mean = None
    for i, step in enumerate(CEM_STEPS[env]):
        agent.set_step(step)
        n = int(meta._horizon_decay(step))
        pi = noise((n, p, z_dim), g)
        sample = noise((cfg.cem_iter, n, s, z_dim), g)
        terminal = noise((cfg.cem_iter, s + p, z_dim), g)
        explore = noise((z_dim,), g)
        normal_tape = [pi[j] for j in range(n)]
        randn_tape = []
        for it in range(cfg.cem_iter):
            randn_tape.append(sample[it])
            normal_tape.append(terminal[it])
        choice_seed = seed * 10 + i
        chosen = []
        np_choice = np.random.choice

        def choice(*args, _rec=chosen, _orig=np_choice, **kwargs):  # noqa: ANN001, ANN002, ANN003, ANN202
            _rec.append(_orig(*args, **kwargs))  # the official draw, recorded
            return _rec[-1]

        np.random.seed(choice_seed)
        np.random.choice = choice
        try:
            with NoiseTape(normal_tape), TorchRandnTape(randn_tape, [explore]):
                ac, new_mean = meta.act({"ob": obs}, mean, is_train=True)
        finally:
            np.random.choice = np_choice
        q = f"p{i}_"
        out.update({q + "env_step": np.asarray(step), q + "horizon": np.asarray(n),
                    q + "eps_pi": pi.numpy().astype(np.float16),
                    q + "eps_sample": sample.numpy().astype(np.float16),
                    q + "eps_terminal": terminal.numpy().astype(np.float16),
                    q + "eps_explore": explore.numpy().astype(np.float16),
                    q + "u": np.asarray(np.random.RandomState(choice_seed).random_sample()),
                    q + "elite": np.asarray(chosen[0]),
                    q + "skill": np.asarray(ac, np.float32),
                    q + "mean": new_mean.numpy().astype(np.float32)})  # fmt: skip
        mean = new_mean
    out["obs"] = obs
    out["num_samples"], out["num_elites"] = np.asarray(s), np.asarray(cfg.num_elites)
    return {k: v if v.dtype in (np.float16, np.float64) or v.dtype.kind == "i" else
            np.asarray(v, np.float32) for k, v in out.items()}  # fmt: skip


class TorchRandnTape:
    """(b3) ``torch.randn`` and ``torch.randn_like`` return the next tensor of their tape
    (the CEM samples and the exploration noise of ``plan``, its only direct draws)."""

    def __init__(self, randn: list[torch.Tensor], randn_like: list[torch.Tensor]) -> None:
        self.randn, self.randn_like = list(randn), list(randn_like)

    def __enter__(self) -> TorchRandnTape:
        self._orig = torch.randn, torch.randn_like

        def randn(*shape, **kwargs):  # noqa: ANN002, ANN003, ANN202
            eps = self.randn.pop(0)
            if tuple(eps.shape) != tuple(shape):
                raise RuntimeError(f"torch.randn{tuple(shape)}, tape has {tuple(eps.shape)}")
            return eps

        def randn_like(x, **kwargs):  # noqa: ANN001, ANN003, ANN202
            eps = self.randn_like.pop(0)
            if eps.shape != x.shape:
                raise RuntimeError(f"torch.randn_like({tuple(x.shape)}), tape {eps.shape}")
            return eps.to(x)

        torch.randn, torch.randn_like = randn, randn_like
        return self

    def __exit__(self, *exc: object) -> None:
        torch.randn, torch.randn_like = self._orig
        if not any(exc) and (self.randn or self.randn_like):
            raise RuntimeError("injected torch.randn noise was not consumed")


def _make_agent(skimo_agent, cfg, env: str):  # noqa: ANN001, ANN202
    import gym

    dims = ENVS[env]
    ob_space = gym.spaces.Dict({"ob": gym.spaces.Box(-np.inf, np.inf, (dims["obs"],), np.float32)})
    ac_space = gym.spaces.Box(-1.0, 1.0, (dims["act"],), np.float32)
    return skimo_agent.SkiMoAgent(cfg, ob_space, ac_space)


def save_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    tmp = path.parent / f".{path.stem}.tmp.npz"
    np.savez_compressed(tmp, **arrays)
    tmp.replace(path)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--skimo-repo", type=Path, required=True, help="clvrai/skimo at 6c31f8c")
    ap.add_argument("--rolf-repo", type=Path, required=True,
                    help="youngwoon/robot-learning at 570c95c (branch skimo)")  # fmt: skip
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "fixtures")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    skimo_repo, rolf_repo = args.skimo_repo.resolve(), args.rolf_repo.resolve()
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    skimo_agent = import_official(skimo_repo, rolf_repo)
    os.chdir(skimo_repo)  # the Maze agent reads envs/assets/maze_40.png relative to it
    with tempfile.TemporaryDirectory() as tmp:
        for i, env in enumerate(ENVS):
            data = Path(tmp) / f"{env}.gz"
            tiny_dataset(data, ENVS[env]["obs"], ENVS[env]["act"], np.random.default_rng(i))
            cfg = official_config(skimo_repo, rolf_repo, env, str(data))
            agent = build(skimo_agent, cfg, env, args.seed + i)
            ckpt = out / f"{env}_official.pt"
            tmp_ckpt = ckpt.with_suffix(".pt.tmp")
            torch.save({"step": STEP[env], "agent": agent.state_dict()}, tmp_ckpt)
            tmp_ckpt.replace(ckpt)
            ref = reference(agent, cfg, env, args.seed + 100 + i)
            tmp_ref = out / f".{env}_reference.tmp.npz"
            np.savez(tmp_ref, **ref)
            tmp_ref.replace(out / f"{env}_reference.npz")
            print(f"{env}: {ckpt} ({ckpt.stat().st_size:,} bytes), {len(ref)} reference arrays")
            pre = pretrain_reference(agent, cfg, env, args.seed + 200 + i)
            save_npz(out / f"{env}_pretrain.npz", pre)
            print(f"{env}: {env}_pretrain.npz, {len(pre)} arrays")
            rl_cfg = official_config(skimo_repo, rolf_repo, env, str(data), ckpt)
            rl = rl_reference(skimo_agent, rl_cfg, env, args.seed + 300 + i)
            save_npz(out / f"{env}_rl.npz", rl)
            print(f"{env}: {env}_rl.npz, {len(rl)} arrays")
            cem = cem_reference(skimo_agent, rl_cfg, env, args.seed + 400 + i)
            save_npz(out / f"{env}_cem.npz", cem)
            print(f"{env}: {env}_cem.npz, {len(cem)} arrays")


if __name__ == "__main__":
    main()
