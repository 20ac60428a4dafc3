"""Write the golden fixtures of tests/golden/ from the *unmodified official SkiMo code*.

Run by hand, never in CI (tests/golden/README.md says how). It imports clvrai/skimo's
``skimo_agent`` and its ``rolf`` package (youngwoon/robot-learning, branch ``skimo``) from
checkouts given on the command line, builds the official ``SkiMoAgent`` at small sizes from the
official configuration files (algo defaults, then the environment's overrides, then the small
sizes), and writes for Maze and Kitchen:

* ``<env>_official.pt`` -- a checkpoint in the official file layout, exactly what rolf's
  ``Trainer._save_ckpt`` saves: ``{"step": N, "agent": agent.state_dict()}``;
* ``<env>_reference.npz`` -- the official modules' outputs for fixed inputs (pickle-free).

Nothing of the official code is changed or copied. The script only supplies what a Python 3.11
environment without the official code's full dependency set lacks:

* modules the official packages import at load time but SkiMo never calls (``wandb``, ``cv2``,
  ``torchvision``, ``tensorflow``, ``dmc2gym``, ``dm_control``, ``mpi4py``, ``moviepy``,
  ``psutil``, ``colorlog``) are replaced by inert stub modules;
* ``collections.MutableMapping`` (removed in Python 3.10; rolf imports it) is pointed at
  ``collections.abc.MutableMapping``;
* the pre-training dataset the agent's constructor loads is a tiny random one written to a
  temporary folder (no network tensor depends on it).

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
    collections.MutableMapping = collections.abc.MutableMapping  # type: ignore[attr-defined]
    sys.path[:0] = [str(rolf_repo), str(skimo_repo)]
    import skimo_agent  # the official module, unmodified

    return skimo_agent


def official_config(skimo_repo: Path, rolf_repo: Path, env: str, data_path: str):  # noqa: ANN201
    """rolf common.yaml <- skimo algo/skimo.yaml <- skimo_<env>.yaml's ``rolf`` <- small sizes."""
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


if __name__ == "__main__":
    main()
