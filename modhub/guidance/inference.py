"""Inference-time guidance: how one or two frozen critics pick or shape a diffusion policy's action.

Strategies (each a small class with a frozen config; ``requires`` lists, per critic slot, the
capabilities of :mod:`modhub.guidance.capabilities` it needs, from
:func:`modhub.guidance.configs.requires_of`, so the composer can ask without building one):

- :class:`NoGuidance`: one sample per state (BC policies, the ``bc`` mode).
- :class:`CandidateSelection`: N candidates per state, all states in one batched sampler call,
  then ``argmax`` (IDQL's original: greedy on ``min`` target Q) or a draw from
  ``softmax(value / temperature)`` (DQL's original: temperature 1 on ``min`` Q; EDP's: logits
  = min Q; CleanDiffuser: ``w = 1/temperature`` per task, e.g. hopper-medium 100 for DQL, 50 for
  IDQL over ``Q − V``). Over the candidates of one state, ``V(s)`` is a constant, so advantage and
  Q give the *same* choice for both argmax and softmax; ``value="advantage"`` is kept for fidelity
  and for reporting advantages, and it requires ``"v"``.
- :class:`GradientShift`: the paper's inference-time guidance (GFDT §3, Eq. 3 and Algorithm 1):
  at each reverse step the next action's mean is shifted by ``λ·∇ₐQ/(‖∇ₐQ‖ + ε)``, through the
  sampler's per-step hook. The gradient is taken at the current noisy action ``a_t`` (Eq. 3's
  ``∇ₐQ(a_t)``, Algorithm 1's ``∇ₐQ(s, a_k)``); ``at="mean"`` or ``"x0"`` evaluate it at the
  unshifted next mean or at the clean-action estimate instead. The norm is per sample over the
  action dimensions; each step moves an action by at most λ, the paper's in-distribution argument
  (Appendix F). ``last_steps=k`` restricts the shift to the final k steps; ``last_steps=1`` with
  ``at="x0"`` is close to the appendix's one-off post-hoc shift (Eq. 7). Optional candidate
  selection after shifting (``select=``), by the same critic.
- :class:`DoubleGuidance`: two independently trained critics at inference (the paper's Double
  Guidance, §6, in the spirit of double Q-learning: decouple proposing from evaluating).
  ``mode="shift_select"``: critic 0 shifts every step, critic 1 selects among the candidates.
  ``mode="average_shift"``: each step's direction is the mean of both critics' *normalised*
  gradients, renormalised (so neither critic's scale dominates); selection, if configured, is by
  critic 1. The paper does not specify the mechanism; these two are our reading.

Deviation: nothing here ever trains; sampling runs under ``no_grad`` and the gradient shift uses a
local ``enable_grad`` for ``∇ₐQ`` only, so a critic's parameters never receive gradients.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, cast

import torch
from torch import Tensor

from modhub.diffusion.samplers import DDIMConfig, DDPMConfig, DPMSolverConfig, run_sampler
from modhub.diffusion.schedules import NoiseSchedule
from modhub.diffusion.types import Denoiser, DenoiseStep
from modhub.errors import ShapeMismatch

# The configs are declared in modhub.guidance.configs (no torch: the composer and the registry
# commands read them); re-exported here, next to the strategies they configure.
from modhub.guidance.configs import AnyInferenceConfig as AnyInferenceConfig
from modhub.guidance.configs import (
    DoubleGuidanceConfig,
    GradientShiftConfig,
    NoGuidanceConfig,
    SelectionConfig,
    parse_inference_config,
    requires_of,
)
from modhub.guidance.configs import InferenceConfig as InferenceConfig
from modhub.guidance.critic import CriticLike, QReduce, check_requirements, reduce_q

SamplerChoice = DDPMConfig | DDIMConfig | DPMSolverConfig




# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Selection:
    """The chosen action per state, its index among the candidates, and every candidate's value."""

    action: Tensor
    index: Tensor
    values: Tensor


def _candidates_state(state: Tensor, n: int) -> Tensor:
    if state.dim() != 2:
        raise ShapeMismatch(f"guided sampling: state must be (batch, obs_dim); got {tuple(state.shape)}")
    return state.unsqueeze(1).expand(state.shape[0], n, state.shape[1])


