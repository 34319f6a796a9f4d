"""Exponential moving averages of network weights, kept apart from the networks themselves.

Why a separate object: CleanDiffuser puts the EMA copy (and the optimiser) inside its model
class, so saving, loading and swapping a model drags training state along. Here an
:class:`EMA` owns only a shadow copy of one source module plus a small frozen
:class:`EMAConfig`; an algorithm holds named EMAs, and the training loop (``modhub.training.loop``)
steps and checkpoints them. It lives in layer 1 because algorithm recipes (layer 3) use EMA copies
as target networks.

Update rules (as each reference implementation applies them):

- ``standard`` (default): ``shadow ← decay·shadow + (1 − decay)·source``. Polyak averaging with
  rate τ is ``decay = 1 − τ`` (DQL/IDQL critic targets: τ = 0.005 every step).
- ``swapped``: ``shadow ← decay·source + (1 − decay)·shadow``, CleanDiffuser's critic-target rule
  (its coefficients are swapped, so with 0.995 the target is nearly a copy of the online critic).
  Offered only to reproduce the paper's numbers; see ``EMAConfig.cleandiffuser_critic``.

Schedule: an update is applied at (0-based) step ``s`` only when ``s >= start`` and
``s % every == 0``, as in the original DQL (``step_ema`` called when ``step % 5 == 0``, returning
early while ``step < 1000``). Before ``start`` the shadow either *holds* its initial weights (the
original DQL: the target actor stays at its initialisation for the first 1000 steps) or *copies*
the source each step (lucidrains/diffusers' ``reset_parameters``). Buffers (e.g. running
statistics) are copied, not averaged: averaging integer counters is meaningless.
"""

from __future__ import annotations

import copy
from collections.abc import Iterator, Mapping
from typing import Literal, Self

import torch
from pydantic import Field
from torch import Tensor, nn

from modhub.config import FrozenConfig
from modhub.errors import ConfigError, ShapeMismatch


class EMAConfig(FrozenConfig):
    """How one EMA copy is updated; stored with every checkpoint that holds the copy."""

    decay: float = Field(0.995, ge=0.0, le=1.0, description="weight of the old shadow (standard rule)")
    every: int = Field(1, ge=1, description="update only at steps divisible by this")
    start: int = Field(0, ge=0, description="first step at which averaging happens")
    before_start: Literal["hold", "copy"] = Field(
        "copy", description="before `start`: keep the initial weights (hold) or track the source exactly (copy)"
    )
    rule: Literal["standard", "swapped"] = "standard"

    @classmethod
    def polyak(cls, tau: float = 0.005) -> EMAConfig:
        """Polyak target: ``target ← τ·online + (1 − τ)·target`` every step (DQL, IDQL, EDP originals)."""
        return cls(decay=1.0 - tau, every=1, start=0, before_start="copy", rule="standard")

    @classmethod
    def dql_actor(cls) -> EMAConfig:
        """Original DQL actor EMA: 0.995 every 5 steps from step 1000, initial weights held until then."""
        return cls(decay=0.995, every=5, start=1000, before_start="hold", rule="standard")

    @classmethod
    def cleandiffuser_critic(cls, every: int = 5) -> EMAConfig:
        """CleanDiffuser's swapped critic-target update (``0.995·online + 0.005·target`` every ``every`` steps)."""
        return cls(decay=0.995, every=every, start=0, before_start="copy", rule="swapped")

    @property
    def source_weight(self) -> float:
        """Weight of the source (online) parameters in one update, after resolving the rule."""
        return 1.0 - self.decay if self.rule == "standard" else self.decay


