"""IQL critic: in-sample Q and V by expectile regression, the guidance that needs no policy.

Paper: Kostrikov, Nair, Levine, "Offline Reinforcement Learning with Implicit Q-Learning",
ICLR 2022; used as IDQL's critic by Hansen-Estruch et al., "IDQL: Implicit Q-Learning as an
Actor-Critic Method with Diffusion Policies", 2023.
Reference implementation: philippe-eecs/IDQL @7582571, ``jaxrl5/agents/ddpm_iql_simple/
ddpm_iql_learner.py`` (``update_v``, ``update_q``); CleanDiffuser @05f17fc for the
``cleandiffuser`` conventions.

One step, in IDQL's order:

1. V: ``L_V = E[|τ − 1(u < 0)|·u²]``, ``u = min_i Q'_i(s, a) − V(s)`` (target critic Q', τ = 0.7
   locomotion, 0.9 AntMaze).
2. Q: ``L_Q = mean_{i,batch} (Q_i(s, a) − (r + γ·(1 − d)·V(s')))²`` with the V just updated.
3. The loop then moves the target: Polyak τ = 0.005 every step (``EMAConfig.polyak``).

No action is ever sampled: the critic only sees dataset actions, which is why it is the natural
guidance to pretrain first (GFDT stage 1 without any policy).

Deviations:
- PyTorch default initialisation (IDQL: xavier-uniform); see ``modhub.nn.critics``.
- ``cleandiffuser`` conventions: LayerNorm-Mish critics, AdamW wd 0.01, the swapped target rule,
  and Q/V updated only every second step (CD's IDQL pipeline), as recorded in the config.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Literal, cast

import torch
from pydantic import Field
from torch import Tensor

from modhub.algos.common import Conventions, DataConventions, OptimConfig, Parts, check_dims, flat, widen
from modhub.algos.domains import domain_settings
from modhub.algos.recipes import Domain, GivenCritic, RecipeSpec, RunFacts, apply_overrides, recipe
from modhub.config import FrozenConfig
from modhub.errors import ConfigError
from modhub.nn.critics import TwinQ, TwinQConfig, VNetwork, VNetworkConfig
from modhub.nn.ema import EMA, EMAConfig


def expectile_loss(diff: Tensor, expectile: float) -> Tensor:
    """``|τ − 1(diff < 0)|·diff²`` elementwise (IQL eq. 2; IDQL's ``expectile_loss``)."""
    weight = torch.where(diff > 0, expectile, 1.0 - expectile)
    return weight * diff.square()


class IQLConfig(FrozenConfig):
    """Everything an IQL critic run depends on; stored with the guidance artifact."""

    algo: Literal["iql"] = "iql"
    conventions: Conventions = "original"
    obs_dim: int = Field(ge=1)
    act_dim: int = Field(ge=1)
    critic: TwinQConfig
    value: VNetworkConfig
    expectile: float = Field(0.7, gt=0.0, lt=1.0)
    discount: float = Field(0.99, ge=0.0, le=1.0)
    target: EMAConfig = Field(default_factory=lambda: EMAConfig.polyak(0.005))
    update_every: int = Field(1, ge=1, description="Q and V are updated at steps divisible by this (CD: 2)")
    critic_optim: OptimConfig = Field(default_factory=OptimConfig)
    value_optim: OptimConfig = Field(default_factory=OptimConfig)
    data: DataConventions = Field(default_factory=DataConventions)
    domain: Domain = Field("locomotion", description="whose published settings were applied "
                                                     "(modhub.algos.domains)")

    @classmethod
    def create(cls, obs_dim: int, act_dim: int, *, conventions: Conventions = "original", hidden: int | None = None,
               env_id: str = "", task: str | None = None, domain: str | None = None,
               **overrides: object) -> IQLConfig:
        """Reference settings for ``conventions``; ``hidden`` rescales both networks' widths; overrides win.

        ``env_id`` / ``task`` (or ``domain``) pick IQL's settings for the data's domain (``original`` only,
        :mod:`modhub.algos.domains`): on AntMaze rewards ``r − 1`` and the expectile 0.9.
        """
        where, dom = domain_settings("iql", env_id, task, domain)
        if conventions == "original":
            critic, value = TwinQConfig.idql(obs_dim, act_dim), VNetworkConfig.idql(obs_dim)
            base: dict[str, object] = {}
            if dom.reward is not None:
                base["data"] = DataConventions(reward=dom.reward)
            if dom.expectile is not None:
                base["expectile"] = dom.expectile
        else:
            critic, value = TwinQConfig.cleandiffuser_idql(obs_dim, act_dim), VNetworkConfig.cleandiffuser_idql(obs_dim)
            base = {"target": EMAConfig.cleandiffuser_critic(every=2), "update_every": 2,
                    "critic_optim": OptimConfig.cleandiffuser(), "value_optim": OptimConfig.cleandiffuser(),
                    "data": DataConventions.cleandiffuser()}
        fields: dict[str, object] = {"obs_dim": obs_dim, "act_dim": act_dim, "conventions": conventions,
                                     "critic": widen(critic, hidden), "value": widen(value, hidden), "domain": where,
                                     **base, **overrides}
        return cls.model_validate(fields)


@recipe("iql", config=IQLConfig, writes="guidance",
        summary="IQL: an in-sample expectile critic (twin Q and V) that never queries an action outside the data")
class IQL(Parts):
    """An ``Algorithm`` for the shared loop: ``critic``, ``value``, their optimisers, the target critic.

    ``critic``/``value`` may be given (pretrained weights to continue from, e.g. IDQL's
    ``unfreeze`` mode); otherwise they are built from the config.
    """

    def __init__(self, config: IQLConfig, *, critic: TwinQ | None = None, value: VNetwork | None = None) -> None:
        super().__init__()
        self.config = config
        self.critic = critic if critic is not None else TwinQ(config.critic)
        self.value = value if value is not None else VNetwork(config.value)
        check_dims(self.critic, config.obs_dim, config.act_dim, "IQL critic")
        check_dims(self.value, config.obs_dim, None, "IQL value")
        self.critic_target = EMA(self.critic, config.target)
        critic_opt = config.critic_optim.build(self.critic.parameters())
        self.add_trained("critic", self.critic, critic_opt, config.critic_optim.build_scheduler(critic_opt),
                         ("critic_target", self.critic_target))
        value_opt = config.value_optim.build(self.value.parameters())
        self.add_trained("value", self.value, value_opt, config.value_optim.build_scheduler(value_opt))

    @classmethod
    def configure(cls, spec: RecipeSpec, facts: RunFacts) -> IQLConfig:
        """IQL's reference config for the data, overrides last; diffusion and TD settings are refused."""
        spec.refuse("backup", why=f"--backup {spec.backup} is a TD target; IQL backs up its value network V(s'), "
                                  "use --algo td")
        spec.refuse("mode", "diffusion_steps", "eta", "warmup_steps")
        if facts.policy:
            raise ConfigError("IQL is an in-sample critic and needs no policy; a policy is for --algo td")
        config = IQLConfig.create(facts.obs_dim, facts.act_dim, conventions=spec.conventions, hidden=spec.hidden,
                                  env_id=facts.env_id, task=facts.task, domain=spec.domain)
        return apply_overrides(config, spec.overrides)

    @classmethod
    def build(cls, config: IQLConfig, critic: GivenCritic | None = None, *, policy: object = None) -> IQL:
        """A fresh IQL critic (``critic``: pretrained weights to continue from)."""
        if policy is not None:
            raise ConfigError("IQL is an in-sample critic and needs no policy; a policy is for --algo td")
        return cls(config, critic=critic.q if critic else None, value=critic.v if critic else None)

    @classmethod
    def example(cls, obs_dim: int, act_dim: int, *, case: str | None, hidden: int | None = None,
                steps: int | None = None) -> IQL:
        """A freshly initialised IQL critic at the given sizes (its one benchmark case)."""
        return cls(IQLConfig.create(obs_dim, act_dim, hidden=hidden))

    #: IQL never samples an action: its targets come from V(s'), not from a policy
    next_actions_source: str | None = None

    def guidance_modules(self) -> GivenCritic:
        """What its guidance artifact holds: the twin Q and the value network."""
        return GivenCritic(self.critic, self.value)

    @property
    def grad_clip(self) -> dict[str, float]:
        """Per-optimiser clipping to hand to ``LoopConfig.grad_clip``."""
        out = {"critic": self.config.critic_optim.grad_clip, "value": self.config.value_optim.grad_clip}
        return {k: v for k, v in out.items() if v is not None}

    def update(self, batch: Mapping[str, Tensor], step: int) -> dict[str, Tensor]:
        """One V step then one Q step (skipped off the ``update_every`` grid); means are per member."""
        if step % self.config.update_every:
            return {}
        cfg = self.config
        obs, act = batch["obs"], batch["act"]
        batch_shape = tuple(obs.shape[:-1])  # (B,), or (S, B) for members
        rew, not_done = flat(batch["rew"], "rew", batch_shape), flat(batch["not_done"], "not_done", batch_shape)

        with torch.no_grad():
            q_target = cast(TwinQ, self.critic_target.module).q_min(obs, act)  # the EMA's deep copy of the critic
        v = self.value(obs)
        value_loss = expectile_loss(q_target - v, cfg.expectile).mean(dim=-1)
        opt_v = self.optimizers["value"]
        opt_v.zero_grad(set_to_none=True)
        value_loss.sum().backward()  # type: ignore[no-untyped-call]  # torch leaves Tensor.backward unannotated
        opt_v.step()

        with torch.no_grad():
            td_target = rew + cfg.discount * not_done * self.value(batch["next_obs"])
        qs = self.critic(obs, act)
        critic_loss = (qs - td_target).square().mean(dim=(0, -1))
        opt_q = self.optimizers["critic"]
        opt_q.zero_grad(set_to_none=True)
        critic_loss.sum().backward()
        opt_q.step()
        for sched in self.schedulers.values():
            sched.step()
        return {"value_loss": value_loss.detach(), "critic_loss": critic_loss.detach(),
                "q": qs.detach().mean(dim=(0, -1)), "v": v.detach().mean(dim=-1)}
