"""modhub.diffusion: schedule constants, forward/loss consistency, samplers' behaviour."""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable

import pytest
import torch
from torch import Tensor

from modhub.diffusion.losses import epsilon_loss, epsilon_loss_terms, one_step_action
from modhub.diffusion.samplers import (
    DDIMConfig,
    DDPMConfig,
    DPMSolverConfig,
    run_sampler,
    sample,
    sample_ddim,
    sample_dpm_solver,
    solver_indices,
)
from modhub.diffusion.schedules import (
    CleanDiffuserCosineConfig,
    CosineScheduleConfig,
    LinearScheduleConfig,
    VPScheduleConfig,
    make_schedule,
    parse_schedule_config,
)
from modhub.diffusion.types import DenoiseStep
from modhub.errors import ConfigError, ShapeMismatch
from modhub.nn.denoisers import DQLDenoiser, DQLDenoiserConfig, IDQLDenoiser, IDQLDenoiserConfig
from modhub.nn.embeddings import TimeEncoderConfig


def test_vp_schedule_constants_match_dql() -> None:
    s = make_schedule(VPScheduleConfig(steps=5))
    assert s.alpha_bars_f == pytest.approx([0.804, 0.435, 0.159, 0.039, 0.0064], abs=6e-4)
    # the formula itself, at t = 1 (index 0): beta = 1 - exp(-0.1/5 - 0.5*9.9*1/25)
    assert s.betas_f[0] == pytest.approx(1 - math.exp(-0.02 - 0.198), rel=1e-12)
    assert s.alpha_bars.dtype == torch.float32 and s.alpha_bars_prev_f[0] == 1.0


def test_linear_and_cosine_schedules() -> None:
    lin = make_schedule(LinearScheduleConfig(steps=5))
    assert lin.betas_f == pytest.approx([1e-4, 0.005075, 0.01005, 0.015025, 0.02])
    edp = make_schedule(LinearScheduleConfig(steps=100, rescale=True))  # improved-diffusion / EDP
    assert edp.betas_f[0] == pytest.approx(1e-3) and edp.betas_f[-1] == pytest.approx(0.2)
    assert edp.alpha_bars_f[-1] < 1e-4
    cos = make_schedule(CosineScheduleConfig(steps=50))
    ab = cos.alpha_bars_f
    assert all(a > b for a, b in itertools.pairwise(ab)) and ab[-1] < 1e-4 and ab[0] > 0.998
    # Nichol: abar_i = f((i+1)/T)/f(0) until the 0.999 clip bites
    f = [math.cos((u + 0.008) / 1.008 * math.pi / 2) ** 2 for u in (0.0, 10 / 50)]
    assert ab[9] == pytest.approx(f[1] / f[0], rel=1e-9)


def test_cleandiffuser_cosine_matches_its_reference_numbers() -> None:
    cd = make_schedule(CleanDiffuserCosineConfig(steps=5))
    assert cd.alpha_bars_f[0] == pytest.approx(0.99996, abs=1e-5)
    assert cd.alpha_bars_f[-1] == pytest.approx(7.1e-5, rel=0.02)
    assert all(0 < b < 1 for b in cd.betas_f)


def test_schedule_config_round_trip_and_errors() -> None:
    cfg = VPScheduleConfig(steps=5, time_input="index_plus_one")
    again = parse_schedule_config(cfg.model_dump(mode="json"))
    assert again == cfg and again.digest() == cfg.digest()
    s = make_schedule(again)
    assert int(s.model_time(torch.tensor(0))) == 1
    assert float(make_schedule(VPScheduleConfig(steps=5, time_input="scaled_1000")).model_time(torch.tensor(4))) == 800
    with pytest.raises(ConfigError, match="invalid noise schedule"):
        parse_schedule_config({"name": "vp", "steps": 5, "T": 5})
    with pytest.raises(ConfigError, match="betas must satisfy"):
        make_schedule(LinearScheduleConfig(steps=10, beta_end=0.2, rescale=True))


