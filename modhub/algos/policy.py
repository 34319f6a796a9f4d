"""The policy side of every diffusion recipe: ``act(state_batch, generator) -> actions``.

Each algorithm's inference rule is data (decision 6), an :class:`InferenceConfig`:

- DQL (orig): 50 candidates from the *online* actor, one drawn from softmax(min Q_target).
- IDQL (orig): N candidates from the *EMA* actor, greedy argmax of min Q_target.
- EDP (orig): 50 candidates from the few-step sampler, categorical over logits = min Q.
- GAI and the paper's inference-time guidance: the gradient shift
  ``mean ← mean + λ·∇ₐQ/(‖∇ₐQ‖ + ε)`` at every reverse step (a sampler hook), optionally followed
  by candidate selection.

The selection and shift maths come from :mod:`modhub.algos.strategies` (to move to
``modhub.guidance``, shared with the composer); this module only wires a denoiser, a schedule,
a sampler and a critic together, so evaluation and composition call one object. States are in
the networks' (normalised) frame.
"""

from __future__ import annotations

from typing import Literal

import torch
from pydantic import Field
from torch import Tensor, nn

from modhub.algos.strategies import GradientShiftHook, select_candidates
from modhub.config import FrozenConfig
from modhub.diffusion.samplers import SamplerConfig, run_sampler
from modhub.diffusion.schedules import NoiseSchedule
from modhub.errors import ConfigError, ShapeMismatch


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
        return (self.candidates > 1 and self.selection != "none") or self.grad_shift > 0.0

    def without_critic(self) -> InferenceConfig:
        """One sample, no selection, no shift: the rule for a policy with no guidance."""
        return self.model_copy(update={"candidates": 1, "selection": "none", "grad_shift": 0.0})


class DiffusionPolicy:
    """``act(states, generator)``: candidates from the sampler (optionally Q-shifted), then selection."""

    def __init__(self, model: nn.Module, schedule: NoiseSchedule, sampler: object, inference: InferenceConfig,
                 critic: nn.Module | None, *, act_dim: int) -> None:
        if inference.needs_critic and critic is None:
            raise ConfigError("this inference rule selects or shifts by Q but no critic is attached; "
                              "give a guidance critic or use InferenceConfig.without_critic()")
        self.model, self.schedule, self.inference, self.critic = model, schedule, inference, critic
        self.act_dim = act_dim
        self.sampler = inference.sampler if inference.sampler is not None else sampler

    def act(self, state_batch: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """``(B, obs_dim)`` → ``(B, act_dim)``; the same generator state gives the same actions."""
        if state_batch.dim() != 2:
            raise ShapeMismatch(f"act: states must be (batch, obs_dim); got {tuple(state_batch.shape)}")
        inf = self.inference
        b, n = state_batch.shape[0], inf.candidates
        states = state_batch.unsqueeze(1).expand(b, n, state_batch.shape[1]) if n > 1 else state_batch
        hook = GradientShiftHook(self.critic, inf.grad_shift) if inf.grad_shift > 0.0 else None
        actions = run_sampler(self.sampler, self.model, states, self.schedule, act_dim=self.act_dim,
                              generator=generator, grad=False, hook=hook)
        if n == 1:
            return actions
        if inf.selection == "none":
            return actions[:, 0]
        assert self.critic is not None
        with torch.no_grad():
            q = self.critic.q_min(states, actions)  # (B, N)
        return select_candidates(actions, q, rule=inf.selection, temperature=inf.temperature, generator=generator)

    __call__ = act
