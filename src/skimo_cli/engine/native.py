"""Native element-wise kernels (``_native.c``), compiled on first use, with a PyTorch fallback.

Why: at the planner's sizes (feature-major [128, 512] activations, ~27 M ELU values per Maze
plan) eager PyTorch spends about as long on ELU (exp, -1, clamp: three passes) and LayerNorm +
tanh (seven ops) as on a third of the matmuls. ``_native.c`` does each in one vectorised pass,
and the Monte-Carlo KL's round trip over its 100 samples (``distributions._RoundTripMoments``,
~20 ops over [K, ..., D] in PyTorch) as well; it also generates the KL's noise (Philox4x32-10 +
Box-Muller, ``distributions.kl_noise``), ~5x faster than ``torch.randn``.

How: the first call compiles ``_native.c`` with the system C compiler (``$SKIMO_NATIVE_CC``,
else ``$CC``, else ``cc`` / ``gcc`` / ``clang`` on PATH) for this CPU (``-march=native``) into
``$XDG_CACHE_HOME/skimo/native/`` (``~/.cache/skimo/native``; written under a temporary name,
then renamed, so concurrent processes are safe), keyed by the source, compiler, flags and CPU;
later processes load the cached library (ctypes). The library is checked against PyTorch on a
fixed vector before use. It is built with OpenMP (``-fopenmp``) where the compiler can: when
the loaded library then shares PyTorch's OpenMP runtime (checked: its thread count follows
``torch.set_num_threads``), big kernels split their work over torch's own intra-op threads,
always in the same pieces, so results do not depend on the number of threads; otherwise (no
OpenMP, another runtime) every kernel runs on the calling thread. No compiler, a failed build
or check, a non-CPU / non-float32 tensor, or ``SKIMO_NATIVE=0``: the same functions run
through PyTorch ops instead (same values to float rounding), and :func:`status` says why.
"""

from __future__ import annotations

import ctypes
import hashlib
import logging
import os
import platform
import shutil
import subprocess
import tempfile
from collections.abc import Callable
from functools import partial
from pathlib import Path

import torch
from torch import Tensor

from skimo_cli.paths import default_cache_dir

log = logging.getLogger(__name__)

SOURCE = Path(__file__).with_name("_native.c")
ENV_SWITCH = "SKIMO_NATIVE"  # "0": never build or use the native kernels
ENV_CC = "SKIMO_NATIVE_CC"
_BASE_FLAGS = [
    "-O3",
    "-std=c11",
    "-ffp-contract=fast",
    "-fPIC",
    "-shared",
    "-fno-math-errno",
    "-fopenmp-simd",
]
_X86_FLAGS = ["-march=native", "-mprefer-vector-width=512"]
_OPENMP_FLAGS = ["-fopenmp"]  # dropped when the compiler cannot (clang without libomp)
ATANH_CLAMP32 = 0.99999994  # float32(0.99999997), the clamp of the MC-KL round trip

_lib: ctypes.CDLL | None = None
_status: str | None = None  # None: not tried yet
_threaded = False  # the loaded library splits big kernels over torch's OpenMP threads
_elementwise = False  # the ELU / LayerNorm-tanh / critic-input wrappers use the library
# The least work (elements) a threaded kernel splits over the team. An ELU of a [128, 128]
# matmul output (16 k) ran 2-4 us slower per call split over two threads inside the RL update
# (half of the freshly written output had to move to the other core's cache), the next sizes
# there (160 k and up) twice as fast; in whole updates thresholds from 16 k to 100 k measured
# the same within noise, so this one keeps the 16 k ops on the calling thread.
PARALLEL_MIN_ELEMS = 32768


def _compiler() -> str | None:
    for cand in (os.environ.get(ENV_CC), os.environ.get("CC"), "cc", "gcc", "clang"):
        if cand:
            path = shutil.which(cand.split()[0])
            if path:
                return path
    return None


def _cpu_id() -> str:
    """The CPU model and flags (the build is -march=native), or the machine name."""
    try:
        text = Path("/proc/cpuinfo").read_text(encoding="utf-8", errors="replace")
    except OSError:
        return platform.machine()
    keep = [ln for ln in text.splitlines() if ln.startswith(("model name", "flags", "Features"))]
    return platform.machine() + "\n" + "\n".join(sorted(set(keep)))


