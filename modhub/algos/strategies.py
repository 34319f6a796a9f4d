"""The guidance maths the recipes need, kept minimal here until ``modhub.guidance`` provides it.

``modhub.guidance`` (layer 2) is the intended home of these strategies; it was still empty when
the recipes were written, so this module holds the smallest versions the recipes call, each a
few lines with its reference. Once ``modhub.guidance`` lands, the recipes import from there and
this file shrinks to re-exports (or goes away).

- :func:`dql_q_loss`: DQL's ``−Q_i(s, a).mean() / |Q_j(s, a)|.mean().detach()``, ``{i, j}`` a random
  order of the twin heads (``agents/ql_diffusion.py`` L141-148).
- :func:`edp_q_loss`: EDP/TD3+BC's ``−Q_1(s, a).mean() / |Q_1(s, a)|.mean().detach()`` (the first
  head, as TD3+BC's λ = α/|Q|.mean() uses Q1; α is the recipe's ``eta``).
- :func:`select_candidates`: softmax (multinomial, logits = w·Q) or greedy argmax over N candidates.
- :class:`GradientShiftHook`: the paper's inference-time shift ``mean + λ·∇ₐQ/(‖∇ₐQ‖ + ε)`` at
  every reverse step, a sampler hook.
"""

from __future__ import annotations

from typing import Literal

import torch
from torch import Tensor, nn

from modhub.diffusion.types import DenoiseStep
from modhub.errors import ConfigError


def dql_q_loss(critic: nn.Module, obs: Tensor, actions: Tensor, *, generator: torch.Generator | None = None) -> Tensor:
    """Scale-free DQL Q-loss; gradients reach ``actions`` (and the critic only if it is trainable)."""
    q = critic(obs, actions)  # (heads, B)
    i = int(torch.randint(2, (1,), generator=generator).item()) if q.shape[0] > 1 else 0
    j = 1 - i if q.shape[0] > 1 else 0
    return -q[i].mean() / q[j].abs().mean().detach().clamp_min(1e-8)


def edp_q_loss(critic: nn.Module, obs: Tensor, actions: Tensor) -> Tensor:
    """TD3+BC-normalised Q-loss on the first head (EDP's α form; α multiplies outside)."""
    q = critic(obs, actions)[0]
    return -q.mean() / q.abs().mean().detach().clamp_min(1e-8)


def select_candidates(actions: Tensor, q: Tensor, *, rule: Literal["softmax", "argmax"], temperature: float = 1.0,
                      generator: torch.Generator | None = None) -> Tensor:
    """``(B, N, act_dim)`` candidates with ``(B, N)`` values → ``(B, act_dim)``."""
    if rule == "argmax":
        idx = q.argmax(dim=1)
    elif rule == "softmax":
        probs = torch.softmax(q * temperature, dim=1)
        idx = torch.multinomial(probs, 1, generator=generator).squeeze(1)
    else:
        raise ConfigError(f"unknown selection rule {rule!r}; expected 'softmax' or 'argmax'")
    return actions[torch.arange(actions.shape[0], device=actions.device), idx]


class GradientShiftHook:
    """Sampler hook: ``mean ← mean + λ·∇ₐQ(s, mean)/(‖∇ₐQ(s, mean)‖ + ε)`` with ``Q = min_i Q_i``."""

    def __init__(self, critic: nn.Module | None, scale: float, eps: float = 1e-6) -> None:
        if critic is None:
            raise ConfigError("the gradient shift needs a critic")
        self.critic, self.scale, self.eps = critic, scale, eps

    def __call__(self, step: DenoiseStep) -> Tensor:
        with torch.enable_grad():
            a = step.mean.detach().requires_grad_(True)
            q = self.critic(step.state, a).amin(dim=0).sum()
            (grad,) = torch.autograd.grad(q, a)
        norm = grad.norm(dim=-1, keepdim=True)
        return step.mean + self.scale * grad / (norm + self.eps)
