"""The mode logic shared by the diffusion recipes (``dql``, ``edp``, ``idql``): which critic exists, who trains it.

Why a base: DQL, EDP and IDQL share the actor, the checks on a given critic, the inference
rule and how a request becomes a config (:class:`DiffusionRecipe`); DQL and EDP also share how
their critic exists and trains in each mode (:class:`GuidedDiffusion`). What a mode means must
not differ between them, so it is decided once, here, by construction:

- ``joint``: a fresh critic (``config.critic``) with a :class:`CriticTrainer` (optimiser + target).
- ``gfdt``: the given critic is frozen once (eval, ``requires_grad=False``) and listed in
  ``frozen``; there is no critic optimiser, no target network and no TD step: the algorithm
  *owns* none of them, so a GFDT step cannot call them.
- ``unfreeze``: the given critic gets a trainer (its target starts as a copy of it).
- ``bc``: no critic at all. ``gai``: trained as ``bc``; a given critic is held frozen for inference.

Each recipe's own update is in its own file and reads top to bottom (:meth:`modhub.algos.dql.DQL.update`:
critic step, BC term, chain Q-loss): this module holds the primitives it is written with
(:meth:`GuidedDiffusion.critic_step`, the actor's ``bc_terms`` and ``step``). The guidance weight
η lives in one place, the config's ``eta`` (with its warm-up ramp, :meth:`GuidedConfig.eta_at`);
the Q-loss objects of :mod:`modhub.guidance.losses` compute the loss, the recipe weighs it.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, ClassVar, TypeVar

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
from modhub.algos.recipes import Domain, GivenCritic, RecipeSpec, RunFacts, apply_overrides
from modhub.algos.td import CriticTrainConfig, CriticTrainer
from modhub.config import FrozenConfig
from modhub.errors import ConfigError
from modhub.guidance.capabilities import Q_GRAD, Q
from modhub.guidance.critic import CriticLike, as_critic
from modhub.guidance.losses import DQLQLossConfig, EDPQLossConfig
from modhub.nn.critics import TwinQ, TwinQConfig, VNetworkConfig
from modhub.nn.ema import EMA
from modhub.rng import Source

QLossConfig = DQLQLossConfig | EDPQLossConfig
#: What a given guidance must offer in each mode of DQL and EDP (None: the mode takes no guidance): the
#: Q-loss back-propagates through the critic (``q_grad``) in gfdt and unfreeze; gai only ranks candidates by Q.
GUIDED_MODES: dict[str, frozenset[str] | None] = {
    "joint": None, "gfdt": frozenset({Q, Q_GRAD}), "unfreeze": frozenset({Q, Q_GRAD}), "bc": None,
    "gai": frozenset({Q})}
#: The training cases ``bench speed`` measures for a diffusion recipe.
BENCH_MODES: tuple[str, ...] = ("joint", "gfdt", "unfreeze", "bc")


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
    domain: Domain = Field("locomotion", description="whose published settings were applied "
                                                     "(modhub.algos.domains)")

    @property
    def guidance_weight(self) -> float | None:
        """η, for the recipes whose actor loss the critic enters; None for those it never enters (IDQL)."""
        return None

    def gai_rule(self) -> InferenceConfig:
        """The inference rule a ``gai`` run of this recipe records, on the same task, domain and conventions.

        Why: GAI is BC training with guidance at inference only, so a ``bc`` model composed with a guidance
        under this rule is GAI (for DQL and EDP exactly their gai run: :attr:`DiffusionRecipe.gai_is_bc`). A
        ``bc`` config records its rule without the critic (:meth:`InferenceConfig.without_critic`); this gives
        back what that took away (candidates, selection, the gradient shift) from the recipe's own ``create``
        in mode ``gai``, and keeps the rest of this config's rule (actor network, sampler, temperature).
        """
        create = type(self).create  # type: ignore[attr-defined]  # every concrete recipe config has one
        twin = create(self.obs_dim, self.act_dim, mode="gai", conventions=self.conventions,
                      task=getattr(self, "task", None), domain=self.domain).inference
        return self.inference.model_copy(update={"candidates": twin.candidates, "selection": twin.selection,
                                                 "grad_shift": twin.grad_shift})

    def with_guidance(self, critic: TwinQConfig, value: VNetworkConfig | None,
                      frame: DataConventions | None) -> Any:
        """The config with a given guidance recorded: its critic's architecture, and the frame the run trains in."""
        update: dict[str, Any] = {"critic": critic.model_dump(mode="json")}
        if frame is not None:
            update["data"] = frame.model_dump(mode="json")
        return apply_overrides(self, update)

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

    @property
    def guidance_weight(self) -> float | None:
        return self.eta

    def eta_at(self, step: int) -> float:
        """η at 0-based ``step``: 0 unless the mode guides training; ramped by the warm-up."""
        if self.mode not in GUIDED_TRAINING_MODES:
            return 0.0
        return self.eta * self.warmup.scale(step)

    def q_loss(self) -> QLossConfig:
        """The :mod:`modhub.guidance.losses` config of this recipe's Q-loss (each recipe says which)."""
        raise NotImplementedError