def _flags() -> list[str]:
    x86 = platform.machine().lower() in ("x86_64", "amd64", "i686")
    return _BASE_FLAGS + (_X86_FLAGS if x86 else [])


def cache_dir() -> Path:
    return default_cache_dir() / "native"


def _fallback_dir() -> Path:
    """Where the library goes when the cache folder cannot be written (read-only home)."""
    uid = os.getuid() if hasattr(os, "getuid") else "user"
    return Path(tempfile.gettempdir()) / f"skimo-native-{uid}"


class BuildError(OSError):
    """The compiler ran and failed (as opposed to a folder that cannot be written)."""


def _build(cc: str, flags: list[str], out: Path) -> None:
    """Compile SOURCE to ``out`` atomically (temporary name in the same folder, then rename)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=out.stem + ".", suffix=".tmp.so", dir=out.parent)
    os.close(fd)
    try:
        proc = subprocess.run(
            [cc, *flags, str(SOURCE), "-o", tmp, "-lm"],
            capture_output=True,
            text=True,
            timeout=120,
        )
        if proc.returncode != 0:
            last = (proc.stderr.strip().splitlines() or ["(no output)"])[-1]
            raise BuildError(f"{Path(cc).name} exited with {proc.returncode}: {last}")
        os.replace(tmp, out)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


_ARGS_ND = [ctypes.c_void_p] + [ctypes.c_long] * 5


def _bind(lib: ctypes.CDLL) -> None:
    lib.skimo_elu.argtypes, lib.skimo_elu.restype = _ARGS_ND, None
    lib.skimo_ln_tanh.argtypes = (
        [ctypes.c_void_p] + [ctypes.c_long] * 5 + [ctypes.c_void_p] * 2 + [ctypes.c_float]
    ) + [ctypes.c_void_p, ctypes.c_long, ctypes.c_long]
    lib.skimo_ln_tanh.restype = None
    lib.skimo_elu_out.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_long]
    lib.skimo_elu_out.restype = None
    lib.skimo_elu_grad.argtypes = [ctypes.c_void_p] * 3 + [ctypes.c_long]
    lib.skimo_elu_grad.restype = None
    lib.skimo_rt_moments.argtypes = (
        [ctypes.c_void_p] * 4 + [ctypes.c_long] * 2 + [ctypes.c_void_p, ctypes.c_int]
    )
    lib.skimo_rt_moments.restype = None
    lib.skimo_simd.argtypes, lib.skimo_simd.restype = [], ctypes.c_int
    lib.skimo_omp_max_threads.argtypes, lib.skimo_omp_max_threads.restype = [], ctypes.c_int
    lib.skimo_set_parallel.argtypes, lib.skimo_set_parallel.restype = [ctypes.c_long], None
    lib.skimo_team_size.argtypes, lib.skimo_team_size.restype = [ctypes.c_long], ctypes.c_int
    lib.skimo_critic_in_fwd.argtypes = (
        [ctypes.c_void_p] + [ctypes.c_long] * 4 + [ctypes.c_void_p] * 3 + [ctypes.c_float]
        + [ctypes.c_void_p] * 3
    )  # fmt: skip
    lib.skimo_critic_in_fwd.restype = None
    lib.skimo_critic_in_bwd.argtypes = (
        [ctypes.c_void_p] * 4 + [ctypes.c_long] * 3 + [ctypes.c_void_p] * 2 + [ctypes.c_long]
        + [ctypes.c_void_p] * 4
    )  # fmt: skip
    lib.skimo_critic_in_bwd.restype = None
    lib.skimo_critic_in_bwd_scratch.argtypes = [ctypes.c_long] * 3
    lib.skimo_critic_in_bwd_scratch.restype = ctypes.c_long
    lib.skimo_bias_elu.argtypes = [ctypes.c_void_p] + [ctypes.c_long] * 3 + [ctypes.c_void_p]
    lib.skimo_bias_elu.restype = None
    lib.skimo_kl_normal.argtypes = [
        ctypes.c_uint32,
        ctypes.c_uint32,
        ctypes.c_long,
        ctypes.c_void_p,
    ]
    lib.skimo_kl_normal.restype = None


def _self_check(lib: ctypes.CDLL) -> str | None:
    """Compare the kernels with PyTorch on values spanning their range; None when they agree."""
    x = torch.cat([torch.linspace(-30.0, 30.0, 4001), torch.tensor([0.0, -0.0, 1e-7, -1e-7])])
    ref_elu = torch.where(x > 0, x, torch.expm1(x))
    got = x.clone()
    lib.skimo_elu(got.data_ptr(), 1, 0, 1, 0, got.numel())
    if not torch.allclose(got, ref_elu, rtol=2e-6, atol=1e-7):
        return f"ELU differs from PyTorch by {float((got - ref_elu).abs().max()):.3g}"
    y = torch.linspace(-1.0, 1.0, 64).reshape(2, 32)  # LayerNorm + tanh on 2 features
    w, b, out = torch.full((2,), 8.0), torch.tensor([0.5, -30.0]), torch.empty(2, 32)
    lib.skimo_ln_tanh(y.data_ptr(), 1, 0, 2, 32, 32, w.data_ptr(), b.data_ptr(), 0.0,
                      out.data_ptr(), 0, 32)  # fmt: skip
    ref = torch.tanh(y * w[:, None] / y.square().sum(0).sqrt() + b[:, None])
    if not torch.allclose(out, ref, rtol=2e-6, atol=4e-7):
        return f"LayerNorm + tanh differs from PyTorch by {float((out - ref).abs().max()):.3g}"
    # the MC-KL round trip: 3 samples of 37 values, |x| <= 3 (well conditioned: tanh roundings
    # move x' by < 1e-5) and x >= 10 (tanh is 1 in float32 for any implementation: clamped)
    loc = torch.linspace(-1.5, 1.5, 37)
    noise = torch.stack([torch.linspace(-0.75, 0.75, 37), torch.zeros(37), torch.full((37,), 6.0)])
    scale, stats = torch.full((37,), 2.0), torch.empty(6, 37)
    lib.skimo_rt_moments(loc.data_ptr(), scale.data_ptr(), noise.data_ptr(), loc.data_ptr(),
                         3, 37, stats.data_ptr(), 1)  # fmt: skip
    y = torch.tanh(loc + scale * noise)
    d = torch.atanh(y.clamp(-ATANH_CLAMP32, ATANH_CLAMP32)) - loc
    ref = torch.stack([d.mean(0), d.square().mean(0), (y.abs() <= ATANH_CLAMP32).float().mean(0)])
    if not torch.allclose(stats[:3], ref, rtol=1e-4, atol=1e-4):
        worst = float((stats[:3] - ref).abs().max())
        return f"the MC-KL round trip differs from PyTorch by {worst:.3g}"
    # the KL's noise: 100 normals of one key against the PyTorch-ops implementation
    from skimo_cli.engine.philox import philox_normal

    key, z = 0x0123456789ABCDEF, torch.empty(100)
    lib.skimo_kl_normal(key & 0xFFFFFFFF, key >> 32, 100, z.data_ptr())
    if not torch.allclose(z, philox_normal(key, 100, "cpu"), rtol=1e-5, atol=1e-5):
        return "the KL noise generator differs from its PyTorch-ops definition"
    return None


def _library_name(cc: str, flags: list[str]) -> str:
    """The cached library's file name: a key of the source, the compiler, the flags, the CPU."""
    stat = os.stat(cc)
    key = hashlib.sha256(
        b"\0".join(
            [
                SOURCE.read_bytes(),
                f"{os.path.realpath(cc)}:{stat.st_size}:{stat.st_mtime_ns}".encode(),
                " ".join(flags).encode(),
                _cpu_id().encode(),
            ]
        )
    ).hexdigest()[:16]
    return f"skimo_native-{key}.so"


