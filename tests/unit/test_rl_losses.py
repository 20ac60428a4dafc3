"""Downstream-RL losses (Eqs. 6-7, alpha), gradient routing and the RLLearner (algorithm.md §3)."""

from __future__ import annotations

import copy
import io
import math

import pytest
import torch

from skimo_cli.engine.checkpoint import load_checkpoint, save_checkpoint
from skimo_cli.engine.distributions import mc_kl
from skimo_cli.engine.rl_learner import RLLearner
from skimo_cli.engine.rl_losses import (
    FrozenPrior,
    RLNets,
    actor_loss,
    alpha_loss,
    encode_batch,
    model_loss,
)
from skimo_cli.engine.world_model import build_model
from skimo_cli.errors import CheckpointError
from skimo_cli.presets import load_preset, preset_to_dict
from skimo_cli.presets.schema import Preset

DEBUG = "debug"
WORLD = ("encoder", "dynamics", "reward", "critic")  # E, D, R, Q


@pytest.fixture(autouse=True)
def _one_thread():
    """Tiny networks: one intra-op thread is faster (and much steadier on a shared host)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def preset(*sets: str, base: str = "maze") -> Preset:
    return load_preset(base, [DEBUG], list(sets))


def pretrained_payload(p: Preset, seed: int = 0) -> dict:
    """A pre-training payload whose target differs from the online model (as after training)."""
    model = build_model(p, seed=seed)
    g = gen(seed + 100)
    with torch.no_grad():
        for t in model.target.parameters():
            t.add_(0.05 * torch.randn(t.shape, generator=g))
    return {"kind": "pretrain", "preset": preset_to_dict(p), "state": {"model": model.state_dict()}}


def make_batch(p: Preset, batch_size: int = 8, seed: int = 0) -> dict[str, torch.Tensor]:
    """Synthetic sequences: the state moves with the skill, the reward is a function of both."""
    g = gen(seed)
    n, od, zd = p.rl.planning_horizon, p.env.obs_dim, p.model.skill_dim
    skills = torch.rand(batch_size, n, zd, generator=g) * 1.8 - 0.9
    proj = torch.randn(zd, od, generator=g) * 0.5
    x = torch.randn(batch_size, od, generator=g)
    obs = [x]
    for t in range(n):
        x = x + skills[:, t] @ proj
        obs.append(x)
    obs_t = torch.stack(obs, 1)
    rewards = torch.tanh(obs_t[:, :-1, 0] + skills[:, :, 0]) + 0.5
    dones = torch.zeros(batch_size, n)
    dones[: batch_size // 4, -1] = 1.0
    if p.env.kind == "maze":  # raw maze units: positions in [0, 40]
        obs_t = torch.cat([20 + 5 * obs_t[..., :2], obs_t[..., 2:]], -1)
    return {"obs": obs_t, "skills": skills, "rewards": rewards, "dones": dones}


def loose_nets(p: Preset, seed: int = 0, q_scale: float = 1.0) -> RLNets:
    """Nets with requires_grad ON everywhere (target, LL, prior, frozen copy included), so a
    routing test sees every path the loss itself opens (the learner's freezing not involved)."""
    model = build_model(p, seed=seed)
    model.load_state_dict(pretrained_payload(p, seed)["state"]["model"])
    with torch.no_grad():  # make Q of order 1 (the 0.01-gain last layer makes it ~0)
        for c in (model.world.critic, model.target.critic):
            c.layers[-1].weight.mul_(q_scale)
    frozen = FrozenPrior(copy.deepcopy(model.world.encoder), copy.deepcopy(model.prior))
    nets = RLNets(model, copy.deepcopy(model.prior), frozen)
    for m in (model, nets.policy, frozen):
        m.requires_grad_(True)
    return nets


def named_groups(nets: RLNets) -> dict[str, list[torch.nn.Parameter]]:
    m = nets.model
    groups = {
        **{f"world.{k}": list(getattr(m.world, k).parameters()) for k in WORLD},
        "target": list(m.target.parameters()),
        "prior p_theta": list(m.prior.parameters()),
        "decoder": list(m.decoder.parameters()),
        "E^L": list(m.ll_encoder.parameters()),
        "pi^L": list(m.ll_policy.parameters()),
        "q": list(m.skill_encoder.parameters()),
        "policy pi": list(nets.policy.parameters()),
        "frozen prior": list(nets.frozen.parameters()),
    }
    return groups


def reached(nets: RLNets) -> set[str]:
    return {
        name
        for name, ps in named_groups(nets).items()
        if any(p.grad is not None and p.grad.abs().sum() > 0 for p in ps)
    }


def snapshot(module: torch.nn.Module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in module.parameters()]


def same(module: torch.nn.Module, snap: list[torch.Tensor]) -> bool:
    return all(torch.equal(p, s) for p, s in zip(module.parameters(), snap, strict=True))


# ------------------------------------------------------------------------------------------------
# Gradient routing of the losses


def test_encode_batch_shapes_and_grad():
    p = preset()
    nets = loose_nets(p)
    lat = encode_batch(nets, make_batch(p, batch_size=5)["obs"])
    n, dh = p.rl.planning_horizon, p.model.state_embed_dim
    assert lat.h.shape == (5, n + 1, dh) and lat.h.requires_grad
    assert lat.h_target.shape == (5, n, dh) and not lat.h_target.requires_grad
    assert lat.h_prior.shape == (5, n + 1, dh) and not lat.h_prior.requires_grad
    assert not lat.detach().h.requires_grad


@pytest.mark.parametrize("terms", ["paper", "official"])
@pytest.mark.parametrize("prior_reg", [False, True])
def test_model_loss_reaches_only_E_D_R_Q(terms, prior_reg):
    p = preset(f"rl.reward_value_terms={terms}", f"rl.prior_reg_critic={str(prior_reg).lower()}")
    nets = loose_nets(p)
    loss, metrics = model_loss(nets, make_batch(p), p.rl, 0.7, gen())
    loss.backward()
    assert reached(nets) == {f"world.{k}" for k in WORLD}
    # The TD target is built under no-grad: neither the target nor pi holds any .grad at all.
    assert all(q.grad is None for q in nets.model.target.parameters())
    assert all(q.grad is None for q in nets.policy.parameters())
    assert all(torch.isfinite(v) for v in metrics.values())


@pytest.mark.parametrize("objective", ["imagined", "h0"])
def test_actor_loss_reaches_only_pi(objective):
    p = preset(f"rl.actor_objective={objective}")
    nets = loose_nets(p, q_scale=100.0)
    batch = make_batch(p)
    with torch.no_grad():
        nets.policy.mlp.layers[-1].bias.add_(0.3)  # KL(pi || p_frozen) > 0, so it has a gradient
    loss, _ = actor_loss(nets, batch, p.rl, 0.5, gen())
    loss.backward()
    assert reached(nets) == {"policy pi"}
    # D and Q run with their parameters frozen: not even a zero .grad is left on the model,
    # and they train again afterwards (requires_grad restored).
    assert all(q.grad is None for q in nets.model.parameters())
    world = nets.model.world
    assert all(q.requires_grad for m in (world.dynamics, world.critic) for q in m.parameters())


def test_params_frozen_restores_what_it_froze_also_on_errors():
    from skimo_cli.engine.rl_losses import _params_frozen

    net = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.Linear(4, 2))
    net[1].bias.requires_grad_(False)  # already frozen (e.g. freeze_model): stays frozen
    x = torch.randn(5, 3, requires_grad=True)
    with _params_frozen(net):
        y = net(x)
        assert not any(q.requires_grad for q in net.parameters())
    assert [q.requires_grad for q in net.parameters()] == [True, True, True, False]
    (gx,) = torch.autograd.grad(y.sum(), [x])  # the input gradient, through the weights
    torch.testing.assert_close(gx, (net[1].weight @ net[0].weight).sum(0).expand(5, 3))
    with pytest.raises(RuntimeError, match="boom"), _params_frozen(net):
        raise RuntimeError("boom")
    assert [q.requires_grad for q in net.parameters()] == [True, True, True, False]


