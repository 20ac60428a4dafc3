"""The native element-wise kernels (engine/native.py, engine/_native.c): ELU against float64
over the whole float range, strided views, the LayerNorm + tanh kernel, the ELU gradient, the
thread rule, and the build: cached, switched off, no compiler, a failing compiler, a failed
self-check -- each of which must leave the same functions working through PyTorch."""

from __future__ import annotations

import copy
import os
import stat
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from skimo_cli.engine import native, nets

needs_native = pytest.mark.skipif(
    native.library() is None, reason=f"native kernels unavailable here: {native.status()}"
)


@pytest.fixture(autouse=True)
def kernels_under_test(monkeypatch):
    """These tests check the kernels themselves: the element-wise wrappers take the library
    wherever it loads (on a host without AVX-512 the product leaves them to PyTorch, see
    test_elementwise_ops_stay_in_pytorch_without_avx512)."""
    monkeypatch.setattr(native, "_elementwise", native.library() is not None)


@pytest.fixture
def fresh_native(monkeypatch, tmp_path):
    """A private cache folder and a forgotten library; the process's state comes back after."""
    saved = (native._lib, native._status)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    monkeypatch.delenv(native.ENV_SWITCH, raising=False)  # the tests set it where they need it
    native.reset()
    yield tmp_path / "cache" / "skimo" / "native"
    native._lib, native._status = saved


@pytest.fixture
def one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _special() -> torch.Tensor:
    tiny = torch.finfo(torch.float32).tiny
    return torch.cat(
        [
            torch.linspace(-100.0, 100.0, 20001),
            torch.logspace(-30, 1, 500),
            -torch.logspace(-30, 1, 500),
            torch.tensor([0.0, -0.0, tiny, -tiny, tiny / 8, -tiny / 8, 88.0, -88.0, 1e30, -1e30]),
        ]
    )


def _assert_ulps(got: torch.Tensor, ref64: torch.Tensor, ulps: float) -> None:
    """|got - ref| <= ulps * eps * max(|ref|, tiny) element-wise (ref in float64)."""
    eps = torch.finfo(torch.float32).eps
    tol = ulps * eps * ref64.abs().clamp_min(torch.finfo(torch.float32).tiny)
    err = (got.double() - ref64).abs()
    worst = int(torch.argmax(err / tol))
    assert bool((err <= tol).all()), (
        f"x-index {worst}: got {float(got[worst])!r}, want {float(ref64[worst])!r}"
    )


@needs_native
def test_elu_matches_float64_over_the_float_range(one_thread):
    x = _special()
    got = native.elu_(x.clone())
    ref = torch.where(x.double() > 0, x.double(), torch.expm1(x.double()))
    _assert_ulps(got, ref, 2.0)
    # every odd-size tail of the 16-wide loop
    for n in range(1, 40):
        y = torch.randn(n) * 3
        assert torch.allclose(native.elu_(y.clone()), F.elu(y), rtol=3e-7, atol=1e-7)


@needs_native
def test_non_finite_values(one_thread):
    x = torch.tensor([float("inf"), float("-inf"), float("nan"), -1e38, 1e38])
    elu = native.elu_(x.clone())
    assert elu[0] == float("inf") and elu[1] == -1.0 and elu[2].isnan()
    assert elu[3] == -1.0 and elu[4] == 1e38


@needs_native
def test_elu_on_a_strided_view_writes_only_the_view(one_thread):
    g = torch.Generator().manual_seed(0)
    buf = torch.randn(2, 129, 37, generator=g) * 4
    before = buf.clone()
    view = buf[:, :128]  # strides (129*37, 37, 1): two blocks of a bigger buffer
    native.elu_(view)
    assert torch.equal(buf[:, 128], before[:, 128])  # the row under the view untouched
    assert torch.allclose(view, F.elu(before[:, :128]), rtol=3e-7, atol=1e-7)
    # a column slice (last dim not contiguous) goes through PyTorch, same values
    col = buf.clone()[0, :, ::2]
    assert native._layout(col) is None
    assert torch.allclose(native.elu_(col.clone()), F.elu(col), atol=1e-7)


def _ln_tanh_reference(y, weight, bias, eps):
    """tanh(LayerNorm over dim -2 of y [E, u, M]) with F.layer_norm, in float64."""
    yt = y.double().transpose(-1, -2)  # [E, M, u]
    u = y.shape[-2]
    out = F.layer_norm(yt, (u,), eps=eps) * weight.double()[:, None] + bias.double()[:, None]
    return torch.tanh(out).transpose(-1, -2)


@needs_native
@pytest.mark.parametrize(("e", "u", "m"), [(1, 128, 300), (2, 32, 537), (1, 7, 1), (2, 16, 17)])
def test_ln_tanh_matches_layer_norm(one_thread, e, u, m):
    g = torch.Generator().manual_seed(e * 1000 + m)
    y = torch.randn(e, u, m, generator=g) * 3
    y = y - y.mean(-2, keepdim=True)  # centred, as the planner's centred weights give
    weight = torch.rand(e, u, generator=g) + 0.5
    bias = torch.randn(e, u, generator=g)
    eps = 1e-5
    ref = _ln_tanh_reference(y, weight, bias, eps)
    w, b = (weight * u**0.5).contiguous(), bias.contiguous()
    out = torch.empty_like(y)
    assert native.try_ln_tanh(y, w, b, u * eps, out)
    assert torch.allclose(out.double(), ref, atol=2e-6)
    same = y.clone()  # out may be y
    native.ln_tanh_(same, w, b, u * eps, same)
    assert torch.equal(same, out)
    # saturated: |pre-tanh| up to ~50 (LayerNorm rounding x 8 as well), never beyond +-1
    big = torch.empty_like(y)
    native.ln_tanh_(y, w * 8, b * 10, u * eps, big)
    ref_big = _ln_tanh_reference(y, weight * 8, bias * 10, eps)
    assert torch.allclose(big.double(), ref_big, atol=1e-5) and bool((big.abs() <= 1).all())
    if e == 1:  # 2-D [u, M] with [u] parameters: the same
        out2 = torch.empty(u, m)
        native.ln_tanh_(y[0], w[0], b[0], u * eps, out2)
        assert torch.equal(out2, out[0])


