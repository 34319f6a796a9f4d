"""Diffusion-QL: a diffusion actor trained by BC plus a Q-loss back-propagated through the whole chain.

Paper: Wang, Hunt, Zhou, "Diffusion Policies as an Expressive Policy Class for Offline
Reinforcement Learning", ICLR 2023. Reference implementation: Zhendong-Wang/Diffusion-Policies-
for-Offline-RL @d871f5c (``agents/ql_diffusion.py``, ``agents/diffusion.py``, ``agents/model.py``,
``main.py``); the paper's framework CleanDiffuser @05f17fc (``pipelines/dql_d4rl_mujoco.py``) for
``conventions="cleandiffuser"``.

Actor loss: ``L_BC + η·L_Q``, ``L_Q = −Q_i(s, a_π).mean() / |Q_j(s, a_π)|.mean().detach()`` with
``{i, j}`` a random ordering of the twin heads and ``a_π`` sampled from the online actor *with
gradients through all T denoiser calls*. η = 1 (locomotion). Critic (joint/unfreeze): the TD
step of :mod:`modhub.algos.td` with next actions from the EMA actor. Actor EMA 0.995 every 5 steps
from step 1000 (weights held before), critic target Polyak 0.005 every step, Adam 3e-4, T = 5 VP
schedule, per-task gradient clipping recorded as ``actor.optim.grad_clip`` (hopper-medium 9).
Inference: 50 candidates from the online actor, one drawn from softmax(min Q_target). The
Q-loss is :class:`modhub.guidance.losses.DQLQLoss` through the actor's own sampler; selection
and the gradient shift are :mod:`modhub.guidance.inference`'s (see :mod:`modhub.algos.policy`).

Modes: see :mod:`modhub.algos.base`. ``gfdt``: BC + η·L_Q through the frozen critic only.

Deviations (all recorded in the config):
- The original steps a cosine LR decay once per 1000-step epoch over the run; here a cosine
  schedule is per step when ``total_steps`` is given to :meth:`DQLConfig.create`, else constant.
- The random head order uses torch's generator (the original: ``np.random.uniform() > 0.5``).
- ``cleandiffuser``: CD's LayerNorm critic and swapped target rule, AdamW wd 0.01 on the actor,
  positional(64) time embedding, softmax temperature and x_T scale 0.5 of CD's inference (CD
  samples with x_T scale 1 in training, for the Q-loss and the TD target, so the 0.5 lives in
  ``inference.sampler`` only), z-scored observations and ×1000/(max−min return) rewards. CD's
  continuous cosine SDE is not offered (``modhub.diffusion.schedules``); the discrete VP schedule
  is kept.
"""

from __future__ import annotations

from typing import Literal

from modhub.algos.actor import ActorConfig
from modhub.algos.base import GuidedConfig, GuidedDiffusion, assemble
from modhub.algos.common import Conventions, DataConventions, Mode, OptimConfig, widen
from modhub.algos.policy import InferenceConfig
from modhub.algos.td import CriticTrainConfig
from modhub.diffusion.samplers import DDPMConfig
from modhub.diffusion.schedules import VPScheduleConfig
from modhub.guidance.losses import DQLQLossConfig
from modhub.nn.critics import TwinQ, TwinQConfig
from modhub.nn.denoisers import DQLDenoiserConfig
from modhub.nn.ema import EMAConfig


class DQLConfig(GuidedConfig):
    algo: Literal["dql"] = "dql"

    @classmethod
    def create(cls, obs_dim: int, act_dim: int, *, mode: Mode = "joint", conventions: Conventions = "original",
               hidden: int | None = None, steps: int = 5, total_steps: int | None = None,
               grad_clip: float | None = None, **overrides: object) -> DQLConfig:
        """Reference settings; ``hidden`` sets every width, ``steps`` is T, overrides win."""
        if conventions == "original":
            denoiser = DQLDenoiserConfig.original(obs_dim, act_dim)
            critic = TwinQConfig.dql(obs_dim, act_dim)
            actor_optim = OptimConfig(schedule="cosine" if total_steps else "constant", decay_steps=total_steps,
                                      grad_clip=grad_clip)
            training = CriticTrainConfig(optim=OptimConfig(schedule="cosine" if total_steps else "constant",
                                                           decay_steps=total_steps, grad_clip=grad_clip))
            sampler, data = DDPMConfig.dql(), DataConventions()
            inference = InferenceConfig(candidates=50, selection="softmax", q_network="target", actor_network="online")
        else:
            denoiser = DQLDenoiserConfig.cleandiffuser(obs_dim, act_dim)
            critic = TwinQConfig.cleandiffuser_dql(obs_dim, act_dim)
            actor_optim = OptimConfig.cleandiffuser(decay_steps=total_steps).model_copy(update={"grad_clip": grad_clip})
            training = CriticTrainConfig.cleandiffuser(
                optim=OptimConfig(schedule="cosine" if total_steps else "constant", decay_steps=total_steps))
            sampler, data = DDPMConfig.cleandiffuser(init_scale=1.0), DataConventions.cleandiffuser()
            inference = InferenceConfig(candidates=50, selection="softmax", temperature=100.0, q_network="target",
                                        actor_network="ema", sampler=DDPMConfig.cleandiffuser(init_scale=0.5))
        actor = ActorConfig(denoiser=widen(denoiser, hidden), schedule=VPScheduleConfig(steps=steps),
                            sampler=sampler, optim=actor_optim, ema=EMAConfig.dql_actor())
        return assemble(cls, obs_dim, act_dim, mode=mode, conventions=conventions, actor=actor, eta=1.0, data=data,
                        critic=widen(critic, hidden), training=training, inference=inference, overrides=overrides)

    def q_loss(self) -> DQLQLossConfig:
        """DQL's loss through the actor's own chain (the sampler ``act`` uses, with gradients)."""
        return DQLQLossConfig(eta=self.eta, sampler=self.actor.sampler)


class DQL(GuidedDiffusion):
    """Diffusion-QL in any mode; ``critic`` is the pretrained guidance for gfdt/unfreeze/gai."""

    config: DQLConfig

    def __init__(self, config: DQLConfig, *, critic: TwinQ | None = None) -> None:
        super().__init__(config, critic=critic)
