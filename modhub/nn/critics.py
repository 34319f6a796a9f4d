"""Critics: an ensemble ("twin") of Q(s, a) heads and a state-value network V(s).

The architectures differ across the reference implementations (below, each with its file and lines),
so each variant is a config:

- DQL (Zhendong-Wang/Diffusion-Policies-for-Offline-RL ``agents/ql_diffusion.py`` L17-46): two
  Q heads on ``concat(s, a)``, 3×(Linear 256, Mish), **no LayerNorm**: :meth:`TwinQConfig.dql`.
  EDP's JAX critics are the same shape.
- CleanDiffuser's ``DQLCritic`` (the paper's code; ``utils/building_blocks.py`` L111-147):
  Linear-LayerNorm-**Tanh**, then 2×(Linear-LayerNorm-Mish): :meth:`TwinQConfig.cleandiffuser_dql`.
- IDQL (philippe-eecs/IDQL ``ddpm_iql_simple``): Q = MLP(256, 256) ReLU, no LayerNorm
  (:meth:`TwinQConfig.idql`); V = the same MLP with a LayerNorm on its *input*
  (jaxrl5's ``MLP(use_layer_norm=True)`` normalises the input only): :meth:`VNetworkConfig.idql`.
  CleanDiffuser's IDQL critics: 2×(Linear-LayerNorm-Mish) (``cleandiffuser_idql``).

Output shapes: ``TwinQ(s, a)`` returns the heads stacked, ``(n_heads, *batch)``; ``V(s)``
returns ``(*batch,)``. The trailing singleton of the references' ``(B, 1)`` is dropped on
purpose: ``r + γ·(1−d)·Q`` with ``r`` of shape ``(B,)`` and ``Q`` of shape ``(B, 1)`` silently
broadcasts to ``(B, B)``, a classic TD bug.

Fused heads, measured and rejected: computing both heads as one batched matmul
(``torch.baddbmm`` over stacked weights) took 9.5 ms forward+backward against 9.7 ms for two
separate MLPs (batch 256, 3×256 Mish, obs 11 + act 3, 1 CPU thread, medians of 7×50 calls): within
noise, so the heads stay ordinary ``mlp`` modules with ordinary state-dict keys. Deviation: PyTorch
default initialisation (IDQL's JAX critics use xavier-uniform).
"""

from __future__ import annotations

from typing import Literal, cast

import torch
from pydantic import Field
from torch import Tensor, nn

from modhub.nn.base import Network, NetworkConfigBase
from modhub.nn.mlp import activation, mlp
from modhub.nn.shapes import check_batch, check_features


def _trunk(in_dim: int, hidden: tuple[int, ...], act: str, first_act: str | None, layer_norm: bool,
           input_layer_norm: bool) -> nn.Sequential:
    """``[LayerNorm(in)] -> mlp(in, 1, hidden)``, with the first hidden activation optionally different."""
    net = mlp(in_dim, 1, list(hidden), act, layer_norm=layer_norm)
    if first_act is not None and hidden:
        net[2 if layer_norm else 1] = activation(first_act)
    if input_layer_norm:
        net = nn.Sequential(nn.LayerNorm(in_dim), *net)
    return net


