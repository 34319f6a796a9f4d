"""Noise-prediction networks ε_θ(a_t, t, s) for diffusion policies: DQL's MLP and IDQL's LN-ResNet.

Every denoiser has the call signature ``model(a_t, t, state) -> ε̂`` that ``modhub.diffusion``'s
samplers and losses expect; leading batch dimensions are free (``(B, N, act_dim)`` candidates
work as well as ``(B, act_dim)``), and ``t`` is either one step index per sample or a scalar
shared by the whole batch (the samplers pass a scalar, so the time MLP runs once per step).

DQL (Wang et al. 2023; Zhendong-Wang/Diffusion-Policies-for-Offline-RL @d871f5c,
``agents/model.py`` L12-48): ``concat(a_t, time_emb(t), s) -> 3×(Linear 256, Mish) ->
Linear act_dim`` with a sinusoidal 16 -> 32 -> 16 time embedding. CleanDiffuser's ``DQLMlp``
(the paper's framework) is the same trunk with a 64-dim positional time embedding:
:meth:`DQLDenoiserConfig.cleandiffuser`.

IDQL (Hansen-Estruch et al. 2023; philippe-eecs/IDQL @7582571, ``ddpm_iql_simple`` and
``jaxrl5/networks/resnet.py``): learnable Fourier(128) -> Dense 256 -> swish -> Dense 256 time
features; ``concat(a_t, s, time) -> Dense 256 -> 3 × [Dropout 0.1 -> LayerNorm -> Dense 1024 ->
swish -> Dense 256] (residual) -> swish -> Dense act_dim``. CleanDiffuser's ``IDQLMlp``: Mish,
positional(64) time, and (in the version the paper's code uses) no activation before the output
layer: :meth:`IDQLDenoiserConfig.cleandiffuser`.

Deviations: PyTorch's default Linear initialisation everywhere (IDQL's JAX code uses
xavier-uniform for the outer layers and LeCun-normal inside the blocks); the concatenation
order of each original is kept, so foreign weights map layer by layer.
"""

from __future__ import annotations

from typing import Literal, cast

import torch
from pydantic import Field
from torch import Tensor, nn

from modhub.nn.base import Network, NetworkConfigBase
from modhub.nn.embeddings import TimeEncoder, TimeEncoderConfig
from modhub.nn.mlp import activation, mlp
from modhub.nn.shapes import check_batch, check_features, check_time


class DQLDenoiserConfig(NetworkConfigBase):
    """DQL's ε-network: ``concat(a_t, time_emb, s) -> hidden (act) -> act_dim``."""

    name: Literal["dql_denoiser"] = "dql_denoiser"
    obs_dim: int = Field(ge=1)
    act_dim: int = Field(ge=1)
    hidden: tuple[int, ...] = (256, 256, 256)
    act: str = "mish"
    time: TimeEncoderConfig = Field(default_factory=TimeEncoderConfig.dql)

    @classmethod
    def original(cls, obs_dim: int, act_dim: int) -> DQLDenoiserConfig:
        """The published DQL network (time embedding 16)."""
        return cls(obs_dim=obs_dim, act_dim=act_dim)

    @classmethod
    def cleandiffuser(cls, obs_dim: int, act_dim: int) -> DQLDenoiserConfig:
        """CleanDiffuser's ``DQLMlp`` as the paper ran it (positional time embedding 64)."""
        return cls(obs_dim=obs_dim, act_dim=act_dim, time=TimeEncoderConfig.cleandiffuser(64))


class IDQLDenoiserConfig(NetworkConfigBase):
    """IDQL's LayerNorm residual MLP."""

    name: Literal["idql_denoiser"] = "idql_denoiser"
    obs_dim: int = Field(ge=1)
    act_dim: int = Field(ge=1)
    hidden_dim: int = Field(256, ge=1)
    n_blocks: int = Field(3, ge=0)
    block_mult: int = Field(4, ge=1)
    dropout: float = Field(0.1, ge=0.0, lt=1.0)
    layer_norm: bool = True
    act: str = "swish"
    output_act: bool = True
    time: TimeEncoderConfig = Field(default_factory=TimeEncoderConfig.idql)

    @classmethod
    def original(cls, obs_dim: int, act_dim: int) -> IDQLDenoiserConfig:
        """The published IDQL network (swish, learnable Fourier time features)."""
        return cls(obs_dim=obs_dim, act_dim=act_dim)

    @classmethod
    def cleandiffuser(cls, obs_dim: int, act_dim: int) -> IDQLDenoiserConfig:
        """CleanDiffuser's ``IDQLMlp``: Mish, positional(64) time, no activation before the output."""
        return cls(
            obs_dim=obs_dim, act_dim=act_dim, act="mish", output_act=False,
            time=TimeEncoderConfig.cleandiffuser(64),
        )


