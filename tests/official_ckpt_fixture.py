"""Checkpoints in the official SkiMo file layout, built here from plain ``torch.nn`` modules.

The official trainer saves ``{"step": N, "agent": agent.state_dict()}`` (rolf
``Trainer._save_ckpt``); the SkiMo agent's state holds the meta agent (skill prior ``actor``,
``model``, ``model_target``, ``decoder``), the skill agent (``actor``, ``encoder``,
``skill_encoder``, ``ob_norm``), ``ob_norm`` and the optimiser state. The modules below have the
official modules' *structure* (which ``nn`` containers, in which order, under which attribute
names -- read from the official code), so ``state_dict()`` names every tensor exactly as the
official file does; their weights are random. They also give reference outputs computed the
official way (``nn.Linear`` with ``[out, in]`` weights, ``nn.LayerNorm``, ``nn.LSTM``),
independent of skimo's own modules.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn


class OfficialMLP(nn.Module):
    """``MLP``: attribute ``fcs`` = Sequential(Linear, ELU, Linear, ..., Linear)."""

    def __init__(self, i: int, o: int, hidden: list[int]) -> None:
        super().__init__()
        dims = [i, *hidden, o]
        layers: list[nn.Module] = []
        for a, b in zip(dims[:-1], dims[1:], strict=True):
            layers += [nn.Linear(a, b), nn.ELU()]
        self.fcs = nn.Sequential(*layers[:-1])

    def forward(self, x: Tensor) -> Tensor:
        return self.fcs(x)


def official_mlp(i: int, o: int, hidden: list[int]) -> nn.Module:
    return OfficialMLP(i, o, hidden)


def official_encoder(ob_dim: int, u: int, dh: int, n_linear: int) -> nn.Module:
    """``Encoder``: ``encoders.ob.fc`` (DenseEncoder MLP) -> ELU -> ``fc`` (one Linear)."""
    e = nn.Module()
    dense = nn.Module()
    dense.fc = official_mlp(ob_dim, u, [u] * (n_linear - 2))
    e.encoders = nn.ModuleDict({"ob": dense})
    e.fc = official_mlp(u, dh, [])
    return e


def official_critic(i: int, u: int, n_linear: int, heads: int) -> nn.Module:
    """``Critic``: ``fcs`` = ModuleList of Sequential(Linear, LayerNorm, Tanh, MLP)."""
    c = nn.Module()
    c.fcs = nn.ModuleList(
        nn.Sequential(nn.Linear(i, u), nn.LayerNorm(u), nn.Tanh(),
                      official_mlp(u, 1, [u] * (n_linear - 2)))
        for _ in range(heads)
    )  # fmt: skip
    return c


def official_head(raw: Tensor) -> tuple[Tensor, Tensor]:
    """Gaussian head with ``log_std: true``: (5 tanh(m / 5), exp(clip(l, -10, 2)) + 1e-4)."""
    m, log_std = raw.chunk(2, dim=-1)
    return 5 * torch.tanh(m / 5), torch.exp(torch.clamp(log_std, -10, 2)) + 1e-4


@dataclass
class Sizes:
    obs: int = 4
    act: int = 2
    u: int = 16
    dh: int = 12
    z: int = 10
    horizon: int = 10
    layers: int = 5  # Linear layers of every MLP (num_layers 4 hidden + output)
    enc_layers: int = 2
    dec_layers: int = 3
    lstm: bool = False
    lstm_units: int = 8


class OfficialAgent(nn.Module):
    """The tensors of an official SkiMo agent, grouped as its state dict groups them."""

    def __init__(self, s: Sizes, seed: int = 0) -> None:
        super().__init__()
        torch.manual_seed(seed)
        self.s = s
        hidden = [s.u] * (s.layers - 1)
        self.meta = nn.ModuleDict(
            {
                "actor": nn.ModuleDict({"fc": official_mlp(s.dh, 2 * s.z, hidden)}),
                "model": self._tdmpc(s),
                "model_target": self._tdmpc(s),
                "decoder": nn.ModuleDict({"decoders": nn.ModuleDict(
                    {"ob": nn.ModuleDict({"fc": official_mlp(
                        s.dh, 2 * s.obs, [s.u] * (s.dec_layers - 1))})})}),
            }
        )  # fmt: skip
        if s.lstm:
            skill_encoder = nn.ModuleDict(
                {"lstm": nn.LSTM(s.act + s.dh, s.lstm_units, 1, batch_first=True),
                 "output_layer": nn.Linear(s.lstm_units, 2 * s.z)}
            )  # fmt: skip
        else:
            skill_encoder = nn.ModuleDict(
                {"fc": official_mlp(s.horizon * s.act + s.dh, 2 * s.z, hidden)}
            )
        self.skill = nn.ModuleDict(
            {
                "actor": nn.ModuleDict({"fc": official_mlp(s.dh + s.z, 2 * s.act, hidden)}),
                "encoder": official_encoder(s.obs, s.u, s.dh, s.enc_layers),
                "skill_encoder": skill_encoder,
            }
        )
        with torch.no_grad():  # LayerNorm starts at (1, 0): make it non-trivial too
            for p in self.parameters():
                p.add_(0.05 * torch.randn_like(p))

    @staticmethod
    def _tdmpc(s: Sizes) -> nn.Module:
        m = nn.Module()
        m.encoder = official_encoder(s.obs, s.u, s.dh, s.enc_layers)
        m.dynamics = official_mlp(s.dh + s.z, s.dh, [s.u] * (s.layers - 1))
        m.reward = official_critic(s.dh + s.z, s.u, s.layers, 1)
        m.critic = official_critic(s.dh + s.z, s.u, s.layers, 2)
        return m

    # -- the official file ------------------------------------------------------------------
    def agent_state(self, *, joint: bool = True) -> dict[str, Any]:
        s = self.s
        norm = collections.OrderedDict(
            ob={"sum": np.zeros(s.obs, np.float32), "sumsq": np.zeros(s.obs, np.float32),
                "count": np.ones(1, np.float32)}
        )  # fmt: skip
        state: dict[str, Any] = {
            "meta_agent": {k: self.meta[k].state_dict() for k in self.meta},
            "skill_agent": {**{k: self.skill[k].state_dict() for k in self.skill},
                            "ob_norm": norm},
            "ob_norm": norm,
        }  # fmt: skip
        params = list(self.meta.parameters()) + list(self.skill.parameters())
        opt = torch.optim.Adam(params, lr=1e-3, eps=1e-7)
        params[0].grad = torch.ones_like(params[0])
        opt.step()
        if joint:
            state["joint_optim"] = opt.state_dict()
        else:
            state["hl_model_optim"] = state["hl_actor_optim"] = state["ll_actor_optim"] = (
                opt.state_dict()
            )
        return state

    def save(self, path: Path, *, step: int = 140_000, agent: dict[str, Any] | None = None) -> Path:
        torch.save({"step": step, "agent": agent or self.agent_state()}, path)
        return path

    # -- reference outputs, computed the official way ---------------------------------------
    def encode(self, enc: nn.Module, x: Tensor) -> Tensor:
        return enc.fc.fcs(nn.functional.elu(enc.encoders["ob"].fc.fcs(x)))

    def critic(self, c: nn.Module, x: Tensor) -> list[Tensor]:
        return [head(x).squeeze(-1) for head in c.fcs]

    def skill_posterior(self, actions: Tensor, embeds: Tensor) -> tuple[Tensor, Tensor]:
        """actions [B, H, A], embeds [B, H, d_h] -> (loc, scale) of q."""
        q = self.skill["skill_encoder"]
        if self.s.lstm:
            out, _ = q["lstm"](torch.cat([actions, embeds], -1))
            return official_head(q["output_layer"](out[:, -1]))
        x = torch.cat([actions.flatten(-2), embeds[:, 0]], -1)
        return official_head(q["fc"].fcs(x))
