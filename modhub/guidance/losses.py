"""Training-time guidance: the Q-losses DQL and EDP add to the diffusion model's BC loss.

Both are scale-free: the critic's values are divided by their own detached mean magnitude, so
the actor's objective does not depend on the reward scale or on which critic provides it (the
paper's reason why a pretrained guidance can be swapped between policies).

DQL (Wang et al. 2023; Zhendong-Wang/Diffusion-Policies-for-Offline-RL ``agents/ql_diffusion.py``
L141-148): ``a_π`` is sampled with gradients through all T reverse steps; with ``i`` a random
head and ``j`` the other, ``L_Q = −η · Q_i(s, a_π).mean() / |Q_j(s, a_π)|.mean().detach()``.
Deviations: the head is drawn from the caller's ``torch.Generator`` (DQL uses ``np.random``); with
more than two heads ``j = (i + 1) mod n``.

EDP (Kang et al. 2023; sail-sg/edp ``diffusion/dql.py`` ``_train_step_td3``): ``a_π`` is the
one-step estimate ``â_0`` from the BC loss's own ``a_t`` and ``ε̂`` (no chain), and
``L_Q = −α · Q_k(s, â_0).mean() / |Q_k(s, â_0)|.mean().detach()`` with one random head ``k`` and
``α = 2`` (sail-sg/edp draws ``k`` uniformly from the two heads, numerator and denominator alike).
CleanDiffuser trains EDP with DQL's cross-head form instead (``EDPQLossConfig(denominator="other")``).

Both losses share one normalisation (:func:`normalised_q_loss`); they differ only in where the
action comes from and which head normalises. A strategy computes the policy action it needs
(:meth:`DQLQLoss.policy_action` runs the differentiable chain, :meth:`EDPQLoss.policy_action` takes
``â_0`` from the BC terms) and the loss on it (:meth:`~DQLQLoss.loss_on`); the recipe adds the
result to its BC loss. With a frozen
critic (GFDT) nothing changes here: its parameters need no gradient, the action still gets one.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Annotated, Any, Literal

import torch
from pydantic import Field, TypeAdapter, ValidationError
from torch import Tensor

from modhub.config import FrozenConfig
from modhub.diffusion.losses import BCTerms, one_step_action
from modhub.diffusion.samplers import DDPMConfig, SamplerConfig, run_sampler
from modhub.diffusion.schedules import NoiseSchedule
from modhub.diffusion.types import Denoiser
from modhub.errors import ConfigError
from modhub.guidance.critic import Q_GRAD, CriticLike

Denominator = Literal["same", "other"]


def _random_head(n: int, generator: torch.Generator | None) -> int:
    """A host-side choice: drawn on the generator's device (the CPU's global one by default), whatever the networks'."""
    device = generator.device if generator is not None else "cpu"
    return int(torch.randint(0, n, (), generator=generator, device=device)) if n > 1 else 0


def normalised_q_loss(qs: Tensor, *, denominator: Denominator, normalise: bool = True,
                      generator: torch.Generator | None) -> Tensor:
    """``−Q_i.mean() / |Q_j|.mean().detach()`` for ensemble values ``qs (n_heads, *batch)``, unweighted.

    ``i`` is a random head; ``j = i`` (``"same"``: EDP, TD3+BC's λ = α/E|Q|) or the next head
    (``"other"``: DQL's twin ordering, ``j = (i + 1) mod n``). The denominator is detached, so the
    gradient is that of ``−Q_i`` rescaled: the loss is free of the critic's reward scale.
    """
    n = qs.shape[0]
    i = _random_head(n, generator)
    j = i if denominator == "same" else (i + 1) % n
    loss = -qs[i].mean()
    if normalise:
        loss = loss / qs[j].abs().mean().detach()
    return loss


class DQLQLossConfig(FrozenConfig):
    """DQL's normalised Q-loss through the reverse chain, weight ``eta`` (η).

    ``sampler`` is the chain the gradient runs through (DQL: DDPM over all T steps); a recipe passes
    its actor's own sampler so training and inference sample the same process.
    """

    name: Literal["dql_q_loss"] = "dql_q_loss"
    eta: float = Field(1.0, ge=0)
    normalise: bool = True
    sampler: SamplerConfig = Field(default_factory=DDPMConfig.dql)


class EDPQLossConfig(FrozenConfig):
    """EDP's normalised Q-loss on the one-step action estimate, weight ``alpha`` (α)."""

    name: Literal["edp_q_loss"] = "edp_q_loss"
    alpha: float = Field(2.0, ge=0)
    normalise: bool = True
    clip: float | None = Field(1.0, gt=0)
    denominator: Denominator = Field("same", description="'other': DQL's cross-head form (CleanDiffuser's EDP)")