@needs_native
def test_elu_gradient_and_forward_match_autograd(one_thread):
    g = torch.Generator().manual_seed(3)
    x = (torch.randn(300, 70, generator=g) * 3).requires_grad_()
    up = torch.randn(300, 70, generator=g)
    y = nets.activation_fn("elu")(x)
    (gx,) = torch.autograd.grad(y, x, up)
    x2 = x.detach().clone().requires_grad_()
    y2 = F.elu(x2)
    (gx2,) = torch.autograd.grad(y2, x2, up)
    assert torch.allclose(y, y2, rtol=3e-7, atol=1e-7)
    assert torch.allclose(gx, gx2, rtol=1e-6, atol=1e-7)
    # the fused MLP's output-form derivative, native and PyTorch
    out = F.elu(torch.randn(64, 33, generator=g))
    gg = torch.randn(64, 33, generator=g)
    want = gg * torch.where(out > 0, torch.ones_like(out), out + 1)
    assert torch.allclose(nets._mul_act_grad("elu", gg, out), want, rtol=1e-6, atol=1e-7)


@needs_native
def test_thread_rule_leaves_big_tensors_to_torch_unless_the_kernels_have_threads(monkeypatch):
    before = torch.get_num_threads()
    try:
        big = torch.randn(2 * native.SERIAL_ELEMS_PER_THREAD)
        small = torch.randn(2 * native.SERIAL_ELEMS_PER_THREAD - 1)
        monkeypatch.setattr(native, "_threaded", False)  # a library running on one thread
        torch.set_num_threads(2)
        assert not native.try_elu_out(big, big.clone())
        assert native.try_elu_out(small, small.clone())
        torch.set_num_threads(1)
        assert native.try_elu_out(big, big.clone())
        monkeypatch.setattr(native, "_threaded", True)  # one on torch's threads takes all
        torch.set_num_threads(2)
        assert native.try_elu_out(big, big.clone())
    finally:
        torch.set_num_threads(before)


def test_switched_off_by_environment(fresh_native, monkeypatch, one_thread):
    monkeypatch.setenv(native.ENV_SWITCH, "0")
    assert native.library() is None
    assert native.status() == f"off ({native.ENV_SWITCH}=0)"
    x = torch.randn(3, 50) * 3
    assert torch.allclose(native.elu_(x.clone()), F.elu(x), atol=1e-6)
    assert not native.try_elu_out(x, x.clone())
    assert not fresh_native.exists()  # nothing was built


