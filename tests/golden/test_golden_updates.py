"""Golden tests of the updates against the official SkiMo code, with injected noise.

``make_golden.py`` ran the unmodified official code on fixed inputs with its noise draws
replaced by pre-drawn tensors (README.md here) and recorded what came out:

* ``<env>_pretrain.npz`` (b1): three official pre-training updates (``SkiMoAgent._pretrain``,
  joint training) -- every loss term, the grad norm, and all network tensors after the third
  (the second made the EMA target update); the third on out-of-range windows, where the
  heads' log-std clip, the KL clip and the grad-norm clip act;
* ``<env>_rl.npz`` (b2): two official downstream updates (``_update_network``) -- the loss
  terms, grad norms, alpha, and the model, target, policy and log alpha after the second;
* ``<env>_cem.npz`` (b3): three official CEM plans at three env steps, warm-started in turn
  -- the returned skill and plan mean.

These tests start our engine (``--preset official``) from the same weights (the official
checkpoint fixture, imported with the code-free loader), hand our noise entry points the same
tensors in the order our code consumes them, and check that the same numbers come out.
"""

from __future__ import annotations

import copy
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from skimo_cli.engine import distributions as dist_mod
from skimo_cli.engine import learner as learner_mod
from skimo_cli.engine import losses as losses_mod
from skimo_cli.engine import planner as planner_mod
from skimo_cli.engine import rl_losses as rl_losses_mod
from skimo_cli.engine.learner import PretrainLearner
from skimo_cli.engine.official_ckpt import map_official_state, read_official_checkpoint
from skimo_cli.engine.planner import PlannerModel, cem_plan, planning_schedule
from skimo_cli.engine.rl_learner import RLLearner
from skimo_cli.engine.rl_losses import FrozenPrior
from skimo_cli.engine.world_model import build_model
from skimo_cli.presets import load_preset

FIXTURES = Path(__file__).parent / "fixtures"
SETS = {  # make_golden.py's small sizes (num_units 16, state_dim 12, lstm_units 8)
    "maze": ["model.hidden_dim=16", "model.state_embed_dim=12", "model.skill_encoder_hidden_dim=16"],
    "kitchen": ["model.hidden_dim=16", "model.state_embed_dim=12", "model.skill_encoder_hidden_dim=8"],
}  # fmt: skip


def _close(ours: torch.Tensor | float, ref: np.ndarray, name: str, rtol: float = 1e-5) -> None:
    torch.testing.assert_close(
        torch.as_tensor(ours).detach().float(),
        torch.from_numpy(np.asarray(ref, np.float32)),
        rtol=rtol,
        atol=1e-6,
        msg=lambda m: f"{name}: {m}",
    )


def _official_model(preset, agent_state: dict | None = None):  # noqa: ANN001, ANN202
    """Our SkiMoModel holding the official checkpoint fixture's weights, or ``agent_state``
    (``{"meta_agent": {"model": {...}, ...}, "skill_agent": {...}}``) mapped the same way."""
    env = preset.env.kind
    data = read_official_checkpoint(FIXTURES / f"{env}_official.pt")
    if agent_state is not None:
        data = {"step": 0, "agent": agent_state}
    model = build_model(preset)
    map_official_state(data, model, preset, f"{env} fixture")
    return model


def _unflatten(flat: dict[str, np.ndarray], prefix: str) -> dict:
    """``{"<prefix>meta_agent.model.<key>": array}`` -> the official nested agent state."""
    out: dict = {}
    for name, value in flat.items():
        if not name.startswith(prefix):
            continue
        agent_key, module, key = name[len(prefix) :].split(".", 2)
        out.setdefault(agent_key, {}).setdefault(module, {})[key] = torch.from_numpy(value)
    return out


class _Tape:
    """Returns pre-drawn tensors in order, checking each requested shape."""

    def __init__(self, tensors: list[torch.Tensor]) -> None:
        self.tensors = list(tensors)

    def __call__(self, shape: tuple[int, ...], *args: object, **kwargs: object) -> torch.Tensor:
        assert self.tensors, f"unexpected noise draw of shape {tuple(shape)}"
        eps = self.tensors.pop(0)
        assert tuple(eps.shape) == tuple(shape), f"draw {tuple(shape)}, tape {tuple(eps.shape)}"
        return eps

    def done(self) -> None:
        assert not self.tensors, f"{len(self.tensors)} injected noise tensors not consumed"


def _f32(a: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.asarray(a, np.float32))


