"""TD critics: twin Q with target networks, next actions from a policy (DQL's critic, GFDT's stage 1).

Paper: Wang, Hunt, Zhou, "Diffusion Policies as an Expressive Policy Class for Offline
Reinforcement Learning" (Diffusion-QL), ICLR 2023, critic update; and the GFDT paper's stage 1.
Reference implementation: Zhendong-Wang/Diffusion-Policies-for-Offline-RL @d871f5c,
``agents/ql_diffusion.py`` L111-131 (TD target, optional max-Q backup, twin-Q loss, Polyak
target); the paper's code modulardiffusion-design/Modular_diffusion @1421835 for stage 1.

Critic step (:class:`CriticTrainer`, shared with ``dql`` and ``edp``):
``y = r + γ·(1 − d)·min_i Q'_i(s', a')``, ``a' ~ π(·|s')`` without gradients; with the max-Q backup,
10 next actions per state and ``y = r + γ·(1 − d)·min_i max_k Q'_i(s', a'_k)`` (max per head, then
min, as DQL). ``L = Σ_i mean (Q_i(s, a) − y)²`` (DQL sums the two heads' MSEs). The loop then
moves the target (Polyak τ = 0.005 per step by default).

Two flavours of :class:`TD` (``TDConfig.behaviour``):

- ``behaviour=None``: the critic of a *given* policy, a callable ``obs -> actions`` (a frozen
  diffusion policy's sampler, or any other), called under ``no_grad``.
- ``behaviour=ActorConfig``: the paper's stage 1. A BC diffusion actor trains alongside by the
  ε-loss only, and the critic's next actions come from its EMA copy. The paper's code gets this
  by running joint DQL at η = 0, which still back-propagates 0·Q through the T-step chain; here
  that pass does not exist (η = 0 contributes nothing), about twice as fast.

Backups (``TDConfig.create(backup=...)``, ``modhub train-guidance --algo td --backup``): ``policy``
(default, DQL's ``max_q_backup=False`` on locomotion) or ``max-q``, the stage-1 target the GFDT
paper's Algorithm 1 writes (max over a'), recorded as ``training.max_q_backup``.

Per domain (:mod:`modhub.algos.domains`, ``domain`` recorded): the critic DQL's stage 1 trains, so
DQL's reward transforms (AntMaze ``(r − 0.5)·4``, Adroit z-scored) and its 10 max-Q samples.

Deviations: none in the update; PyTorch default initialisation; ``cleandiffuser`` conventions
switch to CD's LayerNorm critic, swapped target rule every 5 steps and AdamW wd 0.01.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Literal, cast

import torch
from pydantic import Field
from torch import Tensor
from torch.optim.lr_scheduler import LRScheduler

from modhub.algos.actor import ActorConfig, DiffusionActor
from modhub.algos.common import Conventions, DataConventions, OptimConfig, Parts, check_dims, flat, widen
from modhub.algos.domains import domain_settings
from modhub.algos.recipes import BACKUPS as BACKUPS
from modhub.algos.recipes import Backup as Backup
from modhub.algos.recipes import Domain, GivenCritic, RecipeSpec, RunFacts, apply_overrides, recipe
from modhub.config import FrozenConfig
from modhub.errors import ConfigError, ShapeMismatch
from modhub.nn.critics import TwinQ, TwinQConfig
from modhub.nn.denoisers import DQLDenoiserConfig
from modhub.nn.ema import EMA, EMAConfig
from modhub.rng import Source

NextActions = Callable[[Tensor], Tensor]


class CriticTrainConfig(FrozenConfig):
    """How a twin-Q critic is trained by TD (architecture lives beside it, in a ``TwinQConfig``)."""

    discount: float = Field(0.99, ge=0.0, le=1.0)
    target: EMAConfig = Field(default_factory=lambda: EMAConfig.polyak(0.005))
    optim: OptimConfig = Field(default_factory=OptimConfig)
    max_q_backup: bool = False
    backup_samples: int = Field(10, ge=1)

    @classmethod
    def cleandiffuser(cls, **overrides: object) -> CriticTrainConfig:
        """CD's DQL critic: swapped target rule every 5 steps; its critic optimiser is Adam 3e-4."""
        return cls.model_validate({"target": EMAConfig.cleandiffuser_critic(every=5), **overrides})


