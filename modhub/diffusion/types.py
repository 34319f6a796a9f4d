"""What the samplers need from the outside: a denoiser callable and, optionally, a per-step hook.

``modhub.diffusion`` must not import ``modhub.nn`` (same layer), so a denoiser is anything
callable as ``model(a_t, t, state) -> ε̂`` (diffusers' model/scheduler split): a
``modhub.nn`` network, an EMA copy, or a closed-form function in a test.

A :class:`StepHook` sees each reverse step just before its noise is added and returns the
(possibly shifted) next action mean. That is where inference-time guidance acts
(``modhub.guidance``'s gradient shift, ``a ← a + λ·∇ₐQ/(‖∇ₐQ‖ + ε)``), without the sampler
knowing anything about critics.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

from torch import Tensor

if TYPE_CHECKING:
    from modhub.diffusion.schedules import NoiseSchedule


class Denoiser(Protocol):
    """``ε̂ = model(a_t, t, state)``; ``t`` is a scalar or one value per sample."""

    def __call__(self, x: Tensor, t: Tensor, state: Tensor) -> Tensor: ...


@dataclass(frozen=True)
class DenoiseStep:
    """One reverse step, as a hook sees it.

    ``index`` is the 0-based schedule step being left (``T−1 … 0``; a few-step sampler visits a
    subset); ``x_t`` the current noisy action; ``x0_hat`` the denoiser's clean-action estimate
    (after the sampler's clipping); ``mean`` the next action before noise is added (DDPM: the
    posterior mean; DDIM/DPM-Solver: the deterministic update); ``final`` is true on the step
    that produces the returned action.
    """

    index: int
    x_t: Tensor
    x0_hat: Tensor
    mean: Tensor
    state: Tensor
    schedule: NoiseSchedule
    final: bool


class StepHook(Protocol):
    """Returns the next action mean to use in place of ``step.mean`` (same shape)."""

    def __call__(self, step: DenoiseStep) -> Tensor: ...