def test_gradients_are_scaled_by_one_over_n(monkeypatch):
    """The loss values are unscaled; their gradients carry the official 1/N hook."""
    import skimo_cli.engine.rl_losses as rl_losses

    p = preset()
    n = p.rl.planning_horizon
    nets = loose_nets(p, q_scale=100.0)
    with torch.no_grad():
        nets.policy.mlp.layers[-1].bias.add_(0.3)
    batch = make_batch(p)
    reward_bias = nets.model.world.reward.layers[-1].bias

    def grads() -> tuple[torch.Tensor, torch.Tensor]:
        nets.model.zero_grad(set_to_none=True)
        loss, metrics = model_loss(nets, batch, p.rl, 1.0, gen())
        assert loss.item() == pytest.approx(metrics["model/loss"].item())
        loss.backward()
        a_loss, a_metrics = actor_loss(nets, batch, p.rl, 0.5, gen())
        assert a_loss.item() == pytest.approx(a_metrics["actor/loss"].item())
        return reward_bias.grad.clone(), policy_grad(nets, a_loss)

    scaled = grads()
    monkeypatch.setattr(rl_losses, "scale_grad", lambda x, scale: x)
    unscaled = grads()
    for s, u in zip(scaled, unscaled, strict=True):
        # x N is not exact in float32 (N = 10): entries near 0 get an absolute tolerance
        # relative to the gradient's scale (cancellation leaves ~1e-7 of it there)
        atol = 1e-6 * float(u.abs().max())
        assert torch.allclose(u, s * n, rtol=1e-5, atol=atol)


