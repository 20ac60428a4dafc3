"""SkiMo + SAC (Table 1; algorithm.md §10): preset rules, the observation critic, gradient
routing, the prior-regularised TD target, the learner and checkpoints."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from skimo_cli.engine import planner as P
from skimo_cli.engine.agent import SkiMoAgent
from skimo_cli.engine.checkpoint import load_checkpoint, save_checkpoint
from skimo_cli.engine.distributions import mc_kl
from skimo_cli.engine.rl_learner import RLLearner
from skimo_cli.engine.rl_losses import FrozenPrior, RLNets, actor_loss, model_loss
from skimo_cli.engine.world_model import build_model, build_observation_critic
from skimo_cli.errors import PresetError
from skimo_cli.presets import load_preset

from .test_rl_losses import (
    gen,
    make_batch,
    preset,
    pretrained_payload,
    reached,
    same,
    snapshot,
)

SAC = ("rl.sac=true", "rl.use_cem=false", "rl.prior_reg_critic=true", "rl.planning_horizon=1")


@pytest.fixture(autouse=True)
def _one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def sac_preset(*extra: str, base: str = "maze"):
    return preset(*SAC, *extra, base=base)


def sac_nets(p, seed: int = 0, q_scale: float = 100.0) -> RLNets:
    """Loose nets (requires_grad on everywhere, as test_rl_losses.loose_nets) with SAC's
    observation critic installed and made of order 1."""
    model = build_model(p, seed=seed)
    model.load_state_dict(pretrained_payload(p, seed)["state"]["model"])
    model.install_observation_critic(build_observation_critic(p))
    with torch.no_grad():
        for c in (model.world.critic, model.target.critic):
            c.layers[-1].weight.mul_(q_scale)
        model.target.critic.layers[-1].bias.add_(0.1)  # Q^- != Q
    frozen = FrozenPrior(copy.deepcopy(model.world.encoder), copy.deepcopy(model.prior))
    nets = RLNets(model, copy.deepcopy(model.prior), frozen)
    for m in (model, nets.policy, frozen):
        m.requires_grad_(True)
    with torch.no_grad():  # pi != p_frozen, so KL(pi || p_frozen) > 0
        nets.policy.mlp.layers[-1].bias.add_(0.4)
    return nets


# ------------------------------------------------------------------------------------------------
# Preset rules


def test_sac_needs_use_cem_false_naming_both_fields():
    with pytest.raises(PresetError) as err:
        load_preset("maze", [], ["rl.sac=true", "rl.planning_horizon=1"])
    msg = str(err.value)
    assert "rl: sac=true needs use_cem=false" in msg and "set rl.use_cem=false" in msg


def test_sac_needs_planning_horizon_one():
    with pytest.raises(PresetError) as err:
        load_preset("maze", [], ["rl.sac=true", "rl.use_cem=false"])  # Maze: N = 10
    msg = str(err.value)
    assert "sac=true needs planning_horizon=1 (got 10)" in msg
    assert "set rl.planning_horizon=1" in msg
    ok = load_preset("maze", [], list(SAC))
    assert ok.rl.sac and not ok.rl.use_cem and ok.rl.planning_horizon == 1
    assert not load_preset("maze", []).rl.sac  # default: SkiMo


# ------------------------------------------------------------------------------------------------
# The observation critic


def test_observation_critic_shapes_and_input():
    p = sac_preset()
    nets = sac_nets(p)
    model = nets.model
    od, zd = p.env.obs_dim, p.model.skill_dim
    assert model.critic_on_observation
    assert model.world.critic.first.weight.shape[1] == od + zd  # [s; z], not [h; z]
    assert model.target.critic.first.weight.shape[1] == od + zd
    assert not any(q.requires_grad for q in build_model(p).target.parameters())
    batch = make_batch(p)
    _, m0 = model_loss(nets, batch, p.rl, 0.7, gen())
    with torch.no_grad():  # Q reads the observation: E_psi's weights do not change Q's values
        for w in model.world.encoder.parameters():
            w.add_(0.5)
    _, m1 = model_loss(nets, batch, p.rl, 0.7, gen())
    assert m1["model/q"] == m0["model/q"]
    assert m1["model/consistency"] == 0 and m1["model/reward"] == 0


def test_planner_refuses_the_observation_critic_and_agent_acts_with_the_policy():
    p = sac_preset()
    learner = RLLearner.from_pretrained(pretrained_payload(p), p)
    with pytest.raises(ValueError, match="latent critic"):
        P.PlannerModel.from_model(learner.model, learner.policy)
    agent = SkiMoAgent(learner.model, learner.policy, p, torch.device("cpu"))
    assert agent.planner_model is None
    obs = np.array([12.0, 25.0, 0.3, -0.1], dtype=np.float32)
    z, mean, stats = agent.choose_skill(
        obs, env_step=10**7, schedule_step=10**7, prev_mean=None, explore=False, generator=gen()
    )
    h = learner.model.encode(torch.as_tensor(obs)[None])
    assert torch.equal(z, learner.policy(h).mode[0]) and mean is None and stats == {}


# ------------------------------------------------------------------------------------------------
# Gradient routing (§10: the critic gets no gradient through E_psi; the actor trains pi + E_psi)


def test_model_loss_reaches_only_Q():
    p = sac_preset()
    nets = sac_nets(p)
    loss, metrics = model_loss(nets, make_batch(p), p.rl, 0.7, gen())
    loss.backward()
    assert reached(nets) == {"world.critic"}
    # D, R (no consistency / reward loss), E_psi (Q reads s; TD target under no-grad):
    for name in ("encoder", "dynamics", "reward"):
        assert all(q.grad is None for q in getattr(nets.model.world, name).parameters()), name
    assert all(q.grad is None for q in nets.policy.parameters())
    assert all(torch.isfinite(v) for v in metrics.values())


def test_actor_loss_reaches_pi_and_E_psi_only():
    p = sac_preset()
    nets = sac_nets(p)
    loss, metrics = actor_loss(nets, make_batch(p), p.rl, 0.5, gen())
    loss.backward()
    assert reached(nets) == {"policy pi", "world.encoder"}
    # Q runs with detached parameters: not even a zero .grad on the critic.
    assert all(q.grad is None for q in nets.model.world.critic.parameters())
    assert metrics["actor/kl"] > 0


# ------------------------------------------------------------------------------------------------
# Values: the TD target with its KL term, the value loss and the actor loss by hand


@pytest.mark.parametrize("prior_reg", [True, False])
def test_td_target_includes_minus_alpha_kl(prior_reg):
    """y = r + gamma (1 - d) [Q^-(s', a') - alpha KL(pi(.|h') || p_frozen(.|h^p'))], the same
    draws as the randomness contract: a' noise [B, N, Z], then the KL samples [K, B, N, Z]."""
    p = sac_preset(f"rl.prior_reg_critic={str(prior_reg).lower()}")
    nets = sac_nets(p)
    model = nets.model
    with torch.no_grad():  # Q^- == 0.25 (constant), so the bootstrap is 0.25 - alpha KL
        model.target.critic.layers[-1].weight.zero_()
        model.target.critic.layers[-1].bias.fill_(0.25)
    batch = make_batch(p, batch_size=6)
    batch["dones"][:2] = 1.0
    alpha = 0.7
    _, metrics = model_loss(nets, batch, p.rl, alpha, gen(3))

    g = gen(3)
    with torch.no_grad():
        s = model.preprocess(batch["obs"])
        pi_next = nets.policy(model.world.encode(s[:, 1:]))
        torch.randn(pi_next.loc.shape, generator=g)  # a' (its value does not matter: Q^- const)
        p_next = nets.frozen.prior(nets.frozen.encoder(s[:, 1:]))
        mcfg = model.config
        kl = mc_kl(pi_next, p_next, mcfg.kl_samples, g, max_divergence=mcfg.max_divergence)
    assert kl.min() > 0.01
    boot = 0.25 - (alpha * kl if prior_reg else 0.0)
    y = batch["rewards"] + p.rl.gamma * (1 - batch["dones"]) * boot
    assert metrics["model/td_target"].item() == pytest.approx(y.mean().item(), rel=1e-5)