def select_candidates(
    config: SelectionConfig, critic: CriticLike, state: Tensor, candidates: Tensor, *,
    generator: torch.Generator | None,
) -> Selection:
    """Choose among ``candidates (B, N, act_dim)`` for ``state (B, obs_dim)``, all states at once."""
    if candidates.dim() != 3 or state.dim() != 2 or candidates.shape[0] != state.shape[0]:
        raise ShapeMismatch(
            f"selection: candidates must be (B, N, act_dim) and states (B, obs_dim) with the same B; got "
            f"{tuple(candidates.shape)} and {tuple(state.shape)}"
        )
    with torch.no_grad():
        values = candidate_values(config, critic, state, candidates)
        index = choose_index(config, values, selection_probs(config, values), generator=generator)
    return Selection(action=gather_choice(candidates, index), index=index, values=values)


def candidate_values(config: SelectionConfig, critic: CriticLike, state: Tensor, candidates: Tensor) -> Tensor:
    """The value each candidate is ranked by, ``(B, N)``: min/mean Q, or the advantage ``Q − V(s)``."""
    s = _candidates_state(state, candidates.shape[1])
    values = reduce_q(critic, s, candidates, config.q_reduce)
    if config.value == "advantage":
        values = values - critic.v(state).unsqueeze(-1)
    return values


def selection_probs(config: SelectionConfig, values: Tensor) -> Tensor | None:
    """``softmax(values / temperature)`` for a softmax rule over several candidates; ``None`` for a greedy one."""
    if config.mode == "argmax" or values.shape[-1] == 1:
        return None
    return torch.softmax(values / config.temperature, dim=-1)


def choose_index(config: SelectionConfig, values: Tensor, probs: Tensor | None, *,
                 generator: torch.Generator | None) -> Tensor:
    """The chosen candidate per state: the argmax, or one draw from ``probs`` (on the generator's device)."""
    del config  # the rule is already in ``probs``: None means greedy
    if probs is None:
        return values.argmax(dim=-1)
    if generator is not None and generator.device != probs.device:
        return torch.multinomial(probs.to(generator.device), 1, generator=generator).squeeze(-1).to(probs.device)
    return torch.multinomial(probs, 1, generator=generator).squeeze(-1)


def gather_choice(candidates: Tensor, index: Tensor) -> Tensor:
    """``candidates[b, index[b]]`` for every state ``b``: ``(B, N, act_dim)`` -> ``(B, act_dim)``."""
    return candidates[torch.arange(candidates.shape[0], device=candidates.device), index]


def normalised_grad(critic: CriticLike, state: Tensor, action: Tensor, how: QReduce, eps: float) -> Tensor:
    """``∇ₐQ/(‖∇ₐQ‖ + ε)`` per sample (norm over the action dimensions), without touching parameters."""
    with torch.enable_grad():
        a = action.detach().requires_grad_(True)
        q = reduce_q(critic, state.detach(), a, how)
        (g,) = torch.autograd.grad(q.sum(), a)
    return cast(Tensor, g / (g.norm(dim=-1, keepdim=True) + eps))  # Tensor.norm is unannotated


class ShiftHook:
    """The sampler hook that applies the gradient shift with one critic, or the average of several."""

    def __init__(self, config: GradientShiftConfig, critics: Sequence[CriticLike]) -> None:
        self.config = config
        self.critics = list(critics)
        self.calls = 0

    def __call__(self, step: DenoiseStep) -> Tensor:
        cfg = self.config
        if cfg.scale == 0 or (cfg.last_steps is not None and step.index >= cfg.last_steps):
            return step.mean
        where = {"x_t": step.x_t, "mean": step.mean, "x0": step.x0_hat}[cfg.at]
        dirs = [normalised_grad(c, step.state, where, cfg.q_reduce, cfg.eps) for c in self.critics]
        if len(dirs) == 1:
            direction = dirs[0]
        else:
            mean = torch.stack(dirs).mean(dim=0)
            direction = mean / (mean.norm(dim=-1, keepdim=True) + cfg.eps)
        self.calls += 1
        return step.mean + cfg.scale * direction.to(step.mean.dtype)


# ----------------------------------------------------------------------------------------------
class _Strategy(ABC):
    """Common driver: sample (with an optional hook) ``n`` candidates per state, optionally select."""

    name: str
    requires: tuple[frozenset[str], ...]

    def _sample(self, model: Denoiser, state: Tensor, schedule: NoiseSchedule, n: int, *,
                generator: torch.Generator | None, sampler: SamplerChoice | None, act_dim: int | None,
                hook: ShiftHook | None) -> Tensor:
        s = _candidates_state(state, n)
        return run_sampler(sampler or DDPMConfig(), model, s, schedule, act_dim=act_dim, generator=generator,
                           grad=False, hook=hook)

    def _check(self, critics: Sequence[CriticLike]) -> None:
        check_requirements(self.requires, critics, self.name)

    @abstractmethod
    def act(self, model: Denoiser, state: Tensor, schedule: NoiseSchedule, critics: Sequence[CriticLike] = (), *,
            generator: torch.Generator | None, sampler: SamplerChoice | None = None,
            act_dim: int | None = None) -> Tensor:
        """One action per state, ``(B, obs_dim) -> (B, act_dim)``; ``critics`` fill ``requires``' slots in order."""


