"""Training-time guidance: the Q-losses DQL and EDP add to the diffusion model's BC loss.

Both are scale-free: the critic's values are divided by their own detached mean magnitude, so
the actor's objective does not depend on the reward scale or on which critic provides it (the
paper's reason why a pretrained guidance can be swapped between policies).

DQL (Wang et al. 2023; Zhendong-Wang/Diffusion-Policies-for-Offline-RL ``agents/ql_diffusion.py``
L141-148): ``a_π`` is sampled with gradients through all T reverse steps; with ``i`` a random
head and ``j`` the other, ``L_Q = −Q_i(s, a_π).mean() / |Q_j(s, a_π)|.mean().detach()``.
Deviations: the head is drawn from the caller's ``torch.Generator`` (DQL uses ``np.random``); with
more than two heads ``j = (i + 1) mod n``.

EDP (Kang et al. 2023; sail-sg/edp ``diffusion/dql.py`` ``_train_step_td3``): ``a_π`` is the
one-step estimate ``â_0`` from the BC loss's own ``a_t`` and ``ε̂`` (no chain), and
``L_Q = −Q_k(s, â_0).mean() / |Q_k(s, â_0)|.mean().detach()`` with one random head ``k``
(sail-sg/edp draws ``k`` uniformly from the two heads, numerator and denominator alike).
CleanDiffuser trains EDP with DQL's cross-head form instead (``EDPQLossConfig(denominator="other")``).

Both losses share one normalisation (:func:`normalised_q_loss`); they differ only in where the
action comes from and which head normalises. A strategy computes the policy action it needs
(:meth:`DQLQLoss.policy_action` runs the differentiable chain, :meth:`EDPQLoss.policy_action` takes
``â_0`` from the BC terms) and the loss on it (:meth:`~DQLQLoss.loss_on`). The losses are
unweighted: the recipe weighs them by its guidance weight (η for DQL, α = 2 for EDP, both the
recipe config's ``eta``, with its warm-up) and adds the result to its BC loss, so the weight is
stored in one place. With a frozen critic (GFDT) nothing changes here: its parameters need no
gradient, the action still gets one.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Annotated, Any, Literal

import torch
from pydantic import Field, TypeAdapter, ValidationError
from torch import Tensor

from modhub import rng
from modhub.config import FrozenConfig
from modhub.diffusion.losses import BCTerms, one_step_action
from modhub.diffusion.samplers import DDPMConfig, SamplerConfig, run_sampler
from modhub.diffusion.schedules import NoiseSchedule
from modhub.diffusion.types import Denoiser
from modhub.errors import ConfigError
from modhub.guidance.capabilities import Q_GRAD
from modhub.guidance.critic import CriticLike
from modhub.rng import MemberGenerators, Source

Denominator = Literal["same", "other"]


def _random_head(n: int, generator: torch.Generator | None) -> int:
    """A host-side choice: drawn on the generator's device (the CPU's global one by default), whatever the networks'."""
    device = generator.device if generator is not None else "cpu"
    return int(torch.randint(0, n, (), generator=generator, device=device)) if n > 1 else 0


def normalised_q_loss(qs: Tensor, *, denominator: Denominator, normalise: bool = True,
                      generator: Source) -> Tensor:
    """``−Q_i.mean() / |Q_j|.mean().detach()`` for ensemble values ``qs (n_heads, *batch)``, unweighted.

    ``i`` is a random head; ``j = i`` (``"same"``: EDP, TD3+BC's λ = α/E|Q|) or the next head
    (``"other"``: DQL's twin ordering, ``j = (i + 1) mod n``). The denominator is detached, so the
    gradient is that of ``−Q_i`` rescaled: the loss is free of the critic's reward scale.
    Members (:class:`~modhub.rng.MemberGenerators`, ``qs (n_heads, S, *batch)``): each member draws
    its own head and has its own normaliser; the result is ``(S,)``.
    """
    n = qs.shape[0]
    if isinstance(generator, MemberGenerators):
        heads = [_random_head(n, g) for g in generator.generators]
        i_idx = torch.tensor(heads, device=qs.device)
        j_idx = i_idx if denominator == "same" else (i_idx + 1) % n
        rows = torch.arange(generator.size, device=qs.device)
        loss = -rng.batch_mean(qs[i_idx, rows], generator)
        if normalise:
            loss = loss / rng.batch_mean(qs[j_idx, rows].abs(), generator).detach()
        return loss
    i = _random_head(n, generator)
    j = i if denominator == "same" else (i + 1) % n
    loss = -qs[i].mean()
    if normalise:
        loss = loss / qs[j].abs().mean().detach()
    return loss