class CriticTrainer:
    """One twin-Q critic, its target (an EMA stepped by the loop) and its optimiser."""

    def __init__(self, critic: TwinQ, config: CriticTrainConfig) -> None:
        self.critic = critic
        self.config = config
        self.target = EMA(critic, config.target)
        self.optimizer = config.optim.build(critic.parameters())
        self.scheduler: LRScheduler | None = config.optim.build_scheduler(self.optimizer)

    def td_target(self, batch: Mapping[str, Tensor], next_actions: NextActions) -> Tensor:
        """``r + γ(1 − d)·min_i Q'_i(s', a')`` (or the max-Q backup), no gradients."""
        cfg = self.config
        next_obs = batch["next_obs"]
        batch_shape = tuple(next_obs.shape[:-1])  # (B,), or (S, B) for members
        n = batch_shape[-1]
        rew, not_done = flat(batch["rew"], "rew", batch_shape), flat(batch["not_done"], "not_done", batch_shape)
        target = cast(TwinQ, self.target.module)  # the EMA's deep copy of the TwinQ critic
        with torch.no_grad():
            if cfg.max_q_backup:
                k = cfg.backup_samples
                rep = next_obs.repeat_interleave(k, dim=-2)
                q = target(rep, _checked(next_actions(rep), rep, target.act_dim))
                q_next: Tensor = q.unflatten(-1, (n, k)).amax(dim=-1).amin(dim=0)
            else:
                q_next = target.q_min(next_obs, _checked(next_actions(next_obs), next_obs, target.act_dim))
            return rew + cfg.discount * not_done * q_next

    def update(self, batch: Mapping[str, Tensor], next_actions: NextActions) -> dict[str, Tensor]:
        """One TD step; the loss sums the heads' batch MSEs (per member: ``qs`` is ``(heads, S, B)``)."""
        y = self.td_target(batch, next_actions)
        qs = self.critic(batch["obs"], batch["act"])
        loss = (qs - y).square().mean(dim=-1).sum(dim=0)
        self.optimizer.zero_grad(set_to_none=True)
        loss.sum().backward()
        self.optimizer.step()
        if self.scheduler is not None:
            self.scheduler.step()
        return {"critic_loss": loss.detach(), "q": qs.detach().mean(dim=(0, -1)), "td_target": y.mean(dim=-1)}


def _checked(actions: Tensor, obs: Tensor, act_dim: int) -> Tensor:
    if tuple(actions.shape) != (*obs.shape[:-1], act_dim):
        raise ShapeMismatch(f"next-action policy returned {tuple(actions.shape)} for {tuple(obs.shape[:-1])} states; "
                            f"expected {(*obs.shape[:-1], act_dim)}")
    return actions


class TDConfig(FrozenConfig):
    """A TD critic run: architecture, TD settings, and (stage 1) the BC behaviour actor."""

    algo: Literal["td"] = "td"
    conventions: Conventions = "original"
    obs_dim: int = Field(ge=1)
    act_dim: int = Field(ge=1)
    critic: TwinQConfig
    training: CriticTrainConfig = Field(default_factory=CriticTrainConfig)
    behaviour: ActorConfig | None = Field(None, description="stage 1: a BC diffusion actor whose EMA gives a'")
    data: DataConventions = Field(default_factory=DataConventions)
    domain: Domain = Field("locomotion", description="whose published settings were applied "
                                                     "(modhub.algos.domains)")

    @classmethod
    def create(cls, obs_dim: int, act_dim: int, *, conventions: Conventions = "original", stage1: bool = True,
               hidden: int | None = None, backup: Backup = "policy", env_id: str = "", task: str | None = None,
               domain: str | None = None, **overrides: object) -> TDConfig:
        """DQL-style settings; ``stage1`` adds the BC DQL actor (the paper's behaviour critic).

        ``backup="max-q"`` is the named preset for the paper's Algorithm 1 stage-1 target (max over a'):
        ``training.max_q_backup = True`` with DQL's 10 samples. ``env_id`` / ``task`` (or ``domain``) pick
        the domain's settings (``original`` only, :mod:`modhub.algos.domains`).
        """
        if backup not in BACKUPS:
            raise ConfigError(f"unknown TD backup {backup!r}; choose one of {', '.join(BACKUPS)}")
        where, dom = domain_settings("td", env_id, task, domain)
        if conventions == "original":
            critic = TwinQConfig.dql(obs_dim, act_dim)
            training = CriticTrainConfig(**({"backup_samples": dom.backup_samples} if dom.backup_samples else {}))
            data = DataConventions(reward=dom.reward or "raw")
            denoiser = DQLDenoiserConfig.original(obs_dim, act_dim)
            actor_optim = OptimConfig()
        else:
            critic = TwinQConfig.cleandiffuser_dql(obs_dim, act_dim)
            training, data = CriticTrainConfig.cleandiffuser(), DataConventions.cleandiffuser()
            denoiser = DQLDenoiserConfig.cleandiffuser(obs_dim, act_dim)
            actor_optim = OptimConfig.cleandiffuser()
        if backup == "max-q":
            training = training.model_copy(update={"max_q_backup": True})
        behaviour = ActorConfig(denoiser=widen(denoiser, hidden), optim=actor_optim) if stage1 else None
        fields: dict[str, object] = {"obs_dim": obs_dim, "act_dim": act_dim, "conventions": conventions,
                                     "critic": widen(critic, hidden), "training": training, "behaviour": behaviour,
                                     "data": data, "domain": where, **overrides}
        return cls.model_validate(fields)


