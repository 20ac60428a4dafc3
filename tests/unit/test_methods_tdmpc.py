"""TD-MPC and SPiRL+TD-MPC (Fig. 4; algorithm.md §10) as presets of the engine: preset rules,
the fixed-std actor, the undone-masked TD target, TD-MPC's actor objective and its gradient
routing, the prior-free actor loss, fresh initialisation, warm-up actions, save -> load ->
same actions."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from skimo_cli.engine import rl_losses
from skimo_cli.engine.agent import SkiMoAgent
from skimo_cli.engine.rl_learner import RLLearner, scratch_payload
from skimo_cli.engine.rl_losses import actor_loss, model_loss
from skimo_cli.engine.skills import HeadSpec
from skimo_cli.engine.world_model import build_model
from skimo_cli.errors import PresetError
from skimo_cli.presets import load_preset

from .test_rl_losses import (  # noqa: F401 (_one_thread: the autouse fixture)
    _one_thread,
    gen,
    loose_nets,
    make_batch,
    pretrained_payload,
    reached,
)


def pendulum(*sets: str):
    return load_preset("pendulum", ["debug"], list(sets))


def hybrid(*sets: str):
    return load_preset("maze", ["spirl_tdmpc", "debug"], ["rl.planning_horizon=3", *sets])


# ------------------------------------------------------------------------------------------------
# Preset rules


def test_flat_method_rules_name_the_fields():
    with pytest.raises(PresetError) as err:
        load_preset("pendulum", [], ["model.skill_horizon=10"])
    assert "model.skill_horizon must be 1" in str(err.value)
    with pytest.raises(PresetError) as err:
        load_preset("pendulum", [], ["rl.use_prior=true"])
    assert "rl.use_prior must be false" in str(err.value)
    with pytest.raises(PresetError) as err:
        load_preset("maze", ["tdmpc"], ["model.skill_dim=10"])
    assert "skill_dim must equal env.action_dim 2" in str(err.value)
    with pytest.raises(PresetError) as err:  # a control task has no skills for SkiMo
        load_preset("pendulum", [], ["model.low_level=skills"])
    assert "env.kind 'control' has no offline data or skills" in str(err.value)


def test_overlays_resolve_on_every_env_they_name():
    for base in ("maze", "kitchen", "misaligned_kitchen"):
        p = load_preset(base, ["tdmpc"], [])
        assert p.model.low_level == "primitive" and p.model.skill_dim == p.env.action_dim
        h = load_preset(base, ["spirl_tdmpc"], [])
        assert h.rl.world_model_init == "scratch" and h.rl.alpha == 1.0 and h.rl.use_prior
        assert not h.pretrain.joint_training and h.pretrain.consistency_coef == 0.0


# ------------------------------------------------------------------------------------------------
# Networks and losses


def test_fixed_std_head_keeps_the_mean_and_fixes_the_std():
    raw = torch.randn(4, 6, generator=gen())
    free, fixed = HeadSpec()(raw), HeadSpec(fixed_std=0.05)(raw)
    assert torch.equal(free.loc, fixed.loc)
    assert torch.all(fixed.scale == 0.05) and not torch.all(free.scale == 0.05)


def test_td_target_without_done_mask_bootstraps_through_dones():
    p_mask = load_preset("maze", ["debug"], [])
    p_nomask = load_preset("maze", ["debug"], ["rl.td_done_mask=false"])
    nets = loose_nets(p_mask)
    batch = make_batch(p_mask)
    assert batch["dones"].sum() > 0
    lat = rl_losses.encode_batch(nets, batch["obs"])
    h_next = lat.h[:, 1:].detach()
    args = (nets, h_next, h_next, lat.h_prior, batch)
    y_mask = rl_losses._td_target(*args, p_mask.rl, 1.0, gen(3))
    y_free = rl_losses._td_target(*args, p_nomask.rl, 1.0, gen(3))
    done = batch["dones"] > 0
    assert torch.allclose(y_mask[done], batch["rewards"][done])  # masked: reward only
    assert not torch.allclose(y_free[done], batch["rewards"][done])
    assert torch.allclose(y_mask[~done], y_free[~done])


def test_latent_rollout_actor_reaches_only_the_policy_with_n_plus_one_terms(monkeypatch):
    p = pendulum("rl.planning_horizon=3")
    nets = loose_nets(p, q_scale=100.0)
    batch = make_batch(p)

    def no_kl(*_a, **_k):  # use_prior false: no KL may be drawn at all
        raise AssertionError("the prior KL was computed for a prior-free method")

    monkeypatch.setattr(rl_losses, "_kl_to_prior", no_kl)
    seen = {}
    critic = nets.model.world.critic
    orig = critic.forward

    def spy(x):
        seen["rows"] = x.shape[0]
        return orig(x)

    monkeypatch.setattr(critic, "forward", spy)
    loss, metrics = actor_loss(nets, batch, p.rl, 0.0, gen())
    loss.backward()
    assert seen["rows"] == p.rl.planning_horizon + 1  # Q on z^_0..z^_N: N+1 terms
    assert reached(nets) == {"policy pi"}
    assert float(metrics["actor/kl"]) == 0.0 and float(metrics["actor/kl_loss"]) == 0.0


def test_latent_rollout_states_are_the_models_rollout_under_stored_actions(monkeypatch):
    p = pendulum("rl.planning_horizon=2")
    nets = loose_nets(p)
    batch = make_batch(p)
    lat = rl_losses.encode_batch(nets, batch["obs"])
    got = {}
    policy_forward = nets.policy.forward

    def spy(h):
        got["h"] = h.detach().clone()
        return policy_forward(h)

    monkeypatch.setattr(nets.policy, "forward", spy)
    actor_loss(nets, batch, p.rl, 0.0, gen(), latents=lat)
    w = nets.model.world
    with torch.no_grad():
        z = [lat.h[:, 0]]
        for t in range(2):
            z.append(w.next(z[-1], batch["skills"][:, t]))
    assert torch.allclose(got["h"], torch.stack(z), atol=1e-6)


def test_model_loss_of_a_flat_method_reaches_exactly_the_world_model():
    p = pendulum("rl.planning_horizon=3")
    nets = loose_nets(p)
    loss, _ = model_loss(nets, make_batch(p), p.rl, 0.0, gen())
    loss.backward()
    assert reached(nets) == {"world.encoder", "world.dynamics", "world.reward", "world.critic"}


# ------------------------------------------------------------------------------------------------
# Initialisation


def test_hybrid_starts_model_and_policy_afresh_but_keeps_the_pretrained_prior():
    p = hybrid()
    payload = pretrained_payload(p)
    pre = build_model(p)
    pre.load_state_dict(payload["state"]["model"])
    learner = RLLearner.from_pretrained(payload, p)
    m = learner.model
    for name in ("encoder", "dynamics", "reward", "critic"):
        a, b = getattr(m.world, name).state_dict(), getattr(pre.world, name).state_dict()
        assert not all(torch.equal(a[k], b[k]) for k in a), name
    for k, v in m.world.state_dict().items():  # target = the fresh online model
        assert torch.equal(m.target.state_dict()[k], v)
    for k, v in pre.world.encoder.state_dict().items():  # p_frozen: the pre-trained E and p
        assert torch.equal(learner.frozen.encoder.state_dict()[k], v)
    for k, v in pre.prior.state_dict().items():
        assert torch.equal(learner.frozen.prior.state_dict()[k], v)
    pol = learner.policy.state_dict()
    assert not all(torch.equal(pol[k], v) for k, v in pre.prior.state_dict().items())
    for k, v in pre.ll_policy.state_dict().items():  # the skills stay the pre-trained ones
        assert torch.equal(m.ll_policy.state_dict()[k], v)
    h = torch.randn(5, p.model.state_embed_dim, generator=gen())
    assert torch.all(learner.policy(h).scale == 0.05)  # TD-MPC's fixed-std actor


def test_fresh_networks_follow_the_run_seed():
    a = RLLearner.from_scratch(pendulum("seed=0"))
    b = RLLearner.from_scratch(pendulum("seed=0"))
    c = RLLearner.from_scratch(pendulum("seed=1"))
    wa, wb, wc = (x.model.world.state_dict() for x in (a, b, c))
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    assert not all(torch.equal(wa[k], wc[k]) for k in wa)


# ------------------------------------------------------------------------------------------------
# Acting


def test_warmup_actions_uniform_or_from_the_frozen_prior():
    p = pendulum()
    learner = RLLearner.from_scratch(p)
    agent = SkiMoAgent(learner.model, learner.policy, p, torch.device("cpu"))
    g = gen(5)
    zs = [agent.choose_skill(np.zeros(3, np.float32), env_step=0, schedule_step=0, prev_mean=None,
                             explore=True, generator=g)[0] for _ in range(400)]  # fmt: skip
    z = torch.stack(zs)
    assert z.min() >= -1 and z.max() <= 1 and abs(float(z.mean())) < 0.1
    assert 0.28 < float(z.var()) < 0.38  # uniform on [-1, 1]: variance 1/3
    action = agent.act(np.zeros(3, np.float32), torch.tensor([1.7]))
    assert action.dtype == np.float32 and action.tolist() == [1.0]  # z is the action, clipped

    h = hybrid()
    hl = RLLearner.from_pretrained(pretrained_payload(h), h)
    with pytest.raises(ValueError, match="needs the frozen prior"):
        SkiMoAgent(hl.model, hl.policy, h, torch.device("cpu"))
    ha = SkiMoAgent(hl.model, hl.policy, h, torch.device("cpu"), frozen_prior=hl.frozen)
    obs = np.array([10.0, 24.0, 0.0, 0.0], np.float32)
    z1 = ha.choose_skill(obs, env_step=0, schedule_step=0, prev_mean=None, explore=True,
                         generator=gen(9))[0]  # fmt: skip
    s = hl.model.preprocess(torch.as_tensor(obs)[None])
    want = hl.frozen(hl.frozen.encode(s)).rsample(gen(9))[0]
    assert torch.allclose(z1, want)


def test_save_load_same_plans(tmp_path):
    p = pendulum()
    learner = RLLearner.from_scratch(p)
    batch = make_batch(load_preset("pendulum", ["debug"], []))
    for i in range(3):
        learner.update(batch, gen(i))
    state = learner.state_dict()
    torch.save(state, tmp_path / "s.pt")
    other = RLLearner.from_pretrained(scratch_payload(pendulum("seed=3")), pendulum("seed=3"))
    other.load_state_dict(torch.load(tmp_path / "s.pt", weights_only=False))
    obs = np.array([0.3, -0.2, 0.5], np.float32)
    out = []
    for lrn in (learner, other):
        agent = SkiMoAgent(lrn.model, lrn.policy, p, torch.device("cpu"))
        z, _mean, _ = agent.choose_skill(obs, env_step=10_000, schedule_step=10_000,
                                         prev_mean=None, explore=True, generator=gen(4))  # fmt: skip
        out.append(z)
    assert torch.equal(out[0], out[1])
