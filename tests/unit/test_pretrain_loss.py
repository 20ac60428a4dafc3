"""Pre-training loss (Eq. 5), gradient routing (§2.4) and the PretrainLearner."""

from __future__ import annotations

import copy
import io

import pytest
import torch
import torch.nn.functional as F

from skimo_cli.engine.distributions import TanhNormal, analytic_kl
from skimo_cli.engine.learner import PretrainLearner
from skimo_cli.engine.losses import pretrain_loss
from skimo_cli.engine.world_model import SkiMoModel, build_model
from skimo_cli.presets import load_preset
from skimo_cli.presets.schema import Preset

# Which modules each Eq. 5 term reaches (algorithm.md §2.4). R, Q and the target: nothing.
JOINT_ROUTES = {
    "recon_coef": {"O", "E"},
    "consistency_coef": {"D", "E", "q", "EL"},
    "bc_coef": {"piL", "EL", "q"},
    "encoder_kl_coef": {"q", "EL"},
    "prior_coef": {"p", "E"},
}
NONJOINT_ROUTES = {
    "recon_coef": {"O", "E"},
    "consistency_coef": {"D", "E"},  # sg(z): no path into q or E^L
    "bc_coef": {"piL", "EL", "q"},
    "encoder_kl_coef": {"q", "EL"},
    "prior_coef": {"p"},  # sg(h): no path into E_psi
}
COEFS = tuple(JOINT_ROUTES)


def gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def make_batch(preset: Preset, batch_size: int, seed: int = 0, obs_scale: float = 1.0) -> dict:
    """Structured windows: each skill holds a (noisy) action that is a function of the state at
    its start, and the states integrate the actions, so q, pi^L, D, O and p all have something
    to learn."""
    g = gen(seed)
    n, h = preset.pretrain.num_skills, preset.model.skill_horizon
    od, ad = preset.env.obs_dim, preset.env.action_dim
    policy = torch.randn(od, ad, generator=g) * 1.5
    proj = torch.randn(ad, od, generator=g) * 0.3
    x = torch.randn(batch_size, od, generator=g)
    obs, acts = [x], []
    for _ in range(n):
        skill_act = torch.tanh(x @ policy)
        for _ in range(h):
            a = (skill_act + 0.05 * torch.randn(batch_size, ad, generator=g)).clamp(-0.99, 0.99)
            x = x + a @ proj
            acts.append(a)
            obs.append(x)
    obs_t, acts_t = torch.stack(obs, 1), torch.stack(acts, 1)
    if preset.env.kind == "maze":  # raw maze coordinates: positions in [0, 40], speeds < 5
        obs_t = torch.cat([20 + 4 * obs_t[..., :2], 2 * torch.tanh(obs_t[..., 2:])], -1)
    return {"obs": obs_t * obs_scale, "actions": acts_t}


def modules(model: SkiMoModel) -> dict[str, torch.nn.Module]:
    return {
        "E": model.world.encoder, "D": model.world.dynamics, "R": model.world.reward,
        "Q": model.world.critic, "O": model.decoder, "p": model.prior, "EL": model.ll_encoder,
        "piL": model.ll_policy, "q": model.skill_encoder,
    }  # fmt: skip


def reached(model: SkiMoModel) -> set[str]:
    """Modules with a nonzero gradient somewhere; asserts the rest have None/zero gradients."""
    out = set()
    for name, mod in modules(model).items():
        grads = [p.grad for p in mod.parameters() if p.grad is not None]
        if any(bool(gr.abs().sum() > 0) for gr in grads):
            out.add(name)
    for p in model.target.parameters():
        assert p.grad is None and not p.requires_grad
    return out


def only(cfg, coef: str):
    """A copy of the pretrain config with every Eq. 5 coefficient 0 except ``coef`` (1)."""
    return cfg.model_copy(update={c: (1.0 if c == coef else 0.0) for c in COEFS})


