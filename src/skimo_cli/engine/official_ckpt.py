"""Import the authors' pre-trained SkiMo checkpoints (clvrai/skimo ``pretrained_models.md``).

The official trainer (rolf, ``Trainer._save_ckpt``) writes one ``torch.save`` file holding
``{"step": N, "agent": SkiMoAgent.state_dict()}``. The agent's state is

* ``meta_agent``: ``actor`` (the skill prior p), ``model`` and ``model_target`` (E_psi, D, R, Q
  and their EMA copy), ``decoder`` (O) -- four ``nn.Module`` state dicts;
* ``skill_agent``: ``actor`` (pi^L), ``encoder`` (E^L), ``skill_encoder`` (q), ``ob_norm``;
* ``ob_norm`` (NumPy arrays; the observation normaliser, off in every SkiMo config) and the
  optimiser states (``joint_optim``, or ``hl_model_optim`` / ``hl_actor_optim`` /
  ``ll_actor_optim`` without joint training).

Reading it never runs code from the file: ``torch.load(weights_only=True)`` with NumPy's array
rebuilders as the only extra globals; any other global in the pickle is refused before
anything is loaded. :func:`map_official_state` maps every official network tensor onto one of
:class:`~skimo_cli.engine.world_model.SkiMoModel`'s (transposing Linear weights, which we store
``[in, out]``, and stacking the critic heads), checks every name and shape against the preset,
and reports what is not used (normalisers, optimiser states). Names on the official side are
those of its modules as read from its code: an MLP is an ``nn.Sequential`` ``fcs`` of Linear
layers with the activation between them (Linear ``i`` is ``fcs.{2 i}``), a critic head is
Linear, LayerNorm, Tanh, MLP (``fcs.{e}.0/1/3``), a state encoder is a per-observation-key
``encoders.ob.fc`` MLP followed by an activation and a one-layer ``fc``, the LSTM skill
encoder an ``nn.LSTM`` (``lstm.weight_ih_l0`` ...) and an ``output_layer``.
"""

from __future__ import annotations

import re
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from skimo_cli.errors import CheckpointError

#: The released checkpoints (clvrai/skimo ``pretrained_models.md``): Google Drive file ids.
RELEASES: dict[str, dict[str, Any]] = {
    "maze": {"file": "maze_ckpt_00000140000.pt", "drive_id": "162cmAz9E9D3DyfUSihItI5gae9Z_DdoY",
             "step": 140_000},
    "kitchen": {"file": "kitchen_ckpt_00000085000.pt",
                "drive_id": "1LepFSrzgpmkaEReddM-zYEDJZn2dTrQ-", "step": 85_000},
    "calvin": {"file": "calvin_ckpt_00000085000.pt",
               "drive_id": "1pgVcOhGYc-Romehsk-_doB3kc4NgveEC", "step": 85_000},
}  # fmt: skip
ORIGIN = "imported from the official release (clvrai/skimo pretrained_models.md)"
OB_KEY = "ob"  # the official agents' observation-dict key

#: Official state-dict sections that hold network weights, and the keys every file must have.
NETWORK_SECTIONS = (
    ("meta_agent", "actor"),
    ("meta_agent", "model"),
    ("meta_agent", "model_target"),
    ("meta_agent", "decoder"),
    ("skill_agent", "actor"),
    ("skill_agent", "encoder"),
    ("skill_agent", "skill_encoder"),
)
RL_ONLY_KEYS = ("skill_prior", "model_optim", "actor_optim", "alpha_optim", "log_alpha")


# --------------------------------------------------------------------------------- safe load
def _numpy_globals() -> list[Any]:
    """NumPy's array/dtype/scalar rebuilders in both spellings (1.x ``numpy.core``, 2.x
    ``numpy._core``): the only globals besides torch's own that the official file needs."""
    import importlib

    try:
        multiarray = importlib.import_module("numpy._core.multiarray")
    except ImportError:  # NumPy 1.x
        multiarray = importlib.import_module("numpy.core.multiarray")
    out: list[Any] = [np.ndarray, np.dtype]
    for core in ("numpy.core", "numpy._core"):
        out.append((multiarray._reconstruct, f"{core}.multiarray._reconstruct"))
        out.append((multiarray.scalar, f"{core}.multiarray.scalar"))
    dtypes = getattr(np, "dtypes", None)  # NumPy >= 1.25 pickles a dtype's class by name
    if dtypes is not None:
        for name in dir(dtypes):
            cls = getattr(dtypes, name)
            if isinstance(cls, type) and issubclass(cls, np.dtype):
                out.append(cls)
    return out


