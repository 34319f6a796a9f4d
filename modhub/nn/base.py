"""The base every modhub network derives from: a module that carries the config it was built from.

d3rlpy's rule: config -> create -> object, and the config is saved with the weights, so a model is
rebuilt from its own checkpoint and a changed code default cannot silently change an old model.
A :class:`Network` keeps its :class:`NetworkConfigBase` on ``self.config`` so
``modhub.nn.build.network_config(module)`` can write it into a checkpoint and
``build_network(config_dict)`` can rebuild the exact architecture from it, never from code
defaults that may have changed since.
"""

from __future__ import annotations

from torch import nn

from modhub.config import FrozenConfig


def parameter_count(module: nn.Module, trainable_only: bool = False) -> int:
    """Scalar parameters of any module (only those with ``requires_grad`` if asked)."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)


class NetworkConfigBase(FrozenConfig):
    """Every network config has a ``name`` discriminator (a ``Literal`` in each subclass)."""

    name: str


class Network(nn.Module):
    """An ``nn.Module`` that remembers its config; see :func:`modhub.nn.build.build_network`."""

    config: NetworkConfigBase

    def __init__(self, config: NetworkConfigBase) -> None:
        super().__init__()
        self.config = config

    def parameter_count(self, trainable_only: bool = False) -> int:
        """Number of scalar parameters (all of them, or only those with ``requires_grad``)."""
        return parameter_count(self, trainable_only)

    def extra_repr(self) -> str:
        return f"config={self.config.name}, parameters={self.parameter_count()}"
