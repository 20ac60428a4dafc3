"""Dreamer and SPiRL+Dreamer (Fig. 4; algorithm.md §10): lambda-returns, the RSSM's KL, which
networks each of the three losses trains, the prior term of the hybrid, determinism, acting with
a carried state, save -> load -> same actions, and a world model that learns a toy sequence."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from skimo_cli.engine import dreamer as D
from skimo_cli.engine.rl_learner import scratch_payload
from skimo_cli.presets import load_preset

from .test_rl_losses import _one_thread, gen, make_batch, pretrained_payload  # noqa: F401

SMALL = ["dreamer.deter_dim=16", "dreamer.stoch_dim=4", "dreamer.units=16", "dreamer.embed_dim=8",
         "dreamer.encoder_hidden=16", "dreamer.imagine_horizon=4", "dreamer.sequence_length=5"]  # fmt: skip


def flat(*sets):
    return load_preset("pendulum", ["dreamer", "debug"], [*SMALL, *sets])


def hybrid(*sets):
    return load_preset("maze", ["spirl_dreamer", "debug"], [*SMALL, *sets])


def learner_for(p, seed_sets=()):
    payload = scratch_payload(p) if p.model.low_level == "primitive" else pretrained_payload(p)
    return D.DreamerLearner.from_pretrained(payload, p)


def batch_for(p, b=6):
    return make_batch(load_preset(p.name, list(p.overlays), [*SMALL, "rl.planning_horizon=4"]), b)


def test_lambda_returns_match_the_recursion_and_its_limits():
    g = gen()
    r, v, boot = (
        torch.randn(5, 3, generator=g),
        torch.randn(5, 3, generator=g),
        torch.randn(3, generator=g),
    )
    out = D.lambda_returns(r, v, boot, 0.9, 0.7)
    want = torch.empty_like(r)
    nxt = boot
    for k in range(4, -1, -1):
        v_next = v[k + 1] if k < 4 else boot
        nxt = r[k] + 0.9 * ((1 - 0.7) * v_next + 0.7 * nxt)
        want[k] = nxt
    assert torch.allclose(out, want, atol=1e-6)
    mc = D.lambda_returns(r, v, boot, 0.9, 1.0)  # lambda 1: discounted rewards + bootstrap
    assert torch.allclose(mc[0], sum(0.9**k * r[k] for k in range(5)) + 0.9**5 * boot, atol=1e-5)
    td = D.lambda_returns(r, v, boot, 0.9, 0.0)  # lambda 0: one-step targets
    assert torch.allclose(td[:-1], r[:-1] + 0.9 * v[1:], atol=1e-6)


def test_gaussian_kl_is_the_closed_form():
    g = gen(1)
    m1, m2 = torch.randn(4, 3, generator=g), torch.randn(4, 3, generator=g)
    s1, s2 = torch.rand(4, 3, generator=g) + 0.2, torch.rand(4, 3, generator=g) + 0.2
    z = torch.zeros_like(m1)
    ours = D.gaussian_kl(D.State(m1, s1, z, z), D.State(m2, s2, z, z))
    ref = torch.distributions.kl_divergence(torch.distributions.Normal(m1, s1),
                                            torch.distributions.Normal(m2, s2)).sum(-1)  # fmt: skip
    assert torch.allclose(ours, ref, atol=1e-5)


@pytest.mark.parametrize("make", [flat, hybrid])
def test_each_loss_trains_exactly_its_networks(make, monkeypatch):
    p = make()
    lrn = learner_for(p)
    groups = {"model": lrn.nets.world_modules(), "actor": [lrn.nets.actor],
              "critic": [lrn.nets.critic], "skills": [lrn.model], "frozen": [lrn.frozen]}  # fmt: skip
    seen = {}
    orig = lrn._step

    def spy(name, loss):
        for ms in groups.values():
            for m in ms:
                for q in m.parameters():
                    q.grad = None
        loss.backward(retain_graph=True)
        seen[name] = {
            k for k, ms in groups.items()
            if any(q.grad is not None and q.grad.abs().sum() > 0 for m in ms for q in m.parameters())
        }  # fmt: skip
        return orig(name, loss)

    monkeypatch.setattr(lrn, "_step", spy)
    lrn.update_tensors(batch_for(p), gen(0))
    assert seen == {"model": {"model"}, "actor": {"actor"}, "critic": {"critic"}}


def test_the_hybrid_adds_the_prior_kl_and_the_flat_method_never_draws_it(monkeypatch):
    out = learner_for(hybrid()).update_tensors(batch_for(hybrid()), gen(0))
    assert float(out["actor/kl"]) > 0

    def no_kl(*a, **k):
        raise AssertionError("a prior KL in a method without a prior")

    monkeypatch.setattr(D, "mc_kl", no_kl)
    out = learner_for(flat()).update_tensors(batch_for(flat()), gen(0))
    assert "actor/kl" not in out


def test_same_seed_same_numbers_and_another_seed_others():
    runs = []
    for seed in (0, 0, 1):
        p = flat(f"seed={seed}")
        lrn = learner_for(p)
        b = batch_for(p)
        runs.append([lrn.update(b, gen(5)) for _ in range(2)])
    assert runs[0] == runs[1] and runs[0] != runs[2]


def test_acting_carries_the_rssm_state_and_save_load_gives_the_same_actions(tmp_path):
    p = flat()
    lrn = learner_for(p)
    for i in range(2):
        lrn.update_tensors(batch_for(p), gen(i))
    agent = D.DreamerAgent(lrn, p, torch.device("cpu"))
    obs = [np.array([0.3, -0.2, 0.5], np.float32), np.array([0.1, 0.9, -1.0], np.float32)]
    kw = {"env_step": 10_000, "schedule_step": 0, "explore": False}
    z0, c0, _ = agent.choose_skill(obs[0], prev_mean=None, generator=gen(3), **kw)
    z1, c1, _ = agent.choose_skill(obs[1], prev_mean=c0, generator=gen(4), **kw)
    z1_fresh, _, _ = agent.choose_skill(obs[1], prev_mean=None, generator=gen(4), **kw)
    assert not torch.equal(c0.state.deter, c1.state.deter)
    assert not torch.equal(z1, z1_fresh)  # the carried state changes the action
    torch.save(lrn.state_dict(), tmp_path / "s.pt")
    other = learner_for(flat("seed=7"))
    other.load_state_dict(torch.load(tmp_path / "s.pt", weights_only=False))
    agent2 = D.DreamerAgent(other, p, torch.device("cpu"))
    y0, d0, _ = agent2.choose_skill(obs[0], prev_mean=None, generator=gen(3), **kw)
    y1, _, _ = agent2.choose_skill(obs[1], prev_mean=d0, generator=gen(4), **kw)
    assert torch.equal(z0, y0) and torch.equal(z1, y1)
    explore = agent.choose_skill(obs[0], prev_mean=None, generator=gen(3), env_step=10_000,
                                 schedule_step=0, explore=True)[0]  # fmt: skip
    assert not torch.equal(explore, z0) and explore.abs().max() <= 1


def test_the_world_model_learns_a_toy_sequence():
    """A deterministic rotation x_{t+1} = R x_t + 0.3 a_t with reward x_0: within 150 updates the
    reconstruction NLL improves by > 1.5 nats and the reward error halves."""
    p = flat("dreamer.sequence_length=8", "rl.batch_size=16")
    lrn = learner_for(p)
    g = torch.Generator().manual_seed(0)
    theta = 0.3
    rot = torch.tensor([[np.cos(theta), -np.sin(theta), 0], [np.sin(theta), np.cos(theta), 0], [0, 0, 1.0]],
                       dtype=torch.float32)  # fmt: skip

    def toy(b=16, n=7):
        x = torch.randn(b, 3, generator=g)
        a = torch.rand(b, n, 1, generator=g) * 2 - 1
        xs = [x]
        for t in range(n):
            x = x @ rot.T + 0.3 * a[:, t] * torch.tensor([0.0, 0.0, 1.0])
            xs.append(x)
        obs = torch.stack(xs, 1)
        return {"obs": obs, "skills": a, "rewards": obs[:, :-1, 0], "dones": torch.zeros(b, n)}

    def parts(m):  # what the model fits (the KL term sits on its free-nats floor)
        return np.array([m["model/recon"], m["model/reward"]])

    first = np.mean([parts(lrn.update(toy(), gen(i))) for i in range(5)], axis=0)
    for i in range(150):
        lrn.update(toy(), gen(100 + i))
    last = np.mean([parts(lrn.update(toy(), gen(300 + i))) for i in range(5)], axis=0)
    assert last[0] < first[0] - 1.5, (first, last)  # reconstruction NLL: > 1.5 nats better
    assert last[1] < 0.5 * first[1], (first, last)  # reward error halved
