"""IDQL: a BC diffusion actor and an IQL critic, joined only at inference by candidate selection.

Paper: Hansen-Estruch, Kostrikov, Janner, Kuba, Levine, "IDQL: Implicit Q-Learning as an
Actor-Critic Method with Diffusion Policies", 2023. Reference implementation: philippe-eecs/IDQL
@7582571 (JAX; ``jaxrl5/agents/ddpm_iql_simple/ddpm_iql_learner.py``); CleanDiffuser @05f17fc for
``conventions="cleandiffuser"``.

Training: the actor by the ε-loss summed over action dimensions (``sum_actions``), VP schedule
T = 5, LN-ResNet denoiser, AdamW (optax default wd 1e-4) lr 3e-4 with cosine decay over the run,
actor EMA τ = 0.001 per step; the critic by :mod:`modhub.algos.iql` (twin Q, V, τ = 0.7, Polyak
0.005), in IDQL's order: actor, V, Q. The critic never enters the actor's loss, so IDQL's
"guidance" is inference-only: N = 64 candidates from the EMA actor, greedy argmax of min Q_target.

Modes: ``joint`` trains the IQL critic alongside; ``gfdt`` = BC diffusion + a frozen pretrained
IQL critic used for selection (training is BC only); ``unfreeze`` continues training the given
critic (and value); ``bc`` has no critic (one sample); ``gai`` as ``gfdt`` with the critic attached
for inference only (its training is the same BC).

Deviations: PyTorch default initialisation; the sampler's ``clip_sampler`` and β-variance follow
IDQL (``DDPMConfig.idql``); ``cleandiffuser``: CD's LayerNorm-Mish critics, AdamW wd 0.01, the
swapped target rule every 2 steps, Q/V every second step, selection softmax((Q − V)·w) is offered
only as greedy/softmax over Q here (advantage weighting needs V at inference; not yet wired).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Literal

import torch
from pydantic import Field, model_validator
from torch import Tensor, nn
from torch.optim import Optimizer
from torch.optim.lr_scheduler import LRScheduler

from modhub.algos.actor import ActorConfig, DiffusionActor
from modhub.algos.common import (
    CRITIC_TRAINING_MODES,
    PRETRAINED_CRITIC_MODES,
    Conventions,
    DataConventions,
    Mode,
    OptimConfig,
    check_dims,
    freeze,
)
from modhub.algos.iql import IQL, IQLConfig
from modhub.algos.policy import DiffusionPolicy, InferenceConfig
from modhub.config import FrozenConfig
from modhub.diffusion.samplers import DDPMConfig
from modhub.diffusion.schedules import VPScheduleConfig
from modhub.errors import ConfigError
from modhub.nn.critics import TwinQ, TwinQConfig, VNetwork
from modhub.nn.denoisers import IDQLDenoiserConfig
from modhub.nn.ema import EMA, EMAConfig


class IDQLConfig(FrozenConfig):
    """An IDQL run: the actor, the critic's architecture, and (joint/unfreeze) the IQL settings."""

    algo: Literal["idql"] = "idql"
    mode: Mode = "joint"
    conventions: Conventions = "original"
    obs_dim: int = Field(ge=1)
    act_dim: int = Field(ge=1)
    actor: ActorConfig
    critic: TwinQConfig | None = None
    iql: IQLConfig | None = Field(None, description="joint/unfreeze: how the critic trains")
    inference: InferenceConfig = Field(default_factory=lambda: InferenceConfig(
        candidates=64, selection="argmax", q_network="target", actor_network="ema"))
    data: DataConventions = Field(default_factory=DataConventions)

    @model_validator(mode="after")
    def _mode_consistent(self) -> IDQLConfig:
        if self.mode == "bc":
            if self.critic is not None or self.iql is not None or self.inference.needs_critic:
                raise ValueError("mode 'bc' has no critic: leave critic/iql unset and use one unselected sample")
        elif self.critic is None:
            raise ValueError(f"mode {self.mode!r} needs the critic's architecture")
        trains = self.mode in CRITIC_TRAINING_MODES
        if trains != (self.iql is not None):
            raise ValueError(f"mode {self.mode!r}: iql settings are required exactly when the critic trains")
        if self.iql is not None and self.iql.critic != self.critic:
            raise ValueError("iql.critic must equal critic")
        return self

    @classmethod
    def create(cls, obs_dim: int, act_dim: int, *, mode: Mode = "joint", conventions: Conventions = "original",
               hidden: int | None = None, steps: int = 5, total_steps: int | None = None,
               candidates: int = 64, **overrides: object) -> IDQLConfig:
        """Reference settings (``candidates`` ∈ {16, 64, 256} in the paper); overrides win."""
        sched = "cosine" if total_steps else "constant"
        iql = IQLConfig.create(obs_dim, act_dim, conventions=conventions, hidden=hidden)
        if conventions == "original":
            denoiser = IDQLDenoiserConfig.original(obs_dim, act_dim)
            optim = OptimConfig(kind="adamw", weight_decay=1e-4, schedule=sched, decay_steps=total_steps)
            ema = EMAConfig.polyak(0.001)
            inference = InferenceConfig(candidates=candidates, selection="argmax", q_network="target",
                                        actor_network="ema")
        else:
            denoiser = IDQLDenoiserConfig.cleandiffuser(obs_dim, act_dim)
            optim = OptimConfig.cleandiffuser(decay_steps=total_steps)
            ema = EMAConfig(decay=0.9999)
            inference = InferenceConfig(candidates=256, selection="softmax", temperature=50.0, q_network="target",
                                        actor_network="ema")
        if hidden is not None:
            denoiser = denoiser.model_copy(update={"hidden_dim": hidden})
        actor = ActorConfig(denoiser=denoiser, schedule=VPScheduleConfig(steps=steps), sampler=DDPMConfig.idql(),
                            bc_reduction="sum_actions", optim=optim, ema=ema)
        fields: dict[str, object] = {"obs_dim": obs_dim, "act_dim": act_dim, "mode": mode, "conventions": conventions,
                                     "actor": actor, "data": iql.data, "inference": inference}
        if mode == "bc":
            fields["inference"] = inference.without_critic()
        else:
            fields["critic"] = iql.critic
            if mode in CRITIC_TRAINING_MODES:
                fields["iql"] = iql
        fields.update(overrides)
        return cls.model_validate(fields)