def test_no_compiler(fresh_native, monkeypatch):
    for var in (native.ENV_CC, "CC"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("PATH", str(fresh_native.parent))  # no cc / gcc / clang there
    assert native.library() is None
    assert native.status().startswith("off (no C compiler found")


def test_failing_compiler_falls_back_and_leaves_nothing(fresh_native, monkeypatch, tmp_path):
    fake = tmp_path / "fakecc"
    fake.write_text("#!/bin/sh\necho 'fakecc: error: no such thing' >&2\nexit 1\n")
    fake.chmod(fake.stat().st_mode | stat.S_IEXEC)
    monkeypatch.setenv(native.ENV_CC, str(fake))
    assert native.library() is None
    msg = native.status()
    assert msg.startswith("off (build or load failed: fakecc exited with 1")
    assert "no such thing" in msg
    assert list(fresh_native.glob("*")) == []  # no half-written library
    x = torch.randn(10)
    assert torch.allclose(native.elu_(x.clone()), F.elu(x), atol=1e-6)


@needs_native
def test_build_is_cached_per_source(fresh_native, monkeypatch):
    assert native.library() is not None
    built = list(fresh_native.glob("skimo_native-*.so"))
    assert len(built) == 1 and native.status().startswith(f"on ({built[0].name}")
    calls: list[Path] = []

    def recording_build(cc, flags, out):
        calls.append(out)
        raise OSError("not built in this test")

    monkeypatch.setattr(native, "_build", recording_build)
    native.reset()
    assert native.library() is not None and calls == []  # loaded from the cache, no build
    src = fresh_native.parent / "changed.c"  # another source text: another key, a new build
    src.write_text(native.SOURCE.read_text() + "\n/* changed */\n")
    monkeypatch.setattr(native, "SOURCE", src)
    native.reset()
    assert native.library() is None
    assert calls and calls[0].parent == fresh_native and calls[0] != built[0]
    assert native.status() == "off (build or load failed: not built in this test)"


@needs_native
def test_failed_self_check_disables(fresh_native, monkeypatch):
    monkeypatch.setattr(native, "_self_check", lambda lib: "ELU differs from PyTorch by 1")
    assert native.library() is None
    assert native.status() == "off (self-check failed: ELU differs from PyTorch by 1)"


@needs_native
def test_elementwise_ops_stay_in_pytorch_without_avx512(fresh_native, monkeypatch):
    """A build without the AVX-512 kernels (plain loops calling libm per value, slower than
    PyTorch on an AVX2 host): the element-wise wrappers use PyTorch, the KL noise stays
    native (bit-exact either way); SKIMO_NATIVE=all forces the wrappers onto the library."""
    real_load = native._bind

    def bind_without_simd(lib):
        real_load(lib)
        lib.skimo_simd = lambda: 0

    monkeypatch.setattr(native, "_bind", bind_without_simd)
    assert native.library() is not None and native.elementwise() is None
    assert "element-wise ops in PyTorch: no AVX-512 here" in native.status()
    x = torch.randn(3, 50) * 3
    assert not native.try_elu_out(x, x.clone())
    assert torch.allclose(native.elu_(x.clone()), F.elu(x), atol=1e-6)
    assert native.try_kl_normal(7, torch.empty(64))
    monkeypatch.setenv(native.ENV_SWITCH, "all")
    native.reset()
    assert native.elementwise() is native.library() is not None
    assert "element-wise" not in native.status()
    assert native.try_elu_out(x, x.clone())
    monkeypatch.setattr(native, "_bind", real_load)  # an AVX-512 build keeps them by default
    monkeypatch.delenv(native.ENV_SWITCH)
    native.reset()
    if native.library().skimo_simd():
        assert native.elementwise() is native.library()


@needs_native
def test_source_ships_with_the_package():
    assert native.SOURCE.is_file() and native.SOURCE.parent == Path(native.__file__).parent


@needs_native
def test_portable_build_matches_torch(tmp_path, monkeypatch):
    """The C fallback loops (CPUs without AVX-512): built without -march=native, so this
    machine runs them too; same checks as the AVX-512 path at a looser tolerance."""
    import ctypes

    cc = native._compiler()
    out = tmp_path / "portable.so"
    native._build(cc, native._BASE_FLAGS, out)
    lib = ctypes.CDLL(str(out))
    native._bind(lib)
    assert native._self_check(lib) is None
    x = _special()
    got = x.clone()
    lib.skimo_elu(got.data_ptr(), 1, 0, 1, 0, got.numel())
    _assert_ulps(got, torch.where(x.double() > 0, x.double(), torch.expm1(x.double())), 4.0)
    nan = torch.tensor([float("nan"), float("inf"), float("-inf")])
    lib.skimo_elu(nan.data_ptr(), 1, 0, 1, 0, 3)
    assert nan[0].isnan() and nan[1] == float("inf") and nan[2] == -1.0
    g = torch.Generator().manual_seed(5)
    y = torch.randn(1, 64, 37, generator=g)
    y = y - y.mean(-2, keepdim=True)
    w, b = torch.rand(1, 64, generator=g) + 0.5, torch.randn(1, 64, generator=g)
    res, w8 = torch.empty_like(y), w * 8  # w * sqrt(u), kept alive for the call
    lib.skimo_ln_tanh(y.data_ptr(), 1, 0, 64, 37, 37, w8.data_ptr(), b.data_ptr(),
                      64e-5, res.data_ptr(), 0, 37)  # fmt: skip
    assert torch.allclose(res.double(), _ln_tanh_reference(y, w, b, 1e-5), atol=2e-6)
    assert lib.skimo_simd() == 0
    xs = _rt_inputs()  # the round trip's plain loops (libm tanhf / atanhf)
    _assert_round_trip_accurate(*_rt_elementwise(lib, xs), xs)
    # the critic heads' kernels (input block forward / backward, bias + ELU): the portable
    # build in place of this machine's, the heads against float64 autograd
    monkeypatch.setattr(native, "_lib", lib)
    monkeypatch.setattr(native, "_status", "on (portable build, test)")
    critic = nets.Critic(12, 32, 4, 2, "elu", generator=torch.Generator().manual_seed(7))
    with torch.no_grad():
        critic.ln_weight.normal_(1.0, 0.3, generator=g)
        critic.first.bias.normal_(0.0, 0.5, generator=g)
    x = torch.randn(37, 12, generator=g, requires_grad=True)
    up = torch.randn(2, 37, generator=g)
    wrt = [x, *critic.parameters()]
    grads = torch.autograd.grad((critic(x) * up).sum(), wrt)
    ref_critic = copy.deepcopy(critic).double()
    x64 = x.detach().double().requires_grad_(True)
    ref = ref_critic._plain(x64)
    ref_grads = torch.autograd.grad((ref * up.double()).sum(), [x64, *ref_critic.parameters()])
    torch.testing.assert_close(critic(x).double(), ref, atol=2e-6, rtol=1e-5)
    for got_g, ref_g in zip(grads, ref_grads, strict=True):
        torch.testing.assert_close(got_g.double(), ref_g, atol=2e-5, rtol=1e-4)


@needs_native
def test_unwritable_cache_folder_builds_in_a_temporary_one(fresh_native, monkeypatch, tmp_path):
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("")  # the cache root is a file: no folder can be made under it
    monkeypatch.setenv("XDG_CACHE_HOME", str(blocker))
    monkeypatch.setattr(native, "_fallback_dir", lambda: tmp_path / "fallback")
    assert native.library() is not None
    assert f" in {tmp_path / 'fallback'}," in native.status()
    assert len(list((tmp_path / "fallback").glob("skimo_native-*.so"))) == 1
    x = torch.randn(50)
    assert torch.allclose(native.elu_(x.clone()), F.elu(x), rtol=3e-7, atol=1e-7)


def _compiler_refusing(folder: Path, name: str, flag: str) -> Path:
    """A wrapper of the real compiler that fails on ``flag`` (as a compiler lacking it would)."""
    script = folder / name
    script.write_text(
        f'#!/bin/sh\nfor a in "$@"; do [ "$a" = {flag} ] && '
        f"{{ echo '{name}: error: unsupported option {flag}' >&2; exit 1; }}; done\n"
        f'exec "{native._compiler()}" "$@"\n'
    )
    script.chmod(script.stat().st_mode | stat.S_IEXEC)
    return script


@needs_native
def test_compiler_without_march_native_gets_the_portable_build(fresh_native, monkeypatch, tmp_path):
    picky = _compiler_refusing(tmp_path, "pickycc", "-march=native")
    monkeypatch.setenv(native.ENV_CC, str(picky))
    assert native.library() is not None
    assert ", pickycc, portable flags, " in native.status()
    built = list(fresh_native.glob("skimo_native-*.so"))
    assert len(built) == 1
    native.reset()  # the next process finds the portable build (its own cache name)
    assert native.library() is not None and native.status().startswith(f"on ({built[0].name}")
    assert list(fresh_native.glob("*")) == built


@needs_native
def test_concurrent_first_builds(tmp_path):
    import subprocess
    import sys

    env = {**os.environ, "XDG_CACHE_HOME": str(tmp_path / "cache")}
    code = "from skimo_cli.engine import native; print(native.status())"
    procs = [
        subprocess.Popen([sys.executable, "-c", code], env=env, stdout=subprocess.PIPE, text=True)
        for _ in range(2)
    ]
    outs = [p.communicate(timeout=120)[0] for p in procs]
    assert all(o.startswith("on (") for o in outs), outs
    folder = tmp_path / "cache" / "skimo" / "native"
    assert len(list(folder.glob("skimo_native-*.so"))) == 1
    assert not list(folder.glob("*.tmp*"))  # no temporary left behind


# -- the Monte-Carlo KL's round-trip moments ---------------------------------------------------

RT_CLAMP32 = 0.99999994  # float32(0.99999997): the largest float below 1


def _rt_moments_torch(loc, scale, noise, center):
    """The six moments with PyTorch ops (as distributions._RoundTripMoments' own path)."""
    y = torch.tanh(torch.addcmul(loc, scale, noise))
    mask = (y.abs() <= RT_CLAMP32).to(y.dtype)
    d = torch.atanh(y.clamp(-RT_CLAMP32, RT_CLAMP32)) - center
    return torch.stack(
        [d.mean(0), d.square().mean(0), mask.mean(0), (mask * noise).mean(0),
         (mask * d).mean(0), (mask * noise * d).mean(0)]
    )  # fmt: skip


def _rt_elementwise(lib_or_none, x):
    """x' = atanh(clamp(tanh(x))) and the mask through the kernel (one sample, scale 0)."""
    zero, noise = torch.zeros_like(x), torch.zeros(1, x.numel())
    if lib_or_none is None:
        out = native.try_round_trip_moments(x, zero, noise, zero, True)
    else:
        out = torch.empty(6, x.numel())
        lib_or_none.skimo_rt_moments(x.data_ptr(), zero.data_ptr(), noise.data_ptr(),
                                     zero.data_ptr(), 1, x.numel(), out.data_ptr(), 1)  # fmt: skip
    assert out is not None
    return out[0], out[2]


def _assert_round_trip_accurate(got, mask, x):
    """Against float64: a correctly rounded float32 tanh, the clamp, an exact atanh. The mask
    must be exact; x' within the effect of 1.5 ulp of tanh (amplified by 1 / (1 - y^2), the
    round trip's own sensitivity) plus 4 ulp of x'."""
    y = torch.tanh(x.double()).float()
    assert torch.equal(mask.bool(), y.abs() <= RT_CLAMP32)
    ref = torch.atanh(y.clamp(-RT_CLAMP32, RT_CLAMP32).double())
    ya = y.double().abs().clamp(max=RT_CLAMP32)
    ulp_y = torch.where(ya >= 0.5, torch.full_like(ya, 2.0**-24), ya * 2.0**-23)
    tol = 1.5 * ulp_y / (1 - ya.square()) + 4 * 2.0**-23 * ref.abs() + 1e-45
    err = (got.double() - ref).abs()
    worst = int(torch.argmax(err / tol))
    assert bool((err <= tol).all()), (
        f"x={float(x[worst])!r}: {float(got[worst])!r} vs {float(ref[worst])!r}"
    )


def _rt_inputs():
    return torch.cat([torch.linspace(-12.0, 12.0, 240001), torch.logspace(-30, 1, 2000),
                      -torch.logspace(-30, 1, 2000), torch.tensor([0.0, -0.0, 30.0, -30.0])])  # fmt: skip


@needs_native
def test_round_trip_matches_float64_and_saturates_like_the_clamp():
    if not native.library().skimo_simd():
        pytest.skip("this build has no AVX-512 round trip (PyTorch ops are used instead)")
    x = _rt_inputs()
    got, mask = _rt_elementwise(None, x)
    _assert_round_trip_accurate(got, mask, x)
    flipped, _ = _rt_elementwise(None, -x)
    assert torch.equal(flipped, -got)  # odd
    big = x.abs() >= 9.1  # tanh is +-1 there: clamped, x' = +-atanh(RT_CLAMP32), no gradient
    assert torch.equal(
        got[big].abs(), torch.full_like(got[big], float(torch.atanh(torch.tensor(RT_CLAMP32))))
    )
    assert not mask[big].any()


@needs_native
@pytest.mark.parametrize("need_grad", [True, False])
def test_round_trip_moments_match_float64_and_the_pytorch_ops(one_thread, need_grad):
    """Saturating and non-saturating samples, K = 100, an odd element count (loop tails).
    Reference: the samples x = loc + scale * eps in float32 (as the kernel forms them), a
    correctly rounded float32 tanh, the clamp, then float64 -- so the clamp decisions do not
    depend on this machine's PyTorch tanh kernel; the PyTorch ops themselves agree on average."""
    if not native.library().skimo_simd():
        pytest.skip("this build has no AVX-512 round trip (PyTorch ops are used instead)")
    g = torch.Generator().manual_seed(3)
    p, k = 3001, 100
    loc = (torch.rand(p, generator=g) * 2 - 1) * 5
    scale = torch.rand(p, generator=g) * 3 + 0.01
    noise = torch.randn(k, p, generator=g)
    center = loc + 0.1 * torch.randn(p, generator=g)
    got = native.try_round_trip_moments(loc, scale, noise, center, need_grad)
    assert got is not None and got.shape == (6 if need_grad else 2, p)
    x = torch.addcmul(loc, scale, noise)  # float32 (the kernel's fma may differ by an ulp)
    y = torch.tanh(x.double()).float()
    mask = (y.abs() <= RT_CLAMP32).double()
    eps, d = (
        noise.double(),
        torch.atanh(y.clamp(-RT_CLAMP32, RT_CLAMP32).double()) - center.double(),
    )
    ref = torch.stack([d.mean(0), d.square().mean(0), mask.mean(0), (mask * eps).mean(0),
                       (mask * d).mean(0), (mask * eps * d).mean(0)])[: got.shape[0]]  # fmt: skip
    # per-sample differences are tanh/atanh roundings, amplified near saturation
    torch.testing.assert_close(got.double(), ref, atol=2e-3, rtol=1e-3)
    assert float((got.double() - ref).abs().mean()) < 2e-5
    if need_grad:
        assert torch.equal(got[2], ref[2].float())  # the same samples clamp (counts / K)
        assert float(got[2].min()) < 0.9  # some of them did
    torch_ops = _rt_moments_torch(loc, scale, noise, center)[: got.shape[0]]
    assert float((got - torch_ops).abs().mean()) < 2e-5


@needs_native
def test_round_trip_moments_fall_back_where_the_kernel_does_not_apply(monkeypatch):
    from skimo_cli.engine.distributions import TanhNormal, sample_moments

    g = torch.Generator().manual_seed(4)
    # |x| <= 4: no saturation, so the tanh of this machine's PyTorch and the kernel's agree
    loc = torch.randn(40, 10, generator=g).clamp(-2.0, 2.0)
    scale = torch.rand(40, 10, generator=g) * 0.4 + 0.1
    noise = torch.randn(7, 40, 10, generator=g)
    assert native.try_round_trip_moments(loc.double(), scale.double(), noise.double(),
                                         loc.double(), True) is None  # fmt: skip
    assert native.try_round_trip_moments(loc.T, scale.T, noise.transpose(1, 2), loc.T, True) is None
    assert native.try_round_trip_moments(loc, scale, noise[:, :20], loc, True) is None  # shapes
    if native.library().skimo_simd():
        assert native.try_round_trip_moments(loc, scale, noise, loc, True) is not None
    monkeypatch.setattr(native.library(), "skimo_simd", lambda: 0)  # a build without AVX-512
    assert native.try_round_trip_moments(loc, scale, noise, loc, True) is None
    monkeypatch.undo()

    # and the autograd function gives the same moments and gradients either way
    def moments_and_grads():
        lo, sc = loc.clone().requires_grad_(), scale.clone().requires_grad_()
        m = sample_moments(TanhNormal(lo, sc), noise)
        grads = torch.autograd.grad((m.m1 * 1.3 + m.m2 * 0.7).sum(), [lo, sc])
        return (m.m1.detach(), m.m2.detach(), *grads)

    with_kernel = moments_and_grads()
    monkeypatch.setattr(native, "try_round_trip_moments", lambda *a, **k: None)
    without = moments_and_grads()
    for a, b in zip(with_kernel, without, strict=True):
        torch.testing.assert_close(a, b, atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("n", [128, 37])  # full vectors; a masked tail
def test_bias_elu_in_place(one_thread, n):
    g = torch.Generator().manual_seed(6)
    y = torch.randn(2, 50, n, generator=g) * 3
    bias = torch.randn(2, 1, n, generator=g)
    ref = F.elu(y.double() + bias.double())
    out = native.bias_elu_(y, bias)
    assert out is y  # in place
    # the PyTorch fallback (SKIMO_NATIVE=0) is clamp(x, 0, e^x - 1): 6e-8 absolute near 0
    torch.testing.assert_close(out.double(), ref, atol=1e-7, rtol=1e-6)
    if native.library() is not None:
        _assert_ulps(out.flatten(), ref.flatten(), 4.0)


# -- the KL's noise: Philox4x32-10 + Box-Muller (distributions.kl_noise) ----------------------

_PM, _PW, _M32 = (0xD2511F53, 0xCD9E8D57), (0x9E3779B9, 0xBB67AE85), 0xFFFFFFFF


def _philox_ref(blocks, key):
    """Philox4x32-10 of counters (b, 0, 0, 0) in numpy uint64 arithmetic (the reference)."""
    import numpy as np

    b = np.asarray(blocks, dtype=np.uint64)
    c = [b & np.uint64(_M32), b >> np.uint64(32), np.zeros_like(b), np.zeros_like(b)]
    k0, k1 = np.uint64(key & _M32), np.uint64(key >> 32)
    for _ in range(10):
        p0, p1 = np.uint64(_PM[0]) * c[0], np.uint64(_PM[1]) * c[2]
        h0, l0 = p0 >> np.uint64(32), p0 & np.uint64(_M32)
        h1, l1 = p1 >> np.uint64(32), p1 & np.uint64(_M32)
        c = [h1 ^ c[1] ^ k0, l1, h0 ^ c[3] ^ k1, l0]
        k0, k1 = (
            (k0 + np.uint64(_PW[0])) & np.uint64(_M32),
            (k1 + np.uint64(_PW[1])) & np.uint64(_M32),
        )
    return c


def _normals_ref(n, key):
    """The stream's definition (_native.c) in float64."""
    import numpy as np

    i = np.arange(n)
    g, lane, j = i // 64, i % 16, (i % 64) // 16
    r = _philox_ref(16 * g + lane, key)
    a, c = np.where(j < 2, r[0], r[2]), np.where(j < 2, r[1], r[3])
    u1 = ((a >> np.uint64(8)) + np.uint64(1)).astype(np.float64) * 2.0**-24
    u2 = (c >> np.uint64(8)).astype(np.float64) * 2.0**-24
    rho, theta = np.sqrt(-2 * np.log(u1)), 2 * np.pi * u2
    return torch.from_numpy(np.where(j % 2 == 0, rho * np.cos(theta), rho * np.sin(theta)))


def test_philox_reference_known_answer():
    """Random123's known-answer vector for Philox4x32-10, counter 0 and key 0."""
    words = [int(w[0]) for w in _philox_ref([0], 0)]
    assert words == [0x6627E8D5, 0xE169C58D, 0xBC57AC4C, 0x9B00DBD8]


@needs_native
@pytest.mark.parametrize("n", [1, 63, 64, 1000, 100003])  # every tail of the 64-normal groups
def test_kl_noise_every_implementation_gives_the_stream(n, monkeypatch, tmp_path):
    from skimo_cli.engine.distributions import kl_noise

    key = 0x1234567890ABCDEF
    ref = _normals_ref(n, key)
    like = torch.zeros(1)
    native_out = kl_noise(key, (n,), like)
    assert native.try_kl_normal(key, torch.empty(n))  # the kernel, not a fallback, ran above
    # float32 log / sin / cos: within a few ulp of the float64 definition (1.6e-6 at worst on an
    # AVX2 host); a wrong Philox word, lane or group would be off by O(1)
    torch.testing.assert_close(native_out.double(), ref, atol=4e-6, rtol=1e-5)
    import ctypes  # the portable C loop (CPUs without AVX-512)

    out = tmp_path / "portable.so"
    native._build(native._compiler(), native._BASE_FLAGS, out)
    lib = ctypes.CDLL(str(out))
    native._bind(lib)
    port = torch.empty(n)
    lib.skimo_kl_normal(key & _M32, key >> 32, n, port.data_ptr())
    torch.testing.assert_close(port.double(), ref, atol=5e-6, rtol=1e-5)
    # the PyTorch integer ops (what a GPU runs), on this CPU
    from skimo_cli.engine.distributions import philox_normal

    torch.testing.assert_close(philox_normal(key, n, "cpu").double(), ref, atol=5e-6, rtol=1e-5)
    torch.testing.assert_close(kl_noise(key, (n,), like.double()), ref, atol=4e-6, rtol=1e-5)


def test_kl_noise_without_the_native_library_is_torch_randn_seeded_with_the_key(monkeypatch):
    from skimo_cli.engine.distributions import kl_noise

    monkeypatch.setattr(native, "try_kl_normal", lambda *a, **k: False)
    got = kl_noise(42, (3, 5), torch.zeros(1))
    assert torch.equal(got, torch.randn((3, 5), generator=torch.Generator().manual_seed(42)))
    assert torch.equal(kl_noise(42, (3, 5), torch.zeros(1)), got)
    assert kl_noise(42, (3, 5), torch.zeros(1, dtype=torch.float64)).dtype == torch.float64


def test_kl_noise_is_standard_normal_and_keys_are_independent():
    import math

    from skimo_cli.engine.distributions import kl_noise

    like = torch.zeros(1)
    z = kl_noise(7, (1 << 20,), like).double()
    n = z.numel()
    assert abs(float(z.mean())) < 5 / math.sqrt(n)
    assert abs(float(z.var()) - 1) < 5 * math.sqrt(2 / n)
    assert abs(float((z**3).mean())) < 5 * math.sqrt(15 / n)  # skewness
    assert abs(float((z**4).mean()) - 3) < 5 * math.sqrt(96 / n)  # kurtosis
    # the CDF at a few points (Kolmogorov-Smirnov-style bound)
    zs = torch.sort(z).values
    for x in (-2.0, -1.0, 0.0, 0.5, 1.5, 3.0):
        emp = float(torch.searchsorted(zs, torch.tensor(x, dtype=torch.float64))) / n
        assert abs(emp - 0.5 * (1 + math.erf(x / math.sqrt(2)))) < 2e-3
    for lag in (1, 16, 64):  # no correlation within and across lanes / groups
        assert abs(float((z[:-lag] * z[lag:]).mean())) < 5 / math.sqrt(n)
    other = kl_noise(8, (1 << 20,), like).double()
    assert abs(float((z * other).mean())) < 5 / math.sqrt(n)
    assert torch.equal(kl_noise(7, (1 << 20,), like).double(), z)  # same key, same noise


def test_mc_kl_draws_one_key_from_the_generator():
    from skimo_cli.engine.distributions import TanhNormal, draw_key, mc_kl

    p = TanhNormal(torch.zeros(4, 3), torch.ones(4, 3))
    q = TanhNormal(torch.full((4, 3), 0.5), torch.full((4, 3), 2.0))
    g1, g2 = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    kl = mc_kl(p, q, 50, g1)
    draw_key(g2)  # the same consumption: one int64 draw
    assert torch.equal(g1.get_state(), g2.get_state())
    torch.testing.assert_close(kl, mc_kl(p, q, 50, torch.Generator().manual_seed(3)))


# -- threads: the kernels on torch's OpenMP threads ---------------------------------------------

needs_threads = pytest.mark.skipif(
    not native.threaded(), reason=f"the native kernels run on one thread here: {native.status()}"
)


@pytest.fixture
def restore_threads():
    before = torch.get_num_threads()
    yield
    torch.set_num_threads(before)
    native.library().skimo_set_parallel(native.PARALLEL_MIN_ELEMS if native.threaded() else 0)


@needs_threads
def test_big_kernels_run_on_torchs_threads(restore_threads):
    lib = native.library()
    for n in (1, 2, 3):  # the team follows torch.set_num_threads: the same OpenMP runtime
        torch.set_num_threads(n)
        assert lib.skimo_team_size(native.PARALLEL_MIN_ELEMS) == n
        assert lib.skimo_team_size(native.PARALLEL_MIN_ELEMS - 1) == 1  # small work: one thread
    lib.skimo_set_parallel(0)
    assert lib.skimo_team_size(1 << 20) == 1
    assert "torch's threads" in native.status()


@pytest.fixture(params=["this build", "portable build"])
def threaded_lib(request, restore_threads, monkeypatch, tmp_path):
    """The loaded library, or a portable build (the plain C loops of CPUs without AVX-512) with
    OpenMP standing in for it as native's library."""
    if request.param == "this build":
        yield native.library()
        return
    import ctypes

    out = tmp_path / "portable_openmp.so"
    native._build(native._compiler(), native._BASE_FLAGS + native._OPENMP_FLAGS, out)
    lib = ctypes.CDLL(str(out))
    native._bind(lib)
    assert native._self_check(lib) is None and native._shares_torch_threads(lib)
    monkeypatch.setattr(native, "_lib", lib)
    monkeypatch.setattr(native, "_status", "on (portable build with OpenMP, test)")
    yield lib
    lib.skimo_set_parallel(0)


def _on_every_team(run):
    """run() with the kernels' threads off, then on 1, 2 and 3 torch threads: the outputs."""
    lib = native.library()
    outs = []
    for parallel, n in ((0, 2), (1, 1), (1, 2), (1, 3)):  # parallel: every size gets a team
        lib.skimo_set_parallel(parallel)
        torch.set_num_threads(n)
        outs.append(run())
    return outs


def _assert_all_equal(outs):
    for other in outs[1:]:
        for a, b in zip(outs[0], other, strict=True):
            assert torch.equal(a, b)


@needs_threads
def test_threaded_kernels_give_the_same_numbers_on_any_team_and_match_the_references(
    threaded_lib,
):
    """Sizes above the threading threshold, with tails that are no multiple of the chunks,
    blocks or vectors: bitwise the same results on any team (the work is always cut in the same
    pieces), and each against its float64 / PyTorch reference."""
    lib = native.library()
    g = torch.Generator().manual_seed(11)
    x = torch.randn(100003, generator=g) * 4

    def elu_flat():
        out = torch.empty_like(x)
        lib.skimo_elu_out(x.data_ptr(), out.data_ptr(), x.numel())
        return (out,)

    outs = _on_every_team(elu_flat)
    _assert_all_equal(outs)
    _assert_ulps(outs[0][0], torch.where(x.double() > 0, x.double(), torch.expm1(x.double())), 4)

    base = torch.randn(3, 300, 130, generator=g) * 3  # a strided view: rows of 100 of 130

    def elu_view():
        y = base.clone()
        native.elu_(y[:, :, 10:110])
        return (y,)

    outs = _on_every_team(elu_view)
    _assert_all_equal(outs)
    y = outs[0][0]
    torch.testing.assert_close(y[:, :, 10:110], F.elu(base[:, :, 10:110]), atol=1e-7, rtol=1e-6)
    assert torch.equal(y[:, :, :10], base[:, :, :10]) and torch.equal(
        y[:, :, 110:], base[:, :, 110:]
    )

    gr, out = torch.randn(100003, generator=g), F.elu(x)

    def elu_grad():
        dst = torch.empty_like(gr)
        assert native.try_elu_grad(gr, out, dst)
        return (dst,)

    outs = _on_every_team(elu_grad)
    _assert_all_equal(outs)
    # g (1 + min(out, 0)) from the same float32 out, in float64 (g * m + g may round twice)
    ref_grad = gr.double() * (1 + out.double().clamp(max=0))
    torch.testing.assert_close(outs[0][0].double(), ref_grad, atol=1e-6, rtol=1e-6)

    yb, bias = torch.randn(2, 1301, 37, generator=g) * 3, torch.randn(2, 1, 37, generator=g)
    outs = _on_every_team(lambda: (native.bias_elu_(yb.clone(), bias),))
    _assert_all_equal(outs)
    torch.testing.assert_close(
        outs[0][0].double(), F.elu(yb.double() + bias.double()), atol=1e-7, rtol=1e-6
    )

    yl = torch.randn(2, 64, 1001, generator=g) * 3
    yl = yl - yl.mean(-2, keepdim=True)
    lw, lb = torch.rand(2, 64, generator=g) + 0.5, torch.randn(2, 64, generator=g)

    def ln_tanh():
        res = torch.empty_like(yl)
        assert native.try_ln_tanh(yl, (lw * 8).contiguous(), lb, 64e-5, res)
        return (res,)

    outs = _on_every_team(ln_tanh)
    _assert_all_equal(outs)
    torch.testing.assert_close(
        outs[0][0].double(), _ln_tanh_reference(yl, lw, lb, 1e-5), atol=2e-6, rtol=0
    )

    if lib.skimo_simd():
        p, k = 3001, 100
        loc = (torch.rand(p, generator=g) * 2 - 1) * 3
        scale = torch.rand(p, generator=g) + 0.01
        noise = torch.randn(k, p, generator=g)
        outs = _on_every_team(
            lambda: (native.try_round_trip_moments(loc, scale, noise, loc, True),)
        )
        _assert_all_equal(outs)
        ops = _rt_moments_torch(loc, scale, noise, loc)
        assert float((outs[0][0] - ops).abs().mean()) < 2e-5

    key = 0x0FEDCBA987654321

    def noise_():
        z = torch.empty(100003)
        assert native.try_kl_normal(key, z)
        return (z,)

    outs = _on_every_team(noise_)
    _assert_all_equal(outs)
    torch.testing.assert_close(outs[0][0].double(), _normals_ref(100003, key), atol=5e-6, rtol=1e-5)


@needs_threads
def test_threaded_critic_block_and_its_row_block_sums(threaded_lib):
    """The critic heads' input block kernels over 1301 rows (21 row blocks, a partial last one):
    forward and every gradient bitwise the same on any team, and against float64 autograd
    through F.layer_norm."""
    g = torch.Generator().manual_seed(12)
    e, m, u, eps = 2, 1301, 128, 1e-5
    y = torch.randn(m, e * u, generator=g) * 2
    bias, lnb = torch.randn(e, u, generator=g) * 0.5, torch.randn(e, u, generator=g) * 0.3
    lnw = torch.rand(e, u, generator=g) + 0.5
    up = torch.randn(e, m, u, generator=g)

    def run():
        out, xhat, rstd = torch.empty(e, m, u), torch.empty(e, m, u), torch.empty(e, m)
        assert native.try_critic_in_fwd(y, bias, lnw, lnb, eps, out, xhat, rstd)
        gy, grads = torch.empty(m, e * u), [torch.empty(e, u) for _ in range(3)]
        assert native.try_critic_in_bwd(up, out, xhat, rstd, lnw, gy, *grads)
        return (out, gy, *grads)

    outs = _on_every_team(run)
    _assert_all_equal(outs)
    y64, b64, w64, l64 = (t.double().requires_grad_(True) for t in (y, bias, lnw, lnb))
    heads = [F.layer_norm(y64[:, i * u : (i + 1) * u] + b64[i], (u,), eps=eps) for i in range(e)]
    ref = torch.stack([torch.tanh(h * w64[i] + l64[i]) for i, h in enumerate(heads)])
    ref_grads = torch.autograd.grad((ref * up.double()).sum(), [y64, b64, w64, l64])
    torch.testing.assert_close(outs[0][0].double(), ref, atol=2e-6, rtol=1e-5)
    for got_g, ref_g in zip(outs[0][1:], ref_grads, strict=True):
        torch.testing.assert_close(got_g.double(), ref_g, atol=1e-4, rtol=1e-4)


@needs_native
def test_a_library_without_torchs_runtime_runs_on_one_thread(tmp_path):
    import ctypes

    out = tmp_path / "no_openmp.so"  # built without -fopenmp: no OpenMP runtime at all
    native._build(native._compiler(), native._flags(), out)
    lib = ctypes.CDLL(str(out))
    native._bind(lib)
    assert lib.skimo_omp_max_threads() == 0 and not native._shares_torch_threads(lib)
    lib.skimo_set_parallel(1)
    assert lib.skimo_team_size(1 << 20) == 1

    class OtherRuntime:  # a second OpenMP runtime: its thread count ignores torch's
        @staticmethod
        def skimo_omp_max_threads():
            return 4

    before = torch.get_num_threads()
    assert not native._shares_torch_threads(OtherRuntime())
    assert torch.get_num_threads() == before  # the probe puts torch's count back


@needs_native
def test_compiler_without_openmp_gets_a_one_thread_build(fresh_native, monkeypatch, tmp_path):
    monkeypatch.setenv(native.ENV_CC, str(_compiler_refusing(tmp_path, "noompcc", "-fopenmp")))
    assert native.library() is not None and not native.threaded()
    assert "noompcc, -march=native -mprefer-vector-width=512, one thread" in native.status()
    x = torch.randn(1 << 18)
    assert torch.allclose(native.elu_(x.clone()), F.elu(x), rtol=3e-7, atol=1e-7)
    assert len(list(fresh_native.glob("skimo_native-*.so"))) == 1


@needs_native
def test_critic_block_backward_with_no_rows_gives_zero_gradients():
    e, u = 2, 32
    empty = torch.empty(e, 0, u)
    grads = [torch.full((e, u), 7.0) for _ in range(3)]  # overwritten, not accumulated
    assert native.try_critic_in_bwd(
        empty, empty, empty, torch.empty(e, 0), torch.ones(e, u), torch.empty(0, e * u), *grads
    )
    assert all(torch.equal(gr, torch.zeros(e, u)) for gr in grads)
