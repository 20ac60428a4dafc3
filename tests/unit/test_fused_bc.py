"""The fused, chunked L_BC (engine/fused_bc.py) equals plain autograd, value and gradients."""

from __future__ import annotations

import pytest
import torch

from skimo_cli.engine import build_model
from skimo_cli.engine import fused_bc as fb
from skimo_cli.engine.losses import pretrain_loss
from skimo_cli.engine.nets import MLP
from skimo_cli.presets import load_preset
from tests.unit.test_pretrain_loss import gen, make_batch, reference_loss


def plain_bc(enc: MLP, pol: MLP, bound: float, s, z, acts, horizon: int):
    e = enc._plain(s)
    zz = z.repeat_interleave(horizon, 0)
    raw = pol._plain(torch.cat([e, zz], -1))
    m = raw[:, : acts.shape[1]]
    return (torch.tanh(bound * torch.tanh(m / bound)) - acts).square().mean()


@pytest.mark.parametrize("act", ["elu", "relu", "tanh"])
@pytest.mark.parametrize("chunk", [30, 1024])  # 30: chunks of 3 skills, a shorter last chunk
def test_value_and_every_gradient_match_plain_autograd(act, chunk, monkeypatch) -> None:
    monkeypatch.setattr(fb, "CHUNK_ROWS", chunk)
    g = gen(1)
    horizon, groups, obs_dim, d_h, z_dim, a_dim = 10, 20, 5, 16, 4, 3
    enc = MLP(obs_dim, d_h, 24, 4, act, generator=g)
    pol = MLP(d_h + z_dim, 2 * a_dim, 24, 3, act, generator=g)
    s = torch.randn(groups * horizon, obs_dim, generator=g)
    acts = torch.rand(groups * horizon, a_dim, generator=g) * 2 - 1
    z = (torch.rand(groups, z_dim, generator=g) * 2 - 1).requires_grad_()
    params = [*enc.parameters(), *pol.parameters(), z]

    fused = fb.fused_bc(enc, pol, 2.0, s, z, acts)
    g_fused = torch.autograd.grad(3.0 * fused, params)  # a non-unit incoming gradient
    ref = plain_bc(enc, pol, 2.0, s, z, acts, horizon)
    g_ref = torch.autograd.grad(3.0 * ref, params)

    torch.testing.assert_close(fused, ref, rtol=1e-6, atol=1e-7)
    for a, b in zip(g_fused, g_ref, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-7)
    # the log-std half of pi^L's output does not enter L_BC: its last-layer columns get 0
    last = next(i for i, p in enumerate(params) if p is pol.layers[-1].weight)
    assert torch.count_nonzero(g_fused[last][:, a_dim:]) == 0


@pytest.mark.parametrize("horizon", [1, 4, 10])
def test_given_first_embeddings_match_plain_autograd(horizon, monkeypatch) -> None:
    """With e0 = E^L(s_tH) from the caller's graph, the gradients (E^L's through both e0 and
    the fused pass) equal plain autograd's; H = 1 leaves the fused pass no E^L rows at all."""
    monkeypatch.setattr(fb, "CHUNK_ROWS", 3 * horizon)
    g = gen(6)
    groups, obs_dim, d_h, z_dim, a_dim = 14, 5, 16, 4, 3
    f64 = torch.float64  # float64: the two summation orders agree to ~1e-15
    enc = MLP(obs_dim, d_h, 24, 4, "elu", generator=g).double()
    pol = MLP(d_h + z_dim, 2 * a_dim, 24, 3, "elu", generator=g).double()
    s = torch.randn(groups * horizon, obs_dim, generator=g, dtype=f64)
    acts = torch.rand(groups * horizon, a_dim, generator=g, dtype=f64) * 2 - 1
    z = (torch.rand(groups, z_dim, generator=g, dtype=f64) * 2 - 1).requires_grad_()
    params = [*enc.parameters(), *pol.parameters(), z]
    other = torch.randn(groups, d_h, generator=g, dtype=f64)  # e0's other consumer (q)

    e0 = enc(s[::horizon])
    fused = fb.fused_bc(enc, pol, 2.0, s, z, acts, e0=e0)
    g_fused = torch.autograd.grad(3.0 * fused + (e0 * other).sum(), params)
    ref = plain_bc(enc, pol, 2.0, s, z, acts, horizon)
    g_ref = torch.autograd.grad(3.0 * ref + (enc._plain(s[::horizon]) * other).sum(), params)

    torch.testing.assert_close(fused, ref, rtol=1e-12, atol=1e-14)
    for a, b in zip(g_fused, g_ref, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)
    with pytest.raises(ValueError, match="e0 must be"):
        fb.fused_bc(enc, pol, 2.0, s, z, acts, e0=e0[1:])