def _refused(path: Path, names: list[str]) -> None:
    raise CheckpointError(
        f"{path}: refused, its pickle references {', '.join(names)}, which could run code (an "
        "official checkpoint holds only tensors, NumPy arrays and plain containers; nothing "
        "from the file was run)"
    )


def _refuse_unsafe_globals(path: Path, allowed: list[Any]) -> None:
    """Name every global the pickle references beyond torch's and NumPy's rebuilders.

    The scan reads the pickle's opcodes only (``torch.serialization``); nothing is called.
    """
    scan = getattr(torch.serialization, "get_unsafe_globals_in_checkpoint", None)
    if scan is None:  # older torch: the weights-only load below still refuses them
        return
    names = {n for obj in allowed for n in ([obj[1]] if isinstance(obj, tuple) else
             [f"{obj.__module__}.{obj.__qualname__}"])}  # fmt: skip
    try:
        found = scan(path)
    except Exception:  # noqa: BLE001 - unreadable: the load reports it
        return
    unsafe = sorted(g for g in found if g not in names)
    if unsafe:
        _refused(path, unsafe)


def read_official_checkpoint(path: Path) -> dict[str, Any]:
    """Load an official rolf checkpoint without running code from it.

    Refused with a one-line CheckpointError: a missing/unreadable file, a corrupt archive, a
    pickle that references anything but tensors, NumPy arrays and plain containers (an
    ``os.system`` call, a class of some package), or a layout that is not ``{"step", "agent"}``.
    """
    path = Path(path).expanduser()
    if not path.is_file():
        raise CheckpointError(
            f"{path} does not exist (download it: docs/reproduce.md names the file per environment)"
        )
    if zipfile.is_zipfile(path):  # torch >= 1.6 format: check every member's CRC first
        from skimo_cli.engine.checkpoint import verify_checkpoint_file

        verify_checkpoint_file(path)
    allowed = _numpy_globals()
    _refuse_unsafe_globals(path, allowed)
    try:
        with torch.serialization.safe_globals(allowed):
            data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - every failure is a refusal; nothing has run
        text = str(e)
        match = re.search(r"(?:Unsupported global|GLOBAL)[:\s]+(?:GLOBAL\s+)?([\w.]+)", text)
        if match:
            _refused(path, [match.group(1)])
        first = text.strip().splitlines()[0][:200] if text.strip() else type(e).__name__
        if "weights_only" in first:
            first = type(e).__name__
        raise CheckpointError(
            f"{path}: not a readable checkpoint ({first}); download it again"
        ) from None
    if not isinstance(data, dict) or not isinstance(data.get("agent"), dict):
        raise CheckpointError(
            f"{path}: not an official SkiMo checkpoint (expected a dict with 'step' and 'agent', "
            f"got {sorted(data) if isinstance(data, dict) else type(data).__name__})"
        )
    return data


# --------------------------------------------------------------------------------- mapping
@dataclass(frozen=True)
class Entry:
    """One official tensor -> (part of) one of ours.

    ``kind`` "weight": official ``[out, in]`` is our ``[in, out]`` (transposed); "vector": same
    numbers, our slice may carry singleton dims. ``head``: index into our stacked critic heads.
    """

    official: str
    ours: str
    kind: str
    head: int | None = None