def _ensure(cc: str, flags: list[str]) -> Path:
    """The library built with ``flags``: from the cache, else compiled into it (or, when the
    cache folder cannot be written, into a per-user temporary folder). Raises BuildError when
    the compiler fails, OSError when no folder can be written."""
    name = _library_name(cc, flags)
    for folder in (cache_dir(), _fallback_dir()):
        path = folder / name
        if path.exists():
            return path
        try:
            _build(cc, flags, path)
            return path
        except BuildError:
            raise
        except OSError:
            if folder != cache_dir():
                raise
    raise AssertionError("unreachable")


def _shares_torch_threads(lib: ctypes.CDLL) -> bool:
    """Whether the library's OpenMP runtime is PyTorch's (the dynamic loader reuses torch's
    already loaded ``libgomp.so.1`` for the library's): its thread count then follows
    ``torch.set_num_threads``. False without OpenMP, or with a second runtime (whose team would
    compete with torch's spinning workers for the cores)."""
    if lib.skimo_omp_max_threads() <= 0:
        return False
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(before + 1)
        follows = lib.skimo_omp_max_threads() == before + 1
    finally:
        torch.set_num_threads(before)
    return follows and lib.skimo_omp_max_threads() == before


def _load() -> tuple[ctypes.CDLL | None, str]:
    global _threaded, _elementwise
    _threaded = _elementwise = False
    switch = os.environ.get(ENV_SWITCH, "1").strip()
    if switch == "0":
        return None, f"off ({ENV_SWITCH}=0)"
    cc = _compiler()
    if cc is None:
        return None, "off (no C compiler found: install gcc or clang, or set SKIMO_NATIVE_CC)"
    # for this CPU with OpenMP first; then without OpenMP (a compiler lacking it), then the
    # portable flags (a compiler that refuses -march=native), with and without OpenMP
    arches = [_flags()] + ([_BASE_FLAGS] if _flags() != _BASE_FLAGS else [])
    candidates = [c for a in arches for c in (a + _OPENMP_FLAGS, a)]
    try:
        for i, flags in enumerate(candidates):
            try:
                path = _ensure(cc, flags)
                lib = ctypes.CDLL(str(path))  # an OpenMP runtime that cannot be found: next
                break
            except OSError:  # BuildError included
                if i == len(candidates) - 1:
                    raise
        _bind(lib)
    except (OSError, subprocess.SubprocessError, AttributeError) as exc:
        return None, f"off (build or load failed: {exc})"
    problem = _self_check(lib)
    if problem is not None:
        return None, f"off (self-check failed: {problem})"
    _threaded = _shares_torch_threads(lib)
    lib.skimo_set_parallel(PARALLEL_MIN_ELEMS if _threaded else 0)
    # A build without the AVX-512 kernels runs plain C loops that call libm per value: on an
    # AVX2 host (AMD EPYC) they made a Maze plan 1.5x and an RL update 1.1x slower than
    # PyTorch's vectorised ops (docs/results.md, issue 17), so there the element-wise wrappers
    # use PyTorch and only the bit-exact KL noise stays native; SKIMO_NATIVE=all forces them.
    _elementwise = bool(lib.skimo_simd()) or switch == "all"
    arch = " ".join(f for f in flags[len(_BASE_FLAGS) :] if f not in _OPENMP_FLAGS)
    threads = "torch's threads" if _threaded else "one thread"
    where = "" if path.parent == cache_dir() else f" in {path.parent}"
    ew = (
        ""
        if _elementwise
        else (f", element-wise ops in PyTorch: no AVX-512 here ({ENV_SWITCH}=all forces them)")
    )
    return lib, (
        f"on ({path.name}{where}, {Path(cc).name}, {arch or 'portable flags'}, {threads}{ew})"
    )


