"""modhub.nn networks: published shapes, rebuild-from-config, shape errors, batching."""

from __future__ import annotations

import pytest
import torch

from modhub.errors import ConfigError, ShapeMismatch
from modhub.nn.build import build_network, network_config, parameter_count, parse_network_config
from modhub.nn.critics import TwinQ, TwinQConfig, VNetwork, VNetworkConfig
from modhub.nn.denoisers import DQLDenoiser, DQLDenoiserConfig, IDQLDenoiser, IDQLDenoiserConfig
from modhub.nn.embeddings import TimeEncoderConfig, TimeFeatures

OBS, ACT = 11, 3

CONFIGS = [
    DQLDenoiserConfig.original(OBS, ACT),
    DQLDenoiserConfig.cleandiffuser(OBS, ACT),
    IDQLDenoiserConfig.original(OBS, ACT),
    IDQLDenoiserConfig.cleandiffuser(OBS, ACT),
    TwinQConfig.dql(OBS, ACT),
    TwinQConfig.cleandiffuser_dql(OBS, ACT),
    TwinQConfig.idql(OBS, ACT),
    TwinQConfig.cleandiffuser_idql(OBS, ACT),
    VNetworkConfig.idql(OBS),
    VNetworkConfig.cleandiffuser_idql(OBS),
]


def _inputs(net: torch.nn.Module, batch: tuple[int, ...]) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(1)
    s = torch.randn(*batch, OBS, generator=g)
    if isinstance(net, VNetwork):
        return (s,)
    a = torch.randn(*batch, ACT, generator=g)
    if isinstance(net, TwinQ):
        return (s, a)
    return (a, torch.randint(0, 5, batch, generator=g), s)


@pytest.mark.parametrize("cfg", CONFIGS, ids=lambda c: f"{c.name}")
def test_rebuilt_from_config_alone_is_identical(cfg: object) -> None:
    torch.manual_seed(0)
    net = build_network(cfg)  # type: ignore[arg-type]
    net.eval()
    dumped = network_config(net).model_dump(mode="json")
    twin = build_network(dumped)
    assert list(twin.state_dict()) == list(net.state_dict())
    twin.load_state_dict(net.state_dict())
    twin.eval()
    x = _inputs(net, (4,))
    assert torch.equal(net(*x), twin(*x))
    assert parameter_count(net) == net.parameter_count() > 0


def test_published_architectures() -> None:
    dql = build_network(DQLDenoiserConfig.original(OBS, ACT))
    linears = [m for m in dql.modules() if isinstance(m, torch.nn.Linear)]
    # time MLP 16->32->16, trunk (3+16+11)->256->256->256->3
    assert [(m.in_features, m.out_features) for m in linears] == [
        (16, 32), (32, 16), (ACT + 16 + OBS, 256), (256, 256), (256, 256), (256, ACT)]
    assert sum(isinstance(m, torch.nn.Mish) for m in dql.modules()) == 4
    cd = build_network(DQLDenoiserConfig.cleandiffuser(OBS, ACT))
    assert [(m.in_features, m.out_features) for m in cd.modules() if isinstance(m, torch.nn.Linear)][:3] == [
        (64, 128), (128, 64), (ACT + 64 + OBS, 256)]
    idql = build_network(IDQLDenoiserConfig.original(OBS, ACT))
    assert sum(isinstance(m, torch.nn.LayerNorm) for m in idql.modules()) == 3
    assert sum(isinstance(m, torch.nn.Dropout) for m in idql.modules()) == 3
    assert {(m.in_features, m.out_features) for m in idql.modules() if isinstance(m, torch.nn.Linear)} >= {
        (256, 1024), (1024, 256), (ACT + OBS + 256, 256), (256, ACT)}
    # CleanDiffuser's IDQLMlp is ~1.6M parameters (its 3 residual blocks of 256 -> 1024 -> 256)
    assert 1.55e6 < parameter_count(build_network(IDQLDenoiserConfig.cleandiffuser(OBS, ACT))) < 1.7e6
    assert isinstance(build_network(IDQLDenoiserConfig.cleandiffuser(OBS, ACT)).affine_out[0], torch.nn.Linear)
    cdq = build_network(TwinQConfig.cleandiffuser_dql(OBS, ACT))
    head = cdq.heads[0]
    kinds = [type(m).__name__ for m in head]
    assert kinds == ["Linear", "LayerNorm", "Tanh", "Linear", "LayerNorm", "Mish", "Linear", "LayerNorm", "Mish",
                     "Linear"]
    orig = build_network(TwinQConfig.dql(OBS, ACT))
    assert not any(isinstance(m, torch.nn.LayerNorm) for m in orig.modules())
    v = build_network(VNetworkConfig.idql(OBS))
    assert isinstance(v.net[0], torch.nn.LayerNorm) and v.net[0].normalized_shape == (OBS,)