# --------------------------------------------------------------------------- (b1) pre-training
@pytest.mark.parametrize("env", ["maze", "kitchen"])
def test_pretrain_updates_reproduce_official(monkeypatch, env):
    ref = dict(np.load(FIXTURES / f"{env}_pretrain.npz"))
    preset = load_preset(env, ["official"], SETS[env])
    cfg, mcfg = preset.pretrain, preset.model
    model = _official_model(preset)
    learner = PretrainLearner(model, preset, "cpu")
    captured = []

    def capture(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        out = losses_mod.pretrain_loss(*args, **kwargs)
        captured.append(out)
        return out

    monkeypatch.setattr(learner_mod, "pretrain_loss", capture)
    gen = torch.Generator().manual_seed(0)  # never reaches a draw: the tape answers them
    for u in range(3):  # u2: out-of-range windows (make_golden.py EXTREME)
        p = f"u{u}_"
        # ours: one [1 + K, B, N, Z] draw -- slice 0 for z ~ q, 1..K for both KLs (losses.py);
        # the official code drew eps_z, then eps_kl for each of its two mc_kl calls
        tape = _Tape([torch.cat([_f32(ref[p + "eps_z"])[None], _f32(ref[p + "eps_kl"])])])
        monkeypatch.setattr(losses_mod, "standard_normal", tape)
        batch = {"obs": _f32(ref[p + "obs"]), "actions": _f32(ref[p + "actions"])}
        if u == 2:  # the out-of-range windows reach the skill prior's log-std clip
            with torch.no_grad():
                h = model.encode(batch["obs"][:, :: model.skill_horizon])
                top = model.skill_prior(h).scale.max()
            assert torch.isclose(top, torch.tensor(math.exp(mcfg.log_std_max) + 1e-4))
        out = learner.update(batch, gen)
        tape.done()
        losses, metrics = captured[-1]
        _close(metrics["loss/recon"], ref[p + "hl_recon_loss"], f"{p}L_O")
        _close(metrics["loss/consistency"], ref[p + "consistency_loss"], f"{p}L_L")
        _close(metrics["loss/encoder_kl"], ref[p + "vae_kl_div"], f"{p}L_KL")
        _close(losses.model, ref[p + "hl_model_loss"], f"{p}lambda_O L_O + lambda_L L_L")
        _close(losses.prior, ref[p + "hl_actor_loss"], f"{p}lambda_SP L_SP")
        _close(cfg.bc_coef * metrics["loss/bc"], ref[p + "ll_actor_loss"], f"{p}lambda_BC L_BC")
        _close(
            cfg.encoder_kl_coef * metrics["loss/encoder_kl"],
            ref[p + "ll_vae_kl_loss"],
            f"{p}beta L_KL",
        )
        official_total = sum(
            float(ref[p + k])
            for k in ("hl_actor_loss", "hl_model_loss", "ll_actor_loss", "ll_vae_kl_loss")
        )
        _close(losses.total, np.float32(official_total), f"{p}total", rtol=1e-6)
        _close(out["grad_norm/joint"], ref[p + "joint_grad_norm"], f"{p}grad norm")
    # every network tensor after three Adam steps (grad clip) and the EMA target update of 2
    want = _official_model(preset, _unflatten(ref, "after.")).state_dict()
    for key, value in model.state_dict().items():
        _close(value, want[key].numpy(), f"after 3 updates: {key}")


# --------------------------------------------------------------------------- (b2) downstream RL
@pytest.mark.parametrize("env", ["maze", "kitchen"])
def test_rl_updates_reproduce_official(monkeypatch, env):
    ref = dict(np.load(FIXTURES / f"{env}_rl.npz"))
    preset = load_preset(env, ["official"], SETS[env])
    model = _official_model(preset)
    frozen = FrozenPrior(copy.deepcopy(model.world.encoder), copy.deepcopy(model.prior))
    learner = RLLearner(model, frozen, preset, "cpu")
    gen = torch.Generator().manual_seed(0)  # only draw_key reads it: the tapes answer the rest
    for u in range(2):
        p = f"u{u}_"
        # ours: model_loss draws a' for all t at once [B, N, Z], actor_loss a_t [N, B, Z], then
        # one KL over all t [K, B, N, Z]; the official code drew them per t (make_golden.py)
        normals = _Tape([_f32(ref[p + "eps_next"]), _f32(ref[p + "eps_act"])])
        kl = _Tape([_f32(ref[p + "eps_kl"])])
        monkeypatch.setattr(rl_losses_mod, "standard_normal", normals)
        monkeypatch.setattr(dist_mod, "kl_noise", lambda key, shape, like, _kl=kl: _kl(shape))
        batch = {"obs": _f32(ref[p + "obs"]), "skills": _f32(ref[p + "skills"]),
                 "rewards": _f32(ref[p + "rewards"]), "dones": _f32(ref[p + "dones"])}  # fmt: skip
        _close(learner.alpha, ref[p + "alpha"], f"{p}alpha")
        out = learner.update(batch, gen)
        normals.done()
        kl.done()
        _close(out["model/td_target"], ref[p + "value_target"], f"{p}mean TD target")
        _close(out["model/consistency"], ref[p + "consistency_loss"], f"{p}C")
        _close(out["model/reward"], ref[p + "reward_loss"], f"{p}Rl")
        _close(out["model/value"], ref[p + "critic_loss"], f"{p}V")
        _close(out["model/loss"], ref[p + "model_loss"], f"{p}model loss")
        _close(out["grad_norm/model"], ref[p + "model_grad_norm"], f"{p}model grad norm")
        _close(out["actor/q_loss"], ref[p + "actor_loss"], f"{p}actor Q loss")
        _close(out["actor/kl_loss"], ref[p + "skill_prior_loss"], f"{p}actor KL loss")
        _close(out["grad_norm/actor"], ref[p + "actor_grad_norm"], f"{p}actor grad norm")
        if learner.log_alpha is not None:
            _close(out["alpha/loss"], ref[p + "alpha_loss"], f"{p}alpha loss")
        else:
            assert float(ref[p + "alpha_loss"]) == 0.0  # the official alpha is fixed too
    # after the two updates: E_psi, D, R, Q, their EMA target, the policy, log alpha
    official = read_official_checkpoint(FIXTURES / f"{env}_official.pt")["agent"]
    updated = _unflatten(ref, "after.")
    official["meta_agent"].update(updated["meta_agent"])
    after = _official_model(preset, official)  # the policy lands in `prior`, as p_theta does
    for ours, want, name in ((model.world, after.world, "model"),
                             (model.target, after.target, "target"),
                             (learner.policy, after.prior, "policy")):  # fmt: skip
        want_state = want.state_dict()
        for key, value in ours.state_dict().items():
            _close(value, want_state[key].numpy(), f"after 2 updates: {name}.{key}")
    if learner.log_alpha is not None:
        _close(learner.log_alpha, ref["after_log_alpha"], "after 2 updates: log alpha")


# --------------------------------------------------------------------------- (b3) CEM plans
@pytest.mark.parametrize("fused", [True, False], ids=["fused", "plain"])
@pytest.mark.parametrize("env", ["maze", "kitchen"])
def test_cem_plans_reproduce_official(monkeypatch, env, fused):
    ref = dict(np.load(FIXTURES / f"{env}_cem.npz"))
    sets = [
        f"cem.num_samples={int(ref['num_samples'])}",
        f"cem.num_elites={int(ref['num_elites'])}",
    ]
    preset = load_preset(env, ["official"], SETS[env] + sets)
    model = _official_model(preset).eval()
    planner = PlannerModel.from_model(model, model.prior, fused=fused)  # pi_phi = p_theta here
    assert (planner.fused is not None) == fused
    gen = torch.Generator().manual_seed(0)  # the tapes answer every draw
    rand = torch.rand
    obs = torch.from_numpy(ref["obs"])[None]
    prev_mean = None
    for i in range(3):
        q = f"p{i}_"
        step = int(ref[q + "env_step"])
        schedule = planning_schedule(preset.cem, preset.rl, step)
        assert schedule.horizon == int(ref[q + "horizon"]), f"{q}planning length"
        # ours draws in the official order: pi_j [P, Z] per step j; per iteration the samples
        # (ours [n, Z, S], the official [n, S, Z]) and the terminal a_n [C, Z]; the elite's
        # uniform; the sigma_0 noise [Z]
        tape = [_f32(e) for e in ref[q + "eps_pi"]]
        for sample, terminal in zip(ref[q + "eps_sample"], ref[q + "eps_terminal"], strict=True):
            tape += [_f32(sample).transpose(1, 2), _f32(terminal)]
        tape.append(_f32(ref[q + "eps_explore"]))
        normals = _Tape(tape)
        monkeypatch.setattr(planner_mod, "standard_normal", normals)
        monkeypatch.setattr(dist_mod, "standard_normal", normals)  # the plain path's rsample
        # the official inverse CDF runs over the elites in ascending return order (np.random
        # .choice on sort()'s last k), ours in descending order (topk): the official uniform u
        # picks the same elite as 1 - u does here
        uniforms = [1.0 - float(ref[q + "u"])]

        def fake_rand(*args, _u=uniforms, **kwargs):  # noqa: ANN001, ANN002, ANN003, ANN202
            if args == ((),) and "generator" in kwargs:
                return torch.tensor(_u.pop(0), dtype=kwargs.get("dtype"))
            return rand(*args, **kwargs)

        monkeypatch.setattr(torch, "rand", fake_rand)
        with torch.no_grad():
            h0 = model.encode(obs)[0]
        skill, mean, _ = cem_plan(
            planner, h0, prev_mean, schedule, preset.cem, preset.rl.gamma, gen, explore=True
        )
        monkeypatch.setattr(torch, "rand", rand)
        normals.done()
        assert not uniforms
        _close(mean, ref[q + "mean"], f"{q}plan mean")
        _close(skill, ref[q + "skill"], f"{q}skill")
        prev_mean = mean