def library() -> ctypes.CDLL | None:
    """The loaded kernel library, building it on first use; None when unavailable."""
    global _lib, _status
    if _status is None:
        _lib, _status = _load()
        (log.debug if _lib is not None else log.info)("native kernels: %s", _status)
    return _lib


def status() -> str:
    """One line: whether the native kernels are in use, and why not."""
    library()
    assert _status is not None
    return _status


def reset() -> None:
    """Forget the loaded library (tests: re-read the environment on the next call)."""
    global _lib, _status, _threaded, _elementwise
    _lib, _status, _threaded, _elementwise = None, None, False, False


def elementwise() -> ctypes.CDLL | None:
    """The library when the element-wise wrappers (ELU, LayerNorm + tanh, the critic input)
    should use it: an AVX-512 build, or ``SKIMO_NATIVE=all``; None otherwise."""
    lib = library()
    return lib if _elementwise else None


def threaded() -> bool:
    """Whether the loaded kernels split big work over torch's threads (see the module doc)."""
    library()
    return _threaded


# ------------------------------------------------------------------------------------------------
# Tensor wrappers


def _layout(x: Tensor) -> tuple[int, int, int, int, int] | None:
    """(n0, s0, n1, s1, m) of a float32 CPU tensor of <= 3 dims whose last dim is contiguous."""
    if x.dtype != torch.float32 or x.device.type != "cpu" or x.dim() > 3 or x.numel() == 0:
        return None
    if x.dim() == 0:
        return (1, 0, 1, 0, 1)
    if x.shape[-1] > 1 and x.stride(-1) != 1:
        return None
    shape, strides = [1, 1, *x.shape][-3:], [0, 0, *x.stride()][-3:]
    return (shape[0], strides[0], shape[1], strides[1], shape[2])


