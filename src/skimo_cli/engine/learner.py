"""PretrainLearner: owns the pre-training optimiser(s) and the target update (algorithm.md §1.3, §2.4).

* Joint training: one Adam (lr ``pretrain.lr``) over p, E_psi, D, R, Q, O, E^L, pi^L, q.
* No joint training: three Adams (lr ``pretrain.separate_lr``): ``model`` = (E_psi, D, R, Q, O)
  on lambda_O L_O + lambda_L L_L, ``prior`` = p on lambda_SP L_SP, ``skill`` = (E^L, pi^L, q)
  on lambda_BC L_BC + beta L_KL. The loss routes sg(z) into D and sg(h) into p, so the groups
  touch disjoint parameters and one backward of the total gives each optimiser exactly the
  gradient of its own loss. With ``low_level_encoder: shared`` the one encoder E_psi = E^L is
  in the ``model`` group and receives the gradients of both the model and skill losses.
* Adam eps ``pretrain.adam_eps`` (1e-7), no weight decay; before each step the grad norm of that
  optimiser's own parameters is clipped to ``pretrain.grad_clip`` (100); each optimiser zeroes
  only its own parameters (set to None).
* The target (E^-, D^-, R^-, Q^-) moves by tau every ``target_update_freq`` updates.
"""

from __future__ import annotations

import ctypes
from typing import Any

import torch
from torch import Tensor, nn

from skimo_cli.engine.losses import pretrain_loss
from skimo_cli.engine.world_model import SkiMoModel
from skimo_cli.presets.schema import Preset


def retain_freed_cpu_memory() -> bool:
    """Ask glibc malloc to keep freed blocks up to 32 MiB in the heap instead of unmapping them.

    An update allocates and frees the same few hundred MB of activation buffers every time
    (blocks of up to ~30 MB). With glibc's defaults each such block is a fresh ``mmap``, and
    its first touch page-faults page by page; keeping the blocks makes later updates reuse warm
    memory (about 5-10% faster pre-training updates in our A/B runs on a noisy 2-core host).
    Process-wide; the resident size stays at its peak. Returns False where it does not apply
    (not glibc).
    """
    try:
        libc = ctypes.CDLL("libc.so.6")
        m_trim_threshold, m_mmap_threshold = -1, -3
        ok = libc.mallopt(m_mmap_threshold, 32 * 1024 * 1024)  # glibc's maximum
        ok &= libc.mallopt(m_trim_threshold, 2**31 - 1)
        return bool(ok)
    except (OSError, AttributeError):
        return False


def _adam(
    params: list[nn.Parameter], lr: float, eps: float, device: torch.device
) -> torch.optim.Adam:
    # fused Adam: one kernel per step on CPU and CUDA; same update rule as the for-loop Adam.
    fused = device.type in ("cpu", "cuda")
    return torch.optim.Adam(params, lr=lr, eps=eps, weight_decay=0.0, fused=fused, foreach=None)


class MetricSums:
    """Running sums of per-update metrics kept on the device: one stacked float64 vector per
    add, read back to the host only by :meth:`floats` (one transfer for every metric), so the
    loops read their metrics once per logging interval instead of once per update (issue 28).

    float64 sums of the float32 values in the order added: the same arithmetic as summing the
    Python floats one by one, so the logged numbers are those a float-by-float sum gives.
    """

    def __init__(self) -> None:
        self.keys: tuple[str, ...] = ()
        self.total: Tensor | None = None
        self.count = 0

    def add(self, metrics: dict[str, Tensor]) -> None:
        if self.total is None:
            self.keys = tuple(metrics)
        elif tuple(metrics) != self.keys:
            raise ValueError(f"metric keys changed: {sorted(metrics)} != {sorted(self.keys)}")
        vec = torch.stack([torch.as_tensor(metrics[k]).reshape(()) for k in self.keys])
        vec = vec.to(_SUM_DTYPE.get(vec.device.type, torch.float64))
        self.total = vec if self.total is None else self.total + vec
        self.count += 1

    def mean(self) -> dict[str, Tensor]:
        """The means as 0-dim tensors on the device (no host read)."""
        if self.total is None:
            return {}
        m = self.total / self.count
        return dict(zip(self.keys, m.unbind(0), strict=True))

    def floats(self, *, mean: bool = True) -> dict[str, float]:
        """The means (or sums) as floats: the one host read."""
        if self.total is None:
            return {}
        vec = self.total / self.count if mean else self.total
        return dict(zip(self.keys, vec.tolist(), strict=True))

    @classmethod
    def from_floats(cls, sums: dict[str, float], count: int, device: torch.device) -> MetricSums:
        """Sums saved by ``floats(mean=False)`` (a checkpoint's accumulator), back on ``device``."""
        out = cls()
        if sums:
            out.keys = tuple(sums)
            dtype = _SUM_DTYPE.get(device.type, torch.float64)
            out.total = torch.tensor([sums[k] for k in out.keys], dtype=dtype, device=device)
        out.count = count
        return out


