"""Networks, distributions and the model bag of the engine (algorithm.md §1)."""

from __future__ import annotations

import copy
import math

import pytest
import torch
import torch.nn.functional as F

from skimo_cli.engine import nets
from skimo_cli.engine.distributions import (
    ATANH_CLAMP,
    TanhNormal,
    analytic_kl,
    gaussian_head,
    kl_from_moments,
    mc_kl,
    round_trip,
    sample_moments,
    standard_tanh_normal,
)
from skimo_cli.engine.nets import MLP, Critic
from skimo_cli.engine.skills import SkillEncoderLSTM, SkillEncoderMLP
from skimo_cli.engine.world_model import SkiMoModel, build_model, soft_update_
from skimo_cli.presets import load_preset

PRESETS = ("maze", "kitchen", "misaligned_kitchen", "calvin")


def gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def linear_layers(mlp: MLP) -> list[tuple[torch.Tensor, torch.Tensor]]:
    return [(layer.weight, layer.bias) for layer in mlp.layers]


# -- MLP -------------------------------------------------------------------------------------


def test_mlp_layers_init_and_no_output_activation() -> None:
    mlp = MLP(7, 3, 16, 5, "elu", generator=gen())
    dims = [(w.shape[0], w.shape[1]) for w, _ in linear_layers(mlp)]
    assert dims == [(7, 16), (16, 16), (16, 16), (16, 16), (16, 3)]
    for w, b in linear_layers(mlp):
        assert torch.count_nonzero(b) == 0
        small = min(w.shape)  # semi-orthogonal: the smaller Gram matrix is the identity
        gram = w.T @ w if w.shape[0] >= w.shape[1] else w @ w.T
        torch.testing.assert_close(gram, torch.eye(small), atol=1e-5, rtol=0)
    # Reference forward with F.elu between layers and none after the last.
    x = torch.randn(11, 7, generator=gen(1)) * 3
    ref = x
    for i, (w, b) in enumerate(linear_layers(mlp)):
        ref = ref @ w + b
        if i < 4:
            ref = F.elu(ref)
    torch.testing.assert_close(mlp(x), ref, atol=1e-5, rtol=1e-5)
    assert (mlp(x) < 0).any()  # no output activation clamps the sign


@pytest.fixture
def small_chunks(monkeypatch: pytest.MonkeyPatch) -> None:
    """Chunks of 256 rows, so that the tests below run the fused MLP over many chunks."""
    monkeypatch.setattr(nets, "CHUNK_ELEMS", 1)


@pytest.mark.parametrize("act", ["elu", "relu", "tanh"])
def test_fused_mlp_gradients_match_autograd_over_many_chunks(act: str, small_chunks: None) -> None:
    g = gen(2)
    mlp = MLP(6, 5, 9, 4, act, generator=g).double()
    x = torch.randn(3000, 6, generator=g, dtype=torch.float64, requires_grad=True)
    upstream = torch.randn(3000, 5, generator=g, dtype=torch.float64)
    params = list(mlp.parameters())

    def grads(fn):
        out = fn(x)
        gs = torch.autograd.grad((out * upstream).sum(), [x, *params])
        return out.detach(), gs

    assert nets._chunk_rows(x, [9]) == 256  # 12 chunks
    out_f, g_f = grads(mlp)
    out_p, g_p = grads(mlp._plain)
    torch.testing.assert_close(out_f, out_p, atol=1e-12, rtol=1e-10)
    for a, b in zip(g_f, g_p, strict=True):
        torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-8)