@pytest.mark.parametrize("terms", ["paper", "official"])
def test_value_loss_by_hand(terms):
    """N = 1: L = lambda_Q * c * sum_i (Q_i(s_0, z_0) - y_0)^2, c = 1 (paper) or 2 (official:
    its encoded-state term reads s_0 as well)."""
    p = sac_preset("rl.prior_reg_critic=false", f"rl.reward_value_terms={terms}")
    nets = sac_nets(p)
    model = nets.model
    with torch.no_grad():
        for critic, value in ((model.world.critic, 0.5), (model.target.critic, 0.25)):
            critic.layers[-1].weight.zero_()
            critic.layers[-1].bias.fill_(value)
    batch = make_batch(p, batch_size=4)
    batch["rewards"] = torch.full((4, 1), 1.0)
    batch["dones"] = torch.tensor([[0.0], [1.0], [0.0], [1.0]])
    _, m = model_loss(nets, batch, p.rl, 1.0, gen())
    y = torch.tensor([1 + 0.99 * 0.25, 1.0, 1 + 0.99 * 0.25, 1.0])
    per_sample = 2 * (0.5 - y) ** 2  # two Q heads
    c = 2.0 if terms == "official" else 1.0
    expected = p.rl.value_coef * c * per_sample.mean().item()
    assert m["model/loss"].item() == pytest.approx(expected, rel=1e-6)


