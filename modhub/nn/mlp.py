"""The one MLP builder every network in modhub uses.

Reference implementations differ in activations (Mish, ReLU, swish, tanh) and in whether a
LayerNorm follows each hidden Linear (CleanDiffuser's critics) or not (the original DQL/IDQL
critics). Both are options here, named in the network's config, so a checkpoint records them.
"""

from __future__ import annotations

from collections.abc import Sequence

from torch import nn

from modhub.errors import ConfigError
from modhub.nn.fused import Mish

_ACTIVATIONS: dict[str, type[nn.Module]] = {
    "mish": Mish,  # nn.Mish with a fused CPU kernel (modhub/nn/fused.py)
    "relu": nn.ReLU,
    "silu": nn.SiLU,
    "swish": nn.SiLU,
    "tanh": nn.Tanh,
    "gelu": nn.GELU,
    "elu": nn.ELU,
}


def activation(name: str) -> nn.Module:
    """A fresh activation module by name (``mish``, ``relu``, ``silu``/``swish``, ``tanh``, ...)."""
    try:
        return _ACTIVATIONS[name.lower()]()
    except KeyError:
        raise ConfigError(f"unknown activation {name!r}; expected one of {sorted(_ACTIVATIONS)}") from None


def mlp(
    in_dim: int,
    out_dim: int,
    hidden: Sequence[int],
    act: str = "relu",
    *,
    layer_norm: bool = False,
    output_act: str | None = None,
) -> nn.Sequential:
    """``in -> [Linear (-> LayerNorm) -> act] * len(hidden) -> Linear -> out (-> output_act)``."""
    if in_dim < 1 or out_dim < 1 or any(h < 1 for h in hidden):
        raise ConfigError(f"mlp dimensions must be positive: in={in_dim}, hidden={list(hidden)}, out={out_dim}")
    layers: list[nn.Module] = []
    prev = in_dim
    for width in hidden:
        layers.append(nn.Linear(prev, width))
        if layer_norm:
            layers.append(nn.LayerNorm(width))
        layers.append(activation(act))
        prev = width
    layers.append(nn.Linear(prev, out_dim))
    if output_act is not None:
        layers.append(activation(output_act))
    return nn.Sequential(*layers)
