"""Rebuild any modhub network from its config alone, and read the config back from a module.

``build_network(network_config(m).model_dump())`` gives a module with the same architecture and
the same state-dict keys as ``m``; loading ``m``'s weights into it reproduces ``m`` exactly. The
``name`` field picks the class (a pydantic discriminated union), so an unknown name or a
misspelt key fails with a :class:`ConfigError` that says which.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Annotated, Any

from pydantic import Field, TypeAdapter, ValidationError
from torch import nn

from modhub.errors import ConfigError
from modhub.nn.base import Network, NetworkConfigBase, parameter_count
from modhub.nn.critics import TwinQ, TwinQConfig, VNetwork, VNetworkConfig
from modhub.nn.denoisers import DQLDenoiser, DQLDenoiserConfig, IDQLDenoiser, IDQLDenoiserConfig

NetworkConfig = Annotated[
    DQLDenoiserConfig | IDQLDenoiserConfig | TwinQConfig | VNetworkConfig,
    Field(discriminator="name"),
]

_CLASSES: dict[str, type[Network]] = {
    "dql_denoiser": DQLDenoiser,
    "idql_denoiser": IDQLDenoiser,
    "twin_q": TwinQ,
    "v_network": VNetwork,
}
_ADAPTER: TypeAdapter[NetworkConfigBase] = TypeAdapter(NetworkConfig)

NETWORK_NAMES: tuple[str, ...] = tuple(sorted(_CLASSES))
__all__ = [
    "NETWORK_NAMES", "NetworkConfig", "build_network", "network_config", "parameter_count", "parse_network_config",
]


def parse_network_config(config: Mapping[str, Any] | NetworkConfigBase) -> NetworkConfigBase:
    """Validate a config dict (e.g. from a checkpoint manifest) into its typed config."""
    if isinstance(config, NetworkConfigBase):
        return config
    if not isinstance(config, Mapping):
        raise ConfigError(f"network config must be a mapping with a 'name' key; got {type(config).__name__}")
    name = config.get("name")
    if name not in _CLASSES:
        raise ConfigError(f"unknown network name {name!r}; expected one of {list(NETWORK_NAMES)}")
    try:
        return _ADAPTER.validate_python(dict(config))
    except ValidationError as exc:
        raise ConfigError(f"invalid {name} config: {exc}") from None


def build_network(config: Mapping[str, Any] | NetworkConfigBase) -> Network:
    """Create the network a config describes (fresh weights; load a state dict to restore one)."""
    cfg = parse_network_config(config)
    return _CLASSES[cfg.name](cfg)


def network_config(module: nn.Module) -> NetworkConfigBase:
    """The config a modhub network was built from (store ``.model_dump(mode='json')`` in checkpoints)."""
    cfg = getattr(module, "config", None)
    if not isinstance(module, Network) or not isinstance(cfg, NetworkConfigBase):
        raise ConfigError(
            f"{type(module).__name__} is not a modhub network (no config); build it with modhub.nn.build_network"
        )
    return cfg
