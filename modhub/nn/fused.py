"""Mish as one fused CPU kernel for the forward and one for the backward (issue 12).

Why: Mish is the activation of every DQL/EDP/IDQL network, and ``torch.profiler`` puts
``aten::mish`` + ``aten::mish_backward`` at about 40 % of the DQL training step on this project's
development CPUs (``bench/results/speed.md``): ATen evaluates ``x·tanh(log1p(eˣ))`` with three
transcendental functions per element, and a 256×256 call costs as much as the 256×256×256 matmul
beside it. Algebraically ``tanh(softplus(x)) = n / (n + 2)`` with ``n = eˣ(eˣ + 2)``, so one
``exp`` serves the forward, and with ``σ(x) = eˣ / (1 + eˣ)`` the derivative
``tanh(sp) + x·σ(x)·(1 − tanh(sp)²)`` needs only one more. Composed from eager ops that would
make several passes over memory (``bench/probes/mish_ab.py``: slower than ATen), so both are
compiled by inductor (torch's C++ code generator: one vectorised loop each), for one flat length
(``CHUNK``) so that calling them needs no shape guards.

The module is a drop-in ``nn.Mish`` (same class hierarchy, no parameters, same state dict), so
artifacts do not record whether a run used the fused kernel; the values agree with ATen's to
about 2e-6 absolute (float rounding of a different formula).

``MODHUB_FUSED_MISH`` chooses: ``auto`` (default: fused where it applies, if the first compile
succeeds on this machine), ``on`` (fused, and a compile failure is an error), ``off`` (ATen's).
The fused path applies to contiguous float32 CPU tensors of at least ``CHUNK`` elements (a
training batch of 256 through a 256-wide layer; smaller calls are dominated by per-call costs,
where ATen is as good) outside ``torch.jit`` tracing and outside an enclosing ``torch.compile``
(which fuses ATen's Mish itself); everything else (CUDA, bf16, ``meta``) takes ATen's kernel.
Its backward is first-order only (``once_differentiable``): nothing in modhub differentiates
twice, and the gradient it returns has no graph, so a double backward raises instead of
silently returning zeros.
"""

from __future__ import annotations

import os
import threading
import warnings
from collections.abc import Callable
from typing import Any, Literal

import torch
from torch import nn
from torch.autograd.function import once_differentiable

from modhub.errors import ConfigError

Mode = Literal["auto", "on", "off"]
MODES: tuple[str, ...] = ("auto", "on", "off")

#: above this, Mish(x) = x to float32 precision, and e^x·e^x would overflow
_LINEAR_ABOVE = 20.0


def _forward(x: torch.Tensor) -> torch.Tensor:
    """Mish through one exp: ``x · n / (n + 2)``, ``n = eˣ(eˣ + 2)``."""
    e = torch.exp(torch.clamp(x, max=_LINEAR_ABOVE))
    n = e * (e + 2.0)
    return torch.where(x > _LINEAR_ABOVE, x, x * n / (n + 2.0))


def _backward(x: torch.Tensor, grad: torch.Tensor) -> torch.Tensor:
    """``grad · (tanh(sp) + x·σ(x)·(1 − tanh(sp)²))`` from one exp (``tanh(sp) = n/(n+2)``)."""
    e = torch.exp(torch.clamp(x, max=_LINEAR_ABOVE))
    n = e * (e + 2.0)
    t = n / (n + 2.0)
    sigmoid = e / (1.0 + e)
    return torch.where(x > _LINEAR_ABOVE, grad, grad * (t + x * sigmoid * (1.0 - t * t)))


#: the fused kernels are compiled for one flat length (static shapes: guard-free calls, about 17 µs
#: each, against 70-200 µs per call through ``torch.compile``'s guards); longer tensors are walked
#: in chunks of it, shorter ones and the tail take ATen's kernel. 2¹⁶ = one member's batch 256 × 256.
CHUNK = 1 << 16


