"""Reverse-process samplers, separate from networks: DDPM ancestral, DDIM and DPM-Solver++ (2M).

All samplers share one signature, ``f(model, state, schedule, *, generator, grad, config, hook,
x_init) -> a_0``, take an explicit ``torch.Generator`` (same seed, same actions, bit for bit),
batch over any leading dimensions of ``state`` (``(B, N, obs_dim)`` states give ``B×N``
candidates in one pass; no Python loop per sample), and run either under ``torch.no_grad()``
(``grad=False``: inference, TD targets) or with the graph kept through every step
(``grad=True``: DQL back-propagates the Q-loss through all T denoiser calls).

**DDPM** (Ho et al. 2020), :class:`DDPMConfig`:

- ``DDPMConfig.dql()`` reproduces Diffusion-QL's ``p_sample_loop`` (``agents/diffusion.py``):
  ``x_T ~ N(0, I)``; per step ``x̂_0 = predict_x0`` clamped to ±max_action (``clip_denoised``),
  posterior mean, ``+ exp(½·log σ̃²)·z`` except at ``i = 0``; final clamp to ±max_action.
- ``DDPMConfig.idql()`` reproduces IDQL's ``ddpm_sampler`` (``jaxrl5/networks/diffusion.py``):
  no x̂_0 clamp, variance ``β_t`` instead of the posterior ``σ̃²``, the *sample* clamped to ±1
  after every step (``clip_sampler``), optional ``repeat_last`` extra ``i = 0`` steps, and a
  noise temperature.
- CleanDiffuser's ``x_T`` temperature (0.5 in its DQL pipeline) is ``init_scale``.

**DDIM** (Song et al. 2021, η = 0) and **DPM-Solver++(2M)** (Lu et al. 2022, Algorithm 2,
multistep second order in data prediction) are the fast few-step samplers for EDP-style
inference over a long training schedule (EDP: 1000 linear steps, 15 solver steps). Both visit
``steps`` indices ``round(linspace(T−1, 0, steps))`` and end at the clean action: the last update
(to σ = 0) is first order, i.e. the final ``x̂_0`` (diffusers' ``lower_order_final`` with
``final_sigmas_type="zero"``). ``x̂_0`` is clamped at each step (data-prediction thresholding).
The default fast sampler is DPM-Solver++(2M), as EDP and CleanDiffuser use.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from contextlib import nullcontext
from typing import Any, Literal

import torch
from torch import Tensor

from modhub import rng

# the configs are data (torch-free, read by the registry commands); re-exported where they have always been
from modhub.diffusion.configs import AnySamplerConfig as AnySamplerConfig
from modhub.diffusion.configs import DDIMConfig as DDIMConfig
from modhub.diffusion.configs import DDPMConfig as DDPMConfig
from modhub.diffusion.configs import DPMSolverConfig as DPMSolverConfig
from modhub.diffusion.configs import SamplerConfig as SamplerConfig
from modhub.diffusion.configs import parse_sampler_config as parse_sampler_config
from modhub.diffusion.schedules import NoiseSchedule
from modhub.diffusion.types import Denoiser, DenoiseStep, StepHook
from modhub.errors import ConfigError, ShapeMismatch
from modhub.rng import MemberGenerators, Source


# ----------------------------------------------------------------------------------------------
def _resolve_act_dim(model: Denoiser, act_dim: int | None, x_init: Tensor | None) -> int:
    """``act_dim`` as given, else the model's ``act_dim`` attribute (modhub networks), else ``x_init``'s width."""
    if act_dim is not None:
        return act_dim
    found = getattr(model, "act_dim", None)
    if isinstance(found, int):
        return found
    if x_init is not None:
        return int(x_init.shape[-1])
    raise ConfigError("sampler: pass act_dim= (the denoiser has no act_dim attribute and no x_init was given)")


def _flatten(state: Tensor, act_dim: int, x_init: Tensor | None,
             members: tuple[int, ...] = ()) -> tuple[Tensor, tuple[int, ...]]:
    """``(*members, *batch, obs_dim)`` → ``(*members, n, obs_dim)``: the member axis is kept, the batch flattened."""
    if state.dim() < 2 + len(members) or tuple(state.shape[:len(members)]) != members:
        raise ShapeMismatch(f"sampler: state must be ({'members, ' if members else ''}batch..., obs_dim); "
                            f"got {tuple(state.shape)}")
    batch = tuple(state.shape[:-1])
    if x_init is not None and tuple(x_init.shape) != (*batch, act_dim):
        raise ShapeMismatch(f"sampler: x_init must have shape {(*batch, act_dim)}; got {tuple(x_init.shape)}")
    return state.reshape(*members, -1, state.shape[-1]), batch


def _clamp(x: Tensor, bound: float | None) -> Tensor:
    return x if bound is None else x.clamp(-bound, bound)


def model_times(schedule: NoiseSchedule, device: torch.device | str | None = None) -> list[Tensor]:
    """The (scalar) model time of every index, each built exactly as the denoiser has always received it."""
    dev = torch.device(device) if device is not None else schedule.betas.device
    return [schedule.model_time(torch.tensor(i, device=dev)) for i in range(schedule.steps)]


EpsFn = Callable[[Tensor, int], Tensor]
"""``denoise(x, i) -> ε̂``: the denoiser at 0-based schedule index ``i`` (the state is bound in)."""



def draw_chain_noise(config: AnySamplerConfig, n: int, act_dim: int, schedule: NoiseSchedule, *,
                     generator: Source, device: torch.device, dtype: torch.dtype,
                     x_init: Tensor | None = None) -> tuple[Tensor, Tensor | None]:
    """``x_T`` (after ``init_scale``) and, for DDPM, one noise draw for every noisy step: the chain's randomness.

    The one place the draw order is fixed (``x_T`` first, then the ``(T−1, n, act_dim)`` step
    noise), so the generic samplers and a prepared policy (``modhub.guidance.fast``) consume a
    seeded generator identically. With a generator the draws are made on the generator's device
    and moved: a CPU generator then gives the same noise whatever device the networks are on.
    Members (:class:`~modhub.rng.MemberGenerators`): every draw has the member axis first, member
    ``m``'s slice drawn from its own (CPU) generator exactly as a single run draws it.
    """
    members = rng.lead(generator)
    gen_dev = torch.device("cpu") if isinstance(generator, MemberGenerators) else (
        generator.device if generator is not None else device)

    def randn(shape: tuple[int, ...]) -> Tensor:
        out = rng.randn((*members, *shape), generator, device=gen_dev, dtype=dtype)
        return out if out.device == device else out.to(device)

    x = randn((n, act_dim)) if x_init is None else x_init.reshape(*members, n, act_dim).to(device=device, dtype=dtype)
    if config.init_scale != 1.0:
        x = x * config.init_scale
    noise = None
    if isinstance(config, DDPMConfig) and schedule.steps > 1:
        # One draw for all noisy steps (i = T-1 .. 1): fewer calls, same stream for the same seed.
        noise = randn((schedule.steps - 1, n, act_dim))
    return x, noise


def ddpm_chain(cfg: DDPMConfig, denoise: EpsFn, x: Tensor, noise: Tensor | None, schedule: NoiseSchedule, *,
               state: Tensor, hook: StepHook | None = None) -> Tensor:
    """DDPM's reverse process from ``x_T`` and pre-drawn ``noise`` (:func:`draw_chain_noise`): its one copy."""
    T = schedule.steps
    if cfg.variance == "posterior":
        sigmas = [math.exp(0.5 * lv) for lv in schedule.posterior_log_variance_f]
    else:
        sigmas = [math.sqrt(b) for b in schedule.betas_f]
    order = list(range(T - 1, -1, -1)) + [0] * cfg.repeat_last
    for k, i in enumerate(order):
        eps = denoise(x, i)
        x0 = schedule.sqrt_recip_alpha_bars_f[i] * x - schedule.sqrt_recipm1_alpha_bars_f[i] * eps
        x0 = _clamp(x0, cfg.clip_x0)
        mean = schedule.coef_x0_f[i] * x0 + schedule.coef_xt_f[i] * x
        if hook is not None:
            mean = hook(DenoiseStep(index=i, x_t=x, x0_hat=x0, mean=mean, state=state, schedule=schedule,
                                    final=k == len(order) - 1))
        if i > 0 and noise is not None and cfg.noise_scale > 0:
            x = mean + (sigmas[i] * cfg.noise_scale) * noise[..., T - 1 - i, :, :]
        else:
            x = mean
        x = _clamp(x, cfg.clip_sample)
    return _clamp(x, cfg.clip_final)