G = TypeVar("G", bound=GuidedConfig)


def assemble(cls: type[G], obs_dim: int, act_dim: int, *, mode: Mode, conventions: Conventions,
             actor: ActorConfig, eta: float, data: DataConventions, critic: TwinQConfig, training: CriticTrainConfig,
             inference: InferenceConfig, task: str | None, domain: Domain, warmup_steps: int,
             overrides: Mapping[str, object]) -> G:
    """The end of every Q-guided recipe's ``create``: drop what the mode has no use for, apply overrides.

    ``bc`` has no critic (and one unselected sample); only ``joint``/``unfreeze`` train theirs; a
    warm-up ramps η, so it belongs to the modes whose actor loss has a Q term.
    """
    if warmup_steps and mode not in GUIDED_TRAINING_MODES:
        raise ConfigError(f"mode {mode!r} trains by BC alone; a guidance warm-up ramps η, which only "
                          "joint, gfdt and unfreeze use")
    fields: dict[str, Any] = {"obs_dim": obs_dim, "act_dim": act_dim, "mode": mode, "conventions": conventions,
                              "actor": actor, "eta": eta, "data": data, "critic": critic,
                              "critic_training": training if mode in CRITIC_TRAINING_MODES else None,
                              "inference": inference, "task": task, "domain": domain}
    if warmup_steps:
        fields["warmup"] = WarmupConfig(steps=warmup_steps)
    if mode == "bc":
        fields.update(critic=None, inference=inference.without_critic())
    return cls.model_validate({**fields, **overrides})


def create_kwargs(spec: RecipeSpec, facts: RunFacts) -> dict[str, Any]:
    """The ``create`` keywords every diffusion recipe takes, from a request's recipe spec and the data's facts."""
    kw: dict[str, Any] = {"mode": spec.mode, "conventions": spec.conventions, "hidden": spec.hidden,
                          "total_steps": facts.total_steps, "env_id": facts.env_id, "domain": spec.domain}
    if spec.diffusion_steps is not None:
        kw["steps"] = spec.diffusion_steps
    return kw


class DiffusionRecipe(Parts):
    """What DQL, EDP and IDQL share: the diffusion actor, the checks on a given critic, and inference.

    Constructor: ``critic`` is the pretrained guidance for ``gfdt``/``unfreeze``/``gai`` and must be
    absent for ``joint``/``bc``. Subclasses set ``self.critic`` and their critic's training parts,
    and ``self.critic_target`` when they train one (``act`` ranks by it if the rule asks).
    """

    config: DiffusionRecipeConfig
    recipe_name: ClassVar[str]
    config_class: ClassVar[type[FrozenConfig]]
    #: whether a ``gai`` run trains exactly what a ``bc`` run of the same seed trains (then GAI needs no run of
    #: its own). False unless a recipe shows it: IDQL's gai artifact records the guidance's reward frame, not bc's
    gai_is_bc: ClassVar[bool] = False

    # ---------------------------------------------------------------- the registry's three ways in
    @classmethod
    def create_config(cls, spec: RecipeSpec, facts: RunFacts) -> DiffusionRecipeConfig:
        """The recipe's reference config for ``spec`` (its ``create``), before the run's facts are recorded."""
        raise NotImplementedError

    @classmethod
    def configure(cls, spec: RecipeSpec, facts: RunFacts) -> DiffusionRecipeConfig:
        """The run's config: the recipe's ``create``, the run's batch and a given guidance recorded, then overrides."""
        spec.refuse("backup", why=f"--backup is a TD target of the td guidance recipe; {cls.recipe_name} "
                                  "trains its critic by its own rule")
        config = cls.create_config(spec, facts)
        if facts.batch_size is not None:  # the run's batch, recorded as the recipe's
            config = apply_overrides(config, {"batch_size": facts.batch_size})
        if facts.critic is not None:  # the recipe records the architecture of the critic it is given
            config = config.with_guidance(facts.critic, facts.value, facts.frame)
        return apply_overrides(config, spec.overrides)

    @classmethod
    def build(cls, config: Any, critic: GivenCritic | None = None, *, policy: Any = None) -> DiffusionRecipe:
        """The algorithm of ``config``, with a given pretrained guidance for gfdt/unfreeze/gai."""
        if policy is not None:
            raise ConfigError(f"{cls.recipe_name} samples its own actions; a policy is for the td guidance recipe")
        return cls(config, critic=critic.q if critic is not None else None)

    @classmethod
    def example(cls, obs_dim: int, act_dim: int, *, case: str | None, hidden: int | None = None,
                steps: int | None = None) -> DiffusionRecipe:
        """Freshly initialised, in mode ``case``; a guidance it needs is a random one of the recorded architecture."""
        create = cls.config_class.create  # type: ignore[attr-defined]
        config = create(obs_dim, act_dim, mode=case or "joint", hidden=hidden, **({"steps": steps} if steps else {}))
        return cls.build(config, cls.random_guidance(config) if case in PRETRAINED_CRITIC_MODES else None)

    @classmethod
    def random_guidance(cls, config: Any) -> GivenCritic:
        """A freshly initialised critic of the recorded architecture (benchmarks: costs do not depend on weights)."""
        return GivenCritic(TwinQ(config.critic))

    def trained_critic(self) -> GivenCritic | None:
        """The critic this run trained alongside (joint, unfreeze), written as its own guidance artifact."""
        return None

    # ---------------------------------------------------------------- construction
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
        """gfdt, gai: the given critic is frozen once and never trained."""
        self.critic = critic
        self.add_frozen("critic", critic)

    def target_critic(self) -> TwinQ | None:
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
        target = self.target_critic() if self.config.inference.q_network == "target" else None
        return target if target is not None else self.critic

    def policy(self, critic: TwinQ | None = None, inference: InferenceConfig | None = None) -> DiffusionPolicy:
        """The recipe's inference rule as an object (``critic`` overrides, e.g. a GAI guidance attached later)."""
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

    def set_rng(self, source: Source) -> None:
        """Training noise (the actor's ε-loss and samplers, the Q-loss's random head) from ``source``."""
        super().set_rng(source)
        self.actor.rng = source


