"""The mode logic shared by the diffusion recipes (``dql``, ``edp``, ``idql``): which critic exists, who trains it.

Why a base: DQL and EDP differ only in *how* the Q-loss reaches the denoiser (through the T-step
chain vs. through EDP's one-step estimate, both :mod:`modhub.guidance.losses`) and in a few
defaults; IDQL shares the actor, the checks on a given critic and the inference rule
(:class:`DiffusionRecipe`). What a mode means must not differ between them, so it is decided
once, here, by construction:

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
from typing import Any, TypeVar

import torch
from pydantic import Field, model_validator
from torch import Tensor

from modhub.algos.actor import ActorConfig, DiffusionActor
from modhub.algos.common import (
    CRITIC_TRAINING_MODES,
    GUIDED_TRAINING_MODES,
    PRETRAINED_CRITIC_MODES,
    Conventions,
    DataConventions,
    Mode,
    Parts,
    WarmupConfig,
    check_dims,
)
from modhub.algos.policy import DiffusionPolicy, InferenceConfig
from modhub.algos.td import CriticTrainConfig, CriticTrainer
from modhub.config import FrozenConfig
from modhub.diffusion.losses import BCTerms
from modhub.errors import ConfigError
from modhub.guidance.critic import CriticLike, as_critic
from modhub.guidance.losses import DQLQLossConfig, EDPQLossConfig, build_q_loss
from modhub.nn.critics import TwinQ, TwinQConfig
from modhub.nn.ema import EMA

QLossConfig = DQLQLossConfig | EDPQLossConfig


class DiffusionRecipeConfig(FrozenConfig):
    """Fields every diffusion recipe records (DQL, EDP, IDQL); schedule, sampler and networks live in ``actor``."""

    mode: Mode = "joint"
    conventions: Conventions = "original"
    obs_dim: int = Field(ge=1)
    act_dim: int = Field(ge=1)
    actor: ActorConfig
    critic: TwinQConfig | None = Field(None, description="architecture of the critic used (given or trained)")
    inference: InferenceConfig = Field(default_factory=InferenceConfig)
    data: DataConventions = Field(default_factory=DataConventions)
    batch_size: int = Field(256, ge=1, description="the reference's batch size; the run's unless it gives one")

    @model_validator(mode="after")
    def _critic_matches_mode(self) -> DiffusionRecipeConfig:
        if (self.actor.obs_dim, self.actor.act_dim) != (self.obs_dim, self.act_dim):
            raise ValueError(f"actor dims ({self.actor.obs_dim}, {self.actor.act_dim}) differ from "
                             f"({self.obs_dim}, {self.act_dim})")
        if self.mode == "bc":
            if self.critic is not None:
                raise ValueError("mode 'bc' has no critic: leave critic (and its training settings) unset")
            if self.inference.needs_critic:
                raise ValueError("mode 'bc' has no critic: inference cannot select or shift by Q")
        elif self.critic is None:
            raise ValueError(f"mode {self.mode!r} needs the critic's architecture (critic=TwinQConfig)")
        if self.critic is not None and (self.critic.obs_dim, self.critic.act_dim) != (self.obs_dim, self.act_dim):
            raise ValueError("critic dims differ from the recipe's")
        return self


class GuidedConfig(DiffusionRecipeConfig):
    """A Q-guided recipe (DQL, EDP): adds how its critic trains and the weight of the Q-loss."""

    critic_training: CriticTrainConfig | None = Field(None, description="joint/unfreeze only")
    eta: float = Field(1.0, ge=0.0)
    task: str | None = Field(None, description="the D4RL task whose published row was applied "
                                                "(modhub.algos.tasks); None: no row (defaults)")
    warmup: WarmupConfig = Field(default_factory=WarmupConfig)

    @model_validator(mode="after")
    def _training_matches_mode(self) -> GuidedConfig:
        trains = self.mode in CRITIC_TRAINING_MODES
        if trains and self.critic_training is None:
            raise ValueError(f"mode {self.mode!r} trains the critic: critic_training is required")
        if not trains and self.critic_training is not None:
            raise ValueError(f"mode {self.mode!r} does not train a critic: critic_training must be unset")
        return self

    def q_loss(self) -> QLossConfig:
        """The :mod:`modhub.guidance.losses` config of this recipe's Q-loss (each recipe says which)."""
        raise NotImplementedError


G = TypeVar("G", bound=GuidedConfig)


def assemble(cls: type[G], obs_dim: int, act_dim: int, *, mode: Mode, conventions: Conventions,
             actor: ActorConfig, eta: float, data: DataConventions, critic: TwinQConfig, training: CriticTrainConfig,
             inference: InferenceConfig, task: str | None, overrides: Mapping[str, object]) -> G:
    """The end of every Q-guided recipe's ``create``: drop what the mode has no use for, apply overrides.

    ``bc`` has no critic (and one unselected sample); only ``joint``/``unfreeze`` train theirs.
    """
    fields: dict[str, Any] = {"obs_dim": obs_dim, "act_dim": act_dim, "mode": mode, "conventions": conventions,
                              "actor": actor, "eta": eta, "data": data, "critic": critic,
                              "critic_training": training if mode in CRITIC_TRAINING_MODES else None,
                              "inference": inference, "task": task}
    if mode == "bc":
        fields.update(critic=None, inference=inference.without_critic())
    return cls.model_validate({**fields, **overrides})


