"""Ready for a GPU (issue 28 item 3), checked on the CPU: nothing in a plan or an update reads a
tensor back to the host (`.item()`, `float()`, `int()`, `bool()`, `.tolist()`, `.numpy()`,
`.cpu()` called from skimo's own code), the loops read their metrics once per logging interval,
and the random generators live on the run's device.

On a GPU such a read makes the host wait for the device; `torch.cuda.set_sync_debug_mode` would
catch them there (benchmarks/gpu.py), here the Tensor methods are patched and every call made
from a file of the package is recorded. The one allowed read is the CPU branch of
`distributions.kl_noise` (the CPU kernels take the key as a number; a CPU read waits for
nothing)."""

from __future__ import annotations

import ast
import contextlib
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import skimo_cli
from skimo_cli.engine.agent import SkiMoAgent
from skimo_cli.engine.learner import MetricSums, PretrainLearner
from skimo_cli.engine.rl_learner import RLLearner
from skimo_cli.engine.world_model import build_model
from skimo_cli.presets import load_preset

from .test_rl_losses import _one_thread, gen, make_batch, pretrained_payload  # noqa: F401

SRC = Path(skimo_cli.__file__).resolve().parent
ALLOWED = {("distributions.py", "kl_noise")}
READS = ("item", "tolist", "numpy", "cpu", "__float__", "__int__", "__bool__", "__index__")


@contextlib.contextmanager
def host_reads():
    """Records every host read of a tensor made directly from the package's own code."""
    hits: list[str] = []
    saved = {name: getattr(torch.Tensor, name) for name in READS}

    def trap(name, orig):
        def read(self, *args, **kwargs):
            frame = sys._getframe(1)
            file = frame.f_code.co_filename
            if file.startswith(str(SRC)) and (Path(file).name, frame.f_code.co_name) not in ALLOWED:
                hits.append(f"Tensor.{name} at {Path(file).name}:{frame.f_lineno} "
                            f"({frame.f_code.co_name})")  # fmt: skip
            return orig(self, *args, **kwargs)

        return read

    for name, orig in saved.items():
        setattr(torch.Tensor, name, trap(name, orig))
    try:
        yield hits
    finally:
        for name, orig in saved.items():
            setattr(torch.Tensor, name, orig)


def test_the_trap_catches_a_read():
    from skimo_cli.engine import learner as mod

    with host_reads() as hits:
        sums = mod.MetricSums()
        sums.add({"a": torch.tensor(1.0)})
        sums.floats()  # the one read a logging interval makes
    assert hits and "tolist" in hits[0] and "learner.py" in hits[0]


RL_PRESETS = {
    "skimo": ("maze", ["debug"], []),
    "skimo-no-cem": ("maze", ["debug"], ["rl.use_cem=false"]),
    "skimo+sac": (
        "maze",
        ["debug"],
        ["rl.sac=true", "rl.use_cem=false", "rl.prior_reg_critic=true", "rl.planning_horizon=1"],
    ),  # fmt: skip
    "spirl_tdmpc": ("maze", ["spirl_tdmpc", "debug"], ["rl.planning_horizon=3"]),
    "kitchen": ("kitchen", ["debug"], []),
}


@pytest.mark.parametrize("name", sorted(RL_PRESETS))
def test_no_host_read_in_a_downstream_update_or_a_plan(name):
    base, overlays, sets = RL_PRESETS[name]
    p = load_preset(base, overlays, sets)
    learner = RLLearner.from_pretrained(pretrained_payload(p), p)
    batch = make_batch(p)
    learner.update_tensors(batch, gen(0))  # warm: lazy set-up may read once
    agent = SkiMoAgent(learner.model, learner.policy, p, torch.device("cpu"),
                       frozen_prior=learner.frozen)  # fmt: skip
    obs = np.zeros(p.env.obs_dim, np.float32)
    if p.env.kind == "maze":
        obs[:2] = (10.0, 24.0)
    step = p.rl.warmup_steps + 10_000
    kw = {"env_step": step, "schedule_step": step, "explore": True}
    agent.choose_skill(obs, prev_mean=None, generator=gen(1), **kw)
    with host_reads() as hits:
        for i in range(2):
            learner.update_tensors(batch, gen(i))
        z, mean, _ = agent.choose_skill(obs, prev_mean=None, generator=gen(2), **kw)
        agent.choose_skill(obs, prev_mean=mean, generator=gen(3), **kw)
    assert hits == []


def test_no_host_read_in_a_flat_methods_update_or_plan():
    p = load_preset("pendulum", ["debug"], [])
    learner = RLLearner.from_scratch(p)
    agent = SkiMoAgent(learner.model, learner.policy, p, torch.device("cpu"))
    batch = make_batch(p)
    learner.update_tensors(batch, gen(0))
    obs = np.array([0.3, -0.2, 0.5], np.float32)
    with host_reads() as hits:
        learner.update_tensors(batch, gen(1))
        agent.choose_skill(obs, env_step=30_000, schedule_step=30_000, prev_mean=None,
                           explore=True, generator=gen(2))  # fmt: skip
        agent.choose_skill(obs, env_step=0, schedule_step=0, prev_mean=None, explore=True,
                           generator=gen(3))  # warm-up: uniform actions  # fmt: skip
    assert hits == []