class IDQL:
    """IDQL in any mode; ``critic``/``value`` are the pretrained IQL guidance for gfdt/unfreeze/gai."""

    def __init__(self, config: IDQLConfig, *, critic: TwinQ | None = None, value: VNetwork | None = None) -> None:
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
        self.iql: IQL | None = None
        self.critic: TwinQ | None = None

        if mode in PRETRAINED_CRITIC_MODES and critic is None:
            raise ConfigError(f"IDQL mode {mode!r} needs a pretrained IQL critic (--guidance REF)")
        if mode in ("joint", "bc") and (critic is not None or value is not None):
            raise ConfigError(f"IDQL mode {mode!r} takes no given critic")
        if critic is not None:
            check_dims(critic, config.obs_dim, config.act_dim, f"IDQL {mode} critic")
            if getattr(critic, "config", None) != config.critic:
                raise ConfigError("the given critic's architecture differs from the recipe's recorded critic")
        if mode in CRITIC_TRAINING_MODES:
            assert config.iql is not None
            if mode == "unfreeze" and value is None:
                raise ConfigError("IDQL unfreeze continues IQL training: give the pretrained value network too")
            self.iql = IQL(config.iql, critic=critic, value=value)
            self.critic = self.iql.critic
            self.modules.update(self.iql.modules)
            self.optimizers.update(self.iql.optimizers)
            self.schedulers.update(self.iql.schedulers)
            self.emas.update(self.iql.emas)
        elif critic is not None:  # gfdt, gai: frozen once; used only by act()
            self.critic = critic
            freeze(critic)
            self.modules["critic"] = critic
            self.frozen = frozenset({"critic"})

    @property
    def grad_clip(self) -> dict[str, float]:
        out = {"actor": self.config.actor.optim.grad_clip}
        if self.iql is not None:
            out.update(self.iql.grad_clip)
        return {k: v for k, v in out.items() if v is not None}

    def update(self, batch: Mapping[str, Tensor], step: int) -> dict[str, float]:
        """Actor BC step, then (joint/unfreeze) the IQL V and Q steps, in IDQL's order."""
        bc = self.actor.bc_terms(batch["obs"], batch["act"]).loss
        self.actor.step(bc)
        metrics = {"bc_loss": bc.item()}
        if self.iql is not None:
            metrics.update(self.iql.update(batch, step))
        return metrics

    def inference_critic(self) -> TwinQ | None:
        if self.iql is not None and self.config.inference.q_network == "target":
            module = self.iql.critic_target.module
            assert isinstance(module, TwinQ)
            return module
        return self.critic

    def policy(self, critic: TwinQ | None = None, inference: InferenceConfig | None = None) -> DiffusionPolicy:
        inf = inference if inference is not None else self.config.inference
        model = self.actor.ema.module if inf.actor_network == "ema" else self.actor.model
        return DiffusionPolicy(model, self.actor.schedule, self.config.actor.sampler, inf,
                               critic if critic is not None else self.inference_critic(), act_dim=self.config.act_dim)

    def act(self, state_batch: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """``(B, obs_dim)`` states → ``(B, act_dim)``: N EMA-actor candidates, argmax of min Q_target."""
        return self.policy().act(state_batch, generator)