def test_q_sample_predict_x0_and_loss_are_consistent() -> None:
    s = make_schedule(VPScheduleConfig(steps=5))
    g = torch.Generator().manual_seed(0)
    a0 = torch.rand(64, 3, generator=g) * 2 - 1
    eps = torch.randn(64, 3, generator=g)
    t = torch.randint(0, 5, (64,), generator=g)
    a_t = s.q_sample(a0, t, eps)
    assert torch.allclose(a_t, s.sqrt_alpha_bars[t, None] * a0 + s.sqrt_one_minus_alpha_bars[t, None] * eps)
    assert torch.allclose(s.predict_x0(a_t, t, eps), a0, atol=1e-4)
    # The posterior mean from the true a0 recovers the DDPM closed form.
    mean = s.posterior_mean(a0, a_t, t)
    ab, abp, b = s.alpha_bars[t, None], s.alpha_bars_prev[t, None], s.betas[t, None]
    closed = (abp.sqrt() * b * a0 + (1 - b).sqrt() * (1 - abp) * a_t) / (1 - ab)
    assert torch.allclose(mean, closed, atol=1e-5)

    # A denoiser that knows the (constant) data point recovers ε exactly: loss 0; predicting 0: loss ≈ E[ε²] = 1.
    c = torch.tensor([0.3, -0.5, 0.9])

    def oracle(x: Tensor, tt: Tensor, state: Tensor) -> Tensor:
        return (x - s.sqrt_alpha_bars[tt, None] * c) / s.sqrt_one_minus_alpha_bars[tt, None]

    act, st = c.expand(4096, 3).clone(), torch.zeros(4096, 1)
    assert epsilon_loss(oracle, s, act, st, generator=g).item() < 1e-8
    zero = epsilon_loss(lambda x, tt, st: torch.zeros_like(x), s, act, st, generator=g)
    assert zero.item() == pytest.approx(1.0, abs=0.05)
    summed = epsilon_loss(lambda x, tt, st: torch.zeros_like(x), s, act, st, generator=g, reduction="sum_actions")
    assert summed.item() == pytest.approx(3.0, abs=0.15)
    # EDP's one-step estimate from the same terms gives back the data point.
    terms = epsilon_loss_terms(oracle, s, act, st, generator=g)
    assert torch.allclose(one_step_action(s, terms), act, atol=1e-4)
    with pytest.raises(ShapeMismatch, match="weights"):
        epsilon_loss(oracle, s, act, st, generator=g, weights=torch.ones(3))


def test_one_step_action_is_differentiable_and_clipped() -> None:
    torch.manual_seed(0)
    s = make_schedule(VPScheduleConfig(steps=5))
    net = DQLDenoiser(DQLDenoiserConfig.original(2, 2))
    g = torch.Generator().manual_seed(1)
    terms = epsilon_loss_terms(net, s, torch.rand(32, 2) * 2 - 1, torch.randn(32, 2), generator=g)
    a0 = one_step_action(s, terms, clip=1.0)
    assert a0.abs().max() <= 1.0 and a0.requires_grad
    a0.sum().backward()
    assert net.net[0].weight.grad is not None and net.net[0].weight.grad.abs().sum() > 0


def _bimodal_batch(g: torch.Generator, n: int) -> tuple[Tensor, Tensor]:
    sign = torch.randint(0, 2, (n, 1), generator=g) * 2 - 1
    return 0.6 * sign + 0.05 * torch.randn(n, 1, generator=g), torch.zeros(n, 1)