class DQLQLossConfig(FrozenConfig):
    """DQL's normalised Q-loss through the reverse chain (unweighted: the recipe holds η).

    ``sampler`` is the chain the gradient runs through (DQL: DDPM over all T steps); a recipe passes
    its actor's own sampler so training and inference sample the same process.
    """

    name: Literal["dql_q_loss"] = "dql_q_loss"
    normalise: bool = True
    sampler: SamplerConfig = Field(default_factory=DDPMConfig.dql)


class EDPQLossConfig(FrozenConfig):
    """EDP's normalised Q-loss on the one-step action estimate (unweighted: the recipe holds α)."""

    name: Literal["edp_q_loss"] = "edp_q_loss"
    normalise: bool = True
    clip: float | None = Field(1.0, gt=0)
    denominator: Denominator = Field("same", description="'other': DQL's cross-head form (CleanDiffuser's EDP)")


class _NormalisedQLoss(ABC):
    """What DQL's and EDP's losses share: the normalised loss on a differentiable policy action."""

    requires: tuple[frozenset[str], ...] = (frozenset({Q_GRAD}),)
    config: DQLQLossConfig | EDPQLossConfig
    denominator: Denominator

    @property
    @abstractmethod
    def needs_chain(self) -> bool:
        """Whether :meth:`policy_action` runs the T-step chain."""

    @abstractmethod
    def policy_action(self, model: Denoiser, schedule: NoiseSchedule, state: Tensor, *,
                      generator: Source, act_dim: int | None = None,
                      bc_terms: BCTerms | None = None) -> Tensor:
        """The differentiable policy action the Q-loss is taken at."""

    def loss_on(self, critic: CriticLike, state: Tensor, action: Tensor, *, generator: Source) -> Tensor:
        """The (unweighted) Q-loss at a given differentiable action: :func:`normalised_q_loss` of the critic's Q."""
        return normalised_q_loss(critic.q(state, action), denominator=self.denominator,
                                 normalise=self.config.normalise, generator=generator)

    def __call__(self, model: Denoiser, schedule: NoiseSchedule, critic: CriticLike, state: Tensor, *,
                 generator: Source, act_dim: int | None = None, bc_terms: BCTerms | None = None) -> Tensor:
        """The policy action (:meth:`policy_action`) and the Q-loss on it, in one call."""
        action = self.policy_action(model, schedule, state, generator=generator, act_dim=act_dim, bc_terms=bc_terms)
        return self.loss_on(critic, state, action, generator=generator)


class DQLQLoss(_NormalisedQLoss):
    """``−Q_i/|Q_j|`` on a differentiable sample through the chain (see the module docstring)."""

    config: DQLQLossConfig
    denominator: Denominator = "other"

    def __init__(self, config: DQLQLossConfig | None = None) -> None:
        self.config = config or DQLQLossConfig()

    @property
    def needs_chain(self) -> bool:
        return True

    def policy_action(self, model: Denoiser, schedule: NoiseSchedule, state: Tensor, *,
                      generator: Source, act_dim: int | None = None,
                      bc_terms: BCTerms | None = None) -> Tensor:
        """``a_π ~ π_θ(·|s)`` with the graph through every denoising step."""
        return run_sampler(self.config.sampler, model, state, schedule, act_dim=act_dim, generator=generator,
                           grad=True)


class EDPQLoss(_NormalisedQLoss):
    """``−Q_k/|Q_k|`` on EDP's one-step ``â_0`` (see the module docstring)."""

    config: EDPQLossConfig

    def __init__(self, config: EDPQLossConfig | None = None) -> None:
        self.config = config or EDPQLossConfig()
        self.denominator = self.config.denominator

    @property
    def needs_chain(self) -> bool:
        return False

    def policy_action(self, model: Denoiser, schedule: NoiseSchedule, state: Tensor, *,
                      generator: Source, act_dim: int | None = None,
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