# ------------------------------------------------------------------------------------------------
# Model loss values: a hand-made case and a literal per-step reference


def constant_heads(nets: RLNets, q_online: float, q_target: float, reward: float) -> None:
    """Make R, Q and Q^- constant functions (last layer weight 0, bias = the constant)."""
    with torch.no_grad():
        for critic, value in (
            (nets.model.world.critic, q_online),
            (nets.model.target.critic, q_target),
            (nets.model.world.reward, reward),
        ):
            critic.layers[-1].weight.zero_()
            critic.layers[-1].bias.fill_(value)


@pytest.mark.parametrize(
    ("terms", "expected"),
    [
        # y = (1 + .99 * .25, 2 + 0) (d_1 = 1: no bootstrap); R == 0, Q == .5, Q^- == .25.
        # paper:    .5 * [1 + .5 * 4]        + .1 * [2(.5 - 1.2475)^2 + .5 * 2(.5 - 2)^2]
        ("paper", 0.5 * 3.0 + 0.1 * 3.3675125),
        # official: .25 * [3 + (1 + 4)]       + .1 * [3.3675125 + 2(.5 - 1.2475)^2 + 2(.5 - 2)^2]
        ("official", 0.25 * 8.0 + 0.1 * 8.985025),
    ],
)
def test_model_loss_hand_case(terms, expected):
    p = preset("rl.planning_horizon=2", "rl.consistency_coef=0", f"rl.reward_value_terms={terms}")
    nets = loose_nets(p)
    constant_heads(nets, q_online=0.5, q_target=0.25, reward=0.0)
    batch = make_batch(p, batch_size=3)
    batch["rewards"] = torch.tensor([[1.0, 2.0]]).repeat(3, 1)
    batch["dones"] = torch.tensor([[0.0, 1.0]]).repeat(3, 1)
    _, metrics = model_loss(nets, batch, p.rl, 1.0, gen())
    assert metrics["model/loss"].item() == pytest.approx(expected, rel=1e-6)
    assert metrics["model/td_target"].item() == pytest.approx((1.2475 + 2.0) / 2, rel=1e-6)


def reference_model_loss(nets: RLNets, batch, cfg, alpha: float, g: torch.Generator) -> float:
    """Eq. 6 written out per sample and per step (same random draws as the contract)."""
    model = nets.model
    world, target = model.world, model.target
    obs, skills, r, d = batch["obs"], batch["skills"], batch["rewards"], batch["dones"]
    b_size, n, z_dim = skills.shape
    official = cfg.reward_value_terms == "official"
    with torch.no_grad():
        s = model.preprocess(obs)
        eps = torch.randn((b_size, n, z_dim), generator=g)
        if cfg.prior_reg_critic:
            pi_next = nets.policy(world.encode(s[:, 1:]))
            p_next = nets.frozen.prior(nets.frozen.encoder(s[:, 1:]))
            mcfg = model.config
            kl = mc_kl(pi_next, p_next, mcfg.kl_samples, g, max_divergence=mcfg.max_divergence)
        total = 0.0
        for b in range(b_size):
            cons = rew = val = 0.0
            z_hat = world.encode(s[b, 0])
            for t in range(n):
                rho = cfg.rho**t
                h_t, h_next = world.encode(s[b, t]), world.encode(s[b, t + 1])
                pi = nets.policy(h_next)
                a = torch.tanh(pi.loc + pi.scale * eps[b, t])
                boot = torch.min(target.Q(h_next, a))
                if cfg.prior_reg_critic:
                    boot = boot - alpha * kl[b, t]
                y = r[b, t] + cfg.gamma * (1 - d[b, t]) * boot
                z = skills[b, t]
                rew += rho * (world.predict_reward(z_hat, z) - r[b, t]) ** 2
                val += rho * ((world.Q(z_hat, z) - y) ** 2).sum()
                if official:
                    rew += (world.predict_reward(h_t, z) - r[b, t]) ** 2
                    val += ((world.Q(h_t, z) - y) ** 2).sum()
                z_hat = world.next(z_hat, z)
                cons += rho * ((z_hat - target.encode(s[b, t + 1])) ** 2).mean()
            w_r = cfg.reward_coef * (0.5 if official else 1.0)
            total += (
                cfg.consistency_coef * min(float(cons), 1e5)
                + w_r * min(float(rew), 1e5)
                + cfg.value_coef * min(float(val), 1e5)
            )
    return total / b_size


