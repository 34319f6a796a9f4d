"""Discrete noise schedules as data: a frozen config in every checkpoint, tensors derived from it.

A diffusion checkpoint means nothing without its schedule and its step indexing (the references
differ: VP vs cosine, discretisation, 0- or 1-based steps), so a schedule is *only* its config;
:class:`NoiseSchedule` derives every constant from it, in float64, then stores float32 tensors.

Schedules (0-based step index ``i = 0..T-1``; ``ᾱ_i = Π_{k<=i} (1 − β_k)``):

- ``vp``: Diffusion-QL's discrete VP (``agents/helpers.py`` L107-114, also IDQL's default and
  EDP's ``vp``): ``β_t = 1 − exp(−β_min/T − ½(β_max − β_min)(2t − 1)/T²)`` for ``t = 1..T``,
  ``β_min = 0.1``, ``β_max = 10``. T = 5 gives ᾱ ≈ [0.804, 0.435, 0.159, 0.039, 0.0064].
- ``linear``: DDPM's ``linspace(β_start, β_end, T)`` (DQL/IDQL: 1e-4 to 2e-2). ``rescale=True``
  multiplies both ends by 1000/T, improved-diffusion's ``get_named_beta_schedule("linear")``
  which EDP uses (sail-sg/edp ``diffusion/diffusion.py``), so a short chain still ends near pure
  noise.
- ``cosine``: Nichol & Dhariwal's ``ᾱ(u) = cos²((u + s)/(1 + s)·π/2)`` on ``u = i/T``, betas
  clipped at 0.999 (improved-diffusion's ``betas_for_alpha_bar``; IDQL's ``cosine_beta_schedule``).
  Deviation: the original DQL's ``cosine_beta_schedule`` evaluates it on
  ``linspace(0, T+1, T+1)/(T+1)``, a slightly shifted grid; we use Nichol's.

Step indexing: ``time_input`` says which number the denoiser receives at index ``i``: the index
itself (DQL, IDQL, EDP: ``"index"``), ``i + 1`` (``"index_plus_one"``, schedules written 1..T), or
``i·1000/T`` (``"scaled_1000"``, improved-diffusion's ``rescale_timesteps``). A denoiser trained with
one indexing is wrong under another, which is why the choice lives in the stored config.

- ``cd_cosine``: the paper's compatibility setting, CleanDiffuser's ``DiscreteDiffusionSDE`` with
  its ``cosine`` noise schedule (``utils`` ``cosine_noise_schedule``, ``uniform`` discretisation):
  step ``i`` sits at continuous time ``t_i = linspace(ε, 1, T)[i]`` (ε = 1e-3, the last clipped
  to 0.9946), ``√ᾱ_i = cos(π/2·(t_i + s)/(1 + s))/cos(π/2·s/(1 + s))``. T = 5 gives ᾱ from
  0.99996 to 7.1e-5. The network still receives the integer index. CleanDiffuser's 5-call DDPM
  ends at step 0 (ᾱ = 0.99996) rather than at a clean action; ours takes the last step to the
  clean estimate, a difference of √(1 − 0.99996) ≈ 0.006 in noise scale.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from modhub import rng

# the configs are data (torch-free, read by the registry commands); re-exported where they have always been
from modhub.diffusion.configs import AnyScheduleConfig as AnyScheduleConfig
from modhub.diffusion.configs import CleanDiffuserCosineConfig as CleanDiffuserCosineConfig
from modhub.diffusion.configs import CosineScheduleConfig as CosineScheduleConfig
from modhub.diffusion.configs import LinearScheduleConfig as LinearScheduleConfig
from modhub.diffusion.configs import ScheduleConfig as ScheduleConfig
from modhub.diffusion.configs import VPScheduleConfig as VPScheduleConfig
from modhub.diffusion.configs import parse_schedule_config as parse_schedule_config
from modhub.errors import ConfigError, ShapeMismatch
from modhub.rng import Source


class NoiseSchedule:
    """All per-step constants of a discrete schedule, as float32 tensors indexed by step ``i``.

    ``alpha_bars[i] = ᾱ_i``; ``alpha_bars_prev[i] = ᾱ_{i−1}`` (1 at ``i = 0``); the posterior
    ``q(a_{i−1} | a_i, a_0) = N(coef_x0[i]·a_0 + coef_xt[i]·a_i, posterior_variance[i])``.
    Python-float copies (``*_f``) serve the samplers, which index one step at a time.
    """

    def __init__(self, config: Any) -> None:
        self.config = parse_schedule_config(config)
        betas = torch.tensor(self.config.betas(), dtype=torch.float64)
        if not bool(((betas > 0) & (betas < 1)).all()):
            raise ConfigError(f"schedule {self.config.name} produced betas outside (0, 1): {betas.tolist()}")
        alphas = 1.0 - betas
        abar = torch.cumprod(alphas, dim=0)
        abar_prev = torch.cat([torch.ones(1, dtype=torch.float64), abar[:-1]])
        post_var = betas * (1.0 - abar_prev) / (1.0 - abar)
        d64 = {
            "betas": betas,
            "alphas": alphas,
            "alpha_bars": abar,
            "alpha_bars_prev": abar_prev,
            "sqrt_alpha_bars": abar.sqrt(),
            "sqrt_one_minus_alpha_bars": (1.0 - abar).sqrt(),
            "sqrt_recip_alpha_bars": (1.0 / abar).sqrt(),
            "sqrt_recipm1_alpha_bars": (1.0 / abar - 1.0).sqrt(),
            "posterior_variance": post_var,
            # DQL's clipping: the posterior variance is 0 at i = 0 (never used: no noise there).
            "posterior_log_variance": post_var.clamp(min=1e-20).log(),
            "coef_x0": betas * abar_prev.sqrt() / (1.0 - abar),
            "coef_xt": (1.0 - abar_prev) * alphas.sqrt() / (1.0 - abar),
        }
        self._f64 = d64
        self._on_device: dict[tuple[int, torch.device], Tensor] = {}
        for key, value in d64.items():
            setattr(self, key, value.to(torch.float32))
            setattr(self, key + "_f", value.tolist())

    betas: Tensor
    alphas: Tensor
    alpha_bars: Tensor
    alpha_bars_prev: Tensor
    sqrt_alpha_bars: Tensor
    sqrt_one_minus_alpha_bars: Tensor
    sqrt_recip_alpha_bars: Tensor
    sqrt_recipm1_alpha_bars: Tensor
    posterior_variance: Tensor
    posterior_log_variance: Tensor
    coef_x0: Tensor
    coef_xt: Tensor
    # the Python-float copies (``tolist`` of the float64 tables) the setattr loop above makes
    betas_f: list[float]
    alphas_f: list[float]
    alpha_bars_f: list[float]
    alpha_bars_prev_f: list[float]
    sqrt_alpha_bars_f: list[float]
    sqrt_one_minus_alpha_bars_f: list[float]
    sqrt_recip_alpha_bars_f: list[float]
    sqrt_recipm1_alpha_bars_f: list[float]
    posterior_variance_f: list[float]
    posterior_log_variance_f: list[float]
    coef_x0_f: list[float]
    coef_xt_f: list[float]

    @property
    def steps(self) -> int:
        return self.config.steps

    def __repr__(self) -> str:
        return f"NoiseSchedule({self.config!r})"

    def to(self, device: torch.device | str) -> NoiseSchedule:
        """Move the tensors (the sampler's Python-float constants need no moving)."""
        for key in self._f64:
            setattr(self, key, getattr(self, key).to(device))
        self._on_device.clear()  # keyed by the old tables' ids
        return self

    # ----------------------------------------------------------------------------------
    def model_time(self, index: Tensor | int) -> Tensor:
        """The number the denoiser receives at 0-based step ``index`` (see ``time_input``)."""
        # A tensor index keeps its device (a sampler builds it on the networks' device); an int gets the schedule's.
        i = index if isinstance(index, Tensor) else torch.as_tensor(index, device=self.betas.device)
        mode = self.config.time_input
        if mode == "index":
            return i
        if mode == "index_plus_one":
            return i + 1
        return i.to(torch.float32) * (1000.0 / self.steps)

    def sample_steps(self, batch_shape: tuple[int, ...], *, generator: Source,
                     device: torch.device | str | None = None) -> Tensor:
        """``t ~ U{0..T−1}`` per sample (the ε-loss's timestep distribution; members: see :mod:`modhub.rng`)."""
        return rng.randint(0, self.steps, batch_shape, generator, device=device or self.betas.device)

    def _at(self, table: Tensor, t: Tensor, like: Tensor) -> Tensor:
        """``table[t]`` shaped to broadcast against ``like`` (``(*batch, act_dim)``)."""
        if t.dtype not in (torch.int64, torch.int32):
            raise ShapeMismatch(f"diffusion step indices must be integer tensors; got {t.dtype}")
        if table.device != t.device:
            # The tables follow the indices (a step on the GPU), one cached copy per device.
            key = (id(table), t.device)
            moved = self._on_device.get(key)
            if moved is None:
                moved = self._on_device[key] = table.to(t.device)
            table = moved
        if t.dim() == 0:
            return table[t]
        if tuple(t.shape) != tuple(like.shape[:-1]):
            raise ShapeMismatch(
                f"diffusion step t must have the batch shape {tuple(like.shape[:-1])} of the actions "
                f"{tuple(like.shape)}, or be a scalar; got {tuple(t.shape)}"
            )
        return table[t].unsqueeze(-1)

    def q_sample(self, a0: Tensor, t: Tensor, noise: Tensor) -> Tensor:
        """``a_t = √ᾱ_t·a_0 + √(1 − ᾱ_t)·ε`` (the forward process, in one jump)."""
        if noise.shape != a0.shape:
            raise ShapeMismatch(f"q_sample: noise {tuple(noise.shape)} must match the actions {tuple(a0.shape)}")
        return self._at(self.sqrt_alpha_bars, t, a0) * a0 + self._at(self.sqrt_one_minus_alpha_bars, t, a0) * noise

    def predict_x0(self, a_t: Tensor, t: Tensor, eps: Tensor, clip: float | None = None) -> Tensor:
        """``â_0 = (a_t − √(1 − ᾱ_t)·ε̂)/√ᾱ_t``, clamped to ``±clip`` if given (EDP's approximation)."""
        x0 = self._at(self.sqrt_recip_alpha_bars, t, a_t) * a_t - self._at(self.sqrt_recipm1_alpha_bars, t, a_t) * eps
        return x0.clamp(-clip, clip) if clip is not None else x0

    def posterior_mean(self, x0: Tensor, a_t: Tensor, t: Tensor) -> Tensor:
        """Mean of ``q(a_{t−1} | a_t, a_0)``."""
        return self._at(self.coef_x0, t, a_t) * x0 + self._at(self.coef_xt, t, a_t) * a_t


def make_schedule(config: Any) -> NoiseSchedule:
    """Build a :class:`NoiseSchedule` from a config or its dict form."""
    return NoiseSchedule(config)