@pytest.mark.parametrize("name", ["maze", "kitchen"])
@pytest.mark.parametrize("joint", [True, False])
def test_gradient_routing_per_term(name: str, joint: bool) -> None:
    preset = load_preset(name, ["debug"], [f"pretrain.joint_training={str(joint).lower()}"])
    model = build_model(preset)
    batch = make_batch(preset, 8)
    routes = JOINT_ROUTES if joint else NONJOINT_ROUTES
    for coef, expected in routes.items():
        model.zero_grad(set_to_none=True)
        losses, _ = pretrain_loss(model, batch, only(preset.pretrain, coef), gen())
        losses.total.backward()
        assert reached(model) == expected, coef
    # Full loss: the union; never R or Q.
    model.zero_grad(set_to_none=True)
    losses, _ = pretrain_loss(model, batch, preset.pretrain, gen())
    losses.total.backward()
    assert reached(model) == {"E", "D", "O", "p", "EL", "piL", "q"}
    for mod in (model.world.reward, model.world.critic):
        assert all(p.grad is None for p in mod.parameters())


def test_nonjoint_groups_touch_disjoint_modules() -> None:
    preset = load_preset("kitchen", ["debug"], ["pretrain.joint_training=false"])
    model = build_model(preset)
    batch = make_batch(preset, 8)
    losses, _ = pretrain_loss(model, batch, preset.pretrain, gen())
    expected = {"model": {"E", "D", "O"}, "prior": {"p"}, "skill": {"EL", "piL", "q"}}
    for group, mods in expected.items():
        model.zero_grad(set_to_none=True)
        getattr(losses, group).backward(retain_graph=True)
        assert reached(model) == mods, group
    torch.testing.assert_close(losses.total, losses.model + losses.prior + losses.skill)


def test_shared_low_level_encoder_gets_the_ll_losses() -> None:
    preset = load_preset("maze", ["debug"], ["model.low_level_encoder=shared"])
    model = build_model(preset)
    model.zero_grad(set_to_none=True)
    losses, _ = pretrain_loss(model, make_batch(preset, 8), only(preset.pretrain, "bc_coef"), gen())
    losses.total.backward()
    assert reached(model) == {"E", "EL", "piL", "q"}  # E and EL are one module


def reference_loss(model: SkiMoModel, batch: dict, cfg, seed: int) -> dict[str, torch.Tensor]:
    """Eq. 5 written literally (per-step loops, log_prob differences, plain-autograd MLPs)."""
    h_len, k = model.skill_horizon, model.config.kl_samples
    obs, acts = batch["obs"], batch["actions"]
    b, n = obs.shape[0], cfg.num_skills
    s = model.preprocess(obs)
    noise = torch.randn((1 + k, b, n, model.skill_dim), generator=gen(seed))
    recon, cons, bc, kl_q, kl_p = [], torch.zeros(b), [], [], []
    h_hat = model.world.encoder.mlp._plain(s[:, 0])
    for t in range(n + 1):
        h_t = model.world.encoder.mlp._plain(s[:, t * h_len])
        mean, std = model.decoder(h_t)
        recon.append(-torch.distributions.Normal(mean, std).log_prob(s[:, t * h_len]).sum(-1))
        if t == n:
            break
        win = slice(t * h_len, (t + 1) * h_len)
        e = model.ll_encoder.mlp._plain(s[:, win])
        q = model.skill_encoder(acts[:, win], e)
        z = torch.tanh(q.loc + q.scale * noise[0, :, t])
        h_hat = model.world.dynamics(h_hat, z)
        target = model.target.encoder.mlp._plain(s[:, (t + 1) * h_len]).detach()
        cons = cons + cfg.rho**t * (h_hat - target).square().mean(-1)
        a_hat = torch.stack([model.ll_policy(e[:, j], z).mode for j in range(h_len)], 1)
        bc.append((a_hat - acts[:, win]).square().mean(dim=(1, 2)))
        y = torch.tanh(q.loc + q.scale * noise[1:, :, t])  # K samples of q
        std_n = TanhNormal(torch.zeros_like(q.loc), torch.ones_like(q.loc))
        kl_q.append((q.log_prob(y) - std_n.log_prob(y)).mean(0).clamp(-100, 100))
        p = model.skill_prior(h_t)
        qd = q.detach()
        kl_p.append((qd.log_prob(y.detach()) - p.log_prob(y.detach())).mean(0))
    return {
        "loss/recon": torch.stack(recon).mean(),
        "loss/consistency": cons.clamp(max=1e4).mean(),
        "loss/bc": torch.stack(bc).mean(),
        "loss/encoder_kl": torch.stack(kl_q).mean(),
        "loss/prior_kl": torch.stack(kl_p).mean(),
    }