@pytest.mark.parametrize("terms", ["paper", "official"])
@pytest.mark.parametrize("prior_reg", [False, True])
def test_model_loss_matches_per_step_reference(terms, prior_reg):
    p = preset(
        "rl.planning_horizon=3",
        f"rl.reward_value_terms={terms}",
        f"rl.prior_reg_critic={str(prior_reg).lower()}",
    )
    nets = loose_nets(p, q_scale=100.0)
    with torch.no_grad():
        nets.policy.mlp.layers[-1].bias.add_(0.5)  # nonzero KL for the prior-regularised target
        for c in (nets.model.world.reward,):
            c.layers[-1].weight.mul_(100.0)
    batch = make_batch(p, batch_size=4)
    _, metrics = model_loss(nets, batch, p.rl, 0.7, gen(3))
    ref = reference_model_loss(nets, batch, p.rl, 0.7, gen(3))
    assert metrics["model/loss"].item() == pytest.approx(ref, rel=1e-5, abs=1e-6)


def test_official_equals_paper_plus_value_term_when_n_is_1():
    """N = 1: z^_0 = h_0, so 'official' doubles both terms; with w_R halved the reward part is
    unchanged and the official loss is the paper loss + lambda_Q * V."""
    losses = {}
    for terms in ("paper", "official"):
        p = preset("rl.planning_horizon=1", f"rl.reward_value_terms={terms}")
        nets = loose_nets(p, q_scale=100.0)
        _, m = model_loss(nets, make_batch(p), p.rl, 1.0, gen())
        losses[terms] = m
    pap, off = losses["paper"], losses["official"]
    assert off["model/reward"].item() == pytest.approx(2 * pap["model/reward"].item(), rel=1e-6)
    expected = pap["model/loss"].item() + p.rl.value_coef * pap["model/value"].item()
    assert off["model/loss"].item() == pytest.approx(expected, rel=1e-6)


def test_td_target_uses_target_critic_not_online():
    p = preset()
    nets = loose_nets(p, q_scale=100.0)
    batch = make_batch(p)
    _, m0 = model_loss(nets, batch, p.rl, 1.0, gen())
    with torch.no_grad():
        nets.model.target.critic.layers[-1].bias.add_(1.0)  # Q^- += 1
    _, m1 = model_loss(nets, batch, p.rl, 1.0, gen())
    not_done = 1.0 - batch["dones"]
    shift = (p.rl.gamma * not_done).mean().item()
    assert m1["model/td_target"].item() - m0["model/td_target"].item() == pytest.approx(
        shift, rel=1e-5
    )
    assert m1["model/q"].item() == m0["model/q"].item()  # online Q untouched


# ------------------------------------------------------------------------------------------------
# Actor objectives


def reference_actor_loss(nets, batch, cfg, alpha, g, *, detach_rollout: bool = False):
    """Eq. 7 written out per step; returns the scaled loss (value x 1/N, as the gradient)."""
    model = nets.model
    world = model.world
    s = model.preprocess(batch["obs"])
    b_size, n, z_dim = batch["skills"].shape
    with torch.no_grad():
        h = world.encode(s)
        h_p = nets.frozen.encoder(s)
    eps = torch.randn((n, b_size, z_dim), generator=g)
    pi_all = nets.policy(h[:, :n])
    mcfg = model.config
    kl = mc_kl(
        pi_all,
        nets.frozen.prior(h_p[:, :n]),
        mcfg.kl_samples,
        g,
        max_divergence=mcfg.max_divergence,
    )
    q_part, kl_part, h_hat = 0.0, 0.0, h[:, 0]
    for t in range(n):
        state = h[:, 0] if cfg.actor_objective == "h0" else h_hat
        pi = nets.policy(state)
        a = torch.tanh(pi.loc + pi.scale * eps[t])
        q_part = q_part - cfg.rho**t * world.Q(state, a).min(0).values.mean()
        kl_part = kl_part + cfg.rho**t * alpha * kl[:, t].mean()
        h_hat = world.next(state, a)
        if detach_rollout:
            h_hat = h_hat.detach()
    return (q_part + kl_part) / n


