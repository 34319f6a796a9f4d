"""modhub.guidance: Q-losses, candidate selection, the gradient shift and double guidance, by behaviour."""

from __future__ import annotations

import math
from collections.abc import Callable

import pytest
import torch
from torch import Tensor, nn

from modhub.diffusion.losses import epsilon_loss_terms
from modhub.diffusion.samplers import DDIMConfig, DDPMConfig, DPMSolverConfig, sample
from modhub.diffusion.schedules import LinearScheduleConfig, VPScheduleConfig, make_schedule
from modhub.errors import ConfigError, IncompatibleComposition
from modhub.guidance.critic import Critic, CriticLike, as_critic, check_requirements, probe_q_grad
from modhub.guidance.inference import (
    CandidateSelection,
    DoubleGuidance,
    DoubleGuidanceConfig,
    GradientShift,
    GradientShiftConfig,
    NoGuidance,
    SelectionConfig,
    ShiftHook,
    build_inference,
    select_candidates,
)
from modhub.guidance.losses import DQLQLoss, DQLQLossConfig, EDPQLoss, EDPQLossConfig, build_q_loss
from modhub.nn.critics import TwinQ, TwinQConfig, VNetwork, VNetworkConfig
from modhub.nn.denoisers import DQLDenoiser, DQLDenoiserConfig


class QuadQ(nn.Module):
    """Two heads ``Q_k(s, a) = c_k − ‖a − target‖²``, maximised at ``target`` (fixed, or ``s[..., :A]``)."""

    def __init__(self, target: Tensor | None = None, offsets: tuple[float, float] = (0.0, 0.5)) -> None:
        super().__init__()
        self.target = target
        self.offsets = offsets

    def forward(self, state: Tensor, action: Tensor) -> Tensor:
        goal = self.target if self.target is not None else state[..., : action.shape[-1]]
        d = (action - goal).square().sum(-1)
        return torch.stack([self.offsets[0] - d, self.offsets[1] - d])


class ConstV(nn.Module):
    def forward(self, state: Tensor) -> Tensor:
        return state.sum(-1) * 10.0


def _gaussian_eps(alpha_bars: Tensor, mu: float, sd: float) -> Callable[[Tensor, Tensor, Tensor], Tensor]:
    def eps(x: Tensor, t: Tensor, s: Tensor) -> Tensor:
        ab = alpha_bars[t]
        return (x - ab.sqrt() * mu) * (1 - ab).sqrt() / (ab * sd**2 + 1 - ab)

    return eps


# ---------------------------------------------------------------- training-time losses
def test_dql_q_loss_value_and_detached_normaliser() -> None:
    torch.manual_seed(0)
    q = TwinQ(TwinQConfig(obs_dim=3, act_dim=2, hidden=(16,)))
    critic = Critic(q)
    s, a = torch.randn(32, 3), torch.randn(32, 2, requires_grad=True)
    loss_fn = DQLQLoss(DQLQLossConfig())
    g = torch.Generator().manual_seed(7)
    i = int(torch.randint(0, 2, (), generator=torch.Generator().manual_seed(7)))
    loss = 2.5 * loss_fn.loss_on(critic, s, a, generator=g)  # unweighted: the recipe weighs it by its eta
    qs = q(s, a)
    expected = -2.5 * qs[i].mean() / qs[1 - i].abs().mean()
    assert torch.allclose(loss, expected)
    (grad,) = torch.autograd.grad(loss, a)
    # the denominator is detached: the gradient is that of -eta * Q_i.mean() / const
    (manual,) = torch.autograd.grad(qs[i].mean(), a)
    assert torch.allclose(grad, -2.5 * manual / qs[1 - i].abs().mean().detach(), atol=1e-6)
    # scale-free: multiplying the critic by 100 leaves the loss unchanged
    big = Critic(QuadQ())
    small_loss = DQLQLoss().loss_on(big, s, a[:, :2], generator=torch.Generator().manual_seed(1))

    class Scaled(nn.Module):
        def forward(self, st: Tensor, ac: Tensor) -> Tensor:
            return 100 * QuadQ()(st, ac)

    big_loss = DQLQLoss().loss_on(Critic(Scaled()), s, a[:, :2], generator=torch.Generator().manual_seed(1))
    assert torch.allclose(small_loss, big_loss)