def sample(
    model: Denoiser,
    state: Tensor,
    schedule: NoiseSchedule,
    *,
    act_dim: int | None = None,
    generator: Source,
    grad: bool = False,
    config: DDPMConfig | None = None,
    hook: StepHook | None = None,
    x_init: Tensor | None = None,
) -> Tensor:
    """DDPM ancestral sampling: ``(*batch, obs_dim)`` states -> ``(*batch, act_dim)`` actions.

    Noise is drawn from ``generator`` in a fixed order (``x_T`` first, then one draw per noisy
    step), so a seeded generator gives identical actions. ``x_init`` replaces the ``x_T`` draw
    (before ``init_scale``). With ``grad=True`` the result is differentiable in the denoiser's
    parameters through every step; the hook's shift is added as given (a guidance hook detaches).
    The sampler never changes the model's train/eval mode: put a denoiser with dropout (IDQL's)
    in ``eval()`` for inference, as IDQL samples with ``training=False``.
    """
    cfg = config or DDPMConfig()
    act_dim = _resolve_act_dim(model, act_dim, x_init)
    flat_state, batch = _flatten(state, act_dim, x_init, rng.lead(generator))
    n, dev, dtype = flat_state.shape[-2], flat_state.device, flat_state.dtype
    ctx = nullcontext() if grad else torch.no_grad()
    with ctx:
        x, noise = draw_chain_noise(cfg, n, act_dim, schedule, generator=generator, device=dev, dtype=dtype,
                                    x_init=x_init)
        times = model_times(schedule, dev)
        x = ddpm_chain(cfg, lambda a, i: model(a, times[i], flat_state), x, noise, schedule, state=flat_state,
                       hook=hook)
    return x.reshape(*batch, act_dim)