def test_output_shapes_and_leading_batch_dims() -> None:
    torch.manual_seed(0)
    q = TwinQ(TwinQConfig.dql(OBS, ACT))
    s, a = torch.randn(5, 7, OBS), torch.randn(5, 7, ACT)
    assert q(s, a).shape == (2, 5, 7)
    assert torch.equal(q.q_min(s, a), q(s, a).amin(0))
    # heads are independent networks
    assert not torch.allclose(q(s, a)[0], q(s, a)[1])
    assert VNetwork(VNetworkConfig.idql(OBS))(s).shape == (5, 7)
    d = DQLDenoiser(DQLDenoiserConfig.original(OBS, ACT))
    assert d(a, torch.zeros(5, 7, dtype=torch.long), s).shape == (5, 7, ACT)


def test_scalar_time_equals_per_sample_time() -> None:
    torch.manual_seed(0)
    for net in (DQLDenoiser(DQLDenoiserConfig.original(OBS, ACT)), IDQLDenoiser(IDQLDenoiserConfig.original(OBS, ACT))):
        net.eval()
        a, s = torch.randn(6, ACT), torch.randn(6, OBS)
        per = net(a, torch.full((6,), 3, dtype=torch.long), s)
        one = net(a, torch.tensor(3), s)
        assert torch.allclose(per, one, atol=1e-6)
        assert not torch.allclose(per, net(a, torch.tensor(2), s))


def test_shape_errors_name_expected_and_got() -> None:
    d = DQLDenoiser(DQLDenoiserConfig.original(OBS, ACT))
    with pytest.raises(ShapeMismatch, match=r"state must have shape \(batch\.\.\., 11\); got \(4, 12\)"):
        d(torch.zeros(4, ACT), torch.zeros(4, dtype=torch.long), torch.zeros(4, 12))
    with pytest.raises(ShapeMismatch, match=r"noisy action a_t .*\(batch\.\.\., 3\); got \(4, 2\)"):
        d(torch.zeros(4, 2), torch.zeros(4, dtype=torch.long), torch.zeros(4, OBS))
    with pytest.raises(ShapeMismatch, match="batch dimensions"):
        d(torch.zeros(4, ACT), torch.zeros(4, dtype=torch.long), torch.zeros(5, OBS))
    with pytest.raises(ShapeMismatch, match=r"diffusion step t must have shape \(4,\)"):
        d(torch.zeros(4, ACT), torch.zeros(3, dtype=torch.long), torch.zeros(4, OBS))
    q = TwinQ(TwinQConfig.dql(OBS, ACT))
    with pytest.raises(ShapeMismatch, match=r"action must have shape \(batch\.\.\., 3\); got \(4, 4\)"):
        q(torch.zeros(4, OBS), torch.zeros(4, 4))


def test_config_errors() -> None:
    with pytest.raises(ConfigError, match="unknown network name 'nope'"):
        build_network({"name": "nope"})
    with pytest.raises(ConfigError, match="invalid twin_q config"):
        build_network({"name": "twin_q", "obs_dim": 3, "act_dim": 1, "widht": 5})
    with pytest.raises(ConfigError, match="not a modhub network"):
        network_config(torch.nn.Linear(2, 2))
    with pytest.raises(ConfigError, match="even"):
        TimeEncoderConfig(dim=15)
    cfg = parse_network_config({"name": "twin_q", "obs_dim": 3, "act_dim": 1})
    assert cfg == TwinQConfig(obs_dim=3, act_dim=1)


def test_time_features_match_references() -> None:
    t = torch.tensor([0.0, 1.0, 4.0])
    sin = TimeFeatures(TimeEncoderConfig(kind="sinusoidal", dim=16))(t)
    # DQL's SinusoidalPosEmb: [sin(t f), cos(t f)], f_k = exp(-k ln(1e4)/(half-1))
    f = torch.exp(-torch.arange(8) * (torch.log(torch.tensor(10000.0)) / 7))
    assert torch.allclose(sin, torch.cat([(t[:, None] * f).sin(), (t[:, None] * f).cos()], -1))
    pos = TimeFeatures(TimeEncoderConfig(kind="positional", dim=16))(t)
    f2 = (1 / 10000.0) ** (torch.arange(8) / 8)
    assert torch.allclose(pos, torch.cat([(t[:, None] * f2).cos(), (t[:, None] * f2).sin()], -1))
    four = TimeFeatures(TimeEncoderConfig.idql())
    assert sum(p.numel() for p in four.parameters()) == 64  # learnable kernel (dim/2)
    assert four(t).shape == (3, 128)
