"""The diffusion actor every recipe shares: denoiser, schedule, sampler, EMA copy, optimiser, BC loss.

Why one class: DQL, EDP, IDQL and the TD critic's stage-1 behaviour actor all train an
ε-prediction denoiser by the same BC loss and draw actions from the same reverse process; they
differ only in networks, schedule, sampler and EMA settings, which are data (:class:`ActorConfig`,
stored with every diffusion checkpoint, which means nothing without them). The recipe files then hold only what makes
each algorithm itself.

Randomness during training comes from torch's global generator (``generator=None``), which the
training loop seeds, saves and restores; inference takes an explicit ``torch.Generator``.
"""

from __future__ import annotations

from typing import Annotated, Literal

import torch
from pydantic import Field
from torch import Tensor
from torch.optim.lr_scheduler import LRScheduler

from modhub.algos.common import OptimConfig, check_dims
from modhub.config import FrozenConfig
from modhub.diffusion.losses import BCTerms, epsilon_loss_terms
from modhub.diffusion.samplers import DDPMConfig, SamplerConfig, run_sampler
from modhub.diffusion.schedules import ScheduleConfig, VPScheduleConfig, make_schedule
from modhub.diffusion.types import StepHook
from modhub.nn.base import Network
from modhub.nn.build import build_network
from modhub.nn.denoisers import DQLDenoiserConfig, IDQLDenoiserConfig
from modhub.nn.ema import EMA, EMAConfig
from modhub.rng import Source

DenoiserConfig = Annotated[DQLDenoiserConfig | IDQLDenoiserConfig, Field(discriminator="name")]


class ActorConfig(FrozenConfig):
    """A diffusion policy's training-relevant facts: network, schedule, sampler, BC reduction, optimiser, EMA."""

    denoiser: DenoiserConfig
    schedule: ScheduleConfig = Field(default_factory=lambda: VPScheduleConfig(steps=5))
    sampler: SamplerConfig = Field(default_factory=DDPMConfig.dql)
    bc_reduction: Literal["mean", "sum_actions"] = "mean"
    optim: OptimConfig = Field(default_factory=OptimConfig)
    ema: EMAConfig = Field(default_factory=EMAConfig.dql_actor)

    @property
    def obs_dim(self) -> int:
        return self.denoiser.obs_dim

    @property
    def act_dim(self) -> int:
        return self.denoiser.act_dim


class DiffusionActor:
    """Denoiser + its EMA shadow + optimiser, with the BC loss and the sampler bound to the config."""

    def __init__(self, config: ActorConfig, model: Network | None = None) -> None:
        self.config = config
        self.model = model if model is not None else build_network(config.denoiser)
        check_dims(self.model, config.obs_dim, config.act_dim, "diffusion actor")
        self.schedule = make_schedule(config.schedule)
        self.ema = EMA(self.model, config.ema)
        self.optimizer = config.optim.build(self.model.parameters())
        self.scheduler: LRScheduler | None = config.optim.build_scheduler(self.optimizer)
        self.rng: Source = None  # training noise: the global generator, or a members run's generators

    def bc_terms(self, obs: Tensor, act: Tensor) -> BCTerms:
        """One ε-loss sample with its intermediates (EDP reuses ``a_t``, ``t``, ``ε̂``)."""
        return epsilon_loss_terms(self.model, self.schedule, act, obs, generator=self.rng,
                                  reduction=self.config.bc_reduction)

    def sample(self, obs: Tensor, *, ema: bool, grad: bool = False, generator: torch.Generator | None = None,
               hook: StepHook | None = None, sampler: object | None = None) -> Tensor:
        """Actions for ``(*batch, obs_dim)`` states from the online (``ema=False``) or EMA network.

        ``grad=True`` keeps the graph through every reverse step (DQL's Q-loss); the EMA network
        has no gradients, so ``grad`` only makes sense with the online one. Without a ``generator``
        the training noise source is used (:attr:`rng`).
        """
        model = self.ema.module if ema else self.model
        return run_sampler(sampler if sampler is not None else self.config.sampler, model, obs, self.schedule,
                           act_dim=self.config.act_dim, generator=generator if generator is not None else self.rng,
                           grad=grad, hook=hook)

    def step(self, loss: Tensor) -> None:
        """Backward and one optimiser (and scheduler) step on the actor's loss (members: ``(S,)``, summed)."""
        self.optimizer.zero_grad(set_to_none=True)
        loss.sum().backward()  # type: ignore[no-untyped-call]  # torch leaves Tensor.backward unannotated
        self.optimizer.step()
        if self.scheduler is not None:
            self.scheduler.step()