def policy_grad(nets, loss) -> torch.Tensor:
    nets.policy.zero_grad(set_to_none=True)
    loss.backward()
    return torch.cat([q.grad.flatten() for q in nets.policy.parameters()])


@pytest.mark.parametrize("objective", ["imagined", "h0"])
def test_actor_loss_matches_per_step_reference(objective):
    p = preset(f"rl.actor_objective={objective}", "rl.planning_horizon=4")
    nets = loose_nets(p, q_scale=100.0)
    with torch.no_grad():
        nets.policy.mlp.layers[-1].bias.add_(0.3)
    batch = make_batch(p)
    loss, metrics = actor_loss(nets, batch, p.rl, 0.5, gen(5))
    ref = reference_actor_loss(nets, batch, p.rl, 0.5, gen(5))
    n = p.rl.planning_horizon
    assert metrics["actor/loss"].item() == pytest.approx(ref.item() * n, rel=1e-5)
    g_impl, g_ref = policy_grad(nets, loss), policy_grad(nets, ref)
    assert torch.allclose(g_impl, g_ref, rtol=1e-4, atol=1e-6)
    if objective == "imagined":
        # Decision (rl_losses docstring): the gradient flows through D into earlier skills.
        g_detached = policy_grad(
            nets, reference_actor_loss(nets, batch, p.rl, 0.5, gen(5), detach_rollout=True)
        )
        assert (g_impl - g_detached).norm() > 1e-3 * g_impl.norm()


def test_h0_ignores_dynamics_and_later_states_imagined_uses_them():
    base = preset("rl.actor_objective=h0")
    imag = preset("rl.actor_objective=imagined")
    nets = loose_nets(base, q_scale=100.0)
    batch = make_batch(base)

    def q_loss(p, nets):
        return actor_loss(nets, batch, p.rl, 0.5, gen(1))[1]["actor/q_loss"].item()

    before = {"h0": q_loss(base, nets), "imagined": q_loss(imag, nets)}
    # At t = 0 both evaluate Q(h_0, a_0) with the same draw; they differ from t = 1 on.
    assert before["h0"] != before["imagined"]
    with torch.no_grad():
        for w in nets.model.world.dynamics.parameters():
            w.add_(0.1)
    assert q_loss(base, nets) == before["h0"]  # h0: no imagined rollout at all
    assert q_loss(imag, nets) != before["imagined"]


# ------------------------------------------------------------------------------------------------
# alpha


def test_alpha_loss_direction():
    for kl, grows in ((5.0, True), (1.0, False)):
        log_alpha = torch.zeros((), requires_grad=True)
        loss, _ = alpha_loss(log_alpha, torch.tensor(kl), target_divergence=3.0)
        loss.backward()
        assert (log_alpha.grad < 0) == grows  # a gradient step moves log alpha by -grad
        assert loss.item() == pytest.approx(3.0 - kl)


def test_learner_alpha_grows_above_target_and_shrinks_below():
    p = preset()  # maze: alpha 1, alpha_lr 3e-4, target divergence 3
    batch = make_batch(p)
    below = RLLearner.from_pretrained(pretrained_payload(p), p)
    m = below.update(batch, gen())
    assert m["actor/kl"] < 3.0 and below.alpha < 1.0  # pi == prior at the start: KL = 0

    above = RLLearner.from_pretrained(pretrained_payload(p), p)
    with torch.no_grad():
        above.policy.mlp.layers[-1].bias[:10].add_(2.0)  # shift the pre-tanh means by ~2
    m = above.update(batch, gen())
    assert m["actor/kl"] > 3.0 and above.alpha > 1.0


def test_alpha_fixed_when_alpha_lr_is_zero():
    p = preset("rl.alpha_lr=0", "rl.alpha=0.25")
    learner = RLLearner.from_pretrained(pretrained_payload(p), p)
    assert learner.log_alpha is None and "alpha" not in learner.optimizers
    batch = make_batch(p)
    for i in range(3):
        m = learner.update(batch, gen(i))
        assert m["alpha"] == 0.25
    assert learner.alpha == 0.25
    kitchen = preset(base="kitchen")  # Table 2: fixed alpha 0.5, alpha lr 0
    k_learner = RLLearner.from_pretrained(pretrained_payload(kitchen), kitchen)
    assert k_learner.log_alpha is None and k_learner.alpha == 0.5


