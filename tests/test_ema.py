"""EMA maths: update rules, schedule, exact state round trips.

The update rules are modhub.nn.ema's standard one and CleanDiffuser's swapped one.
"""

from __future__ import annotations

import pytest
import torch
from torch import nn

from modhub.errors import ConfigError, ShapeMismatch
from modhub.nn.ema import EMA, EMAConfig, polyak_update


def _net(seed: int) -> nn.Module:
    torch.manual_seed(seed)
    return nn.Sequential(nn.Linear(3, 4), nn.BatchNorm1d(4), nn.Linear(4, 2))


def _params(m: nn.Module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in m.parameters()]


def _perturb(m: nn.Module, seed: int) -> None:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in m.parameters():
            p.add_(torch.randn(p.shape, generator=g))


def test_standard_rule_matches_formula_and_schedule() -> None:
    src = _net(0)
    ema = EMA(src, EMAConfig(decay=0.9, every=3, start=4, before_start="hold"))
    initial = _params(ema.module)
    expected = [p.clone() for p in initial]
    for step in range(12):
        _perturb(src, step)
        changed = ema.update(step)
        if step >= 4 and step % 3 == 0:
            expected = [0.9 * e + 0.1 * s for e, s in zip(expected, _params(src), strict=True)]
            assert changed
        else:
            assert not changed
        for got, want in zip(_params(ema.module), expected, strict=True):
            torch.testing.assert_close(got, want, rtol=0, atol=1e-6)
    assert ema.num_updates == 2  # steps 6 and 9: >= start and divisible by 3
    assert not any(p.requires_grad for p in ema.module.parameters())
    assert not ema.module.training


def test_hold_versus_copy_before_start() -> None:
    src = _net(1)
    hold = EMA(src, EMAConfig(decay=0.5, start=10, before_start="hold"))
    copy = EMA(src, EMAConfig(decay=0.5, start=10, before_start="copy"))
    initial = _params(hold.module)
    _perturb(src, 7)
    hold.update(3)
    copy.update(3)
    for h, i in zip(_params(hold.module), initial, strict=True):
        assert torch.equal(h, i)
    for c, s in zip(_params(copy.module), _params(src), strict=True):
        assert torch.equal(c, s)


def test_swapped_rule_is_cleandiffusers() -> None:
    src, tgt_init = _net(2), None
    ema = EMA(src, EMAConfig.cleandiffuser_critic(every=1))
    tgt_init = _params(ema.module)
    _perturb(src, 3)
    ema.update(0)
    for got, t, s in zip(_params(ema.module), tgt_init, _params(src), strict=True):
        torch.testing.assert_close(got, 0.995 * s + 0.005 * t, rtol=0, atol=1e-6)


def test_polyak_function_and_preset_agree() -> None:
    src = _net(3)
    a, b = _net(4), _net(4)
    ema = EMA(src, EMAConfig.polyak(0.005))
    ema.module.load_state_dict(a.state_dict())
    _perturb(src, 5)
    ema.update(0)
    polyak_update(b, src, 0.005)
    for x, y in zip(_params(ema.module), _params(b), strict=True):
        assert torch.equal(x, y)
    expected = [0.995 * t + 0.005 * s for t, s in zip(_params(a), _params(src), strict=True)]
    for x, y in zip(_params(b), expected, strict=True):
        torch.testing.assert_close(x, y, rtol=0, atol=1e-6)


def test_buffers_are_copied_not_averaged() -> None:
    src = _net(5)
    ema = EMA(src, EMAConfig(decay=0.99))
    src.train()
    src(torch.randn(8, 3))  # updates BatchNorm running stats
    ema.update(0)
    for b_ema, b_src in zip(ema.module.buffers(), src.buffers(), strict=True):
        assert torch.equal(b_ema, b_src)


def test_dql_preset() -> None:
    cfg = EMAConfig.dql_actor()
    assert (cfg.decay, cfg.every, cfg.start, cfg.before_start, cfg.rule) == (0.995, 5, 1000, "hold", "standard")
    assert cfg.source_weight == pytest.approx(0.005)


def test_state_round_trip_is_exact() -> None:
    src = _net(6)
    ema = EMA(src, EMAConfig(decay=0.7))
    for step in range(3):
        _perturb(src, step)
        ema.update(step)
    other = EMA(_net(9), EMAConfig(decay=0.7)).load_state_dict(ema.state_dict())
    assert other.num_updates == 3
    for x, y in zip(ema.module.state_dict().values(), other.module.state_dict().values(), strict=True):
        assert torch.equal(x, y)
    with pytest.raises(ConfigError, match="num_updates"):
        other.load_state_dict({})


def test_mismatched_shapes_and_bad_tau_are_refused() -> None:
    with pytest.raises(ShapeMismatch):
        polyak_update(nn.Linear(3, 4), nn.Linear(3, 5), 0.1)
    with pytest.raises(ConfigError, match="tau"):
        polyak_update(nn.Linear(3, 4), nn.Linear(3, 4), 1.5)
    with pytest.raises(ValueError):
        EMAConfig(decay=1.5)