_ZERO: dict[tuple[torch.dtype, torch.device], Tensor] = {}


def _zero(like: Tensor) -> Tensor:
    """A cached 0-dim zero of ``like``'s dtype and device (clamp's tensor ``min``: a Python
    scalar there would cost a conversion per call)."""
    key = (like.dtype, like.device)
    z = _ZERO.get(key)
    if z is None:
        z = _ZERO[key] = torch.zeros((), dtype=like.dtype, device=like.device)
    return z


def _torch_elu(x: Tensor, out: Tensor, scratch: Tensor | None = None) -> None:
    """out = ELU(x) with PyTorch ops, clamp(x, 0, e^x - 1) in 3 passes (identical to ELU up to
    6e-8 absolute, ~2.5x faster than F.elu): for x > 0, e^x - 1 >= x (e^x may be inf); for
    x <= 0, e^x - 1 <= 0 = min and clamp returns max. ``scratch``: x's shape, or None; out may
    be x, and is used as the scratch when it is not."""
    t = torch.exp(x, out=scratch if out is x else out).sub_(1.0)
    torch.clamp(x, min=_zero(x), max=t, out=out)


def _torch_elu_(x: Tensor, scratch: Tensor | None = None) -> None:
    _torch_elu(x, x, scratch)


def elu_(x: Tensor, scratch: Tensor | None = None) -> Tensor:
    """ELU (alpha = 1) in place; x: any float tensor (the native kernel: float32 on CPU, <= 3
    dims, last dim contiguous, see _native_size_ok; otherwise PyTorch ops, using ``scratch`` of
    x's shape when given)."""
    lib, lay = elementwise(), _layout(x)
    if lib is None or lay is None or not _native_size_ok(x.numel()):
        _torch_elu_(x, scratch)
    else:
        lib.skimo_elu(x.data_ptr(), *lay)
    return x


# A library without shared threads (see the module doc) runs each kernel on one thread. With
# several torch threads, PyTorch splits an element-wise op over them, which pays off once each
# thread gets a large share. Measured on 2 threads: Maze pre-training, whose fused chunks are
# 196-261 k elements, ran 5-15 % slower with one-thread native ELU on them, while a Maze plan
# (64-139 k-element activations) ran 10 % faster (60 against 66 ms per plan). Hence such a
# library takes only ops below 96 k elements per torch thread; a threaded one takes all.
SERIAL_ELEMS_PER_THREAD = 3 << 15


def _native_size_ok(numel: int) -> bool:
    """Whether the native kernel should take an op over ``numel`` elements."""
    if _threaded:  # checked first: this runs before every kernel call
        return True
    threads = torch.get_num_threads()
    return threads == 1 or numel < SERIAL_ELEMS_PER_THREAD * threads


def elu_out(x: Tensor, out: Tensor) -> Tensor:
    """out = ELU(x) (out may be x): the native kernel when :func:`try_elu_out` applies, else
    PyTorch ops."""
    if not try_elu_out(x, out):
        _torch_elu(x, out)
    return out


def _flat(x: Tensor) -> bool:
    return x.dtype == torch.float32 and x.device.type == "cpu" and x.is_contiguous()


def try_elu_out(x: Tensor, out: Tensor) -> bool:
    """out = ELU(x) with the native kernel when it applies (contiguous float32 CPU tensors of
    one shape; out may be x); False (nothing written) otherwise."""
    lib = elementwise()
    if lib is None or not (_flat(x) and _flat(out)) or x.shape != out.shape:
        return False
    if not _native_size_ok(x.numel()):
        return False
    lib.skimo_elu_out(x.data_ptr(), out.data_ptr(), x.numel())
    return True


def bias_elu_(y: Tensor, bias: Tensor) -> Tensor:
    """y = ELU(y + bias) in place; y [E, M, n], bias [E, 1, n] (an ensemble layer after its
    bmm): one native pass where it applies (as :func:`try_elu_out`), else add_ and
    :func:`elu_`."""
    lib = elementwise()
    if lib is not None and _flat(y) and _flat(bias) and y.dim() == 3 and _native_size_ok(y.numel()):
        e, m, n = y.shape
        if bias.shape == (e, 1, n):
            lib.skimo_bias_elu(y.data_ptr(), e, m, n, bias.data_ptr())
            return y
    return elu_(y.add_(bias))