# ------------------------------------------------------------------------------------------------
# The learner: initialisation, what trains, schedule


def test_from_pretrained_initialisation(tmp_path):
    p = preset()
    payload = pretrained_payload(p)
    payload.update(step=7, seed=0)
    ckpt = load_checkpoint(save_checkpoint(tmp_path, payload), kind="pretrain")
    learner = RLLearner.from_pretrained(ckpt, p)
    model, state = learner.model, payload["state"]["model"]
    # pi_phi = a copy of p_theta (own parameters); p_frozen = copies of E_psi and p_theta.
    assert learner.policy is not model.prior
    for a, b in zip(
        learner.policy.state_dict().values(), model.prior.state_dict().values(), strict=True
    ):
        assert torch.equal(a, b)
    for k, v in learner.frozen.encoder.state_dict().items():
        assert torch.equal(v, state[f"world.encoder.{k}"])
    for k, v in learner.frozen.prior.state_dict().items():
        assert torch.equal(v, state[f"prior.{k}"])
    # E^- is the *pretrained target*, not a copy of E_psi.
    for k, v in model.target.state_dict().items():
        assert torch.equal(v, state[f"target.{k}"])
    assert not torch.equal(
        model.target.encoder.mlp.layers[0].weight, model.world.encoder.mlp.layers[0].weight
    )
    # What trains: model optimiser = E, D, R, Q; actor optimiser = pi; the decoder optimiser
    # (rl.refit_obs_decoder, logs only) = O; nothing else.
    ids = {k: {id(q) for q in ps} for k, ps in learner.param_sets.items()}
    assert ids["model"] == {id(q) for q in model.world.parameters()}
    assert ids["actor"] == {id(q) for q in learner.policy.parameters()}
    assert ids["decoder"] == {id(q) for q in model.decoder.parameters()}
    assert set(ids) == {"model", "actor", "alpha", "decoder"}
    frozen = [model.target, model.prior, model.ll_encoder, model.ll_policy]
    frozen += [model.skill_encoder, learner.frozen]
    assert not any(q.requires_grad for m in frozen for q in m.parameters())
    off = RLLearner.from_pretrained(ckpt, preset("rl.refit_obs_decoder=false"))
    assert set(off.param_sets) == {"model", "actor", "alpha"}
    assert not any(q.requires_grad for q in off.model.decoder.parameters())


def test_update_changes_only_what_trains():
    p = preset()
    learner = RLLearner.from_pretrained(pretrained_payload(p), p)
    m = learner.model
    fixed = {
        "prior": m.prior, "E^L": m.ll_encoder, "pi^L": m.ll_policy,
        "q": m.skill_encoder, "frozen": learner.frozen,
    }  # fmt: skip
    snaps = {k: snapshot(v) for k, v in fixed.items()}
    world, target, policy = snapshot(m.world), snapshot(m.target), snapshot(learner.policy)
    decoder = snapshot(m.decoder)
    batch = make_batch(p)
    learner.update(batch, gen(0))
    assert all(same(v, snaps[k]) for k, v in fixed.items())
    assert not same(m.world, world) and not same(learner.policy, policy)
    assert not same(m.decoder, decoder)  # rl.refit_obs_decoder (logs only)
    assert same(m.target, target)  # target_update_freq = 2: no EMA after the first update
    before_ema = snapshot(m.target)
    learner.update(batch, gen(1))
    tau = p.rl.target_tau
    online_after = list(m.world.parameters())
    for t_new, t_old, o in zip(m.target.parameters(), before_ema, online_after, strict=True):
        assert torch.allclose(t_new, (1 - tau) * t_old + tau * o, atol=1e-7)


def test_actor_step_leaves_the_model_unchanged():
    p = preset()
    learner = RLLearner.from_pretrained(pretrained_payload(p), p)
    batch = make_batch(p)
    learner.update(batch, gen(0))  # some trained state, optimiser moments
    model_snap, policy_snap = snapshot(learner.model), snapshot(learner.policy)
    learner.optimizers["model"].zero_grad(set_to_none=True)  # the model step's own grads
    learner.optimizers["decoder"].zero_grad(set_to_none=True)  # and the decoder refit's
    opt = learner.optimizers["actor"]
    opt.zero_grad(set_to_none=True)
    loss, _ = actor_loss(learner.nets, batch, p.rl, learner.alpha, gen(1))
    loss.backward()
    learner._step("actor")
    assert same(learner.model, model_snap)
    assert all(q.grad is None for q in learner.model.parameters())
    assert not same(learner.policy, policy_snap)