class DiffusionRecipe(Parts):
    """What DQL, EDP and IDQL share: the diffusion actor, the checks on a given critic, and inference.

    Constructor: ``critic`` is the pretrained guidance for ``gfdt``/``unfreeze``/``gai`` and must be
    absent for ``joint``/``bc``. Subclasses set ``self.critic`` and their critic's training parts,
    and ``self.critic_target`` when they train one (``act`` ranks by it if the rule asks).
    """

    config: DiffusionRecipeConfig

    def __init__(self, config: DiffusionRecipeConfig, *, critic: TwinQ | None = None) -> None:
        super().__init__()
        self.config = config
        self.actor = DiffusionActor(config.actor)
        self.add_trained("actor", self.actor.model, self.actor.optimizer, self.actor.scheduler,
                         ("actor_ema", self.actor.ema))
        self.critic: TwinQ | None = None
        self.critic_target: EMA | None = None
        mode = config.mode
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

    def _hold_frozen(self, critic: TwinQ) -> None:
        """gfdt, gai: the given critic is frozen once and never trained (decision 8)."""
        self.critic = critic
        self.add_frozen("critic", critic)

    def _target_critic(self) -> TwinQ | None:
        """The critic's target network, when this recipe trains one (``critic_target``, set by subclasses)."""
        if self.critic_target is None:
            return None
        module = self.critic_target.module
        assert isinstance(module, TwinQ)
        return module

    @property
    def grad_clip(self) -> dict[str, float]:
        """Per-optimiser clipping recorded in the config, for ``LoopConfig.grad_clip`` (subclasses add critics)."""
        clip = self.config.actor.optim.grad_clip
        return {"actor": clip} if clip is not None else {}

    def inference_critic(self) -> TwinQ | None:
        """The critic ``act`` selects or shifts with: the target network when one exists and is asked for."""
        target = self._target_critic() if self.config.inference.q_network == "target" else None
        return target if target is not None else self.critic

    def policy(self, critic: TwinQ | None = None, inference: InferenceConfig | None = None) -> DiffusionPolicy:
        """This recipe's inference rule as an object (``critic`` overrides, e.g. a GAI guidance attached later)."""
        inf = inference if inference is not None else self.config.inference
        model = self.actor.ema.module if inf.actor_network == "ema" else self.actor.model
        return DiffusionPolicy(model, self.actor.schedule, self.config.actor.sampler, inf,
                               critic if critic is not None else self.inference_critic(), act_dim=self.config.act_dim)

    def act(self, state_batch: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """``(B, obs_dim)`` normalised states → ``(B, act_dim)`` actions by the recipe's inference rule.

        The policy object is built on the first call and reused while the rule and the networks it
        runs stay the same objects (their weights may change: the prepared policy follows them).
        """
        inf = self.config.inference
        model = self.actor.ema.module if inf.actor_network == "ema" else self.actor.model
        key = (inf, id(model), id(self.inference_critic()))
        cached: tuple[Any, DiffusionPolicy] | None = getattr(self, "_act_policy", None)
        if cached is None or cached[0] != key:
            cached = self._act_policy = (key, self.policy())
        return cached[1].act(state_batch, generator)


class GuidedDiffusion(DiffusionRecipe):
    """A diffusion actor plus the critic its mode prescribes, trained by ``L_BC + η_t·L_Q``.

    The Q-loss is :mod:`modhub.guidance.losses`' (the recipe's config says which,
    :meth:`GuidedConfig.q_loss`): DQL's through the chain, EDP's on the one-step estimate.
    """

    config: GuidedConfig

    def __init__(self, config: GuidedConfig, *, critic: TwinQ | None = None) -> None:
        super().__init__(config, critic=critic)
        self.trainer: CriticTrainer | None = None
        self._guide: CriticLike | None = None
        self.guidance_loss = build_q_loss(config.q_loss())
        if config.mode == "joint":
            assert config.critic is not None
            critic = TwinQ(config.critic)
        if critic is None:
            return
        if config.mode in CRITIC_TRAINING_MODES:
            assert config.critic_training is not None
            self.critic = critic
            self.trainer = CriticTrainer(critic, config.critic_training)
            self.critic_target = self.trainer.target
            self.add_trained("critic", critic, self.trainer.optimizer, self.trainer.scheduler,
                             ("critic_target", self.critic_target))
        else:
            self._hold_frozen(critic)
        self._guide = as_critic(critic)

    @property
    def grad_clip(self) -> dict[str, float]:
        out = super().grad_clip
        if self.trainer is not None and self.trainer.config.optim.grad_clip is not None:
            out["critic"] = self.trainer.config.optim.grad_clip
        return out

    def q_loss(self, obs: Tensor, terms: BCTerms) -> Tensor:
        """The guidance term of the actor loss, unweighted (η is applied by :meth:`update`)."""
        assert self._guide is not None  # every mode that guides training has a critic
        if self.guidance_loss.needs_chain:  # DQL: the actor's own sampler with gradients (= DQLQLoss.policy_action)
            a_pi = self.actor.sample(obs, ema=False, grad=True)
        else:  # EDP: â_0 from this step's BC terms
            a_pi = self.guidance_loss.policy_action(self.actor.model, self.actor.schedule, obs, generator=None,
                                                    act_dim=self.config.act_dim, bc_terms=terms)
        return self.guidance_loss.loss_on(self._guide, obs, a_pi, generator=None, weight=1.0)

    def next_actions(self, next_obs: Tensor) -> Tensor:
        """``a' ~ π_EMA(·|s')`` for the TD target, without gradients (the full sampler)."""
        return self.actor.sample(next_obs, ema=True)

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
