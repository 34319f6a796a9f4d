"""EDP: Efficient Diffusion Policy, the Q-loss on a one-step action estimate instead of the chain.

Paper: Kang, Ma, Du, Pang, Yan, "Efficient Diffusion Policies for Offline Reinforcement
Learning", NeurIPS 2023. Reference implementation: sail-sg/edp @b019648 (JAX; ``diffusion/dql.py``
``get_diff_terms`` and the TD3-style policy loss, ``diffusion/diffusion.py`` schedules and
DPM-Solver sampling); CleanDiffuser @05f17fc for ``conventions="cleandiffuser"``.

Actor step: one BC evaluation gives ``a_t = q_sample(a, t, ε)`` and ``ε̂``; the Q-loss is taken on
``â_0 = (a_t − √(1−ᾱ_t)·ε̂)/√ᾱ_t`` clipped to ±1 (``modhub.diffusion.losses.one_step_action``):
``L = L_BC + α·(−Q_k(s, â_0).mean() / |Q_k(s, â_0)|.mean().detach())``, α = 2.0 (``eta``), ``k`` a
random head (sail-sg/edp ``_train_step_td3``: ``qf1`` or ``qf2`` with probability ½), so the
actor never runs the chain (:class:`modhub.guidance.losses.EDPQLoss`). The critic's TD target
(joint/unfreeze) still draws ``a'`` from the EMA policy through the full sampler: the
approximation removes the chain only from the actor's gradient. Defaults: 1000-step linear
schedule (improved-diffusion rescaling), DPM-Solver++(2M)
with 15 steps for TD targets and inference, DQL-shaped 3×256 Mish networks, AdamW wd 0, constant
learning rate 3e-4 (``lr_decay`` is off in EDP's default config; ``lr_schedule="cosine"`` is an
option here); inference: 50 candidates, categorical over logits = min Q.

Published settings per task (``create(task=..., env_id=...)``, :mod:`modhub.algos.tasks`):

- Gradient clipping: ``trainer.py`` sets ``max_grad_norm = hyperparameters[env]['gn']`` from
  ``hps.py`` (DQL's table: hopper-medium 9, walker2d-medium 1, ...) for the policy and each critic;
  recorded as ``actor.optim.grad_clip`` and ``critic_training.optim.grad_clip``. Tasks without a row
  (expert, random) are unclipped.
- Rewards, per domain (:mod:`modhub.algos.domains`, ``domain`` recorded): raw on locomotion
  (``reward_scale`` 1, bias 0); ``trainer.py`` min-max scales them to [−1, 1] for Kitchen and
  Adroit (``data.reward = "minmax"``) and shifts AntMaze's to ``(r − 0.5)·4`` for its TD3 loss
  (``"center_x4"``). Shifting locomotion rewards would remove or reverse the alive bonus (47 % /
  97 % of the shipped hopper / walker2d medium policies' shifted returns are negative), so the
  joint critic would prefer ending episodes.

Deviations:
- ``create(steps=T)`` with a short chain (the benchmark's T = 5) switches to the VP schedule: the
  rescaled linear schedule is undefined for T < 50 (its betas exceed 1), and DPM-Solver then
  visits ``min(15, T)`` indices.
- The actor EMA follows DQL's schedule (0.995 every 5 steps from step 1000), on which EDP builds.
- ``cleandiffuser``: CD trains EDP with DQL's cross-head form at η = 1
  (``EDPQLossConfig(denominator="other")``).
- EDP clips each critic head's gradient norm separately (one optax chain per head); here the twin
  critic's global norm is clipped at the same limit.

The step is :meth:`EDP.update`, in this file; α is the recipe config's ``eta`` (``--eta``).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Literal

from torch import Tensor

from modhub.algos.actor import ActorConfig
from modhub.algos.base import BENCH_MODES, GUIDED_MODES, GuidedConfig, GuidedDiffusion, assemble
from modhub.algos.common import Conventions, DataConventions, LRSchedule, Mode, OptimConfig, lr_schedule_fields, widen
from modhub.algos.domains import domain_settings
from modhub.algos.policy import InferenceConfig
from modhub.algos.recipes import recipe
from modhub.algos.tasks import dql_task
from modhub.algos.td import CriticTrainConfig
from modhub.diffusion.samplers import DPMSolverConfig
from modhub.diffusion.schedules import LinearScheduleConfig, VPScheduleConfig
from modhub.guidance.losses import EDPQLoss, EDPQLossConfig
from modhub.nn.critics import TwinQ, TwinQConfig
from modhub.nn.denoisers import DQLDenoiserConfig
from modhub.nn.ema import EMAConfig


class EDPConfig(GuidedConfig):
    """Everything an EDP run depends on (stored with its artifacts); :meth:`create` gives the reference settings."""

    algo: Literal["edp"] = "edp"

    @classmethod
    def create(cls, obs_dim: int, act_dim: int, *, mode: Mode = "joint", conventions: Conventions = "original",
               hidden: int | None = None, steps: int | None = None, solver_steps: int = 15,
               total_steps: int | None = None, grad_clip: float | None = None, task: str | None = None,
               env_id: str = "", domain: str | None = None, eta: float | None = None, warmup_steps: int = 0,
               lr_schedule: LRSchedule = "constant", **overrides: object) -> EDPConfig:
        """Reference settings; ``steps=None`` keeps EDP's 1000-step linear schedule, an int uses VP with T = steps.

        ``task`` (a D4RL name) applies ``hps.py``'s gradient-norm limit to the actor and the critic
        (``original`` only), and ``env_id`` / ``task`` (or ``domain``) pick ``trainer.py``'s reward transform
        by domain (:mod:`modhub.algos.domains`): raw on locomotion, min-max to [−1, 1] on Kitchen and
        Adroit, ``(r − 0.5)·4`` on AntMaze. EDP reads only ``gn`` from the shared table; its α = 2 is
        ``eta`` (an explicit ``eta`` wins) and its lr 3e-4 is fixed.
        """
        where, dom = domain_settings("edp", env_id, task, domain)
        schedule = (LinearScheduleConfig(steps=1000, rescale=True) if steps is None else VPScheduleConfig(steps=steps))
        solver = DPMSolverConfig(steps=min(solver_steps, schedule.steps))
        row = dql_task(task) if conventions == "original" else None
        clip = grad_clip if grad_clip is not None else (row.grad_clip if row else None)
        sched, decay = lr_schedule_fields(lr_schedule, total_steps)
        if conventions == "original":
            denoiser = DQLDenoiserConfig.original(obs_dim, act_dim)
            critic = TwinQConfig.dql(obs_dim, act_dim)
            actor_optim = OptimConfig(kind="adamw", weight_decay=0.0, schedule=sched, decay_steps=decay,
                                      grad_clip=clip)
            training = CriticTrainConfig(optim=OptimConfig(kind="adamw", weight_decay=0.0, schedule=sched,
                                                           decay_steps=decay, grad_clip=clip))
            data = DataConventions(reward=dom.reward or "raw")
            inference = InferenceConfig(candidates=50, selection="softmax", temperature=1.0, q_network="target",
                                        actor_network="online")
        else:
            cd_sched = "cosine" if total_steps else "constant"
            denoiser = DQLDenoiserConfig.cleandiffuser(obs_dim, act_dim)
            critic = TwinQConfig.cleandiffuser_dql(obs_dim, act_dim)
            actor_optim = OptimConfig.cleandiffuser(decay_steps=total_steps)
            training = CriticTrainConfig.cleandiffuser(optim=OptimConfig(schedule=cd_sched, decay_steps=total_steps))
            data = DataConventions.cleandiffuser()
            inference = InferenceConfig(candidates=50, selection="softmax", temperature=300.0, q_network="target",
                                        actor_network="ema")
        actor = ActorConfig(denoiser=widen(denoiser, hidden), schedule=schedule, sampler=solver, optim=actor_optim,
                            ema=EMAConfig.dql_actor())
        weight = eta if eta is not None else (2.0 if conventions == "original" else 1.0)
        return assemble(cls, obs_dim, act_dim, mode=mode, conventions=conventions, actor=actor, eta=weight,
                        data=data, critic=widen(critic, hidden), training=training, inference=inference,
                        task=task if row else None, domain=where, warmup_steps=warmup_steps, overrides=overrides)

    def q_loss(self) -> EDPQLossConfig:
        """EDP's loss on â_0 clipped to ±1; CleanDiffuser's EDP normalises by the other head, as DQL."""
        return EDPQLossConfig(clip=1.0, denominator="other" if self.conventions == "cleandiffuser" else "same")


@recipe("edp", config=EDPConfig, writes="diffusion", modes=GUIDED_MODES, critic="td", guidance="td",
        cases=BENCH_MODES, summary="EDP: BC plus a Q-loss on the one-step action estimate (no chain)")
class EDP(GuidedDiffusion):
    """EDP in any mode; ``critic`` is the pretrained guidance for gfdt/unfreeze/gai."""

    config: EDPConfig

    def __init__(self, config: EDPConfig, *, critic: TwinQ | None = None) -> None:
        super().__init__(config, critic=critic)
        self.q_loss = EDPQLoss(config.q_loss())

    def update(self, batch: Mapping[str, Tensor], step: int) -> dict[str, Tensor | float]:
        """One EDP step: the critic's TD step (joint/unfreeze), then ``L_BC + α_t·L_Q`` on the actor.

        The Q-loss is taken at ``â_0``, computed from this step's own BC terms (one denoiser call).
        """
        metrics = self.critic_step(batch)  # joint/unfreeze: TD with a' from the EMA actor's full sampler
        obs = batch["obs"]
        bc = self.actor.bc_terms(obs, batch["act"])  # the BC term, keeping a_t, t and ε̂
        loss = bc.loss
        metrics["bc_loss"] = bc.loss.detach()
        alpha = self.config.eta_at(step)  # α with its warm-up; 0 in bc/gai
        if alpha > 0.0:
            assert self.guide is not None  # every mode that guides training has a critic
            # â_0 = (a_t − √(1 − ᾱ_t)·ε̂) / √ᾱ_t clipped to ±1, then −Q_k(s, â_0) / |Q_k(s, â_0)|
            a0 = self.q_loss.policy_action(self.actor.model, self.actor.schedule, obs, generator=self.actor.rng,
                                           act_dim=self.config.act_dim, bc_terms=bc)
            q_loss = self.q_loss.loss_on(self.guide, obs, a0, generator=self.actor.rng)
            loss = loss + alpha * q_loss
            metrics["q_loss"] = q_loss.detach()
            metrics["eta"] = alpha
        self.actor.step(loss)
        metrics["actor_loss"] = loss.detach()
        return metrics