def test_dql_q_loss_through_the_chain_trains_actor_not_frozen_critic() -> None:
    torch.manual_seed(0)
    sched = make_schedule(VPScheduleConfig(steps=5))
    actor = DQLDenoiser(DQLDenoiserConfig(obs_dim=3, act_dim=2, hidden=(32, 32)))
    q = TwinQ(TwinQConfig(obs_dim=3, act_dim=2, hidden=(16,))).requires_grad_(False)
    before = {k: v.clone() for k, v in q.state_dict().items()}
    loss = DQLQLoss()(actor, sched, Critic(q), torch.randn(16, 3), generator=torch.Generator().manual_seed(0))
    loss.backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in actor.parameters())
    assert all(p.grad is None for p in q.parameters())
    assert all(torch.equal(before[k], v) for k, v in q.state_dict().items())
    assert DQLQLoss().needs_chain  # eta = 0 skips the chain in the recipe, which holds the weight


def test_edp_q_loss_uses_one_step_estimate() -> None:
    torch.manual_seed(0)
    sched = make_schedule(LinearScheduleConfig(steps=100, rescale=True))
    actor = DQLDenoiser(DQLDenoiserConfig(obs_dim=3, act_dim=2, hidden=(32,)))
    critic = Critic(QuadQ(target=torch.tensor([0.2, 0.1])))
    s = torch.randn(64, 3)
    g = torch.Generator().manual_seed(0)
    terms = epsilon_loss_terms(actor, sched, torch.rand(64, 2) * 2 - 1, s, generator=g)
    edp = build_q_loss({"name": "edp_q_loss"})
    assert isinstance(edp, EDPQLoss) and not edp.needs_chain
    loss = edp(actor, sched, critic, s, generator=torch.Generator().manual_seed(3), bc_terms=terms)
    a0 = sched.predict_x0(terms.a_t, terms.t, terms.eps_hat, clip=1.0)
    k = int(torch.randint(0, 2, (), generator=torch.Generator().manual_seed(3)))
    qk = critic.q(s, a0)[k]
    assert torch.allclose(2.0 * loss, -2.0 * qk.mean() / qk.abs().mean())  # unweighted: EDP's recipe holds α
    loss.backward()
    assert actor.net[0].weight.grad is not None and actor.net[0].weight.grad.abs().sum() > 0
    with pytest.raises(TypeError, match="bc_terms"):
        edp(actor, sched, critic, s, generator=None)


def test_edp_q_loss_cross_head_form_and_any_chain_for_dql() -> None:
    """Options the recipes need: CleanDiffuser's EDP normalises by the other head; DQL's chain may be any sampler."""
    torch.manual_seed(0)
    q = TwinQ(TwinQConfig(obs_dim=3, act_dim=2, hidden=(16,)))
    s, a = torch.randn(32, 3), torch.randn(32, 2)
    k = int(torch.randint(0, 2, (), generator=torch.Generator().manual_seed(4)))
    qs = q(s, a)
    other = EDPQLoss(EDPQLossConfig(denominator="other"))
    got = other.loss_on(Critic(q), s, a, generator=torch.Generator().manual_seed(4))
    assert torch.allclose(got, -qs[k].mean() / qs[1 - k].abs().mean())
    # with the same head drawn, DQL's loss is that form too: one normalisation for both recipes
    dql = DQLQLoss().loss_on(Critic(q), s, a, generator=torch.Generator().manual_seed(4))
    assert torch.allclose(got, dql)
    same = EDPQLoss(EDPQLossConfig()).loss_on(Critic(q), s, a, generator=torch.Generator().manual_seed(4))
    assert torch.allclose(same, -qs[k].mean() / qs[k].abs().mean())
    # DQL through a DDIM chain: still differentiable in the actor's parameters
    sched = make_schedule(VPScheduleConfig(steps=5))
    actor = DQLDenoiser(DQLDenoiserConfig(obs_dim=3, act_dim=2, hidden=(32,)))
    ddim = DQLQLoss(DQLQLossConfig(sampler=DDIMConfig(steps=3)))
    ddim(actor, sched, Critic(q.requires_grad_(False)), s, generator=torch.Generator().manual_seed(0)).backward()
    assert actor.net[0].weight.grad is not None and actor.net[0].weight.grad.abs().sum() > 0
    assert build_q_loss(ddim.config.model_dump(mode="json")).config == ddim.config


