"""Mish as one fused CPU kernel for the forward and one for the backward (issue 12).

Why: Mish is the activation of every DQL/EDP/IDQL network, and ``torch.profiler`` puts
``aten::mish`` + ``aten::mish_backward`` at about 40 % of the DQL training step on this project's
development CPUs (``bench/results/speed.md``): ATen evaluates ``x·tanh(log1p(eˣ))`` with three
transcendental functions per element, and a 256×256 call costs as much as the 256×256×256 matmul
beside it. Algebraically ``tanh(softplus(x)) = n / (n + 2)`` with ``n = eˣ(eˣ + 2)``, so one
``exp`` serves the forward, and with ``σ(x) = eˣ / (1 + eˣ)`` the derivative
``tanh(sp) + x·σ(x)·(1 − tanh(sp)²)`` needs the same one. Composed from eager ops these would make
several passes over memory (``bench/probes/mish_ab.py``: slower than ATen), so each is one C loop.

Why a C loop built here and not inductor (which generated the first version of this kernel):
measured on the development CPU (AMD EPYC, AVX2, one thread, 2¹⁶ elements), the C loop takes 87 µs
forward and 103 µs backward against inductor's 130 and 162, called through ``ctypes`` for a few
µs against inductor's guard-free 17, at any length (inductor's was compiled for one length); and
importing inductor costs about 146 MB of resident memory per process (a 1M-transition training
run's budget is 450 MB) and seconds of start-up. The loop is plain C compiled by the system
compiler with ``-O3 -march=native -fno-math-errno -fno-trapping-math``, which vectorises ``expf``
through glibc's ``libmvec`` while keeping IEEE NaN semantics (``-ffast-math`` would vectorise too,
but it assumes no NaN and, measured, turned a NaN input's gradient into a finite one: a NaN loss
must stay visible to the divergence guard). Every build is checked against ATen before it is used,
NaN inputs included.
The shared object is cached per machine (:func:`modhub.settings.kernel_cache_dir`), keyed by the
source, the flags, the compiler's version and the CPU's feature flags, and written atomically, so
concurrent first calls cannot load a half-written file.

The module is a drop-in ``nn.Mish`` (same class hierarchy, no parameters, same state dict), so
artifacts do not record whether a run used the fused kernel; the values agree with ATen's to
about 4e-6 absolute (float rounding of a different formula).

``MODHUB_FUSED_MISH`` chooses: ``auto`` (default: fused where it applies, if the kernel builds and
passes its check on this machine), ``on`` (fused, and a build failure is an error), ``off``
(ATen's). The fused path applies to contiguous float32 CPU tensors of at least ``MIN_NUMEL``
elements (below it ATen's per-call cost is as low) when torch runs one intra-op thread (the loop
is single-threaded; with more threads ATen's parallel kernel is the better choice) and outside an
enclosing ``torch.compile`` (which fuses ATen's Mish itself); a ``torch.jit.trace`` without
gradients records it as the dispatcher op ``modhub::mish`` (which decides again at every call, so
a graph traced with it follows the mode and the thread count of the moment it runs); everything
else (CUDA, bf16, ``meta``) takes ATen's kernel. Its backward is first-order only
(``once_differentiable``): nothing in modhub differentiates twice, and the gradient it returns
has no graph, so a double backward raises instead of silently returning zeros.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import threading
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

import torch
from torch import nn
from torch.autograd.function import once_differentiable

from modhub.errors import ConfigError
from modhub.settings import kernel_cache_dir

Mode = Literal["auto", "on", "off"]
MODES: tuple[str, ...] = ("auto", "on", "off")

#: below this many elements ATen's kernel is used. Measured (AMD EPYC, one thread, forward +
#: backward through autograd): 2,048 elements 92 µs fused vs 88 ATen (break-even), 4,096 94 vs 126,
#: 12,800 (DQL's 50 inference candidates × 256) 113 vs 279; without a graph the loop is faster at
#: every size (256 elements 2.8 vs 3.9 µs), but small calls are not worth a second threshold
MIN_NUMEL = 2048

#: above 20, Mish(x) = x to float32 precision, and e^x·e^x would overflow; the loops keep ``x`` there
_SOURCE = r"""
#include <math.h>
#include <stddef.h>

/* glibc's vector expf (libmvec) for the vectoriser; <math.h> declares it only under -ffast-math */
float expf(float) __attribute__((__simd__("notinbranch")));

void modhub_mish_forward(const float *restrict x, float *restrict y, ptrdiff_t n) {
  for (ptrdiff_t i = 0; i < n; ++i) {
    float xi = x[i];
    float e = expf(xi < 20.0f ? xi : 20.0f);
    float m = e * (e + 2.0f);
    y[i] = xi > 20.0f ? xi : xi * m / (m + 2.0f);
  }
}