class _Kernels:
    """The compiled pair, built once per process on first use (compiling costs seconds)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.forward: Callable[[torch.Tensor], torch.Tensor] | None = None
        self.backward: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None = None
        self.failed: str | None = None
        self.override: str | None = None

    def mode(self) -> str:
        raw = (self.override or os.environ.get("MODHUB_FUSED_MISH", "auto")).strip().lower()
        if raw not in MODES:
            raise ConfigError(f"MODHUB_FUSED_MISH must be one of {list(MODES)}, got {raw!r}")
        return raw

    def ready(self) -> bool:
        """Whether the fused kernels are usable now, compiling them on the first call."""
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
                probe = torch.linspace(-30.0, 30.0, CHUNK)
                grad = torch.linspace(-1.0, 1.0, CHUNK)
                err_f = (forward(probe) - nn.functional.mish(probe)).abs().max().item()
                err_b = (backward(probe, grad) - torch.ops.aten.mish_backward(grad, probe)).abs().max().item()
            if not (err_f <= 1e-5 and err_b <= 1e-5):
                raise RuntimeError(f"compiled Mish disagrees with ATen (forward {err_f:.3g}, backward {err_b:.3g})")
        except Exception as exc:  # any compiler failure means: use ATen's kernel
            self.failed = f"{type(exc).__name__}: {exc}".splitlines()[0][:300]
            if self.mode() == "auto":
                warnings.warn(f"fused Mish unavailable, using ATen's ({self.failed}); set MODHUB_FUSED_MISH=off "
                              "to silence this", RuntimeWarning, stacklevel=4)
            return
        self.forward, self.backward = forward, backward


def _compile() -> tuple[Callable[[torch.Tensor], torch.Tensor], Callable[[torch.Tensor, torch.Tensor], torch.Tensor]]:
    """Inductor kernels for one ``CHUNK``-long float32 vector, compiled straight from FX graphs.

    ``torch._inductor.compile`` returns the compiled graph's callable without dynamo's guards
    (the inputs are always contiguous ``CHUNK`` vectors, so there is nothing to guard). Inductor
    caches the generated code on disk, so later processes pay about a second, not a compile.
    """
    import torch._inductor
    import torch._inductor.config as inductor_config
    import torch.fx

    # one compile worker: a pool of compile subprocesses is no help on 2 cores and does not
    # survive the sweep's forked workers
    inductor_config.compile_threads = 1
    x, g = torch.zeros(CHUNK), torch.zeros(CHUNK)
    forward = torch._inductor.compile(torch.fx.symbolic_trace(_forward), [x])
    backward = torch._inductor.compile(torch.fx.symbolic_trace(_backward), [x, g])
    return forward, backward  # type: ignore[return-value]


def _aten_backward(x: torch.Tensor, grad: torch.Tensor) -> torch.Tensor:
    """ATen's Mish derivative with the fused kernel's argument order (ATen's is ``(grad, x)``)."""
    return torch.ops.aten.mish_backward(grad, x)


def _chunked(kernel: Callable[..., torch.Tensor], aten: Callable[..., torch.Tensor],
             *args: torch.Tensor) -> torch.Tensor:
    """``kernel`` over whole ``CHUNK``s of the flattened (contiguous) inputs, ``aten`` over the tail."""
    flat = [a.reshape(-1) for a in args]
    n = flat[0].numel()
    whole = n - n % CHUNK
    if whole == n == CHUNK:
        return kernel(*flat).view(args[0].shape)
    out = torch.empty_like(flat[0])
    for i in range(0, whole, CHUNK):
        out[i:i + CHUNK] = kernel(*(f[i:i + CHUNK] for f in flat))
    if whole < n:
        out[whole:] = aten(*(f[whole:] for f in flat))
    return out.view(args[0].shape)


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
    """Compiled forward; the backward recomputes from ``x`` (saving ``x`` only, as ATen does)."""

    @staticmethod
    def forward(ctx: Any, x: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(x)
        assert _KERNELS.forward is not None
        return _chunked(_KERNELS.forward, nn.functional.mish, x)

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, grad: torch.Tensor) -> torch.Tensor:
        (x,) = ctx.saved_tensors
        assert _KERNELS.backward is not None
        return _chunked(_KERNELS.backward, _aten_backward, x, grad.contiguous())


def _fusable(x: torch.Tensor) -> bool:
    # tracing first: a traced graph must not record the size test (it would bake in this input's size)
    return (not torch.jit.is_tracing() and not torch.compiler.is_compiling() and x.numel() >= CHUNK
            and x.device.type == "cpu" and x.dtype == torch.float32 and x.is_contiguous())


def mish(x: torch.Tensor) -> torch.Tensor:
    """Mish through the fused kernels where they apply (see the module docstring), else ATen's."""
    if _fusable(x) and _KERNELS.ready():
        return _FusedMishFunction.apply(x)  # type: ignore[no-any-return]
    return nn.functional.mish(x)


class Mish(nn.Mish):
    """``nn.Mish`` computed by :func:`mish`: same module type and state dict, a faster CPU kernel."""

    def forward(self, input: torch.Tensor) -> torch.Tensor:
        """Apply Mish elementwise."""
        return mish(input)