def test_no_grad_forward_and_bad_inputs() -> None:
    g = gen(2)
    enc, pol = MLP(4, 8, 8, 2, "elu", generator=g), MLP(10, 4, 8, 2, "elu", generator=g)
    s, acts, z = torch.randn(30, 4), torch.rand(30, 2), torch.rand(3, 2)
    with torch.no_grad():
        value = fb.fused_bc(enc, pol, 5.0, s, z, acts)
    torch.testing.assert_close(value, plain_bc(enc, pol, 5.0, s, z, acts, 10))
    with pytest.raises(ValueError, match="equal skill groups"):
        fb.fused_bc(enc, pol, 5.0, s[:29], z, acts[:29])
    silu = MLP(4, 8, 8, 2, "silu", generator=g)
    with pytest.raises(ValueError, match="activation"):
        fb.fused_bc(silu, pol, 5.0, s, z, acts)
    with pytest.raises(ValueError, match="2 Linear layers"):
        fb.fused_bc(enc, MLP(10, 4, 8, 1, "elu", generator=g), 5.0, s, z, acts)


def _maze_loss_and_grads():
    """Eq. 5 on a debug Maze batch (the fused L_BC path unless SKIMO_FUSED=0): the model, its
    batch, config and trainable parameters, the total loss and its gradients."""
    preset = load_preset("maze", ["debug"])
    model, cfg = build_model(preset), preset.pretrain
    batch = make_batch(preset, 8)
    params = [p for p in model.parameters() if p.requires_grad]
    losses, _ = pretrain_loss(model, batch, cfg, gen(3))
    grads = torch.autograd.grad(losses.total, params, allow_unused=True)
    return model, batch, cfg, params, losses.total, grads


def test_pretrain_loss_gradients_equal_the_literal_reference() -> None:
    """Maze takes the fused path; every parameter's gradient of Eq. 5 (joint training) matches
    the literal per-step loss of test_pretrain_loss.py, 1/N hook included."""
    model, batch, cfg, params, _total, got = _maze_loss_and_grads()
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


def test_skimo_fused_0_takes_the_plain_bc_path_with_the_same_loss(monkeypatch) -> None:
    """SKIMO_FUSED=0 (issue 28's end-to-end A/B switch): fused_bc is not called, and the loss
    and its gradients are those of the fused path."""
    model, batch, cfg, params, fused_total, g_fused = _maze_loss_and_grads()
    monkeypatch.setenv("SKIMO_FUSED", "0")
    import skimo_cli.engine.losses as losses_mod

    def refuse(*a, **k):
        raise AssertionError("fused_bc called with SKIMO_FUSED=0")

    monkeypatch.setattr(losses_mod, "fused_bc", refuse)
    plain_losses, _ = pretrain_loss(model, batch, cfg, gen(3))
    g_plain = torch.autograd.grad(plain_losses.total, params, allow_unused=True)
    torch.testing.assert_close(plain_losses.total, fused_total, rtol=1e-5, atol=1e-6)
    for a, b in zip(g_plain, g_fused, strict=True):
        if a is None or b is None:
            assert (a is None or not a.any()) and (b is None or not b.any())
            continue
        torch.testing.assert_close(a, b, rtol=2e-4, atol=2e-6)
