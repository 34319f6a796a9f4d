"""The ε-prediction behaviour-cloning loss, and EDP's one-step action estimate built on it.

BC loss (DDPM; Diffusion-QL ``agents/diffusion.py`` ``p_losses``/``loss``): ``t ~ U{0..T−1}``,
``ε ~ N(0, I)``, ``a_t = q_sample(a, t, ε)``, ``L = ‖ε_θ(a_t, t, s) − ε‖²``. ``reduction="mean"``
averages over batch *and* action dimensions (DQL's ``WeightedL2``, EDP's ``mse_loss``);
``"sum_actions"`` sums over action dimensions then averages over the batch (IDQL's
``((eps_pred − noise)**2).sum(-1).mean()``, ``act_dim`` times larger). Optional per-sample
weights (IDQL's advantage-weighted variants) multiply the per-sample loss.

EDP (Kang et al. 2023; sail-sg/edp ``diffusion/dql.py`` ``get_diff_terms``): the Q-loss is taken
on ``â_0 = (a_t − √(1−ᾱ_t)·ε̂)/√ᾱ_t`` clipped to ±1, computed from the *same* ``a_t``, ``t`` and
``ε̂`` as the BC loss, so EDP's actor step costs one denoiser call instead of a T-step chain.
:func:`epsilon_loss_terms` returns those intermediates and :func:`one_step_action` forms â_0.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from torch import Tensor

from modhub import rng
from modhub.diffusion.schedules import NoiseSchedule
from modhub.diffusion.types import Denoiser
from modhub.errors import ConfigError, ShapeMismatch
from modhub.rng import Source


@dataclass(frozen=True)
class BCTerms:
    """Everything one ε-loss evaluation computed (``loss`` carries the graph to the denoiser)."""

    loss: Tensor
    t: Tensor
    noise: Tensor
    a_t: Tensor
    eps_hat: Tensor


def epsilon_loss_terms(
    model: Denoiser,
    schedule: NoiseSchedule,
    action: Tensor,
    state: Tensor,
    *,
    generator: Source,
    weights: Tensor | None = None,
    reduction: Literal["mean", "sum_actions"] = "mean",
) -> BCTerms:
    """One Monte-Carlo sample of the ε-prediction loss, with its intermediates (see module doc).

    With :class:`~modhub.rng.MemberGenerators` the tensors carry a leading member axis and the
    loss is one value per member (``(S,)``), each member's batch mean.
    """
    if action.dim() < 2:
        raise ShapeMismatch(f"epsilon loss: actions must be (batch..., act_dim); got {tuple(action.shape)}")
    batch = tuple(action.shape[:-1])
    t = schedule.sample_steps(batch, generator=generator, device=action.device)
    noise = rng.randn(action.shape, generator, device=action.device, dtype=action.dtype)
    a_t = schedule.q_sample(action, t, noise)
    eps_hat = model(a_t, schedule.model_time(t), state)
    if eps_hat.shape != noise.shape:
        raise ShapeMismatch(f"denoiser returned {tuple(eps_hat.shape)}; expected {tuple(noise.shape)}")
    sq = (eps_hat - noise).square()
    if reduction == "mean":
        per_sample = sq.mean(dim=-1)
    elif reduction == "sum_actions":
        per_sample = sq.sum(dim=-1)
    else:
        raise ConfigError(f"unknown epsilon-loss reduction {reduction!r}; expected 'mean' or 'sum_actions'")
    if weights is not None:
        if tuple(weights.shape) != batch:
            raise ShapeMismatch(f"epsilon loss weights must have the batch shape {batch}; got {tuple(weights.shape)}")
        per_sample = per_sample * weights
    return BCTerms(loss=rng.batch_mean(per_sample, generator), t=t, noise=noise, a_t=a_t, eps_hat=eps_hat)


def epsilon_loss(
    model: Denoiser,
    schedule: NoiseSchedule,
    action: Tensor,
    state: Tensor,
    *,
    generator: Source,
    weights: Tensor | None = None,
    reduction: Literal["mean", "sum_actions"] = "mean",
) -> Tensor:
    """The scalar BC loss only (see :func:`epsilon_loss_terms`)."""
    return epsilon_loss_terms(
        model, schedule, action, state, generator=generator, weights=weights, reduction=reduction
    ).loss


def one_step_action(schedule: NoiseSchedule, terms: BCTerms, clip: float | None = 1.0) -> Tensor:
    """EDP's action approximation ``â_0`` from a BC evaluation, differentiable in the denoiser."""
    return schedule.predict_x0(terms.a_t, terms.t, terms.eps_hat, clip=clip)