def test_freeze_model_keeps_E_and_D_fixed():
    p = preset("rl.freeze_model=true")
    learner = RLLearner.from_pretrained(pretrained_payload(p), p)
    world = learner.model.world
    ids = {id(q) for q in learner.param_sets["model"]}
    assert ids == {id(q) for m in (world.reward, world.critic) for q in m.parameters()}
    assert not any(q.requires_grad for m in (world.encoder, world.dynamics) for q in m.parameters())
    snaps = {k: snapshot(getattr(world, k)) for k in WORLD}
    policy = snapshot(learner.policy)
    batch = make_batch(p)
    for i in range(3):
        learner.update(batch, gen(i))
    assert same(world.encoder, snaps["encoder"]) and same(world.dynamics, snaps["dynamics"])
    assert not same(world.reward, snaps["reward"]) and not same(world.critic, snaps["critic"])
    assert not same(learner.policy, policy)


def test_losses_decrease_on_a_fixed_batch():
    p = preset()
    learner = RLLearner.from_pretrained(pretrained_payload(p), p)
    batch = make_batch(p, batch_size=16)
    first = learner.update(batch, gen(0))
    for i in range(1, 40):
        last = learner.update(batch, gen(i))
    for key in ("model/loss", "model/consistency", "model/reward"):
        assert last[key] < 0.7 * first[key], key
    # With the model fixed, actor steps lower the actor loss (-Q + alpha KL).
    vals = []
    for _ in range(25):
        learner.optimizers["actor"].zero_grad(set_to_none=True)
        loss, m = actor_loss(learner.nets, batch, p.rl, learner.alpha, gen(1000))
        loss.backward()
        learner._step("actor")
        vals.append(m["actor/loss"].item())
    assert vals[-1] < vals[0]


def test_same_seed_same_metrics():
    p = preset()
    runs = []
    for _ in range(2):
        learner = RLLearner.from_pretrained(pretrained_payload(p), p)
        g = gen(42)
        runs.append([learner.update(make_batch(p, seed=i), g) for i in range(3)])
    assert runs[0] == runs[1]


@pytest.mark.parametrize("base", ["maze", "kitchen"])
def test_state_dict_round_trip(base):
    p = preset(base=base)
    payload = pretrained_payload(p)
    a = RLLearner.from_pretrained(payload, p)
    g = gen(0)
    for i in range(3):
        a.update(make_batch(p, seed=i), g)
    buf = io.BytesIO()
    torch.save(a.state_dict(), buf)
    buf.seek(0)
    b = RLLearner.from_pretrained(payload, p)
    b.load_state_dict(torch.load(buf, weights_only=True))
    gb = torch.Generator().manual_seed(0)
    gb.set_state(g.get_state())
    batch = make_batch(p, seed=9)
    assert a.update(batch, g) == b.update(batch, gb)
    assert a.num_updates == b.num_updates == 4
    for x, y in zip(a.model.state_dict().values(), b.model.state_dict().values(), strict=True):
        assert torch.equal(x, y)
    assert a.alpha == b.alpha


# ------------------------------------------------------------------------------------------------
# Errors


@pytest.mark.parametrize(
    ("sets", "field"),
    [
        (["model.hidden_dim=16"], "model.hidden_dim"),
        (["model.state_embed_dim=24"], "model.state_embed_dim"),
        (["model.skill_dim=6"], "model.skill_dim"),
        (["model.num_layers=4"], "model.num_layers"),
    ],
)
def test_checkpoint_preset_mismatch_names_the_field(sets, field):
    payload = pretrained_payload(preset())
    with pytest.raises(CheckpointError, match=field.replace(".", r"\.")):
        RLLearner.from_pretrained(payload, preset(*sets))


def test_checkpoint_obs_action_dim_mismatch():
    kitchen = preset(base="kitchen")
    payload = pretrained_payload(kitchen)
    with pytest.raises(CheckpointError, match=r"env\.action_dim: checkpoint 9 != preset 8"):
        RLLearner.from_pretrained(payload, preset("env.action_dim=8", base="kitchen"))
    with pytest.raises(CheckpointError, match=r"env\.obs_dim"):
        RLLearner.from_pretrained(payload, preset("env.obs_dim=31", base="kitchen"))