@pytest.mark.parametrize(("name", "obs_scale"), [("maze", 1.0), ("kitchen", 1.0), ("kitchen", 1e5)])
def test_loss_terms_match_a_literal_reference(name: str, obs_scale: float) -> None:
    preset = load_preset(name, ["debug"])
    model, cfg = build_model(preset), preset.pretrain
    batch = make_batch(preset, 16, obs_scale=obs_scale)
    losses, metrics = pretrain_loss(model, batch, cfg, gen(3))
    ref = reference_loss(model, batch, cfg, 3)
    for key, value in ref.items():
        torch.testing.assert_close(metrics[key], value.detach(), rtol=2e-4, atol=2e-4, msg=key)
    if obs_scale > 1:  # every per-sample consistency sum is clamped at 1e4
        assert metrics["loss/consistency"].item() == 1e4
    total = (
        cfg.recon_coef * metrics["loss/recon"]
        + cfg.consistency_coef * metrics["loss/consistency"]
        + cfg.bc_coef * metrics["loss/bc"]
        + cfg.encoder_kl_coef * metrics["loss/encoder_kl"]
        + cfg.prior_coef * metrics["loss/prior_kl"]
    )
    torch.testing.assert_close(losses.total.detach(), total)
    torch.testing.assert_close(metrics["loss/total"], total)


def test_one_over_n_gradient_scaling_on_recon_and_consistency_only() -> None:
    preset = load_preset("maze", ["debug"])  # N = 10
    model, cfg = build_model(preset), preset.pretrain
    batch = make_batch(preset, 8)
    n, h_len = cfg.num_skills, preset.model.skill_horizon
    losses, _ = pretrain_loss(model, batch, cfg, gen(), kl_estimator="analytic")
    dec, pri = list(model.decoder.parameters()), list(model.prior.parameters())
    g_dec = torch.autograd.grad(losses.total, dec, retain_graph=True)
    g_pri = torch.autograd.grad(losses.total, pri)
    # O is reached by recon only: its gradient is (lambda_O / N) * dL_O.
    s_hl = model.preprocess(batch["obs"][:, ::h_len])
    recon = -model.decoder.log_prob(model.world.encoder(s_hl), s_hl).mean()
    for a, b in zip(g_dec, torch.autograd.grad(cfg.recon_coef * recon / n, dec), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-7)
    # p is reached by L_SP only, with no 1/N (analytic KL: deterministic).
    s = model.preprocess(batch["obs"])
    e = model.ll_encoder(s[:, : n * h_len]).reshape(8, n, h_len, -1)
    q = model.skill_posterior(batch["actions"].reshape(8, n, h_len, -1), e)
    prior = model.skill_prior(model.world.encoder(s[:, ::h_len][:, :n]))
    ref = cfg.prior_coef * analytic_kl(q.detach(), prior).mean()
    for a, b in zip(g_pri, torch.autograd.grad(ref, pri), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-7)


def test_batch_shape_is_checked() -> None:
    preset = load_preset("maze", ["debug"])
    model = build_model(preset)
    batch = make_batch(preset, 4)
    with pytest.raises(ValueError, match="N\\*H"):
        pretrain_loss(model, {**batch, "obs": batch["obs"][:, :-1]}, preset.pretrain, gen())
    short = {"obs": batch["obs"][:, :51], "actions": batch["actions"][:, :50]}
    with pytest.raises(ValueError, match="num_skills"):
        pretrain_loss(model, short, preset.pretrain, gen())


# -- learner ---------------------------------------------------------------------------------