class GuidedDiffusion(DiffusionRecipe):
    """A diffusion actor plus the critic its mode prescribes, trained by ``L_BC + η_t·L_Q`` (DQL, EDP).

    The subclass's ``update`` is the step (its own file); this class provides the critic per
    mode and the primitives the step is written with: :meth:`critic_step`, :attr:`guide` (the
    critic the Q-loss is taken through) and :meth:`next_actions`.
    """

    config: GuidedConfig
    #: η is 0 outside joint/gfdt/unfreeze (:meth:`GuidedConfig.eta_at`) and gai's critic is held frozen with no
    #: trainer, so a gai run's step is bc's, draw for draw: the same seed gives the same weights
    #: (``tests/test_training_run.py::test_gai_trains_what_bc_trains``). A sweep scores GAI as the bc model
    #: composed with the guidance under :meth:`DiffusionRecipeConfig.gai_rule` instead of training it twice.
    gai_is_bc: ClassVar[bool] = True

    @classmethod
    def create_config(cls, spec: RecipeSpec, facts: RunFacts) -> GuidedConfig:
        create = cls.config_class.create  # type: ignore[attr-defined]
        return create(facts.obs_dim, facts.act_dim, task=facts.task, eta=spec.eta,  # type: ignore[no-any-return]
                      warmup_steps=spec.warmup_steps, **create_kwargs(spec, facts))

    def __init__(self, config: GuidedConfig, *, critic: TwinQ | None = None) -> None:
        super().__init__(config, critic=critic)
        self.trainer: CriticTrainer | None = None
        self.guide: CriticLike | None = None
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
        self.guide = as_critic(critic)

    @property
    def grad_clip(self) -> dict[str, float]:
        out = super().grad_clip
        if self.trainer is not None and self.trainer.config.optim.grad_clip is not None:
            out["critic"] = self.trainer.config.optim.grad_clip
        return out

    def trained_critic(self) -> GivenCritic | None:
        return GivenCritic(self.critic) if self.trainer is not None and self.critic is not None else None

    def next_actions(self, next_obs: Tensor) -> Tensor:
        """``a' ~ π_EMA(·|s')`` for the TD target, without gradients (the full sampler)."""
        return self.actor.sample(next_obs, ema=True)

    def critic_step(self, batch: Mapping[str, Tensor]) -> dict[str, Tensor | float]:
        """The critic's TD step (:class:`modhub.algos.td.CriticTrainer`) in joint/unfreeze; nothing otherwise."""
        return dict(self.trainer.update(batch, self.next_actions)) if self.trainer is not None else {}

    def eta_at(self, step: int) -> float:
        """η at ``step`` (the config's: :meth:`GuidedConfig.eta_at`)."""
        return self.config.eta_at(step)