def train_bimodal_bc() -> Tensor:
    """400 BC steps on a 1-D two-mode action distribution; 2000 DDPM samples of the result.

    A small IDQL-style LN-ResNet and a 20-step VP schedule: with T = 5 even the *exact* mixture
    denoiser leaves ~20% of the mass between the modes (5 Gaussian reverse steps are too coarse),
    and DQL's Mish MLP sits on a loss plateau for ~1500 steps before finding the modes (measured),
    too long for a unit test. Also timed by ``tests/test_timing.py`` (slow).
    """
    torch.manual_seed(0)
    sched = make_schedule(VPScheduleConfig(steps=20))
    net = IDQLDenoiser(IDQLDenoiserConfig(
        obs_dim=1, act_dim=1, hidden_dim=64, n_blocks=2, dropout=0.0,
        time=TimeEncoderConfig(kind="fourier", dim=16, hidden=32, out_dim=16, act="swish")))
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    g = torch.Generator().manual_seed(0)
    for _ in range(400):
        a, s = _bimodal_batch(g, 256)
        loss = epsilon_loss(net, sched, a, s, generator=g)
        opt.zero_grad()
        loss.backward()
        opt.step()
    net.eval()
    return sample(net, torch.zeros(2000, 1), sched, generator=torch.Generator().manual_seed(5)).squeeze(-1)


def test_bc_denoiser_reproduces_both_modes() -> None:
    """DDPM samples of a BC-trained denoiser land in both modes of the data, little between them."""
    out = train_bimodal_bc()
    near_hi = ((out - 0.6).abs() < 0.2).float().mean().item()
    near_lo = ((out + 0.6).abs() < 0.2).float().mean().item()
    assert 0.3 < near_hi < 0.7 and 0.3 < near_lo < 0.7, (near_hi, near_lo)
    assert near_hi + near_lo > 0.9, (near_hi, near_lo)  # little mass between the modes


def _gaussian_eps(sched_alpha_bars: Tensor, mu: float, sd: float) -> Callable[[Tensor, Tensor, Tensor], Tensor]:
    """The exact ε-predictor for data N(mu, sd²): E[ε | a_t]."""

    def eps(x: Tensor, t: Tensor, state: Tensor) -> Tensor:
        ab = sched_alpha_bars[t] if t.dim() == 0 else sched_alpha_bars[t].unsqueeze(-1)
        return (x - ab.sqrt() * mu) * (1 - ab).sqrt() / (ab * sd**2 + 1 - ab)

    return eps


def test_ddpm_with_exact_denoiser_samples_the_data_distribution() -> None:
    sched = make_schedule(LinearScheduleConfig(steps=1000))
    eps = _gaussian_eps(sched.alpha_bars, 0.3, 0.1)
    out = sample(eps, torch.zeros(4000, 1), sched, act_dim=1, generator=torch.Generator().manual_seed(0),
                 config=DDPMConfig(clip_x0=None, clip_final=None))
    assert out.mean().item() == pytest.approx(0.3, abs=0.01)
    assert out.std().item() == pytest.approx(0.1, abs=0.01)


def test_dpm_solver_follows_the_probability_flow_ode() -> None:
    """For Gaussian data the ODE maps x_T to mu + sd·z exactly; 15 solver steps over 1000 must land there."""
    sched = make_schedule(LinearScheduleConfig(steps=1000))
    mu, sd = 0.3, 0.1
    eps = _gaussian_eps(sched.alpha_bars, mu, sd)
    x_T = torch.randn(500, 1, generator=torch.Generator().manual_seed(0))
    abT = sched.alpha_bars_f[-1]
    exact = mu + sd * (x_T - math.sqrt(abT) * mu) / math.sqrt(abT * sd**2 + 1 - abT)
    st = torch.zeros(500, 1)
    calls: list[int] = []

    def counted(x: Tensor, t: Tensor, s: Tensor) -> Tensor:
        calls.append(int(t))
        return eps(x, t, s)

    dpm = sample_dpm_solver(counted, st, sched, generator=None, x_init=x_T,
                            config=DPMSolverConfig(steps=15, clip_x0=None, clip_final=None))
    assert len(calls) == 15 and calls[0] == 999 and calls[-1] == 0
    ddim = sample_ddim(eps, st, sched, generator=None, x_init=x_T,
                       config=DDIMConfig(steps=15, clip_x0=None, clip_final=None))
    err_dpm, err_ddim = (dpm - exact).abs().max().item(), (ddim - exact).abs().max().item()
    assert err_dpm < 0.01 and err_dpm < err_ddim / 4, (err_dpm, err_ddim)
    assert solver_indices(sched, 5, "uniform") == [999, 749, 500, 250, 0]