@pytest.mark.parametrize("joint", [True, False])
def test_no_host_read_in_a_pretraining_update(joint):
    p = load_preset("maze", ["debug"], [f"pretrain.joint_training={str(joint).lower()}"])
    learner = PretrainLearner(build_model(p), p)
    rng = np.random.default_rng(0)
    t = p.window_length
    b = 8
    batch = {
        "obs": torch.from_numpy(rng.uniform(5, 30, (b, t, 4)).astype(np.float32)),
        "actions": torch.from_numpy(rng.uniform(-1, 1, (b, t - 1, 2)).astype(np.float32)),
    }
    learner.update_tensors(batch, gen(0))
    with host_reads() as hits:
        out = learner.update_tensors(batch, gen(1))
    assert hits == []
    assert all(isinstance(v, torch.Tensor) and v.dim() == 0 for v in out.values())
    assert learner.update(batch, gen(2)).keys() == out.keys()  # the float form: same metrics


def test_metric_sums_give_the_float_by_float_numbers():
    vals = [torch.tensor(v, dtype=torch.float32) for v in (0.1, 1e-8, 3.3, -2.7, 1e6)]
    sums = MetricSums()
    ref = 0.0
    for v in vals:
        sums.add({"x": v})
        ref += float(v)
    assert sums.floats(mean=False) == {"x": ref}
    assert sums.floats() == {"x": ref / len(vals)}
    again = MetricSums.from_floats(sums.floats(mean=False), sums.count, torch.device("cpu"))
    again.add({"x": torch.tensor(2.0)})
    sums.add({"x": torch.tensor(2.0)})
    assert again.floats() == sums.floats()
    with pytest.raises(ValueError, match="metric keys changed"):
        sums.add({"y": torch.tensor(1.0)})


def test_loops_make_their_generators_on_the_runs_device():
    """Every torch.Generator the loops and `skimo eval` make for the model's work is created on
    the run's device, never on a literal "cpu" (a CPU generator would feed a GPU tensor)."""
    files = [SRC / "engine/loops/downstream.py", SRC / "engine/loops/pretrain.py"]
    for file in files:
        for node in ast.walk(ast.parse(file.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Call) and getattr(node.func, "attr", "") == "Generator":
                kws = {k.arg: k.value for k in node.keywords}
                assert "device" in kws, f"{file.name}:{node.lineno}: torch.Generator without device"
                assert not (isinstance(kws["device"], ast.Constant)), (
                    f"{file.name}:{node.lineno}: a generator on a fixed device"
                )


def test_the_replays_device_copy_gives_the_host_batches():
    """The device-side gather (forced on here, as on a GPU) returns exactly the host batch for
    the same draws: after growth, after an eviction and after a reload."""
    from skimo_cli.engine.replay import EpisodeReplay

    rng = np.random.default_rng(0)
    rep = EpisodeReplay(4, 3, capacity=3000)

    def add(k):
        rep.add_episode(rng.normal(size=(k + 1, 4)).astype(np.float32),
                        rng.normal(size=(k, 3)).astype(np.float32),
                        rng.normal(size=k).astype(np.float32),
                        (rng.random(k) < 0.1).astype(np.float32))  # fmt: skip

    def check(seed):
        a = rep.sample(16, 3, np.random.default_rng(seed))
        b = rep.sample_torch(16, 3, np.random.default_rng(seed), "cpu", mirror=True)
        for key in a:
            assert torch.equal(torch.from_numpy(a[key]), b[key]), key

    for i in range(5):
        add(200)
        check(i)  # the copy is extended by each new episode (and grows with the host arrays)
    for _ in range(20):
        add(150)  # past capacity: the oldest episodes are evicted, rows move
    check(10)
    other = EpisodeReplay(4, 3, capacity=3000)
    other._mirror = rep._mirror  # a stale copy must not survive a reload
    other.load_state_dict(rep.state_dict())
    a = rep.sample(8, 3, np.random.default_rng(3))
    b = other.sample_torch(8, 3, np.random.default_rng(3), "cpu", mirror=True)
    assert all(torch.equal(torch.from_numpy(a[k]), b[k]) for k in a)


def test_the_window_samplers_device_path_gives_the_host_windows():
    from types import SimpleNamespace

    from skimo_cli.engine.replay import WindowSampler

    rng = np.random.default_rng(1)
    lengths = np.array([40, 25, 60])
    ds = SimpleNamespace(
        observations=rng.normal(size=(lengths.sum(), 4)).astype(np.float32),
        actions=rng.normal(size=(lengths.sum(), 2)).astype(np.float32),
        lengths=lengths,
        offsets=np.concatenate([[0], np.cumsum(lengths)[:-1]]),
    )
    sampler = WindowSampler(ds, np.arange(3), 21)  # type: ignore[arg-type]
    a = sampler.sample(12, np.random.default_rng(7))
    b = sampler.sample_torch(12, np.random.default_rng(7), "cpu", mirror=True)
    assert all(torch.equal(torch.from_numpy(a[k]), b[k]) for k in a)


def test_plan_value_check_compares_the_plans_with_the_returns_that_followed():
    from skimo_cli.engine.loops.downstream import plan_value_check

    assert plan_value_check([], [1.0, 0.0], 0.9) == {}
    out = plan_value_check([(0, torch.tensor(2.0)), (2, torch.tensor(1.0))], [0.0, 1.0, 1.0], 0.5)
    # return-to-go: t0 = 0 + 0.5 * (1 + 0.5 * 1) = 0.75, t2 = 1
    assert out["plan/predicted"] == 1.5
    assert abs(out["plan/realized"] - 0.875) < 1e-12
    assert abs(out["plan/overestimate"] - 0.625) < 1e-12