def test_losses_fall_on_a_fixed_batch() -> None:
    preset = load_preset("maze", ["debug"])
    learner = PretrainLearner(build_model(preset), preset)
    m = learner.model
    init_prior = copy.deepcopy(m.prior)
    batch, g = make_batch(preset, preset.pretrain.batch_size), gen(1)
    history = [learner.update(batch, g) for _ in range(100)]
    first, last = history[0], history[-1]
    assert last["loss/total"] < first["loss/total"] - 10.0
    assert last["loss/recon"] < first["loss/recon"] - 8.0  # Gaussian NLL: goes negative
    assert last["loss/bc"] < 0.05 * first["loss/bc"]
    assert last["loss/consistency"] < 0.2 * first["loss/consistency"]
    assert last["loss/prior_kl"] < 0.7 * first["loss/prior_kl"]
    # The posterior sharpens meanwhile (beta is tiny); the trained prior must explain the
    # final posterior far better than the initial prior does.
    n, h_len = preset.pretrain.num_skills, preset.model.skill_horizon
    with torch.no_grad():
        s = m.preprocess(batch["obs"])
        b = s.shape[0]
        e = m.ll_encoder(s[:, : n * h_len]).reshape(b, n, h_len, -1)
        q = m.skill_posterior(batch["actions"].reshape(b, n, h_len, -1), e)
        h = m.world.encoder(s[:, ::h_len][:, :n])
        kl_trained = analytic_kl(q, m.prior(h)).mean()
        kl_init = analytic_kl(q, init_prior(h)).mean()
    assert kl_trained < 0.3 * kl_init


def test_same_seed_gives_bitwise_identical_metrics() -> None:
    preset = load_preset("kitchen", ["debug"])
    batch = make_batch(preset, 16)

    def run(seed: int) -> list[dict[str, float]]:
        learner = PretrainLearner(build_model(preset), preset)
        g = gen(seed)
        return [learner.update(batch, g) for _ in range(3)]

    a, b = run(5), run(5)
    assert a == b
    assert run(6)[0] != a[0]


@pytest.mark.parametrize("joint", [True, False])
def test_state_dict_round_trip_continues_identically(joint: bool) -> None:
    preset = load_preset("maze", ["debug"], [f"pretrain.joint_training={str(joint).lower()}"])
    batch = make_batch(preset, 16)
    a = PretrainLearner(build_model(preset), preset)
    g = gen(2)
    for _ in range(3):
        a.update(batch, g)
    buf = io.BytesIO()
    torch.save(a.state_dict(), buf)
    buf.seek(0)
    b = PretrainLearner(build_model(preset, seed=123), preset)
    b.load_state_dict(torch.load(buf, weights_only=True))
    assert b.num_updates == 3
    obs = batch["obs"][:, 0]
    assert torch.equal(a.model.encode(obs), b.model.encode(obs))
    assert torch.equal(a.model.encode_target(obs), b.model.encode_target(obs))
    assert a.update(batch, gen(9)) == b.update(batch, gen(9))  # optimiser state restored too


def test_optimisers_eps_lr_and_parameter_sets() -> None:
    joint = load_preset("maze", ["debug"])
    lj = PretrainLearner(build_model(joint), joint)
    assert set(lj.optimizers) == {"joint"}
    opt = lj.optimizers["joint"].param_groups[0]
    assert opt["eps"] == 1e-7 and opt["lr"] == joint.pretrain.lr
    trainable = {id(p) for p in lj.model.parameters() if p.requires_grad}
    assert {id(p) for p in lj.param_sets["joint"]} == trainable
    nonjoint = load_preset(
        "maze", ["debug"], ["pretrain.joint_training=false", "pretrain.separate_lr=5e-4"]
    )
    ln = PretrainLearner(build_model(nonjoint), nonjoint)
    m = ln.model
    ids = {k: {id(p) for p in v} for k, v in ln.param_sets.items()}

    def of(*mods):
        return {id(p) for mod in mods for p in mod.parameters()}

    assert ids["model"] == of(m.world, m.decoder)
    assert ids["prior"] == of(m.prior)
    assert ids["skill"] == of(m.ll_encoder, m.ll_policy, m.skill_encoder)
    assert all(o.param_groups[0]["lr"] == 5e-4 for o in ln.optimizers.values())