def test_actor_loss_matches_a_per_sample_reference():
    p = sac_preset()
    nets = sac_nets(p)
    model = nets.model
    batch = make_batch(p, batch_size=5)
    alpha = 0.5
    loss, m = actor_loss(nets, batch, p.rl, alpha, gen(5))

    g = gen(5)
    s = model.preprocess(batch["obs"][:, :1])  # N = 1
    h = model.world.encode(s)
    pi = nets.policy(h)
    eps = torch.randn((1, 5, p.model.skill_dim), generator=g)
    a = torch.tanh(pi.loc + pi.scale * eps.transpose(0, 1))
    q = model.world.Q(s, a).min(0).values.mean()
    with torch.no_grad():
        prior = nets.frozen.prior(nets.frozen.encoder(s))
    mcfg = model.config
    kl = mc_kl(pi, prior, mcfg.kl_samples, g, max_divergence=mcfg.max_divergence).mean()
    ref = -q + alpha * kl
    assert m["actor/loss"].item() == pytest.approx(ref.item(), rel=1e-5)
    # Same gradient on pi and on E_psi (N = 1: the 1/N hook is x1).
    params = list(nets.policy.parameters()) + list(model.world.encoder.parameters())
    g_impl = torch.autograd.grad(loss, params)
    g_ref = torch.autograd.grad(ref, params, allow_unused=False)
    for a_, b_ in zip(g_impl, g_ref, strict=True):
        assert torch.allclose(a_, b_, rtol=1e-4, atol=1e-6)


# ------------------------------------------------------------------------------------------------
# The learner


def test_from_pretrained_swaps_the_critic_and_sets_the_optimisers():
    p = sac_preset()
    payload = pretrained_payload(p)
    learner = RLLearner.from_pretrained(payload, p)
    model, state = learner.model, payload["state"]["model"]
    # Everything but Q / Q^- comes from the pre-training (skills, prior, E_psi, pi's init).
    for k, v in model.state_dict().items():
        if ".critic." not in k:
            assert torch.equal(v, state[k]), k
    assert model.world.critic.first.weight.shape[1] == p.env.obs_dim + p.model.skill_dim
    fresh = build_observation_critic(p)
    for a, b in zip(model.world.critic.parameters(), fresh.parameters(), strict=True):
        assert torch.equal(a, b)  # deterministic from the preset's seed
    for a, b in zip(model.target.critic.parameters(), model.world.critic.parameters(), strict=True):
        assert torch.equal(a, b) and not a.requires_grad
    ids = {k: {id(q) for q in ps} for k, ps in learner.param_sets.items()}
    assert ids["model"] == {id(q) for q in model.world.critic.parameters()}
    assert ids["actor"] == {id(q) for m in (learner.policy, model.world.encoder)
                            for q in m.parameters()}  # fmt: skip
    for m in (model.world.dynamics, model.world.reward):
        assert not any(q.requires_grad for q in m.parameters())


