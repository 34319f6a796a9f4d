"""Diffusion-step encoders: a fixed or learnable feature map of t, then a small MLP.

Follows three reference implementations, selectable by :class:`TimeEncoderConfig`:

- ``sinusoidal``: the original Diffusion-QL (Zhendong-Wang/Diffusion-Policies-for-Offline-RL,
  ``agents/helpers.py`` ``SinusoidalPosEmb``): ``freq_k = exp(-k·ln(max_period)/(half-1))``,
  features ``[sin(t·f), cos(t·f)]``. DQL: dim 16 -> Linear 32 -> Mish -> Linear 16.
- ``positional``: CleanDiffuser's ``PositionalEmbedding`` (from NVlabs/edm):
  ``freq_k = (1/max_period)^(k/half)``, features ``[cos(t·f), sin(t·f)]`` (cosine first, and
  ``half`` rather than ``half-1`` in the exponent). CleanDiffuser's DQL: dim 64 -> 128 -> 64.
- ``fourier``: IDQL's learnable Fourier features (philippe-eecs/IDQL, ``jaxrl5/networks/
  diffusion.py`` ``FourierFeatures``): a trainable kernel ``W ~ N(0, 0.2²)`` of shape
  ``(dim/2, 1)``, features ``[cos(2π t W), sin(2π t W)]``. IDQL: dim 128 -> Dense 256 -> swish
  -> Dense 256.

The step ``t`` is whatever the schedule feeds the network (``modhub.diffusion`` passes the
0-based integer index, as all three references do), cast to float here.
"""

from __future__ import annotations

import math
from typing import Literal, cast

import torch
from pydantic import Field, model_validator
from torch import Tensor, nn

from modhub.config import FrozenConfig
from modhub.errors import ConfigError
from modhub.nn.mlp import mlp


class TimeEncoderConfig(FrozenConfig):
    """How the diffusion step becomes a feature vector: ``features(dim) -> Linear(hidden) -> act -> Linear(out)``."""

    kind: Literal["sinusoidal", "positional", "fourier"] = "sinusoidal"
    dim: int = Field(16, ge=2)
    hidden: int = Field(32, ge=1)
    out_dim: int = Field(16, ge=1)
    act: str = "mish"
    max_period: float = Field(10000.0, gt=1.0)
    fourier_std: float = Field(0.2, gt=0.0)

    @model_validator(mode="after")
    def _even(self) -> TimeEncoderConfig:
        if self.dim % 2:
            raise ConfigError(f"time embedding dim must be even (half sines, half cosines); got {self.dim}")
        if self.kind == "sinusoidal" and self.dim < 4:
            raise ConfigError("sinusoidal time embedding needs dim >= 4 (its exponent divides by dim/2 - 1)")
        return self

    @classmethod
    def dql(cls) -> TimeEncoderConfig:
        """The original DQL: sinusoidal 16 -> 32 -> 16, Mish."""
        return cls(kind="sinusoidal", dim=16, hidden=32, out_dim=16, act="mish")

    @classmethod
    def cleandiffuser(cls, dim: int = 64) -> TimeEncoderConfig:
        """CleanDiffuser's DQLMlp/IDQLMlp: positional ``dim`` -> ``2·dim`` -> ``dim``, Mish."""
        return cls(kind="positional", dim=dim, hidden=2 * dim, out_dim=dim, act="mish")

    @classmethod
    def idql(cls) -> TimeEncoderConfig:
        """The original IDQL: learnable Fourier 128 -> Dense 256 -> swish -> Dense 256."""
        return cls(kind="fourier", dim=128, hidden=256, out_dim=256, act="swish")


class TimeFeatures(nn.Module):
    """The parameter-free (sinusoidal, positional) or learnable (fourier) feature map of t."""

    # one of the two, by kind: the learnable fourier kernel, or the registered frequency buffer
    kernel: nn.Parameter
    freqs: Tensor

    def __init__(self, config: TimeEncoderConfig) -> None:
        super().__init__()
        self.kind = config.kind
        half = config.dim // 2
        if config.kind == "fourier":
            self.kernel = nn.Parameter(torch.randn(half) * config.fourier_std)
        else:
            k = torch.arange(half, dtype=torch.float32)
            if config.kind == "sinusoidal":
                freqs = torch.exp(-k * (math.log(config.max_period) / (half - 1)))
            else:
                freqs = (1.0 / config.max_period) ** (k / half)
            # A buffer, not a parameter: moves with .to(device) and is saved, but never trained.
            self.register_buffer("freqs", freqs, persistent=False)

    def forward(self, t: Tensor) -> Tensor:
        t = t.to(torch.float32).unsqueeze(-1)
        if self.kind == "fourier":
            f = (2.0 * math.pi) * t * self.kernel
            return torch.cat([f.cos(), f.sin()], dim=-1)
        f = t * self.freqs
        if self.kind == "sinusoidal":
            return torch.cat([f.sin(), f.cos()], dim=-1)
        return torch.cat([f.cos(), f.sin()], dim=-1)


class TimeEncoder(nn.Module):
    """``TimeFeatures`` followed by the two-layer MLP every reference puts after it."""

    def __init__(self, config: TimeEncoderConfig) -> None:
        super().__init__()
        self.features = TimeFeatures(config)
        self.mlp = mlp(config.dim, config.out_dim, [config.hidden], config.act)
        self.out_dim = config.out_dim

    def forward(self, t: Tensor) -> Tensor:
        return cast(Tensor, self.mlp(self.features(t)))