def solver_indices(schedule: NoiseSchedule, steps: int, spacing: Literal["uniform", "logsnr"] = "logsnr") -> list[int]:
    """The schedule indices a few-step sampler visits, from ``T−1`` down to ``0``, deduplicated.

    ``uniform``: ``round(linspace(T−1, 0, steps))`` (diffusers' ``linspace``). ``logsnr``: the
    indices nearest to a uniform grid in ``λ = log(√ᾱ/√(1−ᾱ))`` (DPM-Solver's ``logSNR`` skip type).
    For a linear schedule, uniform index spacing makes the last λ-steps much longer than the
    first; the multistep extrapolation then overshoots (measured on a Gaussian with the exact
    denoiser: 50 uniform steps were *less* accurate than 25), which λ spacing avoids.
    """
    T = schedule.steps
    if steps == 1:
        return [T - 1]
    if spacing == "uniform":
        raw = [round((T - 1) * (1 - k / (steps - 1))) for k in range(steps)]
    else:
        lam = [0.5 * (math.log(a) - math.log1p(-a)) for a in schedule.alpha_bars_f]
        lo, hi = lam[T - 1], lam[0]
        raw = []
        j = T - 1
        for k in range(steps):
            target = lo + (hi - lo) * k / (steps - 1)
            while j > 0 and abs(lam[j - 1] - target) <= abs(lam[j] - target):
                j -= 1
            raw.append(j)
    out: list[int] = []
    for i in raw:
        if not out or i != out[-1]:
            out.append(i)
    return out


def few_step_chain(config: DDIMConfig | DPMSolverConfig, denoise: EpsFn, x: Tensor, schedule: NoiseSchedule, *,
                   state: Tensor, hook: StepHook | None = None) -> Tensor:
    """DDIM (η = 0) or DPM-Solver++(2M) from ``x_T`` (:func:`draw_chain_noise`): the one copy of their math."""
    idx = solver_indices(schedule, config.steps, config.spacing)
    ab = schedule.alpha_bars_f
    alpha = [math.sqrt(ab[i]) for i in idx]
    sigma = [math.sqrt(1.0 - ab[i]) for i in idx]
    lam = [math.log(a) - math.log(s) for a, s in zip(alpha, sigma, strict=True)]
    ddim = isinstance(config, DDIMConfig)
    prev_x0: Tensor | None = None
    for k, i in enumerate(idx):
        eps = denoise(x, i)
        x0 = _clamp((x - sigma[k] * eps) / alpha[k], config.clip_x0)
        final = k == len(idx) - 1
        if final:
            nxt = x0  # to σ = 0: first order, the clean estimate itself
        elif ddim:
            eps_c = (x - alpha[k] * x0) / sigma[k]  # ε consistent with the clamped x̂_0
            nxt = alpha[k + 1] * x0 + sigma[k + 1] * eps_c
        else:
            h = lam[k + 1] - lam[k]
            if prev_x0 is None:
                d = x0
            else:
                r = (lam[k] - lam[k - 1]) / h
                d = (1.0 + 0.5 / r) * x0 - (0.5 / r) * prev_x0
            nxt = (sigma[k + 1] / sigma[k]) * x - alpha[k + 1] * math.expm1(-h) * d
        if hook is not None:
            nxt = hook(DenoiseStep(index=i, x_t=x, x0_hat=x0, mean=nxt, state=state, schedule=schedule,
                                   final=final))
        prev_x0 = x0
        x = nxt
    return _clamp(x, config.clip_final)


