"""modhub.guidance.fast: the prepared policy gives the generic path's actions, bit for bit, on every backend."""

from __future__ import annotations

import pytest
import torch
from torch import Tensor, nn

from modhub.algos.dql import DQL, DQLConfig
from modhub.algos.edp import EDP, EDPConfig
from modhub.algos.idql import IDQL, IDQLConfig
from modhub.algos.policy import DiffusionPolicy, InferenceConfig
from modhub.diffusion.samplers import DDPMConfig
from modhub.diffusion.schedules import VPScheduleConfig, make_schedule
from modhub.errors import ConfigError, ShapeMismatch
from modhub.guidance.critic import Critic
from modhub.guidance.fast import PreparedPolicy
from modhub.guidance.inference import GradientShiftConfig, NoGuidance, SelectionConfig, build_inference

OBS, ACT, HIDDEN = 5, 2, 32
# compile is covered by bench speed (it compiles for about a minute per shape on two cores).
FAST = ("eager", "trace")


def _policy(rec: object, inference: InferenceConfig, backend: str) -> DiffusionPolicy:
    model = rec.actor.ema.module if inference.actor_network == "ema" else rec.actor.model  # type: ignore[attr-defined]
    critic = rec.inference_critic() if inference.needs_critic else None  # type: ignore[attr-defined]
    return DiffusionPolicy(model, rec.actor.schedule, rec.config.actor.sampler, inference, critic,  # type: ignore[attr-defined]
                           act_dim=ACT, backend=backend)  # type: ignore[arg-type]


def _actions(pol: DiffusionPolicy, states: Tensor, seed: int, calls: int = 2) -> list[Tensor]:
    gen = torch.Generator().manual_seed(seed)
    return [pol.act(states, gen) for _ in range(calls)]


def _recipes() -> dict[str, object]:
    torch.manual_seed(0)
    return {"dql": DQL(DQLConfig.create(OBS, ACT, hidden=HIDDEN)),
            "edp": EDP(EDPConfig.create(OBS, ACT, hidden=HIDDEN)),
            "idql": IDQL(IDQLConfig.create(OBS, ACT, hidden=HIDDEN, candidates=16))}