@pytest.mark.parametrize("act", ["elu", "relu", "tanh"])
@pytest.mark.parametrize("rows", [40, 1500])  # the small-M path; one staged chunk
def test_fused_mlp_single_chunk_paths_match_autograd(act: str, rows: int) -> None:
    g = gen(5)
    mlp = MLP(6 + 2, 5, 64, 4, act, generator=g).double()
    x = torch.randn(rows // 10, 10, 6, generator=g, dtype=torch.float64, requires_grad=True)
    extra = torch.randn(rows // 10, 2, generator=g, dtype=torch.float64, requires_grad=True)
    up = torch.randn(rows // 10, 10, 5, generator=g, dtype=torch.float64)
    assert (rows * 64 <= nets.LEAN_ELEMS) == (rows == 40)
    assert rows <= nets._chunk_rows(x, [64])  # one chunk either way
    wrt = [x, extra, *mlp.parameters()]
    flat = torch.cat([x, extra[:, None].expand(-1, 10, 2)], -1)
    for out, ref in (
        (mlp(flat), mlp._plain(flat)),
        (mlp.forward_grouped(x, extra), mlp._plain(flat)),  # per-group first-layer bias
    ):
        torch.testing.assert_close(out, ref, atol=1e-12, rtol=1e-10)
        g_out = torch.autograd.grad((out * up).sum(), wrt)
        g_ref = torch.autograd.grad((ref * up).sum(), wrt)
        for a, b in zip(g_out, g_ref, strict=True):
            torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-8)


@pytest.mark.parametrize("rows", [40, 3000])  # the small-M path; many staged chunks
@pytest.mark.parametrize("grouped", [False, True])
def test_fused_mlp_with_frozen_parameters_skips_their_gradients(
    rows: int, grouped: bool, small_chunks: None
) -> None:
    """Parameters without grad (the actor's detached-parameter call through D): the input
    gradient still equals autograd's, and the backward runs no weight-gradient GEMM."""
    from torch.utils._python_dispatch import TorchDispatchMode

    class CountMM(TorchDispatchMode):
        calls = 0

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            if func.overloadpacket in (torch.ops.aten.mm, torch.ops.aten.addmm_):
                self.calls += 1
            return func(*args, **(kwargs or {}))

    g = gen(6)
    mlp = MLP(6 + 2, 5, 9, 4, "elu", generator=g).double()
    x = torch.randn(rows // 10, 10, 6, generator=g, dtype=torch.float64, requires_grad=True)
    extra = torch.randn(rows // 10, 2, generator=g, dtype=torch.float64)
    up = torch.randn(rows // 10, 10, 5, generator=g, dtype=torch.float64)
    flat = torch.cat([x, extra[:, None].expand(-1, 10, 2)], -1)

    def input_grad(fn) -> tuple[torch.Tensor, int]:
        out = fn()
        counter = CountMM()
        with counter:
            (gx,) = torch.autograd.grad((out * up).sum(), [x])
        return gx, counter.calls

    fused = (lambda: mlp.forward_grouped(x, extra)) if grouped else (lambda: mlp(flat))
    mlp.requires_grad_(False)
    gx_ref, _ = input_grad(lambda: mlp._plain(flat))
    gx, mm_frozen = input_grad(fused)
    torch.testing.assert_close(gx, gx_ref, atol=1e-10, rtol=1e-8)
    mlp.requires_grad_(True)
    gx_trained, mm_trained = input_grad(fused)
    torch.testing.assert_close(gx_trained, gx_ref, atol=1e-10, rtol=1e-8)
    chunks = len(range(0, rows, 256))  # 256-row chunks (small_chunks); 40 rows: the lean path
    assert mm_trained - mm_frozen == 4 * chunks  # one dW GEMM per layer and chunk


@pytest.mark.parametrize("rows", [40, 3000])  # the small-M path; many staged chunks
@pytest.mark.parametrize("act", ["elu", "relu"])
def test_fused_mlp_float32_with_the_native_kernels_matches_float64(
    rows: int, act: str, small_chunks: None
) -> None:
    """float32 runs the native kernels (ELU in place, its backward from the output) where the
    float64 tests above run PyTorch ops: forward and gradients against float64 autograd."""
    g = gen(9)
    mlp = MLP(6, 5, 32, 4, act, generator=g)
    with torch.no_grad():
        for layer in mlp.layers:
            layer.bias.normal_(0.0, 0.5, generator=g)
    x = torch.randn(rows, 6, generator=g, requires_grad=True)
    up = torch.randn(rows, 5, generator=g)
    out = mlp(x)
    grads = torch.autograd.grad((out * up).sum(), [x, *mlp.parameters()])
    ref_mlp = copy.deepcopy(mlp).double()
    x64 = x.detach().double().requires_grad_(True)
    ref = ref_mlp._plain(x64)
    ref_grads = torch.autograd.grad((ref * up.double()).sum(), [x64, *ref_mlp.parameters()])
    torch.testing.assert_close(out.double(), ref, atol=2e-6, rtol=1e-5)
    # atol: a float32 pre-activation within rounding of 0 can fall on the other side of ReLU's
    # kink than in float64, moving one row's share of a weight gradient (6e-5 seen on an AVX2
    # host, where MKL also orders the 3,000-row sums differently); a wrong kernel is off by O(1)
    for a, b in zip(grads, ref_grads, strict=True):
        torch.testing.assert_close(a.double(), b, atol=2e-4, rtol=1e-4)


def test_fused_mlp_gradcheck_small() -> None:
    g = gen(3)
    mlp = MLP(3, 2, 4, 3, "elu", generator=g).double()
    x = torch.randn(5, 3, generator=g, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda inp, *ps: mlp(inp), (x, *mlp.parameters()))


def test_forward_grouped_equals_concatenation(small_chunks: None) -> None:
    g = gen(4)
    mlp = MLP(8 + 3, 4, 16, 5, "elu", generator=g).double()
    x = torch.randn(700, 10, 8, generator=g, dtype=torch.float64, requires_grad=True)
    extra = torch.randn(700, 3, generator=g, dtype=torch.float64, requires_grad=True)
    up = torch.randn(700, 10, 4, generator=g, dtype=torch.float64)
    ref = mlp(torch.cat([x, extra[:, None].expand(700, 10, 3)], -1))
    out = mlp.forward_grouped(x, extra)
    torch.testing.assert_close(out, ref, atol=1e-12, rtol=1e-10)
    wrt = [x, extra, *mlp.parameters()]
    g_ref = torch.autograd.grad((ref * up).sum(), wrt)
    g_out = torch.autograd.grad((out * up).sum(), wrt)
    for a, b in zip(g_out, g_ref, strict=True):
        torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-8)


# -- Critic ----------------------------------------------------------------------------------


def test_critic_heads_match_a_per_head_reference_and_init() -> None:
    critic = Critic(12, 16, 5, 2, "elu", generator=gen(5))
    x = torch.randn(3, 7, 12, generator=gen(6))
    out = critic(x)
    assert out.shape == (2, 3, 7)
    # First layer: PyTorch default init U(+-1/sqrt(in)); last layer orthogonal gain 0.01.
    bound = 1 / math.sqrt(12)
    assert critic.first.weight.abs().max() <= bound and critic.first.weight.std() > bound / 3
    last = critic.layers[-1].weight  # [E, u, 1]
    torch.testing.assert_close(
        last.square().sum(dim=(1, 2)), torch.full((2,), 1e-4), rtol=1e-4, atol=0
    )
    assert len(critic.layers) + 1 == 5
    for e in range(2):  # each head by hand: Linear -> LayerNorm -> Tanh -> MLP(ELU)
        h = x @ critic.first.weight[e] + critic.first.bias[e, 0]
        h = F.layer_norm(h, (16,), critic.ln_weight[e, 0], critic.ln_bias[e, 0]).tanh()
        for i, layer in enumerate(critic.layers):
            h = h @ layer.weight[e] + layer.bias[e, 0]
            if i < len(critic.layers) - 1:
                h = F.elu(h)
        torch.testing.assert_close(out[e], h.squeeze(-1), atol=1e-5, rtol=1e-5)
    # Independent heads: changing head 1 leaves head 0 alone.
    with torch.no_grad():
        critic.layers[0].weight[1].add_(1.0)
    out2 = critic(x)
    torch.testing.assert_close(out2[0], out[0])
    assert not torch.allclose(out2[1], out[1])


@pytest.mark.parametrize(("native_on", "hidden"), [(True, 32), (False, 32), (True, 20)])
@pytest.mark.parametrize("frozen", [False, True])
def test_critic_input_block_forward_and_gradients_match_autograd(
    native_on: bool, hidden: int, frozen: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The fused input block (one native pass, or its PyTorch formulas) against autograd
    through matmul -> layer_norm -> affine -> tanh, in float32 against a float64 reference
    (the kernel takes u = 32; u = 20, not a multiple of 16, takes the PyTorch formulas with the
    kernels on); ``frozen``: parameters without grad (the actor's detached call), only the
    input gradient. The hidden layers' bias + ELU kernel runs in the same forward."""
    from skimo_cli.engine import native

    if not native_on:
        monkeypatch.setenv("SKIMO_NATIVE", "0")
    native.reset()
    try:
        critic = Critic(12, hidden, 4, 2, "elu", generator=gen(7))
        with torch.no_grad():  # non-trivial LayerNorm parameters
            critic.ln_weight.normal_(1.0, 0.3, generator=gen(8))
            critic.ln_bias.normal_(0.0, 0.3, generator=gen(9))
            critic.first.bias.normal_(0.0, 0.5, generator=gen(10))
        critic.requires_grad_(not frozen)
        x = torch.randn(300, 12, generator=gen(11), requires_grad=True)
        up = torch.randn(2, 300, generator=gen(12))
        wrt = [x] + ([] if frozen else list(critic.parameters()))
        out = critic(x)
        grads = torch.autograd.grad((out * up).sum(), wrt)
        ref_critic = copy.deepcopy(critic).double()
        x64 = x.detach().double().requires_grad_(True)
        ref = ref_critic._plain(x64)
        wrt64 = [x64] + ([] if frozen else list(ref_critic.parameters()))
        ref_grads = torch.autograd.grad((ref * up.double()).sum(), wrt64)
        if native_on and not native.status().startswith("on"):
            pytest.skip(f"native kernels unavailable: {native.status()}")
        torch.testing.assert_close(out.double(), ref, atol=2e-6, rtol=1e-5)
        for a, b in zip(grads, ref_grads, strict=True):
            torch.testing.assert_close(a.double(), b, atol=2e-5, rtol=1e-4)
        # float64 runs the PyTorch formulas: equal to autograd to float64 rounding
        out64 = ref_critic(x64)
        torch.testing.assert_close(out64, ref, atol=1e-12, rtol=1e-10)
        g64 = torch.autograd.grad((out64 * up.double()).sum(), wrt64)
        for a, b in zip(g64, ref_grads, strict=True):
            torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-8)
    finally:
        native.reset()


# -- distributions ---------------------------------------------------------------------------


def test_tanh_normal_log_prob_matches_numerical_density() -> None:
    # Reference density of y = tanh(x): d/dy P(Y <= y) = d/dy Phi((atanh y - mu)/sigma),
    # by central differences in float64.
    mu, sigma = (
        torch.tensor([0.3, -1.2], dtype=torch.float64),
        torch.tensor([0.7, 1.6], dtype=torch.float64),
    )
    dist = TanhNormal(mu, sigma)
    y = torch.tensor([[-0.9, 0.5], [0.1, -0.99], [0.95, 0.0]], dtype=torch.float64)

    def cdf(v: torch.Tensor) -> torch.Tensor:
        return 0.5 * (1 + torch.erf((torch.atanh(v) - mu) / (sigma * math.sqrt(2))))

    eps = 1e-6
    dens = (cdf(y + eps) - cdf(y - eps)) / (2 * eps)
    torch.testing.assert_close(dist.log_prob(y), dens.log().sum(-1), atol=1e-6, rtol=1e-6)
    # Clamp: |y| = 1 is finite (inverted through atanh(0.99999997)).
    assert torch.isfinite(dist.log_prob(torch.ones(1, 2, dtype=torch.float64))).all()
    torch.testing.assert_close(dist.mode, torch.tanh(mu))


def test_gaussian_head_parameterisation() -> None:
    raw = torch.tensor([[100.0, -3.0, 0.0, 50.0, -50.0, 0.5]])
    d = gaussian_head(raw, 5.0, -10.0, 2.0)
    torch.testing.assert_close(d.loc, 5 * torch.tanh(raw[:, :3] / 5))
    assert d.loc.abs().max() <= 5.0 and d.loc[0, 1] == pytest.approx(5 * math.tanh(-0.6))
    torch.testing.assert_close(
        d.scale,
        torch.tensor([[math.exp(2.0) + 1e-4, math.exp(-10.0) + 1e-4, math.exp(0.5) + 1e-4]]),
    )


def test_rsample_is_reproducible_with_a_generator() -> None:
    d = TanhNormal(torch.zeros(4, 3), torch.ones(4, 3))
    a, b = d.rsample(gen(7), (2,)), d.rsample(gen(7), (2,))
    assert a.shape == (2, 4, 3) and torch.equal(a, b)
    assert not torch.equal(a, d.rsample(gen(8), (2,)))


def test_mc_kl_approaches_the_analytic_gaussian_kl() -> None:
    g = gen(9)
    p = TanhNormal(torch.tensor([[0.5, -0.3, 1.0]]), torch.tensor([[0.4, 1.2, 0.8]]))
    q = TanhNormal(torch.tensor([[0.0, 0.2, -0.5]]), torch.tensor([[1.0, 0.7, 1.5]]))
    exact = analytic_kl(p, q)
    est = mc_kl(p, q, 200_000, g)
    torch.testing.assert_close(est, exact, rtol=0.02, atol=0.005)
    torch.testing.assert_close(mc_kl(p, q, 10, g, analytic=True), exact)
    assert mc_kl(p, q, 10, g, max_divergence=0.1).item() == pytest.approx(0.1)


def test_moment_kl_equals_log_prob_difference_with_clamping(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The moment form = mean_k [p.log_prob(y_k) - q.log_prob(y_k)], values and gradients,
    including saturated samples (|x| beyond atanh(0.99999997))."""
    g = gen(10)
    loc = torch.tensor([[4.0, -0.5, 0.2], [1.0, 2.5, -3.0]], requires_grad=True)
    scale = torch.tensor([[3.0, 0.1, 7.0], [0.5, 2.0, 6.0]], requires_grad=True)
    q_loc = torch.tensor([[0.3, -0.1, 1.0], [0.0, 0.0, 0.0]], requires_grad=True)
    q_scale = torch.tensor([[1.5, 0.4, 2.0], [1.0, 1.0, 1.0]], requires_grad=True)
    noise = torch.randn(4000, 2, 3, generator=g)
    p, q = TanhNormal(loc, scale), TanhNormal(q_loc, q_scale)
    import skimo_cli.engine.distributions as dist_mod

    monkeypatch.setattr(dist_mod, "_CHUNK_ELEMS", 600)  # 100 slabs of 100 samples

    y = torch.tanh(loc + scale * noise)
    assert (y.abs() > ATANH_CLAMP).any()  # some samples saturate
    ref = (p.log_prob(y) - q.log_prob(y)).mean(0)
    out = kl_from_moments(sample_moments(p, noise), p, q)
    torch.testing.assert_close(out, ref, rtol=1e-4, atol=1e-4)
    wrt = [loc, scale, q_loc, q_scale]
    g_ref = torch.autograd.grad(ref.sum(), wrt)
    g_out = torch.autograd.grad(out.sum(), wrt)
    for a, b in zip(g_out, g_ref, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-3, atol=1e-3)
    # Sanity of the round trip itself: identity where nothing saturates.
    x = torch.tensor([0.0, 1.0, -3.0, 20.0])
    assert round_trip(x)[3] < 9.5 and torch.allclose(round_trip(x)[:3], x[:3], atol=1e-5)


def test_moment_fast_path_equals_the_masked_path(monkeypatch: pytest.MonkeyPatch) -> None:
    """Without saturation the clamp/mask passes are skipped; the numbers must not change."""
    import skimo_cli.engine.distributions as dist_mod

    g = gen(15)
    loc = (torch.randn(6, 4, generator=g) * 0.5).requires_grad_()
    scale = (torch.rand(6, 4, generator=g) * 0.5 + 0.1).requires_grad_()
    noise = torch.randn(50, 6, 4, generator=g)
    q = TanhNormal(torch.zeros(6, 4), torch.ones(6, 4))

    def run():
        p = TanhNormal(loc, scale)
        kl = kl_from_moments(sample_moments(p, noise), p, q)
        return kl, torch.autograd.grad(kl.sum(), [loc, scale])

    fast = run()
    monkeypatch.setattr(dist_mod, "_SAFE_ABS_X", -1.0)  # force the masked path
    slow = run()
    assert torch.equal(fast[0], slow[0])
    for a, b in zip(fast[1], slow[1], strict=True):
        assert torch.equal(a, b)
    y = torch.tanh(loc + scale * noise)  # and both equal the literal estimate
    ref = (TanhNormal(loc, scale).log_prob(y) - q.log_prob(y)).mean(0)
    torch.testing.assert_close(fast[0], ref, rtol=1e-4, atol=1e-5)


def test_standard_tanh_normal() -> None:
    d = standard_tanh_normal(torch.empty(2, 5))
    assert torch.equal(d.loc, torch.zeros(2, 5)) and torch.equal(d.scale, torch.ones(2, 5))


# -- the model bag ---------------------------------------------------------------------------


@pytest.mark.parametrize("name", PRESETS)
def test_shapes_of_every_network(name: str) -> None:
    preset = load_preset(name)
    m = preset.model
    model = build_model(preset)
    b, obs_dim, act_dim = 3, preset.env.obs_dim, preset.env.action_dim
    dh, z_dim, h_len = m.state_embed_dim, m.skill_dim, m.skill_horizon
    s = torch.randn(b, 2, obs_dim)
    h = model.encode(s)
    assert h.shape == (b, 2, dh)
    assert model.encode_target(s).shape == (b, 2, dh)
    e = model.encode_ll(torch.randn(b, h_len, obs_dim))
    assert e.shape == (b, h_len, dh)
    z = torch.rand(b, z_dim) * 2 - 1
    h0 = h[:, 0]
    assert model.world.next(h0, z).shape == (b, dh)
    assert model.world.predict_reward(h0, z).shape == (b,)
    assert model.world.Q(h0, z).shape == (2, b)
    mean, std = model.decode(h0)
    assert mean.shape == std.shape == (b, obs_dim)
    assert ((std > 0.1) & (std < 1.5)).all()
    prior = model.skill_prior(h0)
    assert prior.loc.shape == prior.scale.shape == (b, z_dim)
    post = model.skill_posterior(torch.rand(b, h_len, act_dim) * 2 - 1, e)
    assert post.loc.shape == (b, z_dim)
    a = model.ll_act(e[:, 0], z)
    assert a.shape == (b, act_dim) and (a.abs() < 1).all()
    assert model.ll_policy.forward_skills(e, z).mode.shape == (b, h_len, act_dim)
    # Layer counts from the preset: E/E^L state_encoder_layers, O obs_decoder_layers, others 5.
    assert len(model.world.encoder.mlp.layers) == m.state_encoder_layers == 5
    assert len(model.ll_encoder.mlp.layers) == 5
    assert len(model.decoder.mlp.layers) == m.obs_decoder_layers == 5
    for mlp in (model.world.dynamics.mlp, model.prior.mlp, model.ll_policy.mlp):
        assert len(mlp.layers) == m.num_layers
        assert mlp.layers[1].weight.shape == (m.hidden_dim, m.hidden_dim)


def test_skill_encoder_kind_follows_the_preset() -> None:
    maze = build_model(load_preset("maze", ["debug"]))
    kitchen = build_model(load_preset("kitchen", ["debug"]))
    assert isinstance(maze.skill_encoder, SkillEncoderMLP)
    assert len(maze.skill_encoder.mlp.layers) == 5
    assert maze.skill_encoder.mlp.layers[0].weight.shape == (10 * 2 + 32, 32)
    assert isinstance(kitchen.skill_encoder, SkillEncoderLSTM)
    assert kitchen.skill_encoder.weight_ih.shape == (9 + 32, 4 * 32)


def test_lstm_skill_encoder_equals_torch_lstm() -> None:
    enc = SkillEncoderLSTM(
        3,
        5,
        4,
        8,
        head=build_model(load_preset("kitchen", ["debug"])).skill_encoder.head,
        generator=gen(11),
    )
    ref = torch.nn.LSTM(8, 8, batch_first=True)
    with torch.no_grad():
        ref.weight_ih_l0.copy_(enc.weight_ih.T)
        ref.weight_hh_l0.copy_(enc.weight_hh.T)
        ref.bias_ih_l0.copy_(enc.bias_ih)
        ref.bias_hh_l0.copy_(enc.bias_hh)
    a, e = torch.randn(6, 10, 3, generator=gen(12)), torch.randn(6, 10, 5, generator=gen(13))
    out, _ = ref(torch.cat([a, e], -1))
    torch.testing.assert_close(enc.last_output(a, e), out[:, -1], atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(enc.last_output_reference(a, e), out[:, -1], atol=1e-6, rtol=1e-5)


def test_fused_lstm_backward_matches_autograd() -> None:
    head = build_model(load_preset("kitchen", ["debug"])).skill_encoder.head
    enc = SkillEncoderLSTM(3, 5, 4, 6, head=head, generator=gen(16)).double()
    a = torch.randn(7, 10, 3, generator=gen(17), dtype=torch.float64, requires_grad=True)
    e = torch.randn(7, 10, 5, generator=gen(18), dtype=torch.float64, requires_grad=True)
    up = torch.randn(7, 6, generator=gen(19), dtype=torch.float64)
    wrt = [a, e, *enc.parameters()]
    wrt = [w for w in wrt if w is not enc.out.weight and w is not enc.out.bias]
    out = enc.last_output(a, e)
    ref = enc.last_output_reference(a, e)
    torch.testing.assert_close(out, ref, atol=1e-12, rtol=1e-10)
    g_out = torch.autograd.grad((out * up).sum(), wrt)
    g_ref = torch.autograd.grad((ref * up).sum(), wrt)
    for x, y in zip(g_out, g_ref, strict=True):
        torch.testing.assert_close(x, y, atol=1e-10, rtol=1e-8)
    assert torch.autograd.gradcheck(enc.last_output, (a[:2, :4], e[:2, :4]))


def test_official_overlay_layer_counts_and_shared_encoder() -> None:
    model = build_model(load_preset("maze", ["official", "debug"]))
    assert len(model.world.encoder.mlp.layers) == 2
    assert len(model.ll_encoder.mlp.layers) == 2
    assert len(model.decoder.mlp.layers) == 3
    assert model.ll_encoder is not model.world.encoder
    shared = build_model(load_preset("maze", ["debug"], ["model.low_level_encoder=shared"]))
    assert shared.ll_encoder is shared.world.encoder
    ll_ids = {id(p) for p in shared.param_groups()["ll"]}
    assert not ll_ids & {id(p) for p in shared.world.encoder.parameters()}


def test_maze_normalisation_before_every_encoder() -> None:
    maze = build_model(load_preset("maze", ["debug"]))
    obs = torch.tensor([[20.0, 40.0, 5.0, -10.0]])
    torch.testing.assert_close(maze.preprocess(obs), torch.tensor([[0.0, 0.5, 0.5, -1.0]]))
    torch.testing.assert_close(maze.encode(obs), maze.world.encoder(maze.preprocess(obs)))
    torch.testing.assert_close(maze.encode_ll(obs), maze.ll_encoder(maze.preprocess(obs)))
    kitchen = build_model(load_preset("kitchen", ["debug"]))
    x = torch.randn(2, 30)
    assert torch.equal(kitchen.preprocess(x), x)


def test_same_seed_same_weights_and_target_starts_equal() -> None:
    preset = load_preset("kitchen", ["debug"])
    a, b, c = build_model(preset), build_model(preset), build_model(preset, seed=1)
    for (name, pa), pb in zip(a.state_dict().items(), b.state_dict().values(), strict=True):
        assert torch.equal(pa, pb), name
    assert not torch.equal(a.prior.mlp.layers[0].weight, c.prior.mlp.layers[0].weight)
    for pt, po in zip(a.target.parameters(), a.world.parameters(), strict=True):
        assert torch.equal(pt, po) and not pt.requires_grad


def test_soft_update_is_the_ema_formula() -> None:
    model: SkiMoModel = build_model(load_preset("maze", ["debug"]))
    old = [p.detach().clone() for p in model.target.parameters()]
    with torch.no_grad():
        for p in model.world.parameters():
            p.add_(torch.randn(p.shape, generator=gen(14)))
    online = [p.detach().clone() for p in model.world.parameters()]
    model.soft_update_target(0.01)
    for t, o, n in zip(model.target.parameters(), old, online, strict=True):
        torch.testing.assert_close(t, 0.99 * o + 0.01 * n, atol=1e-6, rtol=1e-6)
    soft_update_(model.target, model.world, 1.0)
    for t, n in zip(model.target.parameters(), online, strict=True):
        assert torch.equal(t, n)


def test_elu_custom_backward_matches_autograd():
    from skimo_cli.engine.nets import activation_fn

    g = torch.Generator().manual_seed(0)
    x = (torch.randn(4096, generator=g, dtype=torch.float64) * 3).requires_grad_(True)
    y = activation_fn("elu")(x)
    ref = torch.nn.functional.elu(x)
    torch.testing.assert_close(y, ref, atol=1e-7, rtol=0)
    w = torch.randn(4096, generator=g, dtype=torch.float64)
    (gx,) = torch.autograd.grad((y * w).sum(), x)
    (gr,) = torch.autograd.grad((ref * w).sum(), x)
    torch.testing.assert_close(gx, gr, atol=1e-7, rtol=1e-7)
    assert torch.autograd.gradcheck(
        activation_fn("elu"), (x[:64].detach().clone().requires_grad_(True),)
    )


def test_skimo_fused_0_runs_the_plain_modules_with_the_same_values(monkeypatch) -> None:
    """SKIMO_FUSED=0 (issue 28's A/B switch): MLP, its grouped form and the Critic run their
    plain-autograd references (the fused autograd functions are never called), with the fused
    path's values and gradients."""
    mlp, critic = (
        MLP(12, 6, 16, 4, "elu", generator=gen(3)),
        Critic(12, 16, 4, 2, "elu", generator=gen(4)),
    )
    x = torch.randn(40, 12, generator=gen(5), requires_grad=True)
    params = [x, *mlp.parameters(), *critic.parameters()]

    def outputs():
        grouped = mlp.forward_grouped(x[:, :8].reshape(4, 10, 8), x[::10, 8:])
        out = [mlp(x), grouped, critic(x)]
        return out, torch.autograd.grad(sum(o.square().sum() for o in out), params)

    fused_out, fused_grads = outputs()
    monkeypatch.setenv("SKIMO_FUSED", "0")

    def refuse(*a, **k):
        raise AssertionError("a fused autograd function ran under SKIMO_FUSED=0")

    for fn in (nets._FusedMLP, nets._CriticInput, nets._EnsembleLinearELU):
        monkeypatch.setattr(fn, "apply", refuse)
    plain_out, plain_grads = outputs()
    for a, b in zip(plain_out + list(plain_grads), fused_out + list(fused_grads), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