class _NormalisedQLoss(ABC):
    """What DQL's and EDP's losses share: the weight, the normalised loss on an action, the η = 0 short cut."""

    requires: tuple[frozenset[str], ...] = (frozenset({Q_GRAD}),)
    config: DQLQLossConfig | EDPQLossConfig
    denominator: Denominator

    @property
    @abstractmethod
    def weight(self) -> float:
        """The configured weight (η or α)."""

    @property
    @abstractmethod
    def needs_chain(self) -> bool:
        """Whether :meth:`policy_action` runs the T-step chain."""

    @abstractmethod
    def policy_action(self, model: Denoiser, schedule: NoiseSchedule, state: Tensor, *,
                      generator: torch.Generator | None, act_dim: int | None = None,
                      bc_terms: BCTerms | None = None) -> Tensor:
        """The differentiable policy action the Q-loss is taken at."""

    def loss_on(self, critic: CriticLike, state: Tensor, action: Tensor, *, generator: torch.Generator | None,
                weight: float | None = None) -> Tensor:
        """The weighted Q-loss at a given (differentiable) action; ``weight`` overrides η/α (warm-up)."""
        loss = normalised_q_loss(critic.q(state, action), denominator=self.denominator,
                                 normalise=self.config.normalise, generator=generator)
        return (self.weight if weight is None else weight) * loss

    def __call__(self, model: Denoiser, schedule: NoiseSchedule, critic: CriticLike, state: Tensor, *,
                 generator: torch.Generator | None, act_dim: int | None = None, bc_terms: BCTerms | None = None,
                 weight: float | None = None) -> Tensor:
        w = self.weight if weight is None else weight
        if w == 0:
            return torch.zeros((), device=state.device)
        action = self.policy_action(model, schedule, state, generator=generator, act_dim=act_dim, bc_terms=bc_terms)
        return self.loss_on(critic, state, action, generator=generator, weight=w)


class DQLQLoss(_NormalisedQLoss):
    """``−η·Q_i/|Q_j|`` on a differentiable sample through the chain (see the module docstring)."""

    config: DQLQLossConfig
    denominator: Denominator = "other"

    def __init__(self, config: DQLQLossConfig | None = None) -> None:
        self.config = config or DQLQLossConfig()

    @property
    def weight(self) -> float:
        return self.config.eta

    @property
    def needs_chain(self) -> bool:
        """False at η = 0: stage-1 BC skips the chain."""
        return self.config.eta > 0

    def policy_action(self, model: Denoiser, schedule: NoiseSchedule, state: Tensor, *,
                      generator: torch.Generator | None, act_dim: int | None = None,
                      bc_terms: BCTerms | None = None) -> Tensor:
        """``a_π ~ π_θ(·|s)`` with the graph through every denoising step."""
        return run_sampler(self.config.sampler, model, state, schedule, act_dim=act_dim, generator=generator,
                           grad=True)


class EDPQLoss(_NormalisedQLoss):
    """``−α·Q_k/|Q_k|`` on EDP's one-step ``â_0`` (see the module docstring)."""

    config: EDPQLossConfig

    def __init__(self, config: EDPQLossConfig | None = None) -> None:
        self.config = config or EDPQLossConfig()
        self.denominator = self.config.denominator

    @property
    def weight(self) -> float:
        return self.config.alpha

    @property
    def needs_chain(self) -> bool:
        return False

    def policy_action(self, model: Denoiser, schedule: NoiseSchedule, state: Tensor, *,
                      generator: torch.Generator | None, act_dim: int | None = None,
                      bc_terms: BCTerms | None = None) -> Tensor:
        """``â_0`` from the BC loss's terms (pass them: EDP reuses that denoiser call)."""
        if bc_terms is None:
            raise TypeError("EDPQLoss.policy_action needs bc_terms= from modhub.diffusion.losses.epsilon_loss_terms")
        return one_step_action(schedule, bc_terms, clip=self.config.clip)


TrainingGuidanceConfig = Annotated[DQLQLossConfig | EDPQLossConfig, Field(discriminator="name")]
_ADAPTER: TypeAdapter[Any] = TypeAdapter(TrainingGuidanceConfig)
QLoss = DQLQLoss | EDPQLoss


def build_q_loss(config: Any) -> QLoss:
    """The training-time strategy for a config or its dict (``name``: ``dql_q_loss``, ``edp_q_loss``)."""
    if not isinstance(config, DQLQLossConfig | EDPQLossConfig):
        try:
            config = _ADAPTER.validate_python(config)
        except ValidationError as exc:
            raise ConfigError(f"invalid training guidance config {config!r}: {exc}") from None
    return DQLQLoss(config) if isinstance(config, DQLQLossConfig) else EDPQLoss(config)
