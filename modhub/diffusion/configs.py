"""Noise-schedule and sampler configs as data, without torch.

A diffusion artifact's manifest records its schedule and default sampler (``details.schedule``,
``details.sampler``); the registry commands and the composer's checks validate those records
without importing torch, so the configs live here. The maths they parametrise (and the reference
implementations each preset follows) is documented where it runs: :mod:`modhub.diffusion.schedules`
(the schedules, :class:`~modhub.diffusion.schedules.NoiseSchedule`) and
:mod:`modhub.diffusion.samplers` (DDPM, DDIM, DPM-Solver++(2M)).
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

from pydantic import Field, TypeAdapter, model_validator

from modhub.config import FrozenConfig, parse_config
from modhub.errors import ConfigError


class _ScheduleBase(FrozenConfig):
    steps: int = Field(ge=1, le=100_000)
    time_input: Literal["index", "index_plus_one", "scaled_1000"] = "index"


class VPScheduleConfig(_ScheduleBase):
    """Diffusion-QL's discrete variance-preserving schedule (the DQL/IDQL default, T = 5)."""

    name: Literal["vp"] = "vp"
    beta_min: float = Field(0.1, gt=0)
    beta_max: float = Field(10.0, gt=0)

    @model_validator(mode="after")
    def _order(self) -> VPScheduleConfig:
        if self.beta_max < self.beta_min:
            raise ConfigError(f"vp schedule needs beta_min <= beta_max; got {self.beta_min} > {self.beta_max}")
        return self

    def betas(self) -> list[float]:
        T, lo, hi = self.steps, self.beta_min, self.beta_max
        return [1.0 - math.exp(-lo / T - 0.5 * (hi - lo) * (2 * t - 1) / T**2) for t in range(1, T + 1)]


class LinearScheduleConfig(_ScheduleBase):
    """DDPM's linear betas; ``rescale`` gives improved-diffusion's T-independent form (EDP)."""

    name: Literal["linear"] = "linear"
    beta_start: float = Field(1e-4, gt=0)
    beta_end: float = Field(2e-2, gt=0)
    rescale: bool = False

    def betas(self) -> list[float]:
        scale = 1000.0 / self.steps if self.rescale else 1.0
        lo, hi = self.beta_start * scale, self.beta_end * scale
        if not (0 < lo <= hi < 1):
            raise ConfigError(
                f"linear schedule betas must satisfy 0 < start <= end < 1; got {lo:.4g}..{hi:.4g} "
                f"(rescale={self.rescale}, steps={self.steps})"
            )
        if self.steps == 1:
            return [lo]
        return [lo + (hi - lo) * i / (self.steps - 1) for i in range(self.steps)]


class CosineScheduleConfig(_ScheduleBase):
    """Nichol & Dhariwal's cosine schedule, discretised on ``u = i/T``."""

    name: Literal["cosine"] = "cosine"
    s: float = Field(0.008, ge=0)
    max_beta: float = Field(0.999, gt=0, lt=1)

    def betas(self) -> list[float]:
        def abar(u: float) -> float:
            return math.cos((u + self.s) / (1 + self.s) * math.pi / 2) ** 2

        T = self.steps
        return [min(1 - abar((i + 1) / T) / abar(i / T), self.max_beta) for i in range(T)]


class CleanDiffuserCosineConfig(_ScheduleBase):
    """CleanDiffuser's discrete cosine schedule (the paper's runs): ᾱ at uniformly spaced times."""

    name: Literal["cd_cosine"] = "cd_cosine"
    epsilon: float = Field(1e-3, gt=0, lt=1)
    s: float = Field(0.008, ge=0)
    t_max: float = Field(0.9946, gt=0, le=1)

    def betas(self) -> list[float]:
        T = self.steps
        ts = [self.epsilon + (1 - self.epsilon) * i / (T - 1) for i in range(T)] if T > 1 else [1.0]
        ts[-1] = min(ts[-1], self.t_max)
        norm = math.cos(math.pi / 2 * self.s / (1 + self.s))
        abar = [(math.cos(math.pi / 2 * (t + self.s) / (1 + self.s)) / norm) ** 2 for t in ts]
        prev = [1.0, *abar[:-1]]
        return [1 - a / p for a, p in zip(abar, prev, strict=True)]


AnyScheduleConfig = VPScheduleConfig | LinearScheduleConfig | CosineScheduleConfig | CleanDiffuserCosineConfig
ScheduleConfig = Annotated[AnyScheduleConfig, Field(discriminator="name")]
_SCHEDULE_ADAPTER: TypeAdapter[AnyScheduleConfig] = TypeAdapter(ScheduleConfig)


def parse_schedule_config(config: Any) -> AnyScheduleConfig:
    """A typed schedule config from a dict (checkpoint manifest) or an existing config."""
    return parse_config(_SCHEDULE_ADAPTER, config, "noise schedule")


# ---------------------------------------------------------------------------------------------- samplers
class DDPMConfig(FrozenConfig):
    """Ancestral DDPM sampling over every schedule step (see the module docstring for presets)."""

    name: Literal["ddpm"] = "ddpm"
    variance: Literal["posterior", "beta"] = "posterior"
    clip_x0: float | None = Field(1.0, gt=0)
    clip_sample: float | None = Field(None, gt=0)
    clip_final: float | None = Field(1.0, gt=0)
    noise_scale: float = Field(1.0, ge=0)
    init_scale: float = Field(1.0, ge=0)
    repeat_last: int = Field(0, ge=0)

    @classmethod
    def dql(cls, max_action: float = 1.0) -> DDPMConfig:
        return cls(clip_x0=max_action, clip_final=max_action)

    @classmethod
    def idql(cls, temperature: float = 1.0, repeat_last: int = 0) -> DDPMConfig:
        return cls(variance="beta", clip_x0=None, clip_sample=1.0, clip_final=1.0, noise_scale=temperature,
                   repeat_last=repeat_last)

    @classmethod
    def cleandiffuser(cls, init_scale: float = 0.5) -> DDPMConfig:
        return cls(init_scale=init_scale)


class _FewStepConfig(FrozenConfig):
    """What the few-step samplers share: ``steps`` of the schedule's indices, their spacing, the clamps."""

    steps: int = Field(15, ge=1)
    spacing: Literal["uniform", "logsnr"] = "logsnr"
    clip_x0: float | None = Field(1.0, gt=0)
    clip_final: float | None = Field(1.0, gt=0)
    init_scale: float = Field(1.0, ge=0)


class DDIMConfig(_FewStepConfig):
    """Deterministic DDIM (η = 0) over ``steps`` of the schedule's indices."""

    name: Literal["ddim"] = "ddim"


class DPMSolverConfig(_FewStepConfig):
    """DPM-Solver++(2M) over ``steps`` of the schedule's indices (one denoiser call per step)."""

    name: Literal["dpm_solver_2m"] = "dpm_solver_2m"


AnySamplerConfig = DDPMConfig | DDIMConfig | DPMSolverConfig
SamplerConfig = Annotated[AnySamplerConfig, Field(discriminator="name")]
_SAMPLER_ADAPTER: TypeAdapter[AnySamplerConfig] = TypeAdapter(SamplerConfig)


def parse_sampler_config(config: Any) -> AnySamplerConfig:
    """A typed sampler config from a dict (checkpoint/manifest) or an existing config."""
    return parse_config(_SAMPLER_ADAPTER, config, "sampler")