void modhub_mish_backward(const float *restrict x, const float *restrict g, float *restrict out,
                          ptrdiff_t n) {
  for (ptrdiff_t i = 0; i < n; ++i) {
    float xi = x[i];
    float e = expf(xi < 20.0f ? xi : 20.0f);
    float m = e * (e + 2.0f);
    float t = m / (m + 2.0f);
    float s = e / (1.0f + e);
    out[i] = xi > 20.0f ? g[i] : g[i] * (t + xi * s * (1.0f - t * t));
  }
}
"""

#: IEEE arithmetic (NaN in, NaN out), minus errno and traps, which alone keep the loop scalar
_FLAGS = ("-O3", "-march=native", "-fno-math-errno", "-fno-trapping-math", "-shared", "-fPIC")
#: libmvec (glibc's vectorised libm) first; a libc without it still builds, with scalar expf
_LINK_CHOICES: tuple[tuple[str, ...], ...] = (("-lmvec", "-lm"), ("-lm",))

Forward = Callable[[torch.Tensor], torch.Tensor]
Backward = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


class _Kernels:
    """The built pair, loaded once per process on first use."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.forward: Forward | None = None
        self.backward: Backward | None = None
        self.failed: str | None = None
        self.override: str | None = None

    def mode(self) -> str:
        raw = (self.override or os.environ.get("MODHUB_FUSED_MISH", "auto")).strip().lower()
        if raw not in MODES:
            raise ConfigError(f"MODHUB_FUSED_MISH must be one of {list(MODES)}, got {raw!r}")
        return raw

    def ready(self) -> bool:
        """Whether the fused kernels are usable now, building them on the first call."""
        mode = self.mode()
        if mode == "off":
            return False
        if self.forward is not None:
            return True
        if self.failed is not None:
            if mode == "on":
                raise ConfigError(f"MODHUB_FUSED_MISH=on but the fused Mish kernel did not compile: {self.failed}")
            return False
        with self.lock:
            if self.forward is None and self.failed is None:
                self._build()
        return self.ready()

    def _build(self) -> None:
        try:
            with torch.inference_mode(False), torch.no_grad():  # the first Mish may run in any mode
                forward, backward = _compile()
                _check(forward, backward)
        except Exception as exc:  # any build or check failure means: use ATen's kernel
            self.failed = f"{type(exc).__name__}: {exc}".splitlines()[0][:300]
            if self.mode() == "auto":
                warnings.warn(f"fused Mish unavailable, using ATen's ({self.failed}); set MODHUB_FUSED_MISH=off "
                              "to silence this", RuntimeWarning, stacklevel=4)
            return
        self.forward, self.backward = forward, backward


def _check(forward: Forward, backward: Backward) -> None:
    """The built loops against ATen: 1e-5 on a wide grid of finite inputs, and NaN in gives NaN out.

    At ±inf the loops return Mish's limits (the backward gives 1 at +inf where ATen's gives NaN),
    so infinite inputs are not compared.
    """
    grid = torch.linspace(-30.0, 30.0, 4096)
    special = torch.tensor([float("nan"), float("inf"), -float("inf"), 1e30, -1e30, 0.0, 88.0, -104.0, 20.0])
    probe = torch.cat([grid, special, special.flip(0)])
    grad = torch.linspace(-1.0, 1.0, probe.numel())
    nan_in, finite_in = probe.isnan(), probe.isfinite()
    got_f, want_f = forward(probe), nn.functional.mish(probe)
    got_b, want_b = backward(probe, grad), torch.ops.aten.mish_backward(grad, probe)
    for name, got, want in (("forward", got_f, want_f), ("backward", got_b, want_b)):
        if not got[nan_in].isnan().all():
            raise RuntimeError(f"built Mish {name} turns NaN into a number (the compiler's fast-math?)")
        err = (got[finite_in] - want[finite_in]).abs().max().item()
        if not err <= 1e-5:
            raise RuntimeError(f"built Mish {name} disagrees with ATen's by {err:.3g}")