@pytest.mark.parametrize("fused_mish", ["off", "on"])
@pytest.mark.parametrize("backend", FAST)
def test_every_recipe_rule_gives_identical_actions(backend: str, fused_mish: str,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    """With the fused Mish on, DQL's 3 x 50 candidates x 32 wide layers (4,800 elements) take it on every path."""
    monkeypatch.setenv("MODHUB_FUSED_MISH", fused_mish)
    states = torch.randn(3, OBS, generator=torch.Generator().manual_seed(1))
    for name, rec in _recipes().items():
        inf = rec.config.inference  # type: ignore[attr-defined]
        for rule in (inf, inf.without_critic()):
            want = _actions(_policy(rec, rule, "reference"), states, seed=7)
            got = _actions(_policy(rec, rule, backend), states, seed=7)
            for w, g in zip(want, got, strict=True):
                assert torch.equal(w, g), (name, rule.candidates, backend)
            assert not torch.equal(got[0], got[1])  # the generator advanced: two calls, two draws


def test_recipe_act_reuses_one_policy_and_follows_weight_updates() -> None:
    rec = _recipes()["dql"]
    states = torch.randn(2, OBS)
    rec.act(states, torch.Generator().manual_seed(0))  # type: ignore[attr-defined]
    first = rec._act_policy[1]  # type: ignore[attr-defined]
    rec.act(states, torch.Generator().manual_seed(0))  # type: ignore[attr-defined]
    assert rec._act_policy[1] is first  # type: ignore[attr-defined]
    with torch.no_grad():  # an optimiser-like in-place step on every weight, the time MLP's included
        for p in rec.actor.model.parameters():  # type: ignore[attr-defined]
            p.mul_(1.5)
    ref = _policy(rec, rec.config.inference, "reference")  # type: ignore[attr-defined]
    want = ref.act(states, torch.Generator().manual_seed(3))
    assert torch.equal(rec.act(states, torch.Generator().manual_seed(3)), want)  # type: ignore[attr-defined]


def test_train_mode_dropout_is_not_baked_into_a_trace() -> None:
    rec = _recipes()["idql"]
    model = rec.actor.model  # type: ignore[attr-defined]
    inf = InferenceConfig(candidates=4, selection="argmax", actor_network="online")
    states = torch.randn(2, OBS)
    fast, ref = _policy(rec, inf, "trace"), _policy(rec, inf, "reference")
    for training in (False, True, False):
        model.train(training)
        torch.manual_seed(11)  # dropout draws from the global generator on both paths
        a = fast.act(states, torch.Generator().manual_seed(2))
        torch.manual_seed(11)
        b = ref.act(states, torch.Generator().manual_seed(2))
        assert torch.equal(a, b), training


def test_shapes_retrace_and_closed_form_denoisers_run_eagerly() -> None:
    sched = make_schedule(VPScheduleConfig(steps=4))

    class Eps(nn.Module):  # a denoiser without time_embedding: the generic call, inside the prepared chain
        act_dim = ACT

        def forward(self, x: Tensor, t: Tensor, s: Tensor) -> Tensor:
            return 0.3 * x - 0.1 * t.to(x.dtype) + s[..., :ACT]

    class Q(nn.Module):
        def forward(self, s: Tensor, a: Tensor) -> Tensor:
            d = -(a - 0.5).square().sum(-1)
            return torch.stack([d, d + 1.0])

    strategy = build_inference(SelectionConfig(n_candidates=8, mode="softmax", temperature=0.1))
    critics = [Critic(Q())]
    ref = PreparedPolicy(strategy, Eps(), sched, critics, sampler=DDPMConfig.idql(), backend="reference")
    fast = PreparedPolicy(strategy, Eps(), sched, critics, sampler=DDPMConfig.idql(), backend="trace")
    assert fast.backend == "trace"
    for b in (1, 4, 1):
        s = torch.randn(b, OBS)
        assert torch.equal(fast.act(s, torch.Generator().manual_seed(b)), ref.act(s, torch.Generator().manual_seed(b)))
    plain = PreparedPolicy(NoGuidance(), lambda x, t, s: 0.2 * x, sched, act_dim=ACT)
    assert plain.backend == "eager"  # nothing to trace into
    assert plain.act(torch.zeros(3, OBS), torch.Generator().manual_seed(0)).shape == (3, ACT)


def test_gradient_shift_keeps_the_generic_path_and_errors_are_specific() -> None:
    rec = _recipes()["dql"]
    inf = InferenceConfig(candidates=1, selection="none", grad_shift=0.05)
    assert isinstance(inf.guidance(), GradientShiftConfig)
    pol = _policy(rec, inf, "trace")
    assert pol.prepared.backend == "reference"
    with pytest.raises(ShapeMismatch, match=r"act: states must be \(batch, obs_dim\); got \(5,\)"):
        pol.act(torch.zeros(OBS))
    with pytest.raises(ConfigError, match="unknown inference backend 'jit'"):
        _policy(rec, inf, "jit")


def test_a_deep_copied_recipe_acts_with_its_own_networks() -> None:
    import copy

    rec = _recipes()["dql"]
    states = torch.randn(2, OBS)
    before = rec.act(states, torch.Generator().manual_seed(4))  # type: ignore[attr-defined]
    twin = copy.deepcopy(rec)
    with torch.no_grad():
        for p in twin.actor.model.parameters():  # type: ignore[attr-defined]
            p.add_(0.5)
    assert torch.equal(rec.act(states, torch.Generator().manual_seed(4)), before)  # type: ignore[attr-defined]
    moved = twin.act(states, torch.Generator().manual_seed(4))  # type: ignore[attr-defined]
    ref = _policy(twin, twin.config.inference, "reference").act(states, torch.Generator().manual_seed(4))  # type: ignore[attr-defined]
    assert torch.equal(moved, ref) and not torch.equal(moved, before)


def test_auto_traces_small_chains_and_runs_large_ones_eagerly() -> None:
    """``auto``: traced below TRACE_BELOW_ROWS rows (states x candidates), eager from there (measured faster)."""
    from modhub.guidance.fast import TRACE_BELOW_ROWS

    rec = _recipes()["dql"]
    inf = rec.config.inference.without_critic()  # type: ignore[attr-defined]
    pol = _policy(rec, inf, "auto")
    assert TRACE_BELOW_ROWS == 128
    assert pol.prepared.backend_for(127) == "trace" and pol.prepared.backend_for(128) == "eager"
    small, large = torch.randn(127, OBS), torch.randn(128, OBS)
    pol.act(small, torch.Generator().manual_seed(0))
    pol.act(large, torch.Generator().manual_seed(0))
    kinds = sorted(type(r).__name__ for r in pol.prepared._runners.values())
    assert kinds == ["TopLevelTracedModule", "_Chain"]
    assert _policy(rec, inf, "trace").prepared.backend_for(10_000) == "trace"
