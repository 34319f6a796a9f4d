"""The policy side of every diffusion recipe: ``act(state_batch, generator) -> actions``.

Each algorithm's inference rule is data (per-task temperatures included), an :class:`InferenceConfig`:

- DQL (orig): 50 candidates from the *online* actor, one drawn from softmax(min Q_target).
- IDQL (orig): N candidates from the *EMA* actor, greedy argmax of min Q_target.
- EDP (orig): 50 candidates from the few-step sampler, categorical over logits = min Q.
- GAI and the paper's inference-time guidance: the gradient shift
  ``a ← a + λ·∇ₐQ/(‖∇ₐQ‖ + ε)`` at every reverse step (a sampler hook), optionally followed by
  candidate selection.

Why this is not a second implementation: :class:`InferenceConfig` holds only what a *recipe*
decides beyond the strategy (which actor and which critic network, the recipe-level vocabulary
its presets are written in); :meth:`InferenceConfig.guidance` maps it onto one
:mod:`modhub.guidance.inference` config, and :class:`DiffusionPolicy` runs that strategy. The
composer runs the same strategies on artifacts, so a recipe's ``act()`` and a composed policy
select and shift by the same code. States are in the networks' (normalised) frame.

Semantics fixed by ``modhub.guidance`` (the recipes follow it):

- ``temperature`` here is CleanDiffuser's ``w`` (logits ``w·min Q``), the number its per-task
  configs list; the strategy's softmax is over ``min Q / temperature``, so the mapping inverts it.
- The gradient shift takes ``∇ₐQ`` at the current noisy action ``a_t`` (the paper's Eq. 3 and
  Algorithm 1, ``GradientShiftConfig.at="x_t"``).
"""

from __future__ import annotations

from typing import Literal

import torch
from pydantic import Field
from torch import Tensor, nn

from modhub.config import FrozenConfig
from modhub.diffusion.samplers import SamplerConfig
from modhub.diffusion.schedules import NoiseSchedule
from modhub.errors import ConfigError
from modhub.guidance.configs import GradientShiftConfig, NoGuidanceConfig, SelectionConfig
from modhub.guidance.critic import CriticLike, as_critic
from modhub.guidance.fast import Backend, PreparedPolicy
from modhub.guidance.inference import AnyInferenceConfig, SamplerChoice, build_inference


class InferenceConfig(FrozenConfig):
    """How actions are drawn at evaluation time (stored with the diffusion artifact)."""

    candidates: int = Field(50, ge=1)
    selection: Literal["softmax", "argmax", "none"] = "softmax"
    temperature: float = Field(1.0, gt=0.0, description="softmax logits = temperature · min Q (CD's w)")
    q_network: Literal["target", "online"] = "target"
    actor_network: Literal["online", "ema"] = "online"
    grad_shift: float = Field(0.0, ge=0.0, description="λ of the inference gradient shift; 0 = off")
    sampler: SamplerConfig | None = Field(None, description="None: the actor's own sampler")

    @property
    def needs_critic(self) -> bool:
        """Whether the strategy this rule maps to selects or shifts by Q (read off :meth:`guidance`)."""
        return not isinstance(self.guidance(), NoGuidanceConfig)

    def without_critic(self) -> InferenceConfig:
        """One sample, no selection, no shift: the rule for a policy with no guidance."""
        return self.model_copy(update={"candidates": 1, "selection": "none", "grad_shift": 0.0})

    def guidance(self) -> AnyInferenceConfig:
        """The rule as a :mod:`modhub.guidance.inference` config (what ``act`` runs and artifacts record)."""
        select = None
        if self.candidates > 1 and self.selection != "none":
            select = SelectionConfig(n_candidates=self.candidates, mode=self.selection,
                                     temperature=1.0 / self.temperature)
        if self.grad_shift > 0.0:
            return GradientShiftConfig(scale=self.grad_shift, select=select)
        return select if select is not None else NoGuidanceConfig()


class DiffusionPolicy:
    """``act(states, generator)``: the recipe's denoiser, schedule and sampler driven by one guidance strategy.

    Built once and called many times: the strategy is bound to its networks by a
    :class:`~modhub.guidance.fast.PreparedPolicy` (``backend``; actions identical to the generic
    path for a fixed generator), so a call does no set-up of its own.
    """

    def __init__(self, model: nn.Module, schedule: NoiseSchedule, sampler: SamplerChoice, inference: InferenceConfig,
                 critic: nn.Module | CriticLike | None, *, act_dim: int, backend: Backend = "auto") -> None:
        if inference.needs_critic and critic is None:
            raise ConfigError("this inference rule selects or shifts by Q but no critic is attached; "
                              "give a guidance critic or use InferenceConfig.without_critic()")
        self.model, self.schedule, self.inference = model, schedule, inference
        self.act_dim = act_dim
        self.sampler = inference.sampler if inference.sampler is not None else sampler
        self.strategy = build_inference(inference.guidance())
        self.critics: tuple[CriticLike, ...] = ()
        if self.strategy.requires:
            assert critic is not None  # needs_critic above
            self.critics = (as_critic(critic),)
        self.prepared = PreparedPolicy(self.strategy, model, schedule, self.critics, sampler=self.sampler,
                                       act_dim=act_dim, backend=backend)

    def act(self, state_batch: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """``(B, obs_dim)`` → ``(B, act_dim)``; the same generator state gives the same actions."""
        return self.prepared.act(state_batch, generator)

    __call__ = act
