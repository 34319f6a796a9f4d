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
schedule. Inference: 50 candidates from the online actor, one drawn from softmax(min Q_target). The
Q-loss is :class:`modhub.guidance.losses.DQLQLoss` through the actor's own sampler; selection
and the gradient shift are :mod:`modhub.guidance.inference`'s (see :mod:`modhub.algos.policy`).

Published settings per task (``create(task=...)``, ``main.py``'s ``hyperparameters``, the table in
:mod:`modhub.algos.tasks`): the global gradient-norm limit ``gn`` on actor *and* critic
(``actor.optim.grad_clip``, ``critic_training.optim.grad_clip``: hopper-medium 9, walker2d-medium 1,
halfcheetah-medium 9, medium-replay 4 / 4 / 2, medium-expert 5 / 5 / 7), η (1.0 on every locomotion
task), the actor's lr (3e-4 on locomotion; the critic's is 3e-4 everywhere) and the max-Q backup
(off on locomotion). ``task`` records the row applied; a task without a row (expert, random) gets no
clipping, as neither reference has one for it. Per domain (:mod:`modhub.algos.domains`, ``domain``
recorded): AntMaze rewards ``(r − 0.5)·4`` (``reward_tune='cql_antmaze'``) and 10 next-action
samples for the max-Q backup (on for every maze but umaze, per task), Adroit rewards z-scored
(``reward_tune='normalize'``). An explicit ``eta`` (``--eta``) wins over the row.

Learning rate: constant, the reference behaviour. ``main.py``'s ``--lr_decay`` flag is off by
default; with it (the README's commands), ``CosineAnnealingLR(T_max=num_epochs=2000)`` is stepped
once per ``agent.train`` call, i.e. once per ``eval_freq`` = 50 epochs of 1000 steps = every 50k
steps, so over its 2M steps the scheduler takes 40 of its 2000 steps and the rate ends at
(1 + cos(π·40/2000))/2 = 99.9 % of 3e-4: effectively constant. ``lr_schedule="cosine"`` (anneal to 0
over the run, per step) is kept as an option.

Modes: see :mod:`modhub.algos.base`. ``gfdt``: BC + η·L_Q through the frozen critic only. The
step is :meth:`DQL.update`, in this file.

Deviations (all recorded in the config):
- The optional cosine schedule is stepped every step over the whole run (the original's flag
  decays by 0.1 % over 2M steps; that is what the constant default reproduces).
- The final checkpoint is the artifact (the original reports its best evaluation, ``--ms online``).
- The random head order uses torch's generator (the original: ``np.random.uniform() > 0.5``).
- ``cleandiffuser``: CD's LayerNorm critic and swapped target rule, AdamW wd 0.01 on the actor,
  positional(64) time embedding, softmax temperature and x_T scale 0.5 of CD's inference (CD
  samples with x_T scale 1 in training, for the Q-loss and the TD target, so the 0.5 lives in
  ``inference.sampler`` only), z-scored observations and ×1000/(max−min return) rewards. CD's
  continuous cosine SDE is not offered (``modhub.diffusion.schedules``); the discrete VP schedule
  is kept.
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
from modhub.diffusion.samplers import DDPMConfig
from modhub.diffusion.schedules import VPScheduleConfig
from modhub.guidance.losses import DQLQLoss, DQLQLossConfig
from modhub.nn.critics import TwinQ, TwinQConfig
from modhub.nn.denoisers import DQLDenoiserConfig
from modhub.nn.ema import EMAConfig


