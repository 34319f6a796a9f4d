"""The mode logic shared by the Q-guided diffusion recipes (``dql``, ``edp``): which critic exists, who trains it.

Why a base: DQL and EDP differ only in *how* the Q-loss reaches the denoiser (through the T-step
chain vs. through EDP's one-step estimate) and in a few defaults. What a mode means must not
differ between them, so it is decided once, here, by construction:

- ``joint``: a fresh critic (``config.critic``) with a :class:`CriticTrainer` (optimiser + target).
- ``gfdt``: the given critic is frozen once (eval, ``requires_grad=False``) and listed in
  ``frozen``; there is no critic optimiser, no target network and no TD step: the algorithm
  *owns* none of them, so a GFDT step cannot call them (decision 8).
- ``unfreeze``: the given critic gets a trainer (its target starts as a copy of it).
- ``bc``: no critic at all. ``gai``: trained as ``bc``; a given critic is held frozen for inference.

The actor step is ``L = L_BC + η_t·L_Q`` with ``η_t = η·warmup(t)``; when ``η_t = 0`` (or no critic
guides training) the differentiable guidance pass is skipped entirely (decision 9).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from pydantic import Field, model_validator
from torch import Tensor, nn
from torch.optim import Optimizer
from torch.optim.lr_scheduler import LRScheduler

from modhub.algos.actor import ActorConfig, DiffusionActor
from modhub.algos.common import (
    CRITIC_TRAINING_MODES,
    GUIDED_TRAINING_MODES,
    PRETRAINED_CRITIC_MODES,
    Conventions,
    DataConventions,
    Mode,
    WarmupConfig,
    check_dims,
    freeze,
)
from modhub.algos.policy import DiffusionPolicy, InferenceConfig
from modhub.algos.td import CriticTrainConfig, CriticTrainer
from modhub.config import FrozenConfig
from modhub.diffusion.losses import BCTerms
from modhub.errors import ConfigError
from modhub.nn.critics import TwinQ, TwinQConfig
from modhub.nn.ema import EMA


class GuidedConfig(FrozenConfig):
    """Fields every Q-guided diffusion recipe records (schedule, sampler and networks live in ``actor``)."""

    mode: Mode = "joint"
    conventions: Conventions = "original"
    obs_dim: int = Field(ge=1)
    act_dim: int = Field(ge=1)
    actor: ActorConfig
    critic: TwinQConfig | None = Field(None, description="architecture of the critic used (given or trained)")
    critic_training: CriticTrainConfig | None = Field(None, description="joint/unfreeze only")
    eta: float = Field(1.0, ge=0.0)
    warmup: WarmupConfig = Field(default_factory=WarmupConfig)
    inference: InferenceConfig = Field(default_factory=InferenceConfig)
    data: DataConventions = Field(default_factory=DataConventions)

    @model_validator(mode="after")
    def _mode_consistent(self) -> GuidedConfig:
        if (self.actor.obs_dim, self.actor.act_dim) != (self.obs_dim, self.act_dim):
            raise ValueError(f"actor dims ({self.actor.obs_dim}, {self.actor.act_dim}) differ from "
                             f"({self.obs_dim}, {self.act_dim})")
        if self.mode == "bc":
            if self.critic is not None or self.critic_training is not None:
                raise ValueError("mode 'bc' has no critic: leave critic and critic_training unset")
            if self.inference.needs_critic:
                raise ValueError("mode 'bc' has no critic: inference cannot select or shift by Q")
        elif self.critic is None:
            raise ValueError(f"mode {self.mode!r} needs the critic's architecture (critic=TwinQConfig)")
        trains = self.mode in CRITIC_TRAINING_MODES
        if trains and self.critic_training is None:
            raise ValueError(f"mode {self.mode!r} trains the critic: critic_training is required")
        if not trains and self.critic_training is not None:
            raise ValueError(f"mode {self.mode!r} does not train a critic: critic_training must be unset")
        if self.critic is not None and (self.critic.obs_dim, self.critic.act_dim) != (self.obs_dim, self.act_dim):
            raise ValueError("critic dims differ from the recipe's")
        return self


def _defaults_for_mode(mode: Mode, critic: TwinQConfig, training: CriticTrainConfig,
                       inference: InferenceConfig) -> dict[str, Any]:
    """The mode-dependent part of a recipe's ``create`` (used by ``dql`` and ``edp``)."""
    if mode == "bc":
        return {"critic": None, "critic_training": None, "inference": inference.without_critic()}
    return {"critic": critic, "critic_training": training if mode in CRITIC_TRAINING_MODES else None,
            "inference": inference}