def test_as_critic_wraps_bare_networks_once() -> None:
    q = TwinQ(TwinQConfig(obs_dim=3, act_dim=2, hidden=(8,)))
    wrapped = as_critic(q)
    assert isinstance(wrapped, Critic) and isinstance(wrapped, CriticLike) and wrapped.q_net is q
    assert as_critic(wrapped) is wrapped
    v = VNetwork(VNetworkConfig(obs_dim=3, hidden=(8,)))
    assert "v" in as_critic(q, v).capabilities
    with pytest.raises(IncompatibleComposition, match="bare Q network"):
        as_critic(wrapped, v)


# ---------------------------------------------------------------- selection
def test_selection_picks_the_argmax_per_state_in_one_batch() -> None:
    g = torch.Generator().manual_seed(0)
    states = torch.rand(5, 2, generator=g) * 2 - 1  # target of QuadQ = the state itself
    cands = torch.rand(5, 32, 2, generator=g) * 2 - 1
    critic = Critic(QuadQ())
    sel = select_candidates(SelectionConfig(n_candidates=32), critic, states, cands, generator=None)
    best = (cands - states[:, None]).square().sum(-1).argmin(-1)
    assert torch.equal(sel.index, best)
    assert torch.equal(sel.action, cands[torch.arange(5), best])
    # a near-zero temperature softmax is the argmax; a huge one is close to uniform
    cold = select_candidates(SelectionConfig(mode="softmax", temperature=1e-6), critic, states, cands,
                             generator=torch.Generator().manual_seed(1))
    assert torch.equal(cold.index, best)
    hot_idx = torch.stack([
        select_candidates(SelectionConfig(mode="softmax", temperature=1e6), critic, states[:1], cands[:1],
                          generator=torch.Generator().manual_seed(k)).index for k in range(400)])
    assert len(set(hot_idx.flatten().tolist())) > 20
    # advantage = Q - V(s): the same choice (V is constant over one state's candidates), but needs V
    adv_cfg = SelectionConfig(value="advantage")
    adv = select_candidates(adv_cfg, Critic(QuadQ(), ConstV()), states, cands, generator=None)
    assert torch.equal(adv.index, best)
    assert torch.allclose(adv.values, sel.values - 10 * states.sum(-1, keepdim=True))
    with pytest.raises(IncompatibleComposition, match=r"lacks \['v'\]"):
        check_requirements(CandidateSelection(adv_cfg).requires, [critic], "select")


def test_candidate_selection_strategy_improves_value() -> None:
    sched = make_schedule(VPScheduleConfig(steps=5))
    eps = _gaussian_eps(sched.alpha_bars, 0.0, 0.4)
    critic = Critic(QuadQ(target=torch.tensor([0.5, 0.5])))
    s = torch.zeros(200, 2)
    plain = NoGuidance().act(eps, s, sched, generator=torch.Generator().manual_seed(0), act_dim=2)
    picked = CandidateSelection(SelectionConfig(n_candidates=16)).act(
        eps, s, sched, [critic], generator=torch.Generator().manual_seed(0), act_dim=2)
    assert picked.shape == plain.shape == (200, 2)
    assert critic.q_min(s, picked).mean() > critic.q_min(s, plain).mean() + 0.2