def _mlp(entries: list[Entry], ours: str, official: str, n: int, start: int = 0) -> None:
    """Our ``{ours}.layers.{i}`` for i < n <- official ``{official}.fcs.{2 (i - start)}``."""
    for i in range(start, n):
        j = 2 * (i - start)
        entries.append(Entry(f"{official}.fcs.{j}.weight", f"{ours}.layers.{i}.weight", "weight"))
        entries.append(Entry(f"{official}.fcs.{j}.bias", f"{ours}.layers.{i}.bias", "vector"))


def _encoder(entries: list[Entry], ours: str, official: str, n: int) -> None:
    """Official Encoder: ``encoders.ob.fc`` (n - 1 Linear) -> activation -> ``fc`` (1 Linear)."""
    _mlp(entries, ours, f"{official}.encoders.{OB_KEY}.fc", n - 1)
    entries.append(Entry(f"{official}.fc.fcs.0.weight", f"{ours}.layers.{n - 1}.weight", "weight"))
    entries.append(Entry(f"{official}.fc.fcs.0.bias", f"{ours}.layers.{n - 1}.bias", "vector"))


def _critic(entries: list[Entry], ours: str, official: str, heads: int, n: int) -> None:
    """Official Critic head e: ``fcs.{e}.0`` Linear, ``.1`` LayerNorm, ``.3`` MLP (n - 1)."""
    for e in range(heads):
        o = f"{official}.fcs.{e}"
        entries += [
            Entry(f"{o}.0.weight", f"{ours}.first.weight", "weight", e),
            Entry(f"{o}.0.bias", f"{ours}.first.bias", "vector", e),
            Entry(f"{o}.1.weight", f"{ours}.ln_weight", "vector", e),
            Entry(f"{o}.1.bias", f"{ours}.ln_bias", "vector", e),
        ]
        for i in range(n - 1):
            entries.append(Entry(f"{o}.3.fcs.{2 * i}.weight", f"{ours}.layers.{i}.weight",
                                 "weight", e))  # fmt: skip
            entries.append(Entry(f"{o}.3.fcs.{2 * i}.bias", f"{ours}.layers.{i}.bias", "vector", e))


def official_entries(model: Any) -> list[Entry]:
    """Every official tensor name of a SkiMo agent with ``model``'s architecture -> ours."""
    cfg = model.config
    nl, enc = cfg.num_layers, cfg.state_encoder_layers
    out: list[Entry] = []
    for ours, official in (("world", "meta_agent.model"), ("target", "meta_agent.model_target")):
        _encoder(out, f"{ours}.encoder.mlp", f"{official}.encoder", enc)
        _mlp(out, f"{ours}.dynamics.mlp", f"{official}.dynamics", nl)
        _critic(out, f"{ours}.reward", f"{official}.reward", 1, nl)
        _critic(out, f"{ours}.critic", f"{official}.critic", 2, nl)
    _mlp(out, "decoder.mlp", f"meta_agent.decoder.decoders.{OB_KEY}.fc", cfg.obs_decoder_layers)
    _mlp(out, "prior.mlp", "meta_agent.actor.fc", nl)
    _encoder(out, "ll_encoder.mlp", "skill_agent.encoder", enc)
    _mlp(out, "ll_policy.mlp", "skill_agent.actor.fc", nl)
    if cfg.skill_encoder == "mlp":
        _mlp(out, "skill_encoder.mlp", "skill_agent.skill_encoder.fc", nl)
    else:
        s = "skill_agent.skill_encoder"
        out += [
            Entry(f"{s}.lstm.weight_ih_l0", "skill_encoder.weight_ih", "weight"),
            Entry(f"{s}.lstm.weight_hh_l0", "skill_encoder.weight_hh", "weight"),
            Entry(f"{s}.lstm.bias_ih_l0", "skill_encoder.bias_ih", "vector"),
            Entry(f"{s}.lstm.bias_hh_l0", "skill_encoder.bias_hh", "vector"),
            Entry(f"{s}.output_layer.weight", "skill_encoder.out.weight", "weight"),
            Entry(f"{s}.output_layer.bias", "skill_encoder.out.bias", "vector"),
        ]
    return out


def _slice(ours: dict[str, Tensor], entry: Entry) -> Tensor:
    t = ours[entry.ours]
    return t[entry.head] if entry.head is not None else t