def try_elu_grad(g: Tensor, out: Tensor, dst: Tensor) -> bool:
    """dst = g * ELU'(x) = g * (1 + min(out, 0)) from the ELU output ``out`` with the native
    kernel when it applies (as :func:`try_elu_out`; dst may be g); False otherwise."""
    lib = elementwise()
    if lib is None or not (_flat(g) and _flat(out) and _flat(dst)):
        return False
    if not g.shape == out.shape == dst.shape or not _native_size_ok(g.numel()):
        return False
    lib.skimo_elu_grad(g.data_ptr(), out.data_ptr(), dst.data_ptr(), g.numel())
    return True


def bind_elu_(x: Tensor, scratch: Tensor | None = None) -> Callable[[], None]:
    """A no-argument callable applying :func:`elu_` to the fixed tensor (view) ``x``, with the
    kernel choice and layout resolved once: in a hot loop a call is one ctypes call. The
    callable keeps ``x`` (and ``scratch``) alive."""
    lib, lay = elementwise(), _layout(x)
    if lib is None or lay is None or not _native_size_ok(x.numel()):
        return partial(_torch_elu_, x, scratch)
    call = partial(lib.skimo_elu, x.data_ptr(), *lay)
    call.keep = x  # type: ignore[attr-defined]  # the pointer's owner stays alive
    return call


def _torch_ln_tanh(y: Tensor, w: Tensor, b: Tensor, eps: float, out: Tensor) -> None:
    r = y.square().sum(-2, keepdim=True).add_(eps).rsqrt_()  # [..., 1, M]
    torch.tanh(torch.addcmul(b[..., None], y, w[..., None] * r), out=out)


def try_ln_tanh(y: Tensor, w: Tensor, b: Tensor, eps: float, out: Tensor) -> bool:
    """:func:`ln_tanh_` with the native kernel when it applies; False (nothing written) else."""
    lib, ly, lo = elementwise(), _layout(y), _layout(out)
    if lib is None or ly is None or lo is None or not _native_size_ok(y.numel()):
        return False
    if (ly[0], ly[2], ly[4]) != (lo[0], lo[2], lo[4]) or w.numel() != ly[0] * ly[2]:
        return False
    if not (w.dtype == b.dtype == torch.float32 and w.is_contiguous() and b.is_contiguous()):
        return False
    if b.numel() != w.numel():
        return False
    n0, s0, u, s1, m = ly
    lib.skimo_ln_tanh(
        y.data_ptr(), n0, s0, u, s1, m, w.data_ptr(), b.data_ptr(), float(eps),
        out.data_ptr(), lo[1], lo[3],
    )  # fmt: skip
    return True


def ln_tanh_(y: Tensor, w: Tensor, b: Tensor, eps: float, out: Tensor) -> Tensor:
    """out = tanh(y * w / sqrt(sum_i y_i^2 + eps) + b), the sum over dim -2; returns out.

    y, out: [u, M] or [E, u, M] (out may be y); w, b: [u] or [E, u], contiguous. With y
    centred over dim -2, w = LayerNorm weight * sqrt(u) and eps = u * LayerNorm eps, this is
    tanh(LayerNorm(y) * weight + bias) of feature-major activations (features on dim -2).
    """
    if not try_ln_tanh(y, w, b, eps, out):
        _torch_ln_tanh(y, w.view(y.shape[:-1]), b.view(y.shape[:-1]), eps, out)
    return out


def try_round_trip_moments(
    loc: Tensor, scale: Tensor, noise: Tensor, center: Tensor, need_grad: bool
) -> Tensor | None:
    """The moments of the Monte-Carlo KL's round-tripped samples in one native pass.

    loc, scale, center [P...], noise [K, P...] (float32, CPU, contiguous): with
    x = loc + scale * noise_k, x' = atanh(clamp(tanh(x), +-0.99999997)), d = x' - center and
    mask = [|tanh x| <= 0.99999997], returns [6, P...] = means over k of (d, d^2, mask,
    mask*noise, mask*d, mask*noise*d), or only the first two rows without ``need_grad``
    (``distributions._RoundTripMoments``). None (nothing computed) when the kernel does not
    apply: no library, a build without AVX-512 (its plain loops call libm per value and lose
    to PyTorch's vectorised ops), or other tensors. Used whatever torch's thread count: even
    on one thread it beats PyTorch's ops on two at the MC-KL's sizes (benchmarks/native.py).
    """
    lib = library()
    if lib is None or not lib.skimo_simd():
        return None
    if not all(_flat(t) for t in (loc, scale, noise, center)):
        return None
    if not (loc.shape == scale.shape == center.shape == noise.shape[1:]) or noise.dim() < 2:
        return None
    p = loc.numel()
    out = loc.new_empty(6 if need_grad else 2, *loc.shape)
    lib.skimo_rt_moments(
        loc.data_ptr(), scale.data_ptr(), noise.data_ptr(), center.data_ptr(),
        noise.shape[0], p, out.data_ptr(), int(need_grad),
    )  # fmt: skip
    return out


