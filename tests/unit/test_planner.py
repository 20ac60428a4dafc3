"""CEM planning (Algorithm 2; algorithm.md §4): schedules, the refit, warm start, action
selection, determinism, purity, and the fused evaluator against the plain one."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from skimo_cli.engine import native
from skimo_cli.engine import planner as P
from skimo_cli.engine.distributions import TanhNormal
from skimo_cli.engine.world_model import build_model
from skimo_cli.presets import load_preset
from skimo_cli.presets.schema import CEMConfig

Z = 3
Z_STAR = torch.tensor([0.5, -0.3, 0.2])


def gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def cem_cfg(**update) -> CEMConfig:
    """Table 2 Maze CEM sizes (paper defaults), with overrides, validated."""
    base = load_preset("maze", []).cem.model_dump()
    return CEMConfig(**{**base, **update})


def analytic_model(z_star: torch.Tensor = Z_STAR) -> P.PlannerModel:
    """next(h, z) = h, R = -||z - z*||^2, Q = 0, pi = TanhNormal(0, 1): the optimum is z*."""
    return P.PlannerModel(
        next=lambda h, z: h,
        reward=lambda h, z: -(z - z_star).square().sum(-1),
        q_min=lambda h, z: torch.zeros(z.shape[:-1]),
        policy=lambda h: TanhNormal(torch.zeros(*h.shape[:-1], Z), torch.ones(*h.shape[:-1], Z)),
        skill_dim=Z,
    )


@pytest.fixture(scope="module")
def debug_model():
    preset = load_preset("maze", ["debug"])
    model = build_model(preset)
    g = gen(1)
    with torch.no_grad():  # non-trivial biases and LayerNorm affines (init: 0 and 1)
        for name, prm in model.named_parameters():
            if "bias" in name or "ln_" in name:
                prm.add_(0.3 * torch.randn(prm.shape, generator=g))
    h0 = model.encode(torch.tensor([12.0, 25.0, 0.4, -0.2])).detach()
    return preset, model, h0


# -- schedules (§4.1, §4.4g) ------------------------------------------------------------------


def test_linear_decay():
    assert P.linear_decay(0.5, 0.01, 100, 0) == 0.5
    assert P.linear_decay(0.5, 0.01, 100, 50) == pytest.approx(0.255)
    assert P.linear_decay(0.5, 0.01, 100, 100) == pytest.approx(0.01)
    assert P.linear_decay(0.5, 0.01, 100, 1000) == pytest.approx(0.01)
    assert P.linear_decay(1, 10, 100, -5) == 1
    with pytest.raises(ValueError):
        P.linear_decay(1, 2, 0, 1)


@pytest.mark.parametrize(
    ("overlays", "step", "horizon", "std"),
    [
        # Table 2 Maze: N = 10, both decays over 100,000 env steps.
        ([], 0, 1, 0.5),
        ([], 11_111, 1, 0.5 - 0.49 * 0.11111),  # 1 + 9 * 0.11111 = 1.99999 -> 1
        ([], 11_112, 2, 0.5 - 0.49 * 0.11112),
        ([], 50_000, 5, 0.255),  # 1 + 4.5
        ([], 100_000, 10, 0.01),
        ([], 250_000, 10, 0.01),  # beyond the end: clipped
        # Official overlay: Maze decays over 1,000,000 (§8 #4, #5).
        (["official"], 0, 1, 0.5),
        (["official"], 100_000, 1, 0.451),  # 1 + 0.9 -> 1
        (["official"], 500_000, 5, 0.255),
        (["official"], 1_000_000, 10, 0.01),
        (["official"], 2_000_000, 10, 0.01),
    ],
)
def test_planning_schedule_maze(overlays, step, horizon, std):
    preset = load_preset("maze", overlays)
    sched = P.planning_schedule(preset.cem, preset.rl, step)
    assert sched.horizon == horizon
    assert sched.std_bound == pytest.approx(std)


def test_planning_schedule_kitchen_and_calvin():
    kitchen = load_preset("kitchen", [])  # N = 3 over 25,000
    assert P.planning_schedule(kitchen.cem, kitchen.rl, 12_500) == P.PlanSchedule(2, 0.255)
    assert P.planning_schedule(kitchen.cem, kitchen.rl, 25_000).horizon == 3
    calvin = load_preset("calvin", [])  # N = 1: always 1
    assert {P.planning_schedule(calvin.cem, calvin.rl, t).horizon for t in (0, 10**4, 10**7)} == {1}


def test_std_bounds_by_schedule_kind():
    sched = P.PlanSchedule(horizon=3, std_bound=0.3)
    assert P.std_bounds(cem_cfg(std_schedule="upper_bound"), sched) == (0.01, 0.3)
    assert P.std_bounds(cem_cfg(std_schedule="lower_bound", std_clamp_max=2.0), sched) == (0.3, 2.0)


# -- the refit and the warm start (§4.3, §4.4c-g) --------------------------------------------


def test_cem_update_tiny_case_by_hand():
    # n = 1, Z = 2, C = 4 candidates; the top-2 are candidates 1 (G = 4) and 3 (G = 3).
    actions = torch.tensor([[[0.0, 1.0, 2.0, 3.0], [0.0, -1.0, -0.5, 0.5]]])
    returns = torch.tensor([1.0, 4.0, 2.0, 3.0])
    old = torch.tensor([[0.4, -0.8]])
    mean, std, idx, g_e, w = P.cem_update(
        actions, returns, old, num_elites=2, temperature=0.5, momentum=0.25, std_min=0.0, std_max=5
    )
    assert idx.tolist() == [1, 3] and g_e.tolist() == [4.0, 3.0]
    w1 = 1.0 / (1.0 + math.exp(-0.5))  # exp(0.5 * (4 - 4)) / (1 + exp(0.5 * (3 - 4)))
    assert w.tolist() == pytest.approx([w1, 1 - w1])
    mu = [w1 * 1.0 + (1 - w1) * 3.0, w1 * -1.0 + (1 - w1) * 0.5]
    sd = [
        math.sqrt(w1 * (1.0 - mu[0]) ** 2 + (1 - w1) * (3.0 - mu[0]) ** 2),
        math.sqrt(w1 * (-1.0 - mu[1]) ** 2 + (1 - w1) * (0.5 - mu[1]) ** 2),
    ]
    assert mean[0].tolist() == pytest.approx(
        [0.25 * 0.4 + 0.75 * mu[0], 0.25 * -0.8 + 0.75 * mu[1]]
    )
    assert std[0].tolist() == pytest.approx(sd)
    # The clamp of sigma (here both stds are above 0.3 and below 0.9 -> [0.3, 0.9] keeps them).
    _, clamped, *_ = P.cem_update(
        actions, returns, old, num_elites=2, temperature=0.5, momentum=0.25, std_min=0.9, std_max=1
    )
    assert clamped[0].tolist() == pytest.approx([max(0.9, min(1.0, v)) for v in sd])


def test_warm_start_shift():
    prev = torch.arange(12.0).view(4, 3)
    mean = P.warm_start_mean(prev, 4, 3, prev)
    assert torch.equal(mean[:3], prev[1:]) and torch.equal(mean[3], torch.zeros(3))
    assert torch.equal(P.warm_start_mean(prev, 5, 3, prev), torch.zeros(5, 3))  # n changed
    assert torch.equal(P.warm_start_mean(None, 4, 3, prev), torch.zeros(4, 3))
    assert torch.equal(P.warm_start_mean(prev[:1], 1, 3, prev), torch.zeros(1, 3))


def test_warm_start_reaches_the_plan_only_when_enabled():
    # One iteration with momentum 0.99: the returned mean is 0.99 mu^0 + 0.01 mu', so mu^0 shows.
    model, sched = analytic_model(), P.PlanSchedule(horizon=4, std_bound=0.5)
    prev = torch.full((4, Z), 0.8)
    prev[0] = -0.8
    kw = {"iterations": 1, "momentum": 0.99, "num_samples": 64, "num_elites": 8}
    _, warm, _ = P.cem_plan(
        model,
        torch.zeros(4),
        prev,
        sched,
        cem_cfg(warm_start=True, **kw),
        0.99,
        gen(),
        explore=True,
    )
    assert torch.allclose(warm[:3], torch.full((3, Z), 0.99 * 0.8), atol=0.011)
    assert warm[3].abs().max() <= 0.011
    for cfg, p in [
        (cem_cfg(warm_start=False, **kw), prev),
        (cem_cfg(warm_start=True, **kw), prev[:3]),
    ]:
        _, cold, _ = P.cem_plan(model, torch.zeros(4), p, sched, cfg, 0.99, gen(), explore=True)
        assert cold.abs().max() <= 0.011


# -- the plan on an analytic model ----------------------------------------------------------


@pytest.mark.parametrize("selection", ["gaussian", "elite"])
@pytest.mark.parametrize(
    ("schedule_kind", "init_std", "env_step"),
    [
        ("upper_bound", 1.0, 0),  # paper: sigma in [0.01, 0.5] at the start of the schedule
        ("lower_bound", 2.0, 10**6),  # official: sigma in [0.01, 2] at its end
    ],
)
def test_cem_finds_the_optimum(selection, schedule_kind, init_std, env_step):
    cfg = cem_cfg(
        action_selection=selection,
        eval_selection="mean" if selection == "gaussian" else "elite",
        std_schedule=schedule_kind,
        init_std=init_std,
    )
    preset = load_preset("maze", [])
    sched = dataclasses.replace(P.planning_schedule(cfg, preset.rl, env_step), horizon=3)
    lo, hi = P.std_bounds(cfg, sched)
    model = analytic_model()
    for explore in (False, True):
        skill, mean, stats = P.cem_plan(
            model, torch.zeros(4), None, sched, cfg, 0.99, gen(3), explore=explore
        )
        assert skill.shape == (Z,) and mean.shape == (3, Z)
        assert torch.allclose(mean, Z_STAR.expand(3, Z), atol=0.06), mean
        assert lo - 1e-6 <= stats["std_mean"] <= hi + 1e-6
        # mu_0 itself (eval, 'gaussian'); else one elite and / or sigma_0 noise (over 20 seeds
        # the error stayed below 0.025 and 0.18 respectively).
        tol = 0.06 if (selection == "gaussian" and not explore) else 0.35
        assert (skill - Z_STAR).abs().max() <= tol, (skill, stats["std_mean"])


def test_explore_false_adds_no_noise_and_elite_draw_is_an_elite():
    model, sched = analytic_model(), P.PlanSchedule(horizon=2, std_bound=0.5)
    cfg = cem_cfg(action_selection="gaussian", eval_selection="mean", iterations=3)
    skill, mean, _ = P.cem_plan(model, torch.zeros(4), None, sched, cfg, 0.99, gen(), explore=False)
    assert torch.equal(skill, mean[0].clamp(-cfg.clamp, cfg.clamp))
    noisy, mean2, _ = P.cem_plan(model, torch.zeros(4), None, sched, cfg, 0.99, gen(), explore=True)
    assert torch.equal(mean, mean2) and not torch.equal(noisy, skill)

    cfg = cem_cfg(action_selection="elite", iterations=3)
    skill, _, stats = P.cem_plan(
        model, torch.zeros(4), None, sched, cfg, 0.99, gen(), explore=False
    )
    firsts = stats["elite_actions"][:, 0]  # [k, Z]
    assert (firsts == skill).all(-1).any()  # exactly one elite's first skill
    noisy, _, stats = P.cem_plan(model, torch.zeros(4), None, sched, cfg, 0.99, gen(), explore=True)
    assert not (stats["elite_actions"][:, 0] == noisy).all(-1).any()


def test_eval_selection_decides_the_evaluation_skill_only():
    """Training follows action_selection; evaluation (explore=False) follows eval_selection."""
    model, sched = analytic_model(), P.PlanSchedule(horizon=2, std_bound=0.5)
    # the default: Gaussian in training (Algorithm 2 line 8), an elite in evaluation (official)
    cfg = cem_cfg(action_selection="gaussian", iterations=3)
    assert cfg.eval_selection == "elite"
    skill, mean, stats = P.cem_plan(
        model, torch.zeros(4), None, sched, cfg, 0.99, gen(), explore=False
    )
    assert (stats["elite_actions"][:, 0] == skill).all(-1).any()
    assert not torch.equal(skill, mean[0].clamp(-cfg.clamp, cfg.clamp))
    # the training draw is unchanged by eval_selection (same generator, same numbers)
    a, _, _ = P.cem_plan(model, torch.zeros(4), None, sched, cfg, 0.99, gen(), explore=True)
    cfg_mean = cem_cfg(action_selection="gaussian", eval_selection="mean", iterations=3)
    b, _, _ = P.cem_plan(model, torch.zeros(4), None, sched, cfg_mean, 0.99, gen(), explore=True)
    assert torch.equal(a, b)
    # 'mean' under the official training selection: mu_0 in evaluation
    cfg = cem_cfg(action_selection="elite", eval_selection="mean", iterations=3)
    skill, mean, _ = P.cem_plan(model, torch.zeros(4), None, sched, cfg, 0.99, gen(), explore=False)
    assert torch.equal(skill, mean[0].clamp(-cfg.clamp, cfg.clamp))


def test_stats_shapes_and_elite_count():
    cfg = cem_cfg(num_samples=40, num_policy_trajs=5, num_elites=7, iterations=2)
    model, sched = analytic_model(), P.PlanSchedule(horizon=4, std_bound=0.3)
    _, _, stats = P.cem_plan(model, torch.zeros(4), None, sched, cfg, 0.99, gen(), explore=True)
    assert stats["elite_actions"].shape == (7, 4, Z)
    assert stats["elite_returns"].shape == stats["elite_weights"].shape == (7,)
    assert torch.all(stats["elite_returns"][:-1] >= stats["elite_returns"][1:])
    assert stats["elite_weights"].sum() == pytest.approx(1.0)
    assert stats["return_max"] == stats["elite_returns"][0]
    for key in ("elite_return_mean", "return_max", "std_mean"):
        assert isinstance(stats[key], torch.Tensor) and stats[key].dim() == 0
    # The elite returns are the analytic returns of the elite sequences (Q = 0, R per step).
    disc = torch.tensor([0.99**j for j in range(4)])
    expect = -((stats["elite_actions"] - Z_STAR).square().sum(-1) * disc).sum(-1)
    assert torch.allclose(stats["elite_returns"], expect, atol=1e-5)


# -- determinism and purity -----------------------------------------------------------------


def _plan_all(model_fns, h0, cfg, seed, n=3):
    sched = P.PlanSchedule(horizon=n, std_bound=0.2)
    return P.cem_plan(model_fns, h0, None, sched, cfg, 0.99, gen(seed), explore=True)


def _assert_same_plan(a, b):
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    assert a[2].keys() == b[2].keys()
    for key in a[2]:
        assert torch.equal(a[2][key], b[2][key]), key


@pytest.mark.parametrize("fused", [True, False])
def test_same_generator_same_plan_bitwise(debug_model, fused):
    preset, model, h0 = debug_model
    fns = P.PlannerModel.from_model(model, model.prior, fused=fused)
    assert (fns.fused is not None) == fused
    cfg = preset.cem
    torch.manual_seed(0)
    first = _plan_all(fns, h0, cfg, seed=7)
    torch.manual_seed(123)  # the global RNG plays no part
    torch.rand(5)
    _assert_same_plan(first, _plan_all(fns, h0, cfg, seed=7))
    other = _plan_all(fns, h0, cfg, seed=8)
    assert not torch.equal(first[1], other[1])


def test_planner_is_pure_no_parameter_change_no_backward(debug_model, monkeypatch):
    preset, model, h0 = debug_model
    before = {k: v.clone() for k, v in model.state_dict().items()}

    def no_backward(*args, **kwargs):
        raise AssertionError("the planner called backward")

    monkeypatch.setattr(torch.autograd, "backward", no_backward)
    monkeypatch.setattr(torch.Tensor, "backward", no_backward)
    h0_grad = h0.clone().requires_grad_(True)  # even a grad-requiring input gives no graph
    for fused in (True, False):
        for selection in ("gaussian", "elite"):
            cfg = preset.cem.model_copy(update={"action_selection": selection})
            fns = P.PlannerModel.from_model(model, model.prior, fused=fused)
            skill, mean, stats = _plan_all(fns, h0_grad, cfg, seed=1)
            outs = [skill, mean, *stats.values()]
            assert not any(t.requires_grad for t in outs)
    after = model.state_dict()
    assert before.keys() == after.keys()
    assert all(torch.equal(before[k], after[k]) for k in before)
    assert all(p.grad is None for p in model.parameters())


# -- the fused evaluator equals the plain one --------------------------------------------------


@pytest.mark.parametrize("use_native", [True, False])
@pytest.mark.parametrize(("name", "overlays"), [("maze", ["debug"]), ("kitchen", ["debug"])])
def test_fused_evaluator_matches_plain(name, overlays, use_native, monkeypatch):
    # with the native ELU / LayerNorm-tanh kernels (engine/native.py) and with PyTorch's ops
    if use_native and native.library() is None:
        pytest.skip(f"native kernels unavailable: {native.status()}")
    if not use_native:
        monkeypatch.setattr(native, "_lib", None)
        monkeypatch.setattr(native, "_status", "off (this test)")
    preset = load_preset(name, overlays)
    model = build_model(preset)
    g = gen(2)
    with torch.no_grad():
        for pname, prm in model.named_parameters():
            if "bias" in pname or "ln_" in pname:
                prm.add_(0.3 * torch.randn(prm.shape, generator=g))
    h0 = model.encode(torch.randn(preset.env.obs_dim, generator=g)).detach()
    fused = P.PlannerModel.from_model(model, model.prior)
    plain = P.PlannerModel.from_model(model, model.prior, fused=False)
    assert fused.fused is not None and plain.fused is None
    n, s, p = 4, 24, 5
    with torch.no_grad():
        ev_f = P._FusedEvaluator(fused.fused, h0, n, s, p, 0.97)
        ev_p = P._PlainEvaluator(plain, h0, n, s, p, 0.97)
        pi_f, pi_p = ev_f.policy_rollouts(gen(5)), ev_p.policy_rollouts(gen(5))
        assert pi_f.shape == (n, model.skill_dim, p)
        assert torch.allclose(pi_f, pi_p, atol=1e-5)
        assert torch.allclose(ev_f.ret_pi, ev_p.ret_pi, atol=1e-5)
        actions = torch.rand(n, model.skill_dim, s + p, generator=g) * 2 - 1
        actions[:, :, s:] = pi_p
        g_f, g_p = ev_f.returns(actions, gen(6)), ev_p.returns(actions, gen(6))
    assert torch.allclose(g_f, g_p, rtol=1e-5, atol=1e-5)
    # Whole plans agree too (same draws, same elites up to float rounding).
    sched = P.PlanSchedule(horizon=n, std_bound=0.3)
    a = P.cem_plan(fused, h0, None, sched, preset.cem, 0.97, gen(9), explore=True)
    b = P.cem_plan(plain, h0, None, sched, preset.cem, 0.97, gen(9), explore=True)
    assert torch.allclose(a[0], b[0], atol=1e-5) and torch.allclose(a[1], b[1], atol=1e-5)


def test_reused_evaluator_leaks_nothing_between_plans():
    """The fused evaluator (its buffers) is kept between plans: a plan must not depend on the
    plans before it (other h_0, other horizon) -- each equals the plan of a fresh model."""
    preset = load_preset("maze", ["debug"])
    model = build_model(preset)
    h_a = model.encode(torch.tensor([5.0, 5.0, 0.0, 0.0])).detach()
    h_b = model.encode(torch.tensor([12.0, 20.0, 1.0, -1.0])).detach()
    fns = P.PlannerModel.from_model(model, model.prior)
    first = _plan_all(fns, h_a, preset.cem, seed=4)
    kept = fns.fused.cache["evaluator"][1]
    other = _plan_all(fns, h_b, preset.cem, seed=5)
    assert fns.fused.cache["evaluator"][1] is kept  # same sizes: reused
    _plan_all(fns, h_b, preset.cem, seed=6, n=2)  # another horizon: a new evaluator
    _assert_same_plan(_plan_all(fns, h_a, preset.cem, seed=4), first)
    fresh = P.PlannerModel.from_model(model, model.prior)
    _assert_same_plan(_plan_all(fresh, h_b, preset.cem, seed=5), other)


def test_packed_weights_follow_parameter_updates():
    """The fused evaluator's packed weights are cached between plans; an optimiser step or a
    state-dict load must be seen by the next plan (as a fresh PlannerModel sees it)."""
    preset = load_preset("maze", ["debug"])
    model = build_model(preset)
    h0 = model.encode(torch.tensor([5.0, 5.0, 0.0, 0.0])).detach()
    fns = P.PlannerModel.from_model(model, model.prior)
    a = _plan_all(fns, h0, preset.cem, seed=1)
    packed = fns.fused.cache["packed"]["packed"]
    _assert_same_plan(_plan_all(fns, h0, preset.cem, seed=1), a)
    assert fns.fused.cache["packed"]["packed"] is packed  # unchanged parameters: reused

    original = {k: v.clone() for k, v in model.state_dict().items()}
    # the learners' optimiser: fused Adam updates in place *without* bumping version counters
    opt = torch.optim.Adam(model.parameters(), lr=0.05, fused=True)
    loss = sum((prm * torch.randn(prm.shape, generator=gen(3))).sum() for prm in model.parameters())
    loss.backward()
    opt.step()
    b = _plan_all(fns, h0, preset.cem, seed=1)
    assert fns.fused.cache["packed"]["packed"] is not packed
    _assert_same_plan(
        b, _plan_all(P.PlannerModel.from_model(model, model.prior), h0, preset.cem, 1)
    )
    assert not torch.equal(a[2]["elite_returns"], b[2]["elite_returns"])

    model.load_state_dict(original)  # back to the first weights (copy_ into the parameters)
    _assert_same_plan(_plan_all(fns, h0, preset.cem, seed=1), a)


@pytest.mark.parametrize("fused", [True, False])
@pytest.mark.parametrize("n", [1, 3])
def test_no_policy_trajectories(debug_model, fused, n):
    preset, model, h0 = debug_model
    cfg = preset.cem.model_copy(update={"num_policy_trajs": 0})
    fns = P.PlannerModel.from_model(model, model.prior, fused=fused)
    skill, mean, stats = _plan_all(fns, h0, cfg, seed=0, n=n)
    assert skill.shape == (model.skill_dim,) and mean.shape == (n, model.skill_dim)
    assert torch.isfinite(skill).all() and skill.abs().max() <= cfg.clamp
    assert stats["elite_actions"].shape == (cfg.num_elites, n, model.skill_dim)


def test_from_model_falls_back_to_plain_for_silu():
    preset = load_preset("maze", ["debug"])
    preset = preset.model_copy(
        update={"model": preset.model.model_copy(update={"activation": "silu"})}
    )
    model = build_model(preset)
    fns = P.PlannerModel.from_model(model, model.prior)
    assert fns.fused is None
    h0 = model.encode(torch.tensor([5.0, 5.0, 0.0, 0.0])).detach()
    skill, _, _ = _plan_all(fns, h0, preset.cem, seed=0)
    assert torch.isfinite(skill).all()


@pytest.mark.parametrize("fused", [True, False])
def test_policy_only_planning_picks_the_best_policy_sequence(debug_model, fused):
    """cem.num_samples 0: the candidates are the N_pi policy sequences; with one elite and
    'elite' selection the evaluation skill is the first skill of the sequence of highest G,
    recomputed here through the plain callables from the same generator state."""
    preset, model, h0 = debug_model
    cfg = preset.cem.model_copy(
        update={
            "num_samples": 0,
            "num_policy_trajs": 7,
            "num_elites": 1,
            "action_selection": "elite",
            "eval_selection": "elite",
        }  # fmt: skip
    )
    fns = P.PlannerModel.from_model(model, model.prior, fused=fused)
    sched = P.PlanSchedule(horizon=2, std_bound=0.5)
    skill, mean, stats = P.cem_plan(fns, h0, None, sched, cfg, 0.99, gen(3), explore=False)
    plain = P.PlannerModel.from_model(model, model.prior, fused=False)
    ev = P._PlainEvaluator(plain, h0, 2, 0, 7, 0.99)
    g = gen(3)
    seqs = ev.policy_rollouts(g)  # [n, Z, 7]
    best = int(ev.returns(seqs, g).argmax())
    assert torch.allclose(skill, seqs[0, :, best].clamp(-cfg.clamp, cfg.clamp))
    assert torch.allclose(mean, (1 - cfg.momentum) * seqs[:, :, best])  # mu^0 = 0, momentum
    with pytest.raises(ValueError, match="nothing to plan over"):
        CEMConfig(**{**cfg.model_dump(), "num_policy_trajs": 0})


def test_skimo_fused_0_plans_through_the_modules_and_matches(debug_model, monkeypatch):
    """SKIMO_FUSED=0 (the end-to-end A/B switch of issue 28): no fused evaluator, same plan."""
    preset, model, h0 = debug_model
    fused = P.PlannerModel.from_model(model, model.prior)
    assert fused.fused is not None
    monkeypatch.setenv("SKIMO_FUSED", "0")
    plain = P.PlannerModel.from_model(model, model.prior)
    assert plain.fused is None
    a, b = _plan_all(fused, h0, preset.cem, seed=4), _plan_all(plain, h0, preset.cem, seed=4)
    assert torch.allclose(a[0], b[0], atol=1e-4) and torch.allclose(a[1], b[1], atol=1e-4)