_SUM_DTYPE = {"mps": torch.float32}  # MPS has no float64; every other device sums in float64


class PretrainLearner:
    """Gradient updates of Eq. 5 for ``model`` (moved to ``device``)."""

    def __init__(
        self, model: SkiMoModel, preset: Preset, device: torch.device | str = "cpu"
    ) -> None:
        self.device = torch.device(device)
        if self.device.type == "cpu":
            retain_freed_cpu_memory()
        self.model = model.to(self.device)
        self.preset = preset
        self.cfg = preset.pretrain
        groups = model.param_groups()
        cfg = self.cfg
        if cfg.joint_training:
            params = [p for ps in groups.values() for p in ps]
            self.param_sets = {"joint": params}
            lrs = {"joint": cfg.lr}
        else:
            self.param_sets = {
                "model": groups["hl_model"] + groups["decoder"],
                "prior": groups["prior"],
                "skill": groups["ll"],
            }
            lrs = dict.fromkeys(self.param_sets, cfg.separate_lr)
        seen: set[int] = set()
        for ps in self.param_sets.values():
            for p in ps:
                if id(p) in seen:
                    raise RuntimeError("a parameter is in two optimisers")
                seen.add(id(p))
        self.optimizers = {
            name: _adam(ps, lrs[name], cfg.adam_eps, self.device)
            for name, ps in self.param_sets.items()
        }
        self.num_updates = 0

    def update(self, batch: dict[str, Tensor], generator: torch.Generator) -> dict[str, float]:
        """:meth:`update_tensors` with its metrics read back as floats (one host read each)."""
        return {k: float(v) for k, v in self.update_tensors(batch, generator).items()}

    def update_tensors(
        self, batch: dict[str, Tensor], generator: torch.Generator
    ) -> dict[str, Tensor]:
        """One gradient update on ``batch`` (see ``pretrain_loss``); its metrics as detached
        0-dim tensors on the device (no host read: the loop reads them per logging interval)."""
        batch = {k: v.to(self.device, non_blocking=True) for k, v in batch.items()}
        for opt in self.optimizers.values():
            opt.zero_grad(set_to_none=True)
        losses, metrics = pretrain_loss(self.model, batch, self.cfg, generator)
        losses.total.backward()
        out = {k: v.detach() for k, v in metrics.items()}
        for name, opt in self.optimizers.items():
            params = [p for p in self.param_sets[name] if p.grad is not None]
            norm = torch.nn.utils.clip_grad_norm_(params, self.cfg.grad_clip, foreach=True)
            out[f"grad_norm/{name}"] = norm.detach()
            opt.step()
        self.num_updates += 1
        if self.num_updates % self.cfg.target_update_freq == 0:
            self.model.soft_update_target(self.cfg.target_tau)
        return out

    def state_dict(self) -> dict[str, Any]:
        """Model weights (target included), optimiser states and the update counter."""
        return {
            "model": self.model.state_dict(),
            "optimizers": {k: opt.state_dict() for k, opt in self.optimizers.items()},
            "num_updates": self.num_updates,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Inverse of :meth:`state_dict` (strict: same architecture and optimiser layout)."""
        if set(state["optimizers"]) != set(self.optimizers):
            raise ValueError(
                f"optimiser layout {sorted(state['optimizers'])} does not match "
                f"{sorted(self.optimizers)} (joint_training differs?)"
            )
        self.model.load_state_dict(state["model"])
        for k, opt in self.optimizers.items():
            opt.load_state_dict(state["optimizers"][k])
        self.num_updates = int(state["num_updates"])