# ---------------------------------------------------------------- gradient shift
def test_gradient_shift_equals_hand_computed_step() -> None:
    """T = 2, a fixed linear denoiser, no noise: each step is mean + λ·g/(‖g‖+ε) with g = ∇ₐQ(a_t)."""
    sched = make_schedule(VPScheduleConfig(steps=2))
    target = torch.tensor([0.3, -0.2])
    lam, eps_ = 0.1, 1e-6

    def model(x: Tensor, t: Tensor, s: Tensor) -> Tensor:
        return 0.5 * x + 0.1 * (t.float() + 1)

    x = torch.tensor([[0.9, 0.4], [-0.5, -0.7]])
    expected = x.clone()
    for i in (1, 0):
        e = 0.5 * expected + 0.1 * (i + 1)
        ab = sched.alpha_bars_f[i]
        x0 = ((expected - math.sqrt(1 - ab) * e) / math.sqrt(ab)).clamp(-1, 1)
        mean = sched.coef_x0_f[i] * x0 + sched.coef_xt_f[i] * expected
        g = -2 * (expected - target)  # ∇ₐ(−‖a − target‖²) at a_t
        expected = mean + lam * g / (g.norm(dim=-1, keepdim=True) + eps_)
    expected = expected.clamp(-1, 1)
    strategy = GradientShift(GradientShiftConfig(scale=lam, eps=eps_))
    hook_critic = Critic(QuadQ(target=target))
    hook = ShiftHook(strategy.config, [hook_critic])
    got = sample(model, torch.zeros(2, 1), sched, generator=None, x_init=x, hook=hook,
                 config=DDPMConfig(noise_scale=0.0))
    assert hook.calls == 2
    assert torch.allclose(got, expected, atol=1e-6)


def test_gradient_shift_moves_samples_toward_the_argmax() -> None:
    sched = make_schedule(VPScheduleConfig(steps=5))
    eps = _gaussian_eps(sched.alpha_bars, 0.0, 0.3)
    target = torch.tensor([0.6, -0.4])
    critic = Critic(QuadQ(target=target))
    s = torch.zeros(500, 3)
    plain = NoGuidance().act(eps, s, sched, generator=torch.Generator().manual_seed(0), act_dim=2)
    shifted = GradientShift(GradientShiftConfig(scale=0.1)).act(
        eps, s, sched, [critic], generator=torch.Generator().manual_seed(0), act_dim=2)
    d_plain = (plain - target).norm(dim=-1)
    d_shift = (shifted - target).norm(dim=-1)
    assert d_shift.mean() < d_plain.mean() - 0.1
    assert (d_shift < d_plain).float().mean() > 0.9
    # bounded: the shift never moves an action further than T·λ (plus nothing else: same noise)
    assert ((shifted - plain).norm(dim=-1) <= 5 * 0.1 + 1e-4).all()
    # works with the few-step solver too, and with the same seed is reproducible
    a = GradientShift(GradientShiftConfig(scale=0.1, at="x0")).act(
        eps, s[:50], sched, [critic], generator=torch.Generator().manual_seed(2), act_dim=2,
        sampler=DPMSolverConfig(steps=3))
    b = GradientShift(GradientShiftConfig(scale=0.1, at="x0")).act(
        eps, s[:50], sched, [critic], generator=torch.Generator().manual_seed(2), act_dim=2,
        sampler=DPMSolverConfig(steps=3))
    assert torch.equal(a, b)


def test_gradient_shift_leaves_critic_parameters_untouched() -> None:
    torch.manual_seed(0)
    sched = make_schedule(VPScheduleConfig(steps=5))
    actor = DQLDenoiser(DQLDenoiserConfig(obs_dim=3, act_dim=2, hidden=(16,)))
    q = TwinQ(TwinQConfig(obs_dim=3, act_dim=2, hidden=(16,)))  # parameters still require grad
    v = VNetwork(VNetworkConfig(obs_dim=3, hidden=(8,)))
    critic = Critic(q, v)
    assert critic.capabilities == {"q", "q_grad", "v"} and probe_q_grad(critic, torch.randn(4, 3), torch.randn(4, 2))
    cfg = GradientShiftConfig(scale=0.05, select=SelectionConfig(n_candidates=4, value="advantage"))
    out = GradientShift(cfg).act(actor, torch.randn(6, 3), sched, [critic], generator=torch.Generator().manual_seed(0))
    assert out.shape == (6, 2) and not out.requires_grad
    assert all(p.grad is None for p in critic.parameters()) and all(p.grad is None for p in actor.parameters())