class _Denoiser(Network):
    """Shared input handling: shape checks and the (possibly scalar) time embedding."""

    obs_dim: int
    act_dim: int
    time_encoder: TimeEncoder

    def _inputs(self, x: Tensor, t: Tensor, state: Tensor) -> Tensor:
        name = self.config.name
        check_features(x, self.act_dim, "noisy action a_t", name)
        check_features(state, self.obs_dim, "state", name)
        check_batch(x, state, "noisy action a_t", "state", name)
        if not isinstance(t, Tensor):
            t = torch.as_tensor(t)
        batch = tuple(x.shape[:-1])
        check_time(t, batch, name)
        emb: Tensor = self.time_encoder(t)
        if t.dim() == 0:
            # One embedding for the whole batch: the time MLP ran once, not once per sample.
            emb = emb.expand(*batch, emb.shape[-1])
        return emb

    def time_embedding(self, t: Tensor) -> Tensor:
        """The embedding ``forward`` computes for a scalar step ``t``: a prepared sampler computes each once.

        Why it is public: at inference the chain visits the same T steps on every call, so
        ``modhub.guidance.fast`` keeps these T vectors and calls :meth:`denoise_embedded` with
        them, the same arithmetic as ``forward`` without re-running the time MLP every step.
        """
        return cast(Tensor, self.time_encoder(t))

    def denoise_embedded(self, x: Tensor, emb: Tensor, state: Tensor) -> Tensor:
        """``ε̂`` from a time embedding already computed (one vector, or one per sample); ``forward``'s trunk."""
        raise NotImplementedError


class DQLDenoiser(_Denoiser):
    """``ε̂ = MLP(concat(a_t, time_emb(t), s))`` (DQL's ``MLP`` in ``agents/model.py``)."""

    config: DQLDenoiserConfig

    def __init__(self, config: DQLDenoiserConfig) -> None:
        super().__init__(config)
        self.obs_dim, self.act_dim = config.obs_dim, config.act_dim
        self.time_encoder = TimeEncoder(config.time)
        in_dim = config.act_dim + config.time.out_dim + config.obs_dim
        self.net = mlp(in_dim, config.act_dim, list(config.hidden), config.act)

    def forward(self, x: Tensor, t: Tensor, state: Tensor) -> Tensor:
        return self.denoise_embedded(x, self._inputs(x, t, state), state)

    def denoise_embedded(self, x: Tensor, emb: Tensor, state: Tensor) -> Tensor:
        emb = emb.expand(*x.shape[:-1], emb.shape[-1])
        return cast(Tensor, self.net(torch.cat([x, emb, state], dim=-1)))


class ResidualBlock(nn.Module):
    """``x + Dense(h) ∘ act ∘ Dense(mult·h) ∘ LayerNorm ∘ Dropout (x)`` (IDQL's ``MLPResNetBlock``)."""

    def __init__(self, dim: int, mult: int, act: str, dropout: float, layer_norm: bool) -> None:
        super().__init__()
        pre: list[nn.Module] = []
        if dropout > 0:
            pre.append(nn.Dropout(dropout))
        if layer_norm:
            pre.append(nn.LayerNorm(dim))
        self.pre = nn.Sequential(*pre)
        self.mlp = mlp(dim, dim, [dim * mult], act)

    def forward(self, x: Tensor) -> Tensor:
        return x + cast(Tensor, self.mlp(self.pre(x)))


class IDQLDenoiser(_Denoiser):
    """IDQL's ``DDPM`` score network over ``MLPResNet`` (see the module docstring)."""

    config: IDQLDenoiserConfig

    def __init__(self, config: IDQLDenoiserConfig) -> None:
        super().__init__(config)
        self.obs_dim, self.act_dim = config.obs_dim, config.act_dim
        self.time_encoder = TimeEncoder(config.time)
        in_dim = config.act_dim + config.obs_dim + config.time.out_dim
        self.affine_in = nn.Linear(in_dim, config.hidden_dim)
        self.blocks = nn.Sequential(
            *[
                ResidualBlock(config.hidden_dim, config.block_mult, config.act, config.dropout, config.layer_norm)
                for _ in range(config.n_blocks)
            ]
        )
        out: list[nn.Module] = [activation(config.act)] if config.output_act else []
        self.affine_out = nn.Sequential(*out, nn.Linear(config.hidden_dim, config.act_dim))

    def forward(self, x: Tensor, t: Tensor, state: Tensor) -> Tensor:
        return self.denoise_embedded(x, self._inputs(x, t, state), state)

    def denoise_embedded(self, x: Tensor, emb: Tensor, state: Tensor) -> Tensor:
        emb = emb.expand(*x.shape[:-1], emb.shape[-1])
        h = self.affine_in(torch.cat([x, state, emb], dim=-1))
        return cast(Tensor, self.affine_out(self.blocks(h)))