@torch.no_grad()
def lerp_parameters(target: nn.Module, source: nn.Module, weight: float) -> None:
    """``target ← (1 − weight)·target + weight·source`` for every parameter; buffers copied.

    The one implementation of parameter averaging: :class:`EMA` and :func:`polyak_update` use it.
    ``torch._foreach_lerp_`` is the fused kernel ``torch.optim.Adam`` itself uses for its moments.
    """
    # typed as the foreach kernels take them (a list of Parameter is not a list[Tensor] to mypy: list is invariant)
    t_params: list[torch.Tensor] = list(target.parameters())
    s_params: list[torch.Tensor] = list(source.parameters())
    if len(t_params) != len(s_params) or any(a.shape != b.shape for a, b in zip(t_params, s_params, strict=True)):
        raise ShapeMismatch(
            f"cannot average {type(source).__name__} into {type(target).__name__}: parameter shapes differ "
            f"({[tuple(p.shape) for p in s_params]} vs {[tuple(p.shape) for p in t_params]})"
        )
    if t_params:
        if weight == 1.0:
            torch._foreach_copy_(t_params, s_params)
        elif weight != 0.0:
            torch._foreach_lerp_(t_params, s_params, weight)
    for t_buf, s_buf in zip(target.buffers(), source.buffers(), strict=True):
        t_buf.copy_(s_buf)


def polyak_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """Soft target update ``target ← τ·source + (1 − τ)·target`` (τ = 0.005 in DQL/IDQL/EDP)."""
    if not 0.0 <= tau <= 1.0:
        raise ConfigError(f"polyak tau must be in [0, 1], got {tau}")
    lerp_parameters(target, source, tau)


class EMA:
    """A shadow copy of ``source`` averaged on a schedule; the shadow is an ordinary module.

    ``ema.module`` is a deep copy of the source with gradients off and in eval mode, used
    directly as a target network or for inference. The source is referenced, not copied: the
    EMA follows whatever the optimiser does to it. The only mutable state is the shadow's
    weights and the update counter, both in :meth:`state_dict` (tensors only, so it goes
    straight into a safetensors checkpoint).
    """

    def __init__(self, source: nn.Module, config: EMAConfig | None = None) -> None:
        self.source = source
        self.config = config if config is not None else EMAConfig()
        self.module: nn.Module = copy.deepcopy(source)
        self.module.requires_grad_(False)
        self.module.eval()
        self.num_updates = 0

    @torch.no_grad()
    def update(self, step: int) -> bool:
        """Apply the schedule at 0-based ``step``; return whether the shadow changed."""
        cfg = self.config
        if step < cfg.start:
            if cfg.before_start == "copy":
                lerp_parameters(self.module, self.source, 1.0)
                return True
            return False
        if step % cfg.every:
            return False
        lerp_parameters(self.module, self.source, cfg.source_weight)
        self.num_updates += 1
        return True

    def copy_from_source(self) -> None:
        """Make the shadow an exact copy of the source (e.g. after loading pretrained weights)."""
        lerp_parameters(self.module, self.source, 1.0)

    def parameters(self) -> Iterator[nn.Parameter]:
        return self.module.parameters()

    def state_dict(self) -> dict[str, Tensor]:
        """Shadow weights plus the update counter, all tensors (safetensors-ready)."""
        state = {f"module.{k}": v.detach().clone() for k, v in self.module.state_dict().items()}
        state["num_updates"] = torch.tensor(self.num_updates, dtype=torch.int64)
        return state

    def load_state_dict(self, state: Mapping[str, Tensor]) -> Self:
        if "num_updates" not in state:
            raise ConfigError("EMA state has no 'num_updates' entry: not an EMA.state_dict()")
        module_state = {k[len("module."):]: v for k, v in state.items() if k.startswith("module.")}
        self.module.load_state_dict(module_state, strict=True)
        self.num_updates = int(state["num_updates"].item())
        return self

    def __repr__(self) -> str:
        c = self.config
        return (f"EMA({type(self.source).__name__}, decay={c.decay}, every={c.every}, start={c.start}, "
                f"before_start={c.before_start!r}, rule={c.rule!r}, updates={self.num_updates})")