def official_shape(ours: dict[str, Tensor], entry: Entry) -> tuple[int, ...]:
    """The shape the official tensor of ``entry`` has for our model's sizes."""
    s = _slice(ours, entry)
    if entry.kind == "weight":
        return (int(s.shape[-1]), int(s.shape[-2]))
    return (int(s.shape[-1]),)


def flatten_networks(agent: dict[str, Any], source: str) -> dict[str, Any]:
    """``{"meta_agent.model.encoder....weight": tensor}`` over the official network sections."""
    flat: dict[str, Any] = {}
    for agent_key, module in NETWORK_SECTIONS:
        section = agent.get(agent_key)
        if not isinstance(section, dict):
            raise CheckpointError(
                f"{source}: not an official SkiMo checkpoint (agent has no '{agent_key}' state)"
            )
        state = section.get(module)
        if not isinstance(state, dict):
            raise CheckpointError(
                f"{source}: missing section agent.{agent_key}.{module} (not a SkiMo checkpoint, "
                "or truncated)"
            )
        for key, value in state.items():
            flat[f"{agent_key}.{module}.{key}"] = value
    return flat


def unused_entries(agent: dict[str, Any]) -> list[str]:
    """What of the official agent state the import leaves out (not network weights)."""
    used = {a for a, _ in NETWORK_SECTIONS}
    out = [k for k in agent if k not in used]
    for agent_key in sorted(used):
        section = agent.get(agent_key, {})
        mods = {m for a, m in NETWORK_SECTIONS if a == agent_key}
        out += [f"{agent_key}.{k}" for k in section if k not in mods]
    return sorted(out)