def test_target_moves_every_second_update_and_r_q_never_change() -> None:
    preset = load_preset("maze", ["debug"])
    learner = PretrainLearner(build_model(preset), preset)
    m = learner.model
    init = [p.detach().clone() for p in m.target.parameters()]
    rq = [p.detach().clone() for p in [*m.world.reward.parameters(), *m.world.critic.parameters()]]
    batch, g = make_batch(preset, 8), gen()
    learner.update(batch, g)
    assert all(torch.equal(t, i) for t, i in zip(m.target.parameters(), init, strict=True))
    learner.update(batch, g)
    online = list(m.world.parameters())
    for t, i, o in zip(m.target.parameters(), init, online, strict=True):
        torch.testing.assert_close(t, 0.99 * i + 0.01 * o.detach(), atol=1e-6, rtol=1e-6)
    enc_t, enc_i = next(m.target.encoder.parameters()), init[0]
    assert not torch.equal(enc_t, enc_i)  # E^- moved
    now = [*m.world.reward.parameters(), *m.world.critic.parameters()]
    assert all(torch.equal(a, b) for a, b in zip(now, rq, strict=True))


def test_grad_norm_is_clipped_per_optimiser() -> None:
    preset = load_preset(
        "maze", ["debug"], ["pretrain.joint_training=false", "pretrain.grad_clip=1e-3"]
    )
    learner = PretrainLearner(build_model(preset), preset)
    out = learner.update(make_batch(preset, 8), gen())
    for name, params in learner.param_sets.items():
        grads = [p.grad for p in params if p.grad is not None]
        total = torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g) for g in grads]))
        assert out[f"grad_norm/{name}"] > 1e-3  # reported before clipping
        assert total <= 1e-3 * (1 + 1e-4)


def test_plain_reference_mlp_helper_matches_fused() -> None:
    # The literal reference above uses MLP._plain (plain autograd); it is the same function.
    model = build_model(load_preset("maze", ["debug"]))
    x = torch.randn(5, 4) * 3
    ref = x
    for i, layer in enumerate(model.world.encoder.mlp.layers):
        ref = ref @ layer.weight + layer.bias
        ref = F.elu(ref) if i < 4 else ref
    torch.testing.assert_close(model.world.encoder.mlp._plain(x), ref, atol=1e-6, rtol=1e-6)
    torch.testing.assert_close(model.world.encoder(x), ref, atol=1e-6, rtol=1e-6)


def test_pretrain_loss_gradients_equal_the_literal_reference() -> None:
    """Every parameter's gradient of Eq. 5 (joint training, the Maze MLP skill encoder) matches
    the literal per-step loss of test_pretrain_loss.py, 1/N hook included."""
    preset = load_preset("maze", ["debug"])
    model, cfg = build_model(preset), preset.pretrain
    batch = make_batch(preset, 8)
    params = [p for p in model.parameters() if p.requires_grad]
    losses, _ = pretrain_loss(model, batch, cfg, gen(3))
    got = torch.autograd.grad(losses.total, params, allow_unused=True)
    ref = reference_loss(model, batch, cfg, 3)
    assert cfg.joint_training
    n = cfg.num_skills
    total = (
        (cfg.recon_coef * ref["loss/recon"] + cfg.consistency_coef * ref["loss/consistency"]) / n
        + cfg.bc_coef * ref["loss/bc"]
        + cfg.encoder_kl_coef * ref["loss/encoder_kl"]
        + cfg.prior_coef * ref["loss/prior_kl"]
    )
    want = torch.autograd.grad(total, params, allow_unused=True)
    for p, a, b in zip(params, got, want, strict=True):
        if b is None:
            assert a is None or torch.count_nonzero(a) == 0, p.shape
            continue
        torch.testing.assert_close(a, b, rtol=2e-4, atol=2e-6)