class GuidedDiffusion:
    """A diffusion actor plus the critic its mode prescribes; subclasses define :meth:`q_loss`.

    Constructor: ``critic`` is the pretrained guidance for ``gfdt``/``unfreeze``/``gai`` and must
    be absent for ``joint``/``bc``.
    """

    config: GuidedConfig

    def __init__(self, config: GuidedConfig, *, critic: TwinQ | None = None) -> None:
        self.config = config
        mode = config.mode
        self.actor = DiffusionActor(config.actor)
        self.modules: dict[str, nn.Module] = {"actor": self.actor.model}
        self.optimizers: dict[str, Optimizer] = {"actor": self.actor.optimizer}
        self.schedulers: dict[str, LRScheduler] = {}
        if self.actor.scheduler is not None:
            self.schedulers["actor"] = self.actor.scheduler
        self.emas: dict[str, EMA] = {"actor_ema": self.actor.ema}
        self.frozen: frozenset[str] = frozenset()
        self.trainer: CriticTrainer | None = None
        self.critic: TwinQ | None = None

        if mode in PRETRAINED_CRITIC_MODES and critic is None:
            raise ConfigError(f"mode {mode!r} needs a pretrained critic (--guidance REF)")
        if mode in ("joint", "bc") and critic is not None:
            raise ConfigError(f"mode {mode!r} trains {'its own critic' if mode == 'joint' else 'without a critic'}; "
                              "a given critic belongs to gfdt, unfreeze or gai")
        if critic is not None:
            check_dims(critic, config.obs_dim, config.act_dim, f"{mode} guidance critic")
            if getattr(critic, "config", None) != config.critic:
                raise ConfigError(f"the given critic's architecture {getattr(critic, 'config', None)!r} differs from "
                                  f"the recipe's recorded critic {config.critic!r}")
        if mode == "joint":
            assert config.critic is not None
            critic = TwinQ(config.critic)
        if critic is not None:
            self.critic = critic
            self.modules["critic"] = critic
        if mode in CRITIC_TRAINING_MODES:
            assert self.critic is not None and config.critic_training is not None
            self.trainer = CriticTrainer(self.critic, config.critic_training)
            self.optimizers["critic"] = self.trainer.optimizer
            if self.trainer.scheduler is not None:
                self.schedulers["critic"] = self.trainer.scheduler
            self.emas["critic_target"] = self.trainer.target
        elif self.critic is not None:  # gfdt, gai: frozen once, never trained
            freeze(self.critic)
            self.frozen = frozenset({"critic"})

    # -- hooks for subclasses -----------------------------------------------------------------

    def q_loss(self, obs: Tensor, terms: BCTerms) -> Tensor:
        """The guidance term of the actor loss (DQL: through the chain; EDP: on the one-step estimate)."""
        raise NotImplementedError

    def next_actions(self, next_obs: Tensor) -> Tensor:
        """``a' ~ π_EMA(·|s')`` for the TD target, without gradients (the full sampler)."""
        return self.actor.sample(next_obs, ema=True)

    # -- the Algorithm protocol ---------------------------------------------------------------

    @property
    def grad_clip(self) -> dict[str, float]:
        """Per-optimiser clipping recorded in the config, for ``LoopConfig.grad_clip``."""
        out: dict[str, float | None] = {"actor": self.config.actor.optim.grad_clip}
        if self.trainer is not None:
            out["critic"] = self.trainer.config.optim.grad_clip
        return {k: v for k, v in out.items() if v is not None}

    def eta_at(self, step: int) -> float:
        """η at ``step``: 0 unless the mode guides training; ramped by the warm-up."""
        if self.config.mode not in GUIDED_TRAINING_MODES:
            return 0.0
        return self.config.eta * self.config.warmup.scale(step)

    def update(self, batch: Mapping[str, Tensor], step: int) -> dict[str, float]:
        """Critic TD step (joint/unfreeze only), then ``L_BC + η_t·L_Q`` on the actor."""
        metrics: dict[str, float] = {}
        if self.trainer is not None:
            metrics.update(self.trainer.update(batch, self.next_actions))
        obs = batch["obs"]
        terms = self.actor.bc_terms(obs, batch["act"])
        loss = terms.loss
        metrics["bc_loss"] = terms.loss.item()
        eta = self.eta_at(step)
        if eta > 0.0:
            q_loss = self.q_loss(obs, terms)
            loss = loss + eta * q_loss
            metrics["q_loss"] = q_loss.item()
            metrics["eta"] = eta
        self.actor.step(loss)
        metrics["actor_loss"] = loss.item()
        return metrics

    # -- inference ----------------------------------------------------------------------------

    def inference_critic(self) -> TwinQ | None:
        """The critic ``act`` selects or shifts with: the target network when one exists and is asked for."""
        if self.critic is None:
            return None
        if self.config.inference.q_network == "target" and self.trainer is not None:
            module = self.trainer.target.module
            assert isinstance(module, TwinQ)
            return module
        return self.critic

    def policy(self, critic: TwinQ | None = None, inference: InferenceConfig | None = None) -> DiffusionPolicy:
        """This recipe's inference rule as an object (``critic`` overrides, e.g. a GAI guidance attached later)."""
        inf = inference if inference is not None else self.config.inference
        model = self.actor.ema.module if inf.actor_network == "ema" else self.actor.model
        return DiffusionPolicy(model, self.actor.schedule, self.config.actor.sampler, inf,
                               critic if critic is not None else self.inference_critic(), act_dim=self.config.act_dim)

    def act(self, state_batch: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """``(B, obs_dim)`` normalised states → ``(B, act_dim)`` actions by the recipe's inference rule."""
        return self.policy().act(state_batch, generator)