def test_freeze_model_keeps_E_psi_out_of_the_actor_optimiser():
    p = sac_preset("rl.freeze_model=true")
    learner = RLLearner.from_pretrained(pretrained_payload(p), p)
    enc = snapshot(learner.model.world.encoder)
    assert {id(q) for q in learner.param_sets["actor"]} == {
        id(q) for q in learner.policy.parameters()
    }
    learner.update(make_batch(p), gen())
    assert same(learner.model.world.encoder, enc)


def test_update_changes_Q_pi_and_E_psi_only():
    p = sac_preset()
    learner = RLLearner.from_pretrained(pretrained_payload(p), p)
    m = learner.model
    fixed = {
        "D": m.world.dynamics, "R": m.world.reward, "prior": m.prior,
        "E^L": m.ll_encoder, "pi^L": m.ll_policy, "q": m.skill_encoder, "frozen": learner.frozen,
        "target": m.target,
    }  # fmt: skip
    snaps = {k: snapshot(v) for k, v in fixed.items()}
    trained = {"Q": m.world.critic, "E": m.world.encoder, "pi": learner.policy}
    before = {k: snapshot(v) for k, v in trained.items()}
    out = learner.update(make_batch(p), gen(0))  # target_update_freq 2: no EMA yet
    assert all(same(v, snaps[k]) for k, v in fixed.items())
    assert not any(same(v, before[k]) for k, v in trained.items())
    assert out["model/consistency"] == 0 and out["model/reward"] == 0
    assert np.isfinite([out["model/loss"], out["actor/loss"], out["alpha"]]).all()


def test_losses_decrease_on_a_fixed_batch():
    p = sac_preset()
    learner = RLLearner.from_pretrained(pretrained_payload(p), p)
    batch = make_batch(p, batch_size=16)
    first = learner.update(batch, gen(0))
    for i in range(1, 30):
        last = learner.update(batch, gen(i))
    assert last["model/value"] < 0.7 * first["model/value"]


def test_checkpoint_round_trip_same_actions(tmp_path):
    """save -> load (the `skimo eval` route: from_pretrained on the train checkpoint's own model
    state, then load_state_dict) -> the same skills and primitive actions."""
    p = sac_preset()
    payload = pretrained_payload(p)
    a = RLLearner.from_pretrained(payload, p)
    g = gen(0)
    for i in range(3):
        a.update(make_batch(p, seed=i), g)
    path = save_checkpoint(
        tmp_path, {"kind": "train", "step": 3, "preset": payload["preset"], "state": a.state_dict()}
    )
    ckpt = load_checkpoint(path, kind="train")
    shell = {"kind": "pretrain", "path": ckpt["path"], "preset": ckpt["preset"],
             "state": {"model": ckpt["state"]["model"]}}  # fmt: skip
    b = RLLearner.from_pretrained(shell, p)
    b.load_state_dict(ckpt["state"])
    dev = torch.device("cpu")
    agents = [SkiMoAgent(x.model, x.policy, p, dev) for x in (a, b)]
    rng = np.random.default_rng(0)
    for _ in range(4):
        obs = np.r_[rng.uniform(5, 35, 2), rng.normal(0, 1, 2)].astype(np.float32)
        zs = [
            ag.choose_skill(obs, env_step=10**6, schedule_step=10**6, prev_mean=None,
                            explore=explore, generator=gen(7))[0]
            for ag in agents
            for explore in (False, True)
        ]  # fmt: skip
        assert torch.equal(zs[0], zs[2]) and torch.equal(zs[1], zs[3])
        assert np.array_equal(agents[0].act(obs, zs[0]), agents[1].act(obs, zs[0]))
    for x, y in zip(a.model.state_dict().values(), b.model.state_dict().values(), strict=True):
        assert torch.equal(x, y)