def _cpu_flags() -> str:
    """The CPU's feature flags (``-march=native`` builds for them): part of the cache key."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _compiler() -> str:
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
    if not cc:
        raise RuntimeError("no C compiler found (set CC, or install gcc)")
    return cc


def _build_library() -> Path:
    """The shared object for this machine: from the cache, else compiled and published atomically."""
    cc = _compiler()
    version = subprocess.run([cc, "--version"], capture_output=True, text=True, check=False).stdout
    key = hashlib.sha256("\0".join([_SOURCE, " ".join(_FLAGS), version, _cpu_flags()]).encode()).hexdigest()[:24]
    cache = kernel_cache_dir()
    target = cache / f"mish-{key}.so"
    if target.is_file():
        return target
    cache.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=cache, prefix=".build-") as tmp:
        src = Path(tmp) / "mish.c"
        src.write_text(_SOURCE)
        out = Path(tmp) / "mish.so"
        errors = []
        for link in _LINK_CHOICES:
            done = subprocess.run([cc, *_FLAGS, str(src), "-o", str(out), *link],
                                  capture_output=True, text=True, check=False)
            if done.returncode == 0:
                os.replace(out, target)  # atomic: a concurrent builder publishes the same bytes
                return target
            errors.append(done.stderr.strip().splitlines()[-1] if done.stderr.strip() else f"exit {done.returncode}")
    raise RuntimeError(f"{cc} could not build the Mish kernel: {errors[-1]}")


def _compile() -> tuple[Forward, Backward]:
    """The two loops as tensor functions (contiguous float32 CPU in, a new tensor out)."""
    path = _build_library()
    lib = ctypes.CDLL(str(path))
    fwd, bwd = lib.modhub_mish_forward, lib.modhub_mish_backward
    fwd.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_ssize_t]
    bwd.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_ssize_t]
    fwd.restype = bwd.restype = None

    def forward(x: torch.Tensor) -> torch.Tensor:
        y = torch.empty_like(x)
        fwd(x.data_ptr(), y.data_ptr(), x.numel())
        return y

    def backward(x: torch.Tensor, grad: torch.Tensor) -> torch.Tensor:
        out = torch.empty_like(x)
        bwd(x.data_ptr(), grad.data_ptr(), out.data_ptr(), x.numel())
        return out

    return forward, backward


_KERNELS = _Kernels()


def set_fused_mish(mode: str | None) -> None:
    """Override ``MODHUB_FUSED_MISH`` in this process (``None``: back to the environment)."""
    if mode is not None and mode not in MODES:
        raise ConfigError(f"fused Mish mode must be one of {list(MODES)}, got {mode!r}")
    _KERNELS.override = mode


def fused_mish_status() -> dict[str, Any]:
    """What this process uses, for ``bench speed`` and run metadata: mode, compiled, failure."""
    return {"mode": _KERNELS.mode(), "compiled": _KERNELS.forward is not None, "failed": _KERNELS.failed}


class _FusedMishFunction(torch.autograd.Function):
    """Built forward; the backward recomputes from ``x`` (saving ``x`` only, as ATen does)."""

    @staticmethod
    def forward(ctx: Any, x: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(x)
        assert _KERNELS.forward is not None
        return _KERNELS.forward(x)

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, grad: torch.Tensor) -> torch.Tensor:
        (x,) = ctx.saved_tensors
        assert _KERNELS.backward is not None
        return _KERNELS.backward(x, grad.contiguous())


def _fusable(x: torch.Tensor) -> bool:
    return (not torch.compiler.is_compiling() and x.numel() >= MIN_NUMEL and x.device.type == "cpu"
            and x.dtype == torch.float32 and x.is_contiguous() and torch.get_num_threads() == 1)


@torch.library.custom_op("modhub::mish", mutates_args=())
def _traced_mish(x: torch.Tensor) -> torch.Tensor:
    """The fused forward as a dispatcher op, so that a ``torch.jit.trace`` graph records and replays it.

    Why: ``PreparedPolicy``'s ``trace`` backend runs the inference chain as a TorchScript graph,
    which cannot call ``ctypes``; through this op the traced chain uses the same kernel as eager
    calls, so its actions stay identical to the generic path's. Forward only: traced graphs run
    under ``inference_mode``; a graph that needs gradients is traced with ATen's Mish instead.
    """
    if _fusable(x) and _KERNELS.mode() != "off" and _KERNELS.forward is not None:
        return _KERNELS.forward(x)
    return nn.functional.mish(x)


@_traced_mish.register_fake
def _(x: torch.Tensor) -> torch.Tensor:
    return torch.empty_like(x)


def mish(x: torch.Tensor) -> torch.Tensor:
    """Mish through the fused kernels where they apply (see the module docstring), else ATen's."""
    if _fusable(x) and _KERNELS.ready():
        # torch.jit re-exports is_tracing outside its __all__, and leaves it unannotated
        if torch.jit.is_tracing():  # type: ignore[attr-defined,no-untyped-call]
            if x.requires_grad and torch.is_grad_enabled():
                return nn.functional.mish(x)  # the op has no backward: record ATen's
            return torch.ops.modhub.mish(x)  # type: ignore[no-any-return]
        if x.requires_grad and torch.is_grad_enabled():
            # torch leaves Function.apply unannotated
            return _FusedMishFunction.apply(x)  # type: ignore[no-untyped-call,no-any-return]
        assert _KERNELS.forward is not None
        return _KERNELS.forward(x)  # no graph to record: skip autograd's per-call cost
    return nn.functional.mish(x)


class Mish(nn.Mish):
    """``nn.Mish`` computed by :func:`mish`: same module type and state dict, a faster CPU kernel."""

    def forward(self, input: torch.Tensor) -> torch.Tensor:
        """Apply Mish elementwise."""
        return mish(input)
