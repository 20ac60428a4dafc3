"""SPiRL's original skills (``model.skill_decoder: open_loop``, issue 27): the decoder makes the
H actions from z alone, the skill encoder never sees a state, BC trains exactly the decoder and
the encoder, acting replays the decoded actions step by step, and older checkpoints (without the
field) still load as the closed-loop skills they are."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from skimo_cli.engine.agent import SkiMoAgent
from skimo_cli.engine.losses import pretrain_loss
from skimo_cli.engine.rl_learner import RLLearner, check_checkpoint_preset
from skimo_cli.engine.world_model import build_model
from skimo_cli.presets import load_preset, preset_to_dict

from .test_pretrain_loss import gen, make_batch, reached

OPEN = "model.skill_decoder=open_loop"


@pytest.mark.parametrize("name", ["maze", "kitchen"])
def test_bc_trains_the_open_loop_decoder_and_the_encoder_only(name):
    p = load_preset(name, ["spirl", "debug"], [OPEN])
    model = build_model(p)
    cfg = p.pretrain.model_copy(update={"bc_coef": 1.0, "encoder_kl_coef": 0.0, "prior_coef": 0.0})
    losses, _ = pretrain_loss(model, make_batch(p, 4), cfg, gen())
    losses.skill.backward()
    got = reached(model)
    assert got == {"q"}, got  # among the closed-loop modules only q (pi^L, E^L untouched)
    assert any(q.grad is not None and q.grad.abs().sum() > 0 for q in model.open_loop.parameters())


def test_the_skill_encoder_never_sees_the_states():
    p = load_preset("kitchen", ["spirl", "debug"], [OPEN])
    model = build_model(p)
    batch = make_batch(p, 3)
    other = {**batch, "obs": batch["obs"] + 5.0}
    a = pretrain_loss(model, batch, p.pretrain, gen(1))[1]
    b = pretrain_loss(model, other, p.pretrain, gen(1))[1]
    assert a["loss/bc"] == b["loss/bc"] and a["loss/encoder_kl"] == b["loss/encoder_kl"]


def test_acting_replays_the_decoded_actions_whatever_the_state():
    p = load_preset("maze", ["spirl", "debug"], [OPEN])
    payload = {"kind": "pretrain", "preset": preset_to_dict(p),
               "state": {"model": build_model(p).state_dict()}}  # fmt: skip
    lrn = RLLearner.from_pretrained(payload, p)
    agent = SkiMoAgent(lrn.model, lrn.policy, p, torch.device("cpu"))
    z = torch.rand(p.model.skill_dim, generator=gen(2)) * 1.8 - 0.9
    plan = lrn.model.open_loop.act(z[None])[0].numpy()  # [H, A]
    rng = np.random.default_rng(0)
    for j in range(p.model.skill_horizon):
        obs = rng.uniform(5, 30, 4).astype(np.float32)
        assert np.allclose(agent.act(obs, z, j), plan[j])
    assert not np.allclose(plan[0], plan[-1])  # the steps differ: an open-loop sequence
    assert all(not q.requires_grad for q in lrn.model.open_loop.parameters())  # frozen in RL


def test_a_checkpoint_without_the_field_is_closed_loop():
    p = load_preset("maze", ["debug"], [])
    old = preset_to_dict(p)
    del old["model"]["skill_decoder"]
    check_checkpoint_preset(old, p)  # fits: the field's default
    with pytest.raises(Exception, match="model.skill_decoder"):
        check_checkpoint_preset(old, load_preset("maze", ["debug"], [OPEN]))


def test_closed_loop_weights_do_not_depend_on_the_field_existing():
    a = build_model(load_preset("maze", ["debug"], [])).state_dict()
    b = build_model(load_preset("maze", ["debug"], [OPEN])).state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a) and set(b) - set(a)
    assert all(k.startswith("open_loop.") for k in set(b) - set(a))