def test_same_seed_bit_identical_and_batched_candidates() -> None:
    torch.manual_seed(0)
    sched = make_schedule(VPScheduleConfig(steps=5))
    net = DQLDenoiser(DQLDenoiserConfig.original(4, 2))
    states = torch.randn(3, 4)
    cand = states.unsqueeze(1).expand(3, 7, 4)
    for cfg in (DDPMConfig.dql(), DDPMConfig.idql(repeat_last=2), DDIMConfig(steps=3), DPMSolverConfig(steps=3)):
        a = run_sampler(cfg, net, cand, sched, generator=torch.Generator().manual_seed(3))
        b = run_sampler(cfg.model_dump(), net, cand, sched, generator=torch.Generator().manual_seed(3))
        c = run_sampler(cfg, net, cand, sched, generator=torch.Generator().manual_seed(4))
        assert a.shape == (3, 7, 2) and torch.equal(a, b) and not torch.equal(a, c)
        assert a.abs().max() <= 1.0
        # leading dims are only a reshape: the flat call with the same seed gives the same numbers
        flat = run_sampler(cfg, net, cand.reshape(21, 4), sched, generator=torch.Generator().manual_seed(3))
        assert torch.equal(flat.reshape(3, 7, 2), a)


def test_gradients_flow_through_the_chain_only_with_grad_true() -> None:
    torch.manual_seed(0)
    sched = make_schedule(VPScheduleConfig(steps=5))
    net = DQLDenoiser(DQLDenoiserConfig.original(4, 2))
    s = torch.randn(8, 4)
    out = sample(net, s, sched, generator=torch.Generator().manual_seed(0), grad=False)
    assert not out.requires_grad
    out = sample(net, s, sched, generator=torch.Generator().manual_seed(0), grad=True, config=DDPMConfig(clip_x0=None))
    out.square().sum().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in net.parameters())
    # The gradient reaches the first denoising step: perturbing x_T changes the result.
    x_T = torch.randn(8, 2, requires_grad=True)
    out = sample(net, s, sched, generator=torch.Generator().manual_seed(0), grad=True, x_init=x_T,
                 config=DDPMConfig(clip_x0=None, clip_final=None))
    (g,) = torch.autograd.grad(out.sum(), x_T)
    assert g.abs().sum() > 0


def test_hook_sees_every_step_in_order() -> None:
    sched = make_schedule(VPScheduleConfig(steps=5))
    seen: list[tuple[int, bool]] = []

    def hook(step: DenoiseStep) -> Tensor:
        seen.append((step.index, step.final))
        return step.mean + 0.01

    zero = sample(lambda x, t, s: torch.zeros_like(x), torch.zeros(2, 1), sched, act_dim=1,
                  generator=torch.Generator().manual_seed(0), config=DDPMConfig(noise_scale=0.0, clip_final=None,
                                                                               init_scale=0.0))
    shifted = sample(lambda x, t, s: torch.zeros_like(x), torch.zeros(2, 1), sched, act_dim=1,
                     generator=torch.Generator().manual_seed(0), hook=hook,
                     config=DDPMConfig(noise_scale=0.0, clip_final=None, init_scale=0.0))
    assert seen == [(4, False), (3, False), (2, False), (1, False), (0, True)]
    assert torch.all(shifted > zero)


def test_sampler_errors() -> None:
    sched = make_schedule(VPScheduleConfig(steps=5))
    with pytest.raises(ConfigError, match="act_dim"):
        sample(lambda x, t, s: x, torch.zeros(2, 1), sched, generator=None)
    with pytest.raises(ShapeMismatch, match="x_init must have shape"):
        sample(lambda x, t, s: x, torch.zeros(2, 1), sched, generator=None, x_init=torch.zeros(3, 1))
    with pytest.raises(ConfigError, match="invalid sampler config"):
        run_sampler({"name": "ddpm", "clip": 1}, lambda x, t, s: x, torch.zeros(2, 1), sched, act_dim=1,
                    generator=None)