def run_chain(config: AnySamplerConfig, denoise: EpsFn, x: Tensor, noise: Tensor | None, schedule: NoiseSchedule, *,
              state: Tensor, hook: StepHook | None = None) -> Tensor:
    """The reverse process of any sampler config from pre-drawn randomness (:func:`draw_chain_noise`)."""
    if isinstance(config, DDPMConfig):
        return ddpm_chain(config, denoise, x, noise, schedule, state=state, hook=hook)
    return few_step_chain(config, denoise, x, schedule, state=state, hook=hook)


def _few_step(
    kind: Literal["ddim", "dpm_solver_2m"],
    model: Denoiser,
    state: Tensor,
    schedule: NoiseSchedule,
    *,
    act_dim: int | None = None,
    generator: Source,
    grad: bool,
    config: DDIMConfig | DPMSolverConfig,
    hook: StepHook | None,
    x_init: Tensor | None,
) -> Tensor:
    del kind  # the config's type says which
    act_dim = _resolve_act_dim(model, act_dim, x_init)
    flat_state, batch = _flatten(state, act_dim, x_init, rng.lead(generator))
    n, dev, dtype = flat_state.shape[-2], flat_state.device, flat_state.dtype
    ctx = nullcontext() if grad else torch.no_grad()
    with ctx:
        x, _ = draw_chain_noise(config, n, act_dim, schedule, generator=generator, device=dev, dtype=dtype,
                                x_init=x_init)
        times = model_times(schedule, dev)
        x = few_step_chain(config, lambda a, i: model(a, times[i], flat_state), x, schedule, state=flat_state,
                           hook=hook)
    return x.reshape(*batch, act_dim)


def sample_ddim(model: Denoiser, state: Tensor, schedule: NoiseSchedule, *, act_dim: int | None = None,
                generator: Source, grad: bool = False, config: DDIMConfig | None = None,
                hook: StepHook | None = None, x_init: Tensor | None = None) -> Tensor:
    """Deterministic DDIM (η = 0) in ``config.steps`` denoiser calls; only ``x_T`` is random."""
    return _few_step("ddim", model, state, schedule, act_dim=act_dim, generator=generator, grad=grad,
                     config=config or DDIMConfig(), hook=hook, x_init=x_init)


def sample_dpm_solver(model: Denoiser, state: Tensor, schedule: NoiseSchedule, *, act_dim: int | None = None,
                      generator: Source, grad: bool = False, config: DPMSolverConfig | None = None,
                      hook: StepHook | None = None, x_init: Tensor | None = None) -> Tensor:
    """DPM-Solver++(2M) in ``config.steps`` denoiser calls; only ``x_T`` is random."""
    return _few_step("dpm_solver_2m", model, state, schedule, act_dim=act_dim, generator=generator, grad=grad,
                     config=config or DPMSolverConfig(), hook=hook, x_init=x_init)


def run_sampler(config: Any, model: Denoiser, state: Tensor, schedule: NoiseSchedule, *, act_dim: int | None = None,
                generator: Source, grad: bool = False, hook: StepHook | None = None,
                x_init: Tensor | None = None) -> Tensor:
    """Dispatch on a stored sampler config (``name``: ``ddpm``, ``ddim``, ``dpm_solver_2m``)."""
    cfg = parse_sampler_config(config)
    if isinstance(cfg, DDPMConfig):
        return sample(model, state, schedule, act_dim=act_dim, generator=generator, grad=grad, config=cfg, hook=hook,
                      x_init=x_init)
    if isinstance(cfg, DDIMConfig):
        return sample_ddim(model, state, schedule, act_dim=act_dim, generator=generator, grad=grad, config=cfg,
                           hook=hook, x_init=x_init)
    return sample_dpm_solver(model, state, schedule, act_dim=act_dim, generator=generator, grad=grad, config=cfg,
                             hook=hook, x_init=x_init)