def test_checkpoint_state_and_kind_errors():
    p = preset()
    payload = pretrained_payload(p)
    bad = copy.deepcopy(payload)
    bad["state"]["model"]["world.dynamics.mlp.layers.0.weight"] = torch.zeros(3, 3)
    with pytest.raises(CheckpointError, match=r"world\.dynamics\.mlp\.layers\.0\.weight"):
        RLLearner.from_pretrained(bad, p)
    missing = copy.deepcopy(payload)
    del missing["state"]["model"]["world.critic.ln_bias"]
    with pytest.raises(CheckpointError, match=r"missing world\.critic\.ln_bias"):
        RLLearner.from_pretrained(missing, p)
    with pytest.raises(CheckpointError, match="has no preset"):
        RLLearner.from_pretrained({**payload, "preset": None}, p)
    with pytest.raises(CheckpointError, match="'pretrain' one is needed"):
        RLLearner.from_pretrained({**payload, "kind": "train"}, p)


def test_frozen_prior_must_be_a_copy_and_batch_shapes_are_checked():
    p = preset()
    model = build_model(p)
    with pytest.raises(ValueError, match="copy"):
        RLLearner(model, (model.world.encoder, model.prior), p)
    learner = RLLearner(
        build_model(p),
        FrozenPrior(copy.deepcopy(model.world.encoder), copy.deepcopy(model.prior)),
        p,
    )
    batch = make_batch(preset("rl.planning_horizon=3"))
    with pytest.raises(ValueError, match="planning_horizon"):
        learner.update(batch, gen())
    batch = make_batch(p)
    batch["rewards"] = batch["rewards"][:, :-1]
    with pytest.raises(ValueError, match="rewards"):
        learner.update(batch, gen())
    assert math.isfinite(learner.alpha)


def test_decoder_refit_changes_nothing_else_and_fits_the_new_encoder():
    """rl.refit_obs_decoder is for the logs only: with it on or off every other parameter, the
    optimiser moments and every metric are bit for bit the same; with it on O's NLL on the
    fine-tuned encodings falls, and a checkpoint without its optimiser (older runs) resumes."""
    runs = {}
    for flag in ("true", "false"):
        p = preset(f"rl.refit_obs_decoder={flag}")
        learner = RLLearner.from_pretrained(pretrained_payload(p), p)
        g = gen(3)
        metrics = [learner.update(make_batch(p, seed=i), g) for i in range(4)]
        runs[flag] = (learner, metrics)
    (on, m_on), (off, m_off) = runs["true"], runs["false"]
    for a, b in zip(m_on, m_off, strict=True):
        assert "decoder/nll" in a and "decoder/nll" not in b
        assert {k: v for k, v in a.items() if "decoder" not in k} == b
    for name in ("world", "target"):
        for x, y in zip(
            getattr(on.model, name).parameters(), getattr(off.model, name).parameters(), strict=True
        ):
            assert torch.equal(x, y)
    for x, y in zip(on.policy.parameters(), off.policy.parameters(), strict=True):
        assert torch.equal(x, y)
    for name in ("model", "actor", "alpha"):  # the optimiser moments too
        s_on, s_off = on.optimizers[name].state_dict(), off.optimizers[name].state_dict()
        for k, st in s_on["state"].items():
            for key, t in st.items():
                assert torch.equal(torch.as_tensor(t), torch.as_tensor(s_off["state"][k][key]))
    assert not same(on.model.decoder, snapshot(off.model.decoder))

    # The refit lowers the reconstruction NLL of O(sg(E_psi(s))) on a fixed batch.
    p = preset()
    learner = RLLearner.from_pretrained(pretrained_payload(p), p)
    batch = make_batch(p, batch_size=16)
    nll = [learner.update(batch, gen(i))["decoder/nll"] for i in range(30)]
    assert nll[-1] < nll[0] - 0.5

    # An older checkpoint (no decoder optimiser) loads; the refit starts from fresh moments.
    state = copy.deepcopy(learner.state_dict())
    del state["optimizers"]["decoder"]
    again = RLLearner.from_pretrained(pretrained_payload(p), p)
    again.load_state_dict(state)
    assert again.num_updates == learner.num_updates
    again.update(batch, gen(99))
    # ... and a refit checkpoint loads into a learner without the refit.
    plain = preset("rl.refit_obs_decoder=false")
    bare = RLLearner.from_pretrained(pretrained_payload(plain), plain)
    bare.load_state_dict(learner.state_dict())
    assert set(bare.optimizers) == {"model", "actor", "alpha"}