def _critic_in_ok(lib: ctypes.CDLL | None, u: int, *tensors: Tensor) -> bool:
    return lib is not None and u % 16 == 0 and all(_flat(t) for t in tensors)


def try_critic_in_fwd(
    y: Tensor, bias: Tensor, lnw: Tensor, lnb: Tensor, eps: float, out: Tensor,
    xhat: Tensor | None, rstd: Tensor | None,
) -> bool:  # fmt: skip
    """The Critic heads' input block (``nets._CriticInput``) in one native pass per row.

    y [M, E*u] (the shared first matmul), bias / lnw / lnb [E, u]: out [E, M, u] =
    tanh(LayerNorm(y[:, e] + bias[e]) * lnw[e] + lnb[e]); xhat [E, M, u] and rstd [E, M] (for
    the backward) are written when given. False (nothing written) when the kernel does not
    apply (no library, tensors other than contiguous float32 CPU ones, u not a multiple of 16).
    Used whatever torch's thread count: one pass instead of ~10 PyTorch ops, it won on two
    threads even before the kernels had threads (Maze downstream update: 97 vs 103 ms).
    """
    lib = elementwise()
    e, m, u = out.shape
    extra = [t for t in (xhat, rstd) if t is not None]
    if not _critic_in_ok(lib, u, y, bias, lnw, lnb, out, *extra):
        return False
    assert lib is not None
    lib.skimo_critic_in_fwd(
        y.data_ptr(), y.stride(0), m, e, u, bias.data_ptr(), lnw.data_ptr(), lnb.data_ptr(),
        float(eps), out.data_ptr(), 0 if xhat is None else xhat.data_ptr(),
        0 if rstd is None else rstd.data_ptr(),
    )  # fmt: skip
    return True


def try_critic_in_bwd(
    g: Tensor, t: Tensor, xhat: Tensor, rstd: Tensor, lnw: Tensor, gy: Tensor,
    dbias: Tensor, dlnw: Tensor, dlnb: Tensor,
) -> bool:  # fmt: skip
    """Backward of :func:`try_critic_in_fwd`: g, t, xhat [E, M, u], rstd [E, M], lnw [E, u] ->
    gy [M, E*u] (the gradient of y) and dbias, dlnw, dlnb [E, u]. False when not applicable."""
    lib = elementwise()
    e, m, u = g.shape
    if not _critic_in_ok(lib, u, g, t, xhat, rstd, lnw, gy, dbias, dlnw, dlnb):
        return False
    assert lib is not None
    work = g.new_empty(lib.skimo_critic_in_bwd_scratch(m, e, u))  # per-row-block partial sums
    lib.skimo_critic_in_bwd(
        g.data_ptr(), t.data_ptr(), xhat.data_ptr(), rstd.data_ptr(), m, e, u, lnw.data_ptr(),
        gy.data_ptr(), gy.stride(0), dbias.data_ptr(), dlnw.data_ptr(), dlnb.data_ptr(),
        work.data_ptr(),
    )  # fmt: skip
    return True


def try_kl_normal(key: int, out: Tensor) -> bool:
    """out = the first ``out.numel()`` standard normals of ``key``'s Philox4x32-10 / Box-Muller
    stream (``distributions.kl_noise`` defines it) in one native pass; False (nothing written)
    without the library or for an out other than a contiguous float32 CPU tensor. The AVX-512
    build writes 64 normals per Philox call; the plain C loop gives the same 32-bit words."""
    lib = library()
    if lib is None or not _flat(out) or not 0 <= key < 2**64:
        return False
    lib.skimo_kl_normal(key & 0xFFFFFFFF, key >> 32, out.numel(), out.data_ptr())
    return True