# --------------------------------------------------------------------------------- sizes
def infer_architecture(flat: dict[str, Any]) -> dict[str, Any]:
    """Model facts read off the official tensors (only those that can be read unambiguously)."""

    def shape(key: str) -> tuple[int, ...] | None:
        v = flat.get(key)
        return tuple(v.shape) if isinstance(v, Tensor) else None

    def linears(prefix: str) -> list[int]:
        pat = re.compile(re.escape(prefix) + r"\.fcs\.(\d+)\.weight$")
        return sorted(int(m.group(1)) for k in flat if (m := pat.match(k)))

    facts: dict[str, Any] = {}
    hl = f"meta_agent.model.encoder.encoders.{OB_KEY}.fc"
    ll = f"skill_agent.encoder.encoders.{OB_KEY}.fc"
    first = [shape(f"{p}.fcs.0.weight") for p in (hl, ll)]
    if first[0] is not None and first[0] == first[1] and len(first[0]) == 2:
        facts["obs_dim"] = first[0][1]
        facts["hidden_dim"] = first[0][0]
    embed = [
        shape(f"{p}.fc.fcs.0.weight") for p in ("meta_agent.model.encoder", "skill_agent.encoder")
    ]
    if embed[0] is not None and embed[0] == embed[1] and len(embed[0]) == 2:
        facts["state_embed_dim"] = embed[0][0]
    counts = {
        len(linears(p)) for p in (hl, ll, f"meta_agent.model_target.encoder.encoders.{OB_KEY}.fc")
    }
    if len(counts) == 1 and 0 not in counts:
        facts["state_encoder_layers"] = counts.pop() + 1
    dec = linears(f"meta_agent.decoder.decoders.{OB_KEY}.fc")
    if dec:
        facts["obs_decoder_layers"] = len(dec)
        last = shape(f"meta_agent.decoder.decoders.{OB_KEY}.fc.fcs.{dec[-1]}.weight")
        if last is not None and facts.get("obs_dim") not in (None, last[0] // 2):
            facts.pop("obs_dim")  # disagreeing tensors: leave it to the per-tensor check
    prior = linears("meta_agent.actor.fc")
    if prior and len(prior) == len(linears("skill_agent.actor.fc")):
        facts["num_layers"] = len(prior)
        last = shape(f"meta_agent.actor.fc.fcs.{prior[-1]}.weight")
        if last is not None:
            facts["skill_dim"] = last[0] // 2
        last = shape(f"skill_agent.actor.fc.fcs.{prior[-1]}.weight")
        if last is not None:
            facts["action_dim"] = last[0] // 2
    if any(k.startswith("skill_agent.skill_encoder.lstm.") for k in flat):
        facts["skill_encoder"] = "lstm"
        hh = shape("skill_agent.skill_encoder.lstm.weight_hh_l0")
        if hh is not None and len(hh) == 2:
            facts["skill_encoder_hidden_dim"] = hh[1]
    elif any(k.startswith("skill_agent.skill_encoder.fc.") for k in flat):
        facts["skill_encoder"] = "mlp"
        first_q = shape("skill_agent.skill_encoder.fc.fcs.0.weight")
        if first_q is not None and len(first_q) == 2:
            facts["skill_encoder_hidden_dim"] = first_q[0]
    return facts


def preset_facts(preset: Any) -> dict[str, Any]:
    m = preset.model
    facts = {
        "obs_dim": preset.env.obs_dim,
        "action_dim": preset.env.action_dim,
        "hidden_dim": m.hidden_dim,
        "state_embed_dim": m.state_embed_dim,
        "state_encoder_layers": m.state_encoder_layers,
        "obs_decoder_layers": m.obs_decoder_layers,
        "num_layers": m.num_layers,
        "skill_dim": m.skill_dim,
        "skill_encoder": m.skill_encoder,
        "skill_encoder_hidden_dim": m.skill_encoder_hidden_dim,
    }
    return facts


FIELD = {
    "obs_dim": "env.obs_dim", "action_dim": "env.action_dim", "hidden_dim": "model.hidden_dim",
    "state_embed_dim": "model.state_embed_dim", "num_layers": "model.num_layers",
    "state_encoder_layers": "model.state_encoder_layers", "skill_dim": "model.skill_dim",
    "obs_decoder_layers": "model.obs_decoder_layers", "skill_encoder": "model.skill_encoder",
    "skill_encoder_hidden_dim": "model.skill_encoder_hidden_dim",
}  # fmt: skip


def _mismatches(facts: dict[str, Any], want: dict[str, Any]) -> list[str]:
    return [k for k, v in facts.items() if k in want and want[k] != v]


WIDTHS = ("hidden_dim", "state_embed_dim", "skill_dim", "skill_encoder_hidden_dim")


def suggest_presets(facts: dict[str, Any]) -> list[str]:
    """Preset options that fit ``facts``: the shipped presets (``--preset official`` first)
    whose structure (dimensions, layer counts, skill encoder) matches, with ``--set`` for any
    width that differs; exact fits first."""
    from skimo_cli.presets import load_preset

    found: list[tuple[int, str]] = []
    for base in ("maze", "kitchen", "misaligned_kitchen", "calvin"):
        for overlays in (["official"], []):
            try:
                p = load_preset(base, overlays)
            except Exception:  # noqa: BLE001 - a preset that does not load suggests nothing
                continue
            bad = _mismatches(facts, preset_facts(p))
            if any(k not in WIDTHS for k in bad):
                continue
            opts = " ".join(f"--preset {n}" for n in [base, *overlays])
            opts += "".join(f" --set {FIELD[k]}={facts[k]}" for k in bad)
            found.append((len(bad), opts))
            break
    return [opts for _, opts in sorted(found, key=lambda t: t[0])]


def check_sizes(facts: dict[str, Any], preset: Any, source: str) -> None:
    """Refuse a checkpoint whose sizes differ from ``preset``'s, naming the preset to use."""
    want = preset_facts(preset)
    bad = _mismatches(facts, want)
    if not bad:
        return
    what = ", ".join(f"{FIELD[k]} {facts[k]} (preset: {want[k]})" for k in bad)
    fits = suggest_presets(facts)
    overlays = " ".join(f"--preset {o}" for o in preset.overlays)
    used = f"--preset {preset.name}" + (f" {overlays}" if overlays else "")
    advice = (
        f"use {' or '.join(fits[:2])}"
        if fits
        else "no shipped preset has this structure; set the fields above with --set"
    )
    raise CheckpointError(f"{source}: the checkpoint does not fit {used}: {what}; {advice}")


# --------------------------------------------------------------------------------- import
@dataclass
class ImportReport:
    """What :func:`map_official_state` did."""

    step: int
    mapped: int  # official tensors copied
    parameters: int  # numbers copied
    unused: list[str] = field(default_factory=list)


def map_official_state(data: dict[str, Any], model: Any, preset: Any, source: str) -> ImportReport:
    """Copy the official networks of ``data`` (from :func:`read_official_checkpoint`) into
    ``model`` (a freshly built :class:`SkiMoModel` of ``preset``), in place.

    Every official network tensor must map to one of ours with the right shape and every one
    of ours (but the fixed observation normaliser) must be filled; the first problem is a
    one-line CheckpointError naming the tensor.
    """
    agent = data["agent"]
    present = [k for k in RL_ONLY_KEYS if k in agent]
    if present:
        raise CheckpointError(
            f"{source}: a downstream-RL checkpoint (it has {', '.join(present)}); import the "
            "pre-training checkpoint (pretrained_models.md) instead"
        )
    if preset.model.low_level_encoder != "separate" or preset.model.dynamics != "skill":
        raise CheckpointError(
            f"{source}: the official agent has a separate low-level encoder and skill dynamics; "
            "preset needs model.low_level_encoder=separate and model.dynamics=skill"
        )
    flat = flatten_networks(agent, source)
    check_sizes(infer_architecture(flat), preset, source)
    ours = model.state_dict()
    entries = official_entries(model)
    by_name = {e.official: e for e in entries}
    missing = [e.official for e in entries if e.official not in flat]
    extra = [k for k in flat if k not in by_name]
    if missing or extra:
        parts = []
        if missing:
            e = by_name[missing[0]]
            parts.append(
                f"missing tensor {missing[0]} (shape {list(official_shape(ours, e))}, for our "
                f"{e.ours})" + (f" and {len(missing) - 1} more" if len(missing) > 1 else "")
            )
        if extra:
            parts.append(
                f"unexpected tensor {extra[0]} (no SkiMo network has it)"
                + (f" and {len(extra) - 1} more" if len(extra) > 1 else "")
            )
        raise CheckpointError(f"{source}: " + "; ".join(parts) + " (renamed or not SkiMo's?)")
    filled: dict[str, int] = {}
    numbers = 0
    for e in entries:
        value = flat[e.official]
        if not isinstance(value, Tensor) or not value.is_floating_point():
            raise CheckpointError(
                f"{source}: {e.official} is a {type(value).__name__}"
                f"{'' if not isinstance(value, Tensor) else ' of ' + str(value.dtype)}, "
                "not a float tensor"
            )
        want = official_shape(ours, e)
        if tuple(value.shape) != want:
            raise CheckpointError(
                f"{source}: tensor {e.official} has shape {list(value.shape)}, but "
                f"--preset {preset.name} needs {list(want)} (for our {e.ours})"
            )
        if not torch.isfinite(value).all():
            raise CheckpointError(f"{source}: tensor {e.official} holds NaN or infinite values")
        target = _slice(ours, e)
        src = value.detach().to(torch.float32)
        target.copy_(src.T if e.kind == "weight" else src.view(target.shape))
        filled[e.ours] = filled.get(e.ours, 0) + src.numel()
        numbers += src.numel()
    for key, t in ours.items():
        if key.startswith("normalizer."):
            continue  # fixed by the preset (Maze scaling), not a learnt tensor
        if filled.get(key, 0) != t.numel():
            raise CheckpointError(  # a mapping bug, never a property of the file
                f"{source}: our tensor {key} was not filled from the checkpoint "
                f"({filled.get(key, 0)} of {t.numel()} numbers)"
            )
    model.load_state_dict(ours)
    step = data.get("step", 0)
    return ImportReport(
        step=int(step) if isinstance(step, (int, float)) else 0,
        mapped=len(entries),
        parameters=numbers,
        unused=unused_entries(agent),
    )