class TwinQConfig(NetworkConfigBase):
    """``n_heads`` independent Q(s, a) MLPs on ``concat(s, a)``."""

    name: Literal["twin_q"] = "twin_q"
    obs_dim: int = Field(ge=1)
    act_dim: int = Field(ge=1)
    n_heads: int = Field(2, ge=1)
    hidden: tuple[int, ...] = (256, 256, 256)
    act: str = "mish"
    first_act: str | None = None
    layer_norm: bool = False
    input_layer_norm: bool = False

    @classmethod
    def dql(cls, obs_dim: int, act_dim: int) -> TwinQConfig:
        """The original DQL / EDP critic: 3×256 Mish, no LayerNorm."""
        return cls(obs_dim=obs_dim, act_dim=act_dim)

    @classmethod
    def cleandiffuser_dql(cls, obs_dim: int, act_dim: int, hidden_dim: int = 256) -> TwinQConfig:
        """CleanDiffuser's ``DQLCritic``: Linear-LN-Tanh, then 2×(Linear-LN-Mish)."""
        return cls(obs_dim=obs_dim, act_dim=act_dim, hidden=(hidden_dim,) * 3, act="mish", first_act="tanh",
                   layer_norm=True)

    @classmethod
    def idql(cls, obs_dim: int, act_dim: int) -> TwinQConfig:
        """The original IDQL critic: MLP(256, 256) ReLU, no LayerNorm."""
        return cls(obs_dim=obs_dim, act_dim=act_dim, hidden=(256, 256), act="relu")

    @classmethod
    def cleandiffuser_idql(cls, obs_dim: int, act_dim: int) -> TwinQConfig:
        """CleanDiffuser's IDQL critic: 2×(Linear-LayerNorm-Mish)."""
        return cls(obs_dim=obs_dim, act_dim=act_dim, hidden=(256, 256), act="mish", layer_norm=True)


class TwinQ(Network):
    """Ensemble of Q heads; ``forward(s, a) -> (n_heads, *batch)``, ``q_min(s, a) -> (*batch,)``."""

    config: TwinQConfig

    def __init__(self, config: TwinQConfig) -> None:
        super().__init__(config)
        self.obs_dim, self.act_dim = config.obs_dim, config.act_dim
        in_dim = config.obs_dim + config.act_dim
        self.heads = nn.ModuleList(
            _trunk(in_dim, config.hidden, config.act, config.first_act, config.layer_norm, config.input_layer_norm)
            for _ in range(config.n_heads)
        )

    def _input(self, state: Tensor, action: Tensor) -> Tensor:
        name = self.config.name
        check_features(state, self.obs_dim, "state", name)
        check_features(action, self.act_dim, "action", name)
        check_batch(state, action, "state", "action", name)
        return torch.cat([state, action], dim=-1)

    def forward(self, state: Tensor, action: Tensor) -> Tensor:
        x = self._input(state, action)
        return torch.stack([head(x).squeeze(-1) for head in self.heads])

    def q_min(self, state: Tensor, action: Tensor) -> Tensor:
        """The clipped double-Q value ``min_i Q_i(s, a)`` (DQL/IDQL targets and selection)."""
        return self.forward(state, action).amin(dim=0)


class VNetworkConfig(NetworkConfigBase):
    """A state-value MLP V(s) (IQL's expectile value)."""

    name: Literal["v_network"] = "v_network"
    obs_dim: int = Field(ge=1)
    hidden: tuple[int, ...] = (256, 256)
    act: str = "relu"
    layer_norm: bool = False
    input_layer_norm: bool = True

    @classmethod
    def idql(cls, obs_dim: int) -> VNetworkConfig:
        """The original IDQL value: LayerNorm on the input, MLP(256, 256) ReLU."""
        return cls(obs_dim=obs_dim)

    @classmethod
    def cleandiffuser_idql(cls, obs_dim: int) -> VNetworkConfig:
        """CleanDiffuser's IDQL value: 2×(Linear-LayerNorm-Mish)."""
        return cls(obs_dim=obs_dim, act="mish", layer_norm=True, input_layer_norm=False)


class VNetwork(Network):
    """``forward(s) -> (*batch,)``."""

    config: VNetworkConfig

    def __init__(self, config: VNetworkConfig) -> None:
        super().__init__(config)
        self.obs_dim = config.obs_dim
        self.net = _trunk(config.obs_dim, config.hidden, config.act, None, config.layer_norm, config.input_layer_norm)

    def forward(self, state: Tensor) -> Tensor:
        check_features(state, self.obs_dim, "state", self.config.name)
        return cast(Tensor, self.net(state)).squeeze(-1)