def test_requirements_are_data_and_checked() -> None:
    assert GradientShift().requires == (frozenset({"q_grad"}),)
    assert CandidateSelection().requires == (frozenset({"q"}),)
    assert NoGuidance().requires == ()
    assert DoubleGuidance().requires == (frozenset({"q_grad"}), frozenset({"q"}))
    assert DoubleGuidance(DoubleGuidanceConfig(mode="average_shift", select=None)).requires == (
        frozenset({"q_grad"}), frozenset({"q_grad"}))
    table = Critic(QuadQ(), differentiable=False)
    with pytest.raises(IncompatibleComposition, match=r"lacks \['q_grad'\].*differentiable"):
        GradientShift().act(lambda x, t, s: x, torch.zeros(2, 2), make_schedule(VPScheduleConfig(steps=2)), [table],
                            generator=None, act_dim=2)
    with pytest.raises(IncompatibleComposition, match="needs 2 critic"):
        DoubleGuidance().act(lambda x, t, s: x, torch.zeros(2, 2), make_schedule(VPScheduleConfig(steps=2)),
                             [Critic(QuadQ())], generator=None, act_dim=2)

    class Detached(nn.Module):
        def forward(self, s: Tensor, a: Tensor) -> Tensor:
            return QuadQ()(s, a.detach())

    assert not probe_q_grad(Critic(Detached()), torch.zeros(3, 2), torch.zeros(3, 2))


# ---------------------------------------------------------------- double guidance
def test_double_guidance_shift_by_one_select_by_other() -> None:
    sched = make_schedule(VPScheduleConfig(steps=5))
    eps = _gaussian_eps(sched.alpha_bars, 0.0, 0.4)
    c0 = Critic(QuadQ(target=torch.tensor([0.5, 0.5])))
    c1 = Critic(QuadQ(target=torch.tensor([0.5, -0.5])))
    s = torch.zeros(64, 2)
    shift = GradientShiftConfig(scale=0.08)
    sel = SelectionConfig(n_candidates=8)
    double = DoubleGuidance(DoubleGuidanceConfig(shift=shift, select=sel)).act(
        eps, s, sched, [c0, c1], generator=torch.Generator().manual_seed(0), act_dim=2)
    # the same thing by hand: shifted candidates from critic 0, chosen by critic 1
    cands = GradientShift(shift.model_copy(update={"select": None}))._sample(
        eps, s, sched, 8, generator=torch.Generator().manual_seed(0), sampler=None, act_dim=2,
        hook=ShiftHook(shift, [c0]))
    manual = select_candidates(sel, c1, s, cands, generator=None).action
    assert torch.equal(double, manual)
    # averaged shift with two copies of one critic is that critic's shift
    one = GradientShift(shift).act(eps, s, sched, [c0], generator=torch.Generator().manual_seed(1), act_dim=2)
    avg = DoubleGuidance(DoubleGuidanceConfig(mode="average_shift", shift=shift, select=None)).act(
        eps, s, sched, [c0, c0], generator=torch.Generator().manual_seed(1), act_dim=2)
    assert torch.allclose(one, avg, atol=1e-5)
    # two opposed critics cancel in the averaged direction where their gradients oppose
    plain = NoGuidance().act(eps, s, sched, generator=torch.Generator().manual_seed(1), act_dim=2)
    both = DoubleGuidance(DoubleGuidanceConfig(mode="average_shift", shift=shift, select=None)).act(
        eps, s, sched, [c0, c1], generator=torch.Generator().manual_seed(1), act_dim=2)
    assert (both - plain)[:, 0].mean() > 0.05  # both critics agree on +x
    assert abs((both - plain)[:, 1].mean()) < abs((one - plain)[:, 1].mean())


def test_configs_round_trip_and_validate() -> None:
    for cfg in (SelectionConfig.dql(), SelectionConfig.idql(), SelectionConfig.cleandiffuser(100.0),
                GradientShiftConfig(select=SelectionConfig()), DoubleGuidanceConfig()):
        strat = build_inference(cfg.model_dump(mode="json"))
        assert strat.config == cfg
    assert SelectionConfig.cleandiffuser(100.0).temperature == pytest.approx(0.01)
    with pytest.raises(ConfigError, match="invalid inference guidance"):
        build_inference({"name": "select", "n": 3})
    with pytest.raises(ConfigError, match="needs a 'select'"):
        DoubleGuidanceConfig(select=None)
    with pytest.raises(ConfigError, match="invalid training guidance"):
        build_q_loss({"name": "dql_q_loss", "alpha": 2})
