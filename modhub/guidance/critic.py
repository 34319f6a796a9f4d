"""The critic interface every guidance strategy talks to, and what each strategy requires of it.

The composer's question "can this guidance steer that policy?" starts with capabilities:
gradient guidance needs ``Q(s, a)`` differentiable in ``a``; candidate selection needs ``Q``
values (or an advantage ``Q − V``, which needs ``V(s)``). Capabilities are plain strings, declared
once in :mod:`modhub.guidance.capabilities` (``q``, ``q_grad``, ``v``; re-exported here), so
strategies can declare them as data (``strategy.requires``) and the composer can compare them with
what a stored guidance artifact offers without importing torch.

:class:`Critic` adapts modhub's networks (``modhub.nn.critics.TwinQ`` and ``VNetwork``) or any
modules with the same call shapes; it holds references, not copies, so wrapping a critic under
training costs nothing and frozen weights stay frozen.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Protocol, cast, runtime_checkable

import numpy as np
import torch
from torch import Tensor, nn

from modhub.data.normstats import NormStats
from modhub.data.sketch import DatasetSketch
from modhub.errors import IncompatibleComposition, ShapeMismatch

# re-exported: callers that hold a critic find the capability names and the Q summary here too
from modhub.guidance.capabilities import CAPABILITIES as CAPABILITIES
from modhub.guidance.capabilities import Q_GRAD, Q, V
from modhub.guidance.capabilities import Q_LEVELS as Q_LEVELS
from modhub.guidance.capabilities import q_statistics as q_statistics
from modhub.guidance.configs import QReduce as QReduce


@runtime_checkable
class CriticLike(Protocol):
    """What guidance strategies call; see the module docstring for the capability strings."""

    @property
    def capabilities(self) -> frozenset[str]: ...

    def q(self, state: Tensor, action: Tensor) -> Tensor:
        """Ensemble values ``(n_heads, *batch)``."""
        ...

    def q_min(self, state: Tensor, action: Tensor) -> Tensor:
        """``min`` over the ensemble, ``(*batch,)``."""
        ...

    def v(self, state: Tensor) -> Tensor:
        """State value ``(*batch,)``; only if ``"v"`` is a capability."""
        ...


class MinQ(Protocol):
    """What :func:`q_on_sketch` needs: ``min`` Q alone.

    So a bare twin Q (a joint recipe's) and a whole :class:`CriticLike` guidance are measured by the one
    estimator.
    """

    def q_min(self, state: Tensor, action: Tensor) -> Tensor:
        """``min`` over the ensemble, ``(*batch,)``."""
        ...


class Critic(nn.Module):
    """A Q ensemble plus an optional V network, exposed through :class:`CriticLike`."""

    def __init__(self, q_net: nn.Module, v_net: nn.Module | None = None, *, differentiable: bool = True) -> None:
        super().__init__()
        self.q_net = q_net
        self.v_net = v_net
        caps = {Q}
        if differentiable:
            caps.add(Q_GRAD)
        if v_net is not None:
            caps.add(V)
        self._capabilities = frozenset(caps)

    @property
    def capabilities(self) -> frozenset[str]:
        return self._capabilities

    def q(self, state: Tensor, action: Tensor) -> Tensor:
        out: Tensor = self.q_net(state, action)
        if out.dim() < 1 or tuple(out.shape[1:]) != tuple(action.shape[:-1]):
            expected = ", ".join(map(str, action.shape[:-1]))
            raise ShapeMismatch(f"critic's Q network returned {tuple(out.shape)}; expected (n_heads, {expected})")
        return out

    def q_min(self, state: Tensor, action: Tensor) -> Tensor:
        return self.q(state, action).amin(dim=0)

    def v(self, state: Tensor) -> Tensor:
        if self.v_net is None:
            raise IncompatibleComposition(
                "this critic has no V(s) network: advantage-based guidance needs an IQL-style critic"
            )
        return cast(Tensor, self.v_net(state))

    def forward(self, state: Tensor, action: Tensor) -> Tensor:
        return self.q(state, action)


def as_critic(critic: CriticLike | nn.Module, value: nn.Module | None = None) -> CriticLike:
    """``critic`` itself if it already speaks :class:`CriticLike`, else a :class:`Critic` around it (and ``value``).

    Why: recipes hold bare networks (``TwinQ``), the composer framed critics; every strategy call
    site takes either without each building its own adapter.
    """
    if isinstance(critic, CriticLike):
        if value is not None:
            raise IncompatibleComposition("a value network goes with a bare Q network, not with a wrapped critic")
        return critic
    return Critic(critic, value)


def reduce_q(critic: CriticLike, state: Tensor, action: Tensor, how: QReduce) -> Tensor:
    """One value per sample from the ensemble: ``min`` (clipped double Q) or ``mean``."""
    qs = critic.q(state, action)
    if how == "min":
        return qs.amin(dim=0)
    return qs.mean(dim=0)


def check_requirements(requires: Iterable[frozenset[str]], critics: Iterable[CriticLike], strategy: str) -> None:
    """Raise :class:`IncompatibleComposition` unless each critic slot offers what the strategy needs."""
    req, crit = list(requires), list(critics)
    if len(req) != len(crit):
        raise IncompatibleComposition(f"{strategy} needs {len(req)} critic(s); got {len(crit)}")
    for k, (need, critic) in enumerate(zip(req, crit, strict=True)):
        have = critic.capabilities
        missing = set(need) - set(have)
        if missing:
            raise IncompatibleComposition(
                f"{strategy}: critic #{k} lacks {sorted(missing)} (it offers {sorted(have)}); "
                f"{'gradient guidance needs Q(s, a) differentiable in a' if Q_GRAD in missing else ''}"
                f"{'advantage selection needs V(s)' if V in missing else ''}".rstrip("; ")
            )


def probe_q_grad(critic: CriticLike, state: Tensor, action: Tensor) -> bool:
    """Check on real inputs that ``∇ₐ min Q`` exists, is finite, and is not identically zero."""
    with torch.enable_grad():
        a = action.detach().clone().requires_grad_(True)
        try:
            q = critic.q_min(state, a)
            (grad,) = torch.autograd.grad(q.sum(), a, allow_unused=True)
        except RuntimeError:
            return False
    return grad is not None and bool(torch.isfinite(grad).all()) and bool(grad.abs().sum() > 0)


def q_on_sketch(critic: MinQ, normstats: NormStats, sketch: DatasetSketch) -> np.ndarray:
    """``min`` Q on a sketch's raw (s, a) pairs, states mapped into the critic's own frame.

    One estimator for both sides of the composer's Q-scale check: training records it on the
    guidance's own data, the composer applies it to the other model's data.
    """
    s = normstats.normalize_obs(torch.from_numpy(np.array(sketch.obs, dtype=np.float32)))
    a = torch.from_numpy(np.array(sketch.act, dtype=np.float32))
    module = critic if isinstance(critic, nn.Module) else None
    was = module.training if module is not None else False
    if module is not None:
        module.eval()
    try:
        with torch.no_grad():
            return critic.q_min(s, a).numpy().astype(np.float64)
    finally:
        if module is not None:
            module.train(was)