class NoGuidance(_Strategy):
    """Plain sampling: one action per state, no critic."""

    name = "none"
    requires: tuple[frozenset[str], ...] = ()

    def __init__(self, config: NoGuidanceConfig | None = None) -> None:
        self.config = config or NoGuidanceConfig()

    def act(self, model: Denoiser, state: Tensor, schedule: NoiseSchedule, critics: Sequence[CriticLike] = (), *,
            generator: torch.Generator | None, sampler: SamplerChoice | None = None,
            act_dim: int | None = None) -> Tensor:
        self._check(critics)
        return self._sample(model, state, schedule, 1, generator=generator, sampler=sampler, act_dim=act_dim,
                            hook=None)[:, 0]


class CandidateSelection(_Strategy):
    """N candidates per state, one picked by the critic (:class:`SelectionConfig`)."""

    name = "select"

    def __init__(self, config: SelectionConfig | None = None) -> None:
        self.config = config or SelectionConfig()
        self.requires = requires_of(self.config)

    def act(self, model: Denoiser, state: Tensor, schedule: NoiseSchedule, critics: Sequence[CriticLike] = (), *,
            generator: torch.Generator | None, sampler: SamplerChoice | None = None,
            act_dim: int | None = None) -> Tensor:
        self._check(critics)
        cands = self._sample(model, state, schedule, self.config.n_candidates, generator=generator, sampler=sampler,
                             act_dim=act_dim, hook=None)
        return select_candidates(self.config, critics[0], state, cands, generator=generator).action


class GradientShift(_Strategy):
    """The paper's guidance: every reverse step shifted by λ·∇ₐQ/‖∇ₐQ‖, optionally then a selection."""

    name = "gradient_shift"

    def __init__(self, config: GradientShiftConfig | None = None) -> None:
        self.config = config or GradientShiftConfig()
        self.requires = requires_of(self.config)

    def act(self, model: Denoiser, state: Tensor, schedule: NoiseSchedule, critics: Sequence[CriticLike] = (), *,
            generator: torch.Generator | None, sampler: SamplerChoice | None = None,
            act_dim: int | None = None) -> Tensor:
        self._check(critics)
        sel = self.config.select
        n = sel.n_candidates if sel is not None else 1
        hook = ShiftHook(self.config, critics[:1])
        cands = self._sample(model, state, schedule, n, generator=generator, sampler=sampler, act_dim=act_dim,
                             hook=hook)
        if sel is None:
            return cands[:, 0]
        return select_candidates(sel, critics[0], state, cands, generator=generator).action


class DoubleGuidance(_Strategy):
    """Two critics: shift by one (or both, averaged), select by the second."""

    name = "double"

    def __init__(self, config: DoubleGuidanceConfig | None = None) -> None:
        self.config = config or DoubleGuidanceConfig()
        self.requires = requires_of(self.config)

    def act(self, model: Denoiser, state: Tensor, schedule: NoiseSchedule, critics: Sequence[CriticLike] = (), *,
            generator: torch.Generator | None, sampler: SamplerChoice | None = None,
            act_dim: int | None = None) -> Tensor:
        self._check(critics)
        sel = self.config.select
        n = sel.n_candidates if sel is not None else 1
        shifters = critics[:1] if self.config.mode == "shift_select" else critics[:2]
        hook = ShiftHook(self.config.shift, shifters)
        cands = self._sample(model, state, schedule, n, generator=generator, sampler=sampler, act_dim=act_dim,
                             hook=hook)
        if sel is None:
            return cands[:, 0]
        return select_candidates(sel, critics[1], state, cands, generator=generator).action


InferenceStrategy = NoGuidance | CandidateSelection | GradientShift | DoubleGuidance

_STRATEGIES: dict[str, type[_Strategy]] = {
    "none": NoGuidance, "select": CandidateSelection, "gradient_shift": GradientShift, "double": DoubleGuidance,
}


def build_inference(config: Any) -> InferenceStrategy:
    """The strategy object for a config (``name``: ``none``, ``select``, ``gradient_shift``, ``double``)."""
    cfg = parse_inference_config(config)
    return _STRATEGIES[cfg.name](cfg)  # type: ignore[call-arg, return-value]
