"""SkiMo w/ single-step dynamics (Table 1; algorithm.md §10): the skill step is H calls of a
one-step D; consistency at every primitive step in pre-training; H*N model calls in the
downstream model loss, the actor's imagination and the planner; checkpoints."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from torch import nn

from skimo_cli.engine import planner as P
from skimo_cli.engine.agent import SkiMoAgent
from skimo_cli.engine.checkpoint import load_checkpoint, save_checkpoint
from skimo_cli.engine.distributions import TanhNormal
from skimo_cli.engine.losses import pretrain_loss
from skimo_cli.engine.rl_learner import RLLearner
from skimo_cli.engine.rl_losses import FrozenPrior, RLNets, actor_loss, model_loss
from skimo_cli.engine.world_model import WorldModel, build_model
from skimo_cli.errors import CheckpointError
from skimo_cli.presets import load_preset, preset_to_dict

from . import test_pretrain_loss as pre
from . import test_rl_losses as rl

SINGLE = "model.dynamics=single_step"


@pytest.fixture(autouse=True)
def _one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


class CountCalls:
    """Counts forward calls of a module (forward hook; functional_call fires it too)."""

    def __init__(self, module: nn.Module) -> None:
        self.n = 0
        self.handle = module.register_forward_hook(self._hook)

    def _hook(self, *_args) -> None:
        self.n += 1

    def __enter__(self) -> CountCalls:
        return self

    def __exit__(self, *_exc) -> None:
        self.handle.remove()


class ShiftD(nn.Module):
    """A toy one-step D: h' = h + 1 (every dimension), whatever the skill."""

    def forward(self, h: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        return h + 1.0 + 0.0 * z.sum(-1, keepdim=True)


class Zeros(nn.Module):
    """A toy encoder: E(s) = 0 in R^d."""

    def __init__(self, d: int) -> None:
        super().__init__()
        self.d = d

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        return s.new_zeros(*s.shape[:-1], self.d) + 0.0 * s.sum(-1, keepdim=True)


# ------------------------------------------------------------------------------------------------
# The preset field and the skill step


def test_field_and_steps_per_skill():
    assert load_preset("maze", []).model.dynamics == "skill"
    for name, h in (("maze", 10), ("kitchen", 10)):
        model = build_model(load_preset(name, ["debug"], [SINGLE]))
        assert model.world.steps_per_skill == model.target.steps_per_skill == h
    assert build_model(load_preset("maze", ["debug"])).world.steps_per_skill == 1


@pytest.mark.parametrize(("dynamics", "calls"), [("skill", 1), ("single_step", 10)])
def test_next_is_one_skill_step(dynamics, calls):
    p = load_preset("maze", ["debug"], [f"model.dynamics={dynamics}"])
    world = build_model(p).world
    h = torch.randn(3, p.model.state_embed_dim, generator=gen())
    z = torch.rand(3, p.model.skill_dim, generator=gen(1)) * 2 - 1
    with CountCalls(world.dynamics) as c:
        out = world.next(h, z)
    assert c.n == calls and out.shape == h.shape
    ref = h
    for _ in range(calls):
        ref = world.dynamics(ref, z)
    assert torch.equal(out, ref)
    roll = world.primitive_rollout(h, z[:, None].expand(3, 2, -1))
    assert roll.shape == (3, 2 * calls, p.model.state_embed_dim)
    assert torch.allclose(roll[:, calls - 1], out) and torch.allclose(
        roll[:, -1], world.next(out, z)
    )


# ------------------------------------------------------------------------------------------------
# Pre-training: consistency at every primitive step


def test_pretrain_consistency_has_NH_terms_by_hand():
    """Toy D (h' = h + 1) and zero encoders: h^_k = k, targets 0, so primitive step k < NH
    contributes (rho^{k // H} / H) * (k + 1)^2. N = 2, H = 3, rho = 0.5:
    (1 + 4 + 9) / 3 + 0.5 * (16 + 25 + 36) / 3 = 17.5 (skill dynamics: 1 + 0.5 * 4 = 3)."""
    results = {}
    for dynamics in ("skill", "single_step"):
        p = load_preset("maze", ["debug"], [f"model.dynamics={dynamics}", "model.skill_horizon=3",
                                            "pretrain.num_skills=2"])  # fmt: skip
        model = build_model(p)
        d = p.model.state_embed_dim
        model.world.dynamics = ShiftD()
        model.world.encoder = Zeros(d)
        model.target.encoder = Zeros(d)
        batch = pre.make_batch(p, 4)
        with CountCalls(model.world.dynamics) as c:
            _, metrics = pretrain_loss(model, batch, p.pretrain, gen())
        results[dynamics] = (metrics["loss/consistency"].item(), c.n)
    assert results["skill"] == (pytest.approx(3.0), 2)
    assert results["single_step"] == (pytest.approx(17.5), 6)  # H*N = 6 terms


def reference_consistency(model, batch, cfg, seed: int) -> torch.Tensor:
    """L_L of single-step dynamics written out per primitive step (same draws as the loss)."""
    big_h, k = model.skill_horizon, model.config.kl_samples
    obs, acts = batch["obs"], batch["actions"]
    b, n = obs.shape[0], cfg.num_skills
    s = model.preprocess(obs)
    noise = torch.randn((1 + k, b, n, model.skill_dim), generator=gen(seed))
    e = model.ll_encoder(s[:, : n * big_h]).reshape(b, n, big_h, -1)
    q = model.skill_posterior(acts.reshape(b, n, big_h, -1), e)
    z = q.transform(noise[0])
    h_hat = model.world.encoder(s[:, 0])
    cons = torch.zeros(b)
    for j in range(n * big_h):
        t = j // big_h
        h_hat = model.world.dynamics(h_hat, z[:, t])
        target = model.target.encoder(s[:, j + 1])
        cons = cons + cfg.rho**t / big_h * (h_hat - target).square().mean(-1)
    return cons.clamp(max=1e4).mean()


@pytest.mark.parametrize("name", ["maze", "kitchen"])
def test_pretrain_consistency_matches_a_per_step_reference(name):
    p = load_preset(name, ["debug"], [SINGLE, "pretrain.num_skills=3"])
    model = build_model(p)
    with torch.no_grad():  # a target different from the online encoder
        for t in model.target.parameters():
            t.add_(0.05 * torch.randn(t.shape, generator=gen(4)))
    batch = pre.make_batch(p, 8)
    _, metrics = pretrain_loss(model, batch, p.pretrain, gen(3))
    ref = reference_consistency(model, batch, p.pretrain, 3)
    torch.testing.assert_close(metrics["loss/consistency"], ref.detach(), rtol=2e-4, atol=1e-6)


@pytest.mark.parametrize("joint", [True, False])
def test_pretrain_gradient_routing_is_unchanged(joint):
    p = load_preset("maze", ["debug"], [SINGLE, f"pretrain.joint_training={str(joint).lower()}",
                                        "pretrain.num_skills=2"])  # fmt: skip
    model = build_model(p)
    batch = pre.make_batch(p, 6)
    routes = pre.JOINT_ROUTES if joint else pre.NONJOINT_ROUTES
    for coef, expected in routes.items():
        model.zero_grad(set_to_none=True)
        losses, _ = pretrain_loss(model, batch, pre.only(p.pretrain, coef), gen())
        losses.total.backward()
        assert pre.reached(model) == expected, coef


def test_pretrain_learner_trains_the_single_step_model():
    from skimo_cli.engine.learner import PretrainLearner

    p = load_preset("maze", ["debug"], [SINGLE, "pretrain.num_skills=2"])
    learner = PretrainLearner(build_model(p), p)
    batch = pre.make_batch(p, 16)
    first = learner.update(batch, gen(0))
    for i in range(1, 40):
        last = learner.update(batch, gen(i))
    assert last["loss/consistency"] < 0.5 * first["loss/consistency"]


# ------------------------------------------------------------------------------------------------
# Downstream: model loss, actor imagination


def single_nets(p, q_scale: float = 100.0) -> RLNets:
    return rl.loose_nets(p, q_scale=q_scale)


def test_model_loss_rollout_makes_H_calls_per_skill_and_matches_reference():
    p = rl.preset(SINGLE, "rl.planning_horizon=3", "rl.reward_value_terms=official")
    nets = single_nets(p)
    batch = rl.make_batch(p, batch_size=4)
    with CountCalls(nets.model.world.dynamics) as c:
        loss, metrics = model_loss(nets, batch, p.rl, 0.7, gen(3))
    assert c.n == 3 * p.model.skill_horizon
    ref = rl.reference_model_loss(nets, batch, p.rl, 0.7, gen(3))  # uses world.next
    assert metrics["model/loss"].item() == pytest.approx(ref, rel=1e-5, abs=1e-6)
    loss.backward()
    assert rl.reached(nets) == {f"world.{k}" for k in rl.WORLD}


def test_actor_imagination_makes_H_calls_per_skill_step():
    for dynamics, per_skill in (("skill", 1), ("single_step", 10)):
        p = rl.preset(f"model.dynamics={dynamics}", "rl.planning_horizon=4",
                      "rl.actor_objective=imagined")  # fmt: skip
        nets = single_nets(p)
        batch = rl.make_batch(p)
        with CountCalls(nets.model.world.dynamics) as c:
            loss, _ = actor_loss(nets, batch, p.rl, 0.5, gen(5))
        assert c.n == 3 * per_skill  # N - 1 imagined skill steps
        loss.backward()
        assert rl.reached(nets) == {"policy pi"}
        loss, _ = actor_loss(nets, batch, p.rl, 0.5, gen(5))
        ref = rl.reference_actor_loss(nets, batch, p.rl, 0.5, gen(5))  # world.next
        g_impl, g_ref = rl.policy_grad(nets, loss), rl.policy_grad(nets, ref)
        assert torch.allclose(g_impl, g_ref, rtol=1e-4, atol=1e-6)


# ------------------------------------------------------------------------------------------------
# Planning


def toy_world(h_len: int, z_dim: int = 3) -> WorldModel:
    """h in R^Z; one-step D(h, z) = h + z / H (so a skill step moves h by z)."""

    class StepD(nn.Module):
        def forward(self, h, z):
            return h + z / h_len

    return WorldModel(nn.Identity(), StepD(), nn.Identity(), nn.Identity(),  # type: ignore[arg-type]
                      steps_per_skill=h_len)  # fmt: skip


def test_planner_finds_the_optimum_through_the_single_step_model():
    """R(h_j, z_j) = -||h_j + z_j - g||^2 from h_0 = 0: the optimum is z_0 = g, z_1 = 0 only if
    the skill step moves h by z, i.e. applies the one-step D H times (once would give
    h_1 = g / H and z_1 = g (1 - 1/H))."""
    h_len, goal = 10, torch.tensor([0.5, -0.3, 0.2])
    world = toy_world(h_len)
    model = P.PlannerModel(
        next=world.next,
        reward=lambda h, z: -(h + z - goal).square().sum(-1),
        q_min=lambda h, z: torch.zeros(z.shape[:-1]),
        policy=lambda h: TanhNormal(torch.zeros(*h.shape[:-1], 3), torch.ones(*h.shape[:-1], 3)),
        skill_dim=3,
    )
    # the plan mean as the evaluation skill (the default draws an elite: test_planner.py)
    cfg = load_preset("maze", []).cem.model_copy(update={"eval_selection": "mean"})
    # the schedule's end (0.01): sigma may shrink to it under either std_schedule reading
    sched = P.PlanSchedule(horizon=2, std_bound=0.01)
    with CountCalls(world.dynamics) as c:
        skill, mean, _ = P.cem_plan(model, torch.zeros(3), None, sched, cfg, 0.99, gen(3),
                                    explore=False)  # fmt: skip
    assert torch.allclose(mean[0], goal, atol=0.06) and mean[1].abs().max() < 0.06, mean
    assert (skill - goal).abs().max() < 0.06
    # H * n calls per rollout: policy trajectories once + every CEM iteration.
    assert c.n == h_len * 2 * (1 + cfg.iterations)


@pytest.fixture(scope="module")
def single_model():
    p = load_preset("maze", ["debug"], [SINGLE])
    model = build_model(p)
    g = gen(2)
    with torch.no_grad():  # nonzero biases, LayerNorm affines; R and Q of order 1
        for name, prm in model.named_parameters():
            if "bias" in name or "ln_" in name:
                prm.add_(0.3 * torch.randn(prm.shape, generator=g))
        for c in (model.world.reward, model.world.critic):
            c.layers[-1].weight.mul_(100.0)
    h0 = model.encode(torch.tensor([12.0, 25.0, 0.4, -0.2])).detach()
    return p, model, h0


def _evaluate(fns, h0, n, s, pp, fused: bool):
    ev_cls = P._FusedEvaluator if fused else P._PlainEvaluator
    ev = ev_cls(fns.fused if fused else fns, h0, n, s, pp, 0.97)
    pi = ev.policy_rollouts(gen(5))
    actions = torch.rand(n, fns.skill_dim, s + pp, generator=gen(1)) * 2 - 1
    actions[:, :, s:] = pi
    return pi, ev.ret_pi.clone(), ev.returns(actions, gen(6))


def test_fused_evaluator_matches_plain_with_single_step(single_model):
    p, model, h0 = single_model
    fused = P.PlannerModel.from_model(model, model.prior)
    plain = P.PlannerModel.from_model(model, model.prior, fused=False)
    assert fused.fused is not None and fused.fused.steps_per_skill == p.model.skill_horizon
    with torch.no_grad():
        a = _evaluate(fused, h0, 3, 16, 4, True)
        with CountCalls(model.world.dynamics) as c:
            b = _evaluate(plain, h0, 3, 16, 4, False)
        assert c.n == 3 * p.model.skill_horizon * 2  # policy rollouts + one evaluation
        model.world.steps_per_skill = 1  # the same weights as a skill model: other returns
        try:
            skill = _evaluate(P.PlannerModel.from_model(model, model.prior, fused=False),
                              h0, 3, 16, 4, False)  # fmt: skip
        finally:
            model.world.steps_per_skill = p.model.skill_horizon
    for x, y, z in zip(a, b, skill, strict=True):
        assert torch.allclose(x, y, rtol=1e-5, atol=1e-5)
        assert (x - z).abs().max() > 1e-2
    sched = P.PlanSchedule(horizon=3, std_bound=0.3)
    pa = P.cem_plan(fused, h0, None, sched, p.cem, 0.97, gen(9), explore=True)
    pb = P.cem_plan(plain, h0, None, sched, p.cem, 0.97, gen(9), explore=True)
    assert torch.allclose(pa[0], pb[0], atol=1e-5) and torch.allclose(pa[1], pb[1], atol=1e-5)
    assert pa[0].shape == (p.model.skill_dim,) and pa[1].shape == (3, p.model.skill_dim)
    assert torch.isfinite(pa[2]["elite_returns"]).all()


@pytest.mark.parametrize("fused", [True, False])
def test_plan_without_policy_trajectories(single_model, fused):
    p, model, h0 = single_model
    cfg = p.cem.model_copy(update={"num_policy_trajs": 0})
    fns = P.PlannerModel.from_model(model, model.prior, fused=fused)
    skill, mean, stats = P.cem_plan(fns, h0, None, P.PlanSchedule(2, 0.3), cfg, 0.99, gen(),
                                    explore=True)  # fmt: skip
    assert skill.shape == (p.model.skill_dim,) and mean.shape == (2, p.model.skill_dim)
    assert torch.isfinite(skill).all() and torch.isfinite(stats["elite_returns"]).all()


# ------------------------------------------------------------------------------------------------
# Checkpoints


def test_checkpoint_dynamics_must_match():
    skill = rl.preset()
    single = rl.preset(SINGLE)
    with pytest.raises(CheckpointError, match=r"model\.dynamics: checkpoint 'skill' != preset "
                                              r"'single_step'"):  # fmt: skip
        RLLearner.from_pretrained(rl.pretrained_payload(skill), single)
    # A checkpoint written before the field existed was made with skill dynamics.
    old = rl.pretrained_payload(skill)
    del old["preset"]["model"]["dynamics"]
    RLLearner.from_pretrained(old, skill)
    with pytest.raises(CheckpointError, match=r"model\.dynamics"):
        RLLearner.from_pretrained(old, single)


def test_checkpoint_round_trip_same_plans_and_actions(tmp_path):
    p = rl.preset(SINGLE, "rl.planning_horizon=2", "cem.num_samples=16", "cem.num_elites=4",
                  "cem.num_policy_trajs=2")  # fmt: skip
    payload = rl.pretrained_payload(p)
    a = RLLearner.from_pretrained(payload, p)
    g = gen(0)
    for i in range(2):
        a.update(rl.make_batch(p, seed=i), g)
    path = save_checkpoint(tmp_path, {"kind": "train", "step": 2, "preset": preset_to_dict(p),
                                      "state": a.state_dict()})  # fmt: skip
    ckpt = load_checkpoint(path, kind="train")
    shell = {"kind": "pretrain", "path": ckpt["path"], "preset": ckpt["preset"],
             "state": {"model": ckpt["state"]["model"]}}  # fmt: skip
    b = RLLearner.from_pretrained(shell, p)
    b.load_state_dict(ckpt["state"])
    agents = [SkiMoAgent(x.model, x.policy, p, torch.device("cpu")) for x in (a, b)]
    rng = np.random.default_rng(1)
    for _ in range(3):
        obs = np.r_[rng.uniform(5, 35, 2), rng.normal(0, 1, 2)].astype(np.float32)
        outs = [
            ag.choose_skill(obs, env_step=10**6, schedule_step=10**6, prev_mean=None,
                            explore=False, generator=gen(4))
            for ag in agents
        ]  # fmt: skip
        assert outs[0][2]  # CEM planned (stats present)
        assert torch.equal(outs[0][0], outs[1][0]) and torch.equal(outs[0][1], outs[1][1])
        assert np.array_equal(agents[0].act(obs, outs[0][0]), agents[1].act(obs, outs[0][0]))
        imagined = agents[0].imagine(obs, outs[0][1])
        assert imagined.shape == (3, p.env.obs_dim) and np.isfinite(imagined).all()


def test_frozen_prior_copy_unchanged_by_the_variant():
    """p_frozen is the same for both variants: a copy of the pretrained E_psi and p."""
    p = rl.preset(SINGLE)
    model = build_model(p)
    frozen = FrozenPrior(copy.deepcopy(model.world.encoder), copy.deepcopy(model.prior))
    learner = RLLearner(model, frozen, p)
    assert learner.model.world.steps_per_skill == p.model.skill_horizon
    assert not any(q.requires_grad for q in learner.frozen.parameters())