class DQLConfig(GuidedConfig):
    """Everything a DQL run depends on (stored with its artifacts); :meth:`create` gives the reference settings."""

    algo: Literal["dql"] = "dql"

    @classmethod
    def create(cls, obs_dim: int, act_dim: int, *, mode: Mode = "joint", conventions: Conventions = "original",
               hidden: int | None = None, steps: int = 5, total_steps: int | None = None,
               grad_clip: float | None = None, task: str | None = None, env_id: str = "",
               domain: str | None = None, eta: float | None = None, warmup_steps: int = 0,
               lr_schedule: LRSchedule = "constant", **overrides: object) -> DQLConfig:
        """Reference settings; ``hidden`` sets every width, ``steps`` is T, overrides win.

        ``task`` (a D4RL name, :func:`modhub.algos.tasks.task_name`) applies DQL ``main.py``'s row for it
        (``original`` conventions only; CleanDiffuser has no per-task table): gradient clipping on actor and
        critic, η, the actor's lr and the max-Q backup. ``env_id`` / ``task`` (or ``domain``) pick the domain's
        settings (:mod:`modhub.algos.domains`: reward transform, max-Q samples), ``original`` only too.
        ``grad_clip`` and ``eta`` given explicitly win over the row. ``lr_schedule="cosine"`` anneals both
        networks to 0 over ``total_steps`` (an option; the reference is constant, see the module docstring).
        """
        where, dom = domain_settings("dql", env_id, task, domain)
        row = dql_task(task) if conventions == "original" else None
        clip = grad_clip if grad_clip is not None else (row.grad_clip if row else None)
        sched, decay = lr_schedule_fields(lr_schedule, total_steps)
        if conventions == "original":
            denoiser = DQLDenoiserConfig.original(obs_dim, act_dim)
            critic = TwinQConfig.dql(obs_dim, act_dim)
            actor_optim = OptimConfig(lr=row.lr if row else 3e-4, schedule=sched, decay_steps=decay, grad_clip=clip)
            # DQL's critic optimiser is Adam 3e-4 on every task (ql_diffusion.py); only the actor's lr is per task
            training = CriticTrainConfig(optim=OptimConfig(schedule=sched, decay_steps=decay, grad_clip=clip),
                                         max_q_backup=row.max_q_backup if row else False,
                                         **({"backup_samples": dom.backup_samples} if dom.backup_samples else {}))
            sampler, data = DDPMConfig.dql(), DataConventions(reward=dom.reward or "raw")
            inference = InferenceConfig(candidates=50, selection="softmax", q_network="target", actor_network="online")
        else:
            denoiser = DQLDenoiserConfig.cleandiffuser(obs_dim, act_dim)
            critic = TwinQConfig.cleandiffuser_dql(obs_dim, act_dim)
            actor_optim = OptimConfig.cleandiffuser(decay_steps=total_steps).model_copy(update={"grad_clip": clip})
            training = CriticTrainConfig.cleandiffuser(
                optim=OptimConfig(schedule="cosine" if total_steps else "constant", decay_steps=total_steps))
            sampler, data = DDPMConfig.cleandiffuser(init_scale=1.0), DataConventions.cleandiffuser()
            inference = InferenceConfig(candidates=50, selection="softmax", temperature=100.0, q_network="target",
                                        actor_network="ema", sampler=DDPMConfig.cleandiffuser(init_scale=0.5))
        actor = ActorConfig(denoiser=widen(denoiser, hidden), schedule=VPScheduleConfig(steps=steps),
                            sampler=sampler, optim=actor_optim, ema=EMAConfig.dql_actor())
        weight = eta if eta is not None else (row.eta if row else 1.0)
        return assemble(cls, obs_dim, act_dim, mode=mode, conventions=conventions, actor=actor, eta=weight,
                        data=data, critic=widen(critic, hidden), training=training, inference=inference,
                        task=task if row else None, domain=where, warmup_steps=warmup_steps, overrides=overrides)

    def q_loss(self) -> DQLQLossConfig:
        """DQL's loss through the actor's own chain (the sampler ``act`` uses, with gradients)."""
        return DQLQLossConfig(sampler=self.actor.sampler)


@recipe("dql", config=DQLConfig, writes="diffusion", modes=GUIDED_MODES, critic="td", guidance="td",
        cases=BENCH_MODES, summary="Diffusion-QL: BC plus a Q-loss back-propagated through the whole chain")
class DQL(GuidedDiffusion):
    """Diffusion-QL in any mode; ``critic`` is the pretrained guidance for gfdt/unfreeze/gai."""

    config: DQLConfig

    def __init__(self, config: DQLConfig, *, critic: TwinQ | None = None) -> None:
        super().__init__(config, critic=critic)
        self.q_loss = DQLQLoss(config.q_loss())

    def update(self, batch: Mapping[str, Tensor], step: int) -> dict[str, Tensor | float]:
        """One DQL step: the critic's TD step (joint/unfreeze), then ``L_BC + η_t·L_Q`` on the actor.

        Metrics are detached tensors (the loop reads them all in one conversion), ``(S,)`` for members.
        """
        metrics = self.critic_step(batch)  # joint/unfreeze: TD on r + γ(1 − d)·min Q'(s', a' ~ π_EMA)
        obs = batch["obs"]
        bc = self.actor.bc_terms(obs, batch["act"])  # the BC term: the ε-prediction loss at a random t
        loss = bc.loss
        metrics["bc_loss"] = bc.loss.detach()
        eta = self.config.eta_at(step)  # η with its warm-up; 0 in bc/gai, where no Q term exists
        if eta > 0.0:
            assert self.guide is not None  # every mode that guides training has a critic
            # a_π through all T reverse steps of the actor's own sampler with gradients (the chain, as
            # DQLQLoss.policy_action with the sampler config.q_loss() records), then −Q_i(s, a_π) / |Q_j(s, a_π)|
            a_pi = self.actor.sample(obs, ema=False, grad=True)
            q_loss = self.q_loss.loss_on(self.guide, obs, a_pi, generator=self.actor.rng)
            loss = loss + eta * q_loss
            metrics["q_loss"] = q_loss.detach()
            metrics["eta"] = eta
        self.actor.step(loss)
        metrics["actor_loss"] = loss.detach()
        return metrics