@recipe("td", config=TDConfig, writes="guidance", cases=("stage1", "policy"),
        summary="TD critic of a BC behaviour actor trained alongside (GFDT's stage 1) or of a given policy")
class TD(Parts):
    """An ``Algorithm``: a TD critic of a given policy, or of a BC diffusion actor trained alongside.

    Modules: ``critic`` (and ``actor`` in stage 1). EMAs: ``critic_target`` (and ``actor_ema``).
    """

    def __init__(self, config: TDConfig, *, policy: NextActions | None = None, critic: TwinQ | None = None) -> None:
        if (policy is None) == (config.behaviour is None):
            raise ConfigError("TD critic: give exactly one source of next actions: a policy callable, or "
                              "config.behaviour (stage 1: a BC diffusion actor trained alongside)")
        super().__init__()
        self.config = config
        self.critic = critic if critic is not None else TwinQ(config.critic)
        check_dims(self.critic, config.obs_dim, config.act_dim, "TD critic")
        self.trainer = CriticTrainer(self.critic, config.training)
        self.add_trained("critic", self.critic, self.trainer.optimizer, self.trainer.scheduler,
                         ("critic_target", self.trainer.target))
        self.actor: DiffusionActor | None = None
        if config.behaviour is not None:
            actor = DiffusionActor(config.behaviour)
            check_dims(actor.model, config.obs_dim, config.act_dim, "TD behaviour actor")
            self.actor = actor
            self.add_trained("actor", actor.model, actor.optimizer, actor.scheduler, ("actor_ema", actor.ema))
            self._next_actions: NextActions = lambda s: actor.sample(s, ema=True)
        else:
            assert policy is not None
            self._next_actions = policy

    @classmethod
    def configure(cls, spec: RecipeSpec, facts: RunFacts) -> TDConfig:
        """TD's reference config for the data (stage 1 unless a policy was given), overrides last."""
        spec.refuse("mode", "diffusion_steps", "eta", "warmup_steps")
        config = TDConfig.create(facts.obs_dim, facts.act_dim, conventions=spec.conventions, stage1=not facts.policy,
                                 hidden=spec.hidden, backup=spec.backup or "policy", env_id=facts.env_id,
                                 task=facts.task, domain=spec.domain)
        return apply_overrides(config, spec.overrides)

    @classmethod
    def build(cls, config: TDConfig, critic: GivenCritic | None = None, *, policy: NextActions | None = None) -> TD:
        """The critic of ``policy`` (a callable ``obs -> actions``), or of the stage-1 BC actor when none is given."""
        return cls(config, policy=policy, critic=critic.q if critic is not None else None)

    @classmethod
    def example(cls, obs_dim: int, act_dim: int, *, case: str | None, hidden: int | None = None,
                steps: int | None = None) -> TD:
        """``stage1``: with its BC actor; ``policy``: the critic of a frozen diffusion policy of that architecture."""
        config = TDConfig.create(obs_dim, act_dim, stage1=case == "stage1", hidden=hidden)
        if case == "stage1":
            return cls(config)
        behaviour = TDConfig.create(obs_dim, act_dim, stage1=True, hidden=hidden).behaviour
        assert behaviour is not None
        actor = DiffusionActor(behaviour)
        actor.model.requires_grad_(False)
        return cls(config, policy=lambda s: actor.sample(s, ema=False))

    @property
    def next_actions_source(self) -> str:
        """Where a' comes from, as the guidance artifact records it: the stage-1 BC actor, or the given policy."""
        return "stage1_bc_actor" if self.actor is not None else "policy"

    def guidance_modules(self) -> GivenCritic:
        """What its guidance artifact holds: the twin Q (a TD critic has no value network)."""
        return GivenCritic(self.critic)

    @property
    def grad_clip(self) -> dict[str, float]:
        out = {"critic": self.config.training.optim.grad_clip}
        if self.config.behaviour is not None:
            out["actor"] = self.config.behaviour.optim.grad_clip
        return {k: v for k, v in out.items() if v is not None}

    def update(self, batch: Mapping[str, Tensor], step: int) -> dict[str, Tensor]:
        """Critic TD step, then (stage 1) one BC step of the behaviour actor; no differentiable sampling."""
        metrics = self.trainer.update(batch, self._next_actions)
        if self.actor is not None:
            bc = self.actor.bc_terms(batch["obs"], batch["act"]).loss
            self.actor.step(bc)
            metrics["bc_loss"] = bc.detach()
        return metrics

    def set_rng(self, source: Source) -> None:
        """Stage 1: the behaviour actor's ε-loss and next-action sampler draw from ``source``."""
        super().set_rng(source)
        if self.actor is not None:
            self.actor.rng = source
