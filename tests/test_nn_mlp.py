from __future__ import annotations

import pytest
import torch

from modhub.errors import ConfigError
from modhub.nn.mlp import mlp


def test_mlp_shapes_and_layernorm() -> None:
    net = mlp(4, 2, [8, 8], "mish", layer_norm=True, output_act="tanh")
    assert sum(isinstance(m, torch.nn.LayerNorm) for m in net) == 2
    out = net(torch.randn(5, 4))
    assert out.shape == (5, 2) and out.abs().max() <= 1.0


def test_mlp_rejects_bad_config() -> None:
    with pytest.raises(ConfigError, match="unknown activation"):
        mlp(4, 2, [8], "nope")
    with pytest.raises(ConfigError, match="positive"):
        mlp(0, 2, [8])
