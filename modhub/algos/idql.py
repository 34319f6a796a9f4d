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

Data and batch (IDQL's launcher): rewards × 1000 / (max − min episode return) (``data.reward =
"return_range"``, over the dataset's complete episodes) on locomotion, ``r − 1`` with the expectile
0.9 on AntMaze and raw rewards elsewhere (:mod:`modhub.algos.domains`, ``domain`` recorded), and
batch 512 (``batch_size``, the run's batch unless one is given). Greedy argmax selection is
scale-invariant, but the critic's learning (its targets' scale against Adam's step and the
expectile loss) is not. In ``gfdt``/``gai`` the run
trains in the given guidance's frame instead (:mod:`modhub.training.run`).

Deviations: the budget is the run's ``steps`` (IDQL: 3M); PyTorch default initialisation; the
sampler's ``clip_sampler`` and β-variance follow IDQL (``DDPMConfig.idql``); ``cleandiffuser``: CD's
LayerNorm-Mish critics, AdamW wd 0.01, the swapped target rule every 2 steps, Q/V every second step;
CD's selection softmax((Q − V)·w) is run as softmax(Q·w): ``V(s)`` is one constant over a state's
candidates, so the draw is the same (``modhub.guidance.inference.CandidateSelection``) and no V is
needed at inference.

The actor, the checks on a given critic and ``act`` are :class:`modhub.algos.base.DiffusionRecipe`'s,
shared with DQL and EDP.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Literal

from pydantic import Field, model_validator
from torch import Tensor

from modhub.algos.actor import ActorConfig
from modhub.algos.base import BENCH_MODES, DiffusionRecipe, DiffusionRecipeConfig, create_kwargs
from modhub.algos.common import CRITIC_TRAINING_MODES, Conventions, DataConventions, Mode, OptimConfig
from modhub.algos.domains import domain_settings
from modhub.algos.iql import IQL, IQLConfig
from modhub.algos.policy import InferenceConfig
from modhub.algos.recipes import GivenCritic, RecipeSpec, RunFacts, apply_overrides, recipe
from modhub.diffusion.samplers import DDPMConfig
from modhub.diffusion.schedules import VPScheduleConfig
from modhub.errors import ConfigError
from modhub.guidance.capabilities import Q, V
from modhub.nn.critics import TwinQ, TwinQConfig, VNetwork, VNetworkConfig
from modhub.nn.denoisers import IDQLDenoiserConfig
from modhub.nn.ema import EMAConfig

#: IDQL's launcher (github.com/philippe-eecs/IDQL at commit 7582571): batch 512, and D4RL locomotion
#: rewards scaled by 1000 / (max − min episode return)
IDQL_BATCH = 512
IDQL_DATA = DataConventions(reward="return_range")
#: What a given guidance must offer per mode: candidates are ranked by Q; unfreeze continues IQL training,
#: which needs the value network V(s) too. None: the mode takes no guidance.
IDQL_MODES: dict[str, frozenset[str] | None] = {
    "joint": None, "gfdt": frozenset({Q}), "unfreeze": frozenset({Q, V}), "bc": None, "gai": frozenset({Q})}


class IDQLConfig(DiffusionRecipeConfig):
    """An IDQL run: the actor, the critic's architecture, and (joint/unfreeze) the IQL settings."""

    algo: Literal["idql"] = "idql"
    iql: IQLConfig | None = Field(None, description="joint/unfreeze: how the critic trains")
    inference: InferenceConfig = Field(default_factory=lambda: InferenceConfig(
        candidates=64, selection="argmax", q_network="target", actor_network="ema"))

    @model_validator(mode="after")
    def _iql_matches_mode(self) -> IDQLConfig:
        trains = self.mode in CRITIC_TRAINING_MODES
        if trains != (self.iql is not None):
            raise ValueError(f"mode {self.mode!r}: iql settings are required exactly when the critic trains")
        if self.iql is not None and self.iql.critic != self.critic:
            raise ValueError("iql.critic must equal critic")
        return self

    def with_guidance(self, critic: TwinQConfig, value: VNetworkConfig | None,
                      frame: DataConventions | None) -> Any:
        """Also records the given guidance in the IQL settings when the run continues training it (unfreeze)."""
        out = super().with_guidance(critic, value, frame)
        if out.iql is None:
            return out
        if value is None:
            raise ConfigError("IDQL unfreeze continues IQL training, which needs the guidance's value network; "
                              "this guidance has no 'v/' module (train it with --algo iql)")
        return apply_overrides(out, {"iql": {"critic": critic.model_dump(mode="json"),
                                             "value": value.model_dump(mode="json"),
                                             **({"data": frame.model_dump(mode="json")} if frame else {})}})

    @classmethod
    def create(cls, obs_dim: int, act_dim: int, *, mode: Mode = "joint", conventions: Conventions = "original",
               hidden: int | None = None, steps: int = 5, total_steps: int | None = None,
               candidates: int = 64, env_id: str = "", task: str | None = None, domain: str | None = None,
               **overrides: object) -> IDQLConfig:
        """Reference settings (``candidates`` ∈ {16, 64, 256} in the paper); overrides win.

        ``env_id`` / ``task`` (or ``domain``) pick IDQL's settings for the data's domain (``original`` only,
        :mod:`modhub.algos.domains`): the reward transform and the IQL expectile.
        """
        sched = "cosine" if total_steps else "constant"
        where, dom = domain_settings("idql", env_id, task, domain)
        own: dict[str, Any] = {}
        if conventions == "original":
            own["data"] = DataConventions(reward=dom.reward) if dom.reward is not None else IDQL_DATA
            if dom.expectile is not None:
                own["expectile"] = dom.expectile
        iql = IQLConfig.create(obs_dim, act_dim, conventions=conventions, hidden=hidden, domain=where, **own)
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
        if hidden is not None:  # the LN-ResNet has one width, not a tuple of layers
            denoiser = denoiser.model_copy(update={"hidden_dim": hidden})
        actor = ActorConfig(denoiser=denoiser, schedule=VPScheduleConfig(steps=steps), sampler=DDPMConfig.idql(),
                            bc_reduction="sum_actions", optim=optim, ema=ema)
        fields: dict[str, object] = {"obs_dim": obs_dim, "act_dim": act_dim, "mode": mode, "conventions": conventions,
                                     "actor": actor, "data": iql.data, "inference": inference,
                                     "batch_size": IDQL_BATCH if conventions == "original" else 256, "domain": where}
        if mode == "bc":
            fields["inference"] = inference.without_critic()
        else:
            fields["critic"] = iql.critic
            if mode in CRITIC_TRAINING_MODES:
                fields["iql"] = iql
        fields.update(overrides)
        return cls.model_validate(fields)


@recipe("idql", config=IDQLConfig, writes="diffusion", modes=IDQL_MODES, critic="iql", guidance="iql",
        cases=BENCH_MODES, summary="IDQL: a BC diffusion actor and an IQL critic, joined at inference by selection")
class IDQL(DiffusionRecipe):
    """IDQL in any mode; ``critic``/``value`` are the pretrained IQL guidance for gfdt/unfreeze/gai."""

    config: IDQLConfig

    @classmethod
    def create_config(cls, spec: RecipeSpec, facts: RunFacts) -> IDQLConfig:
        """IDQL's reference config; η and its warm-up are refused: the critic never enters the actor loss."""
        why = ("IDQL's critic never enters the actor loss (guidance is selection at inference), so there is no η "
               "to {}")
        spec.refuse("eta", why=why.format("set"))
        spec.refuse("warmup_steps", why=why.format("warm up"))
        return IDQLConfig.create(facts.obs_dim, facts.act_dim, task=facts.task, **create_kwargs(spec, facts))

    @classmethod
    def build(cls, config: Any, critic: GivenCritic | None = None, *, policy: Any = None) -> IDQL:
        """IDQL with a given IQL guidance; unfreeze continues training its value network too."""
        if policy is not None:
            raise ConfigError("idql samples its own actions; a policy is for the td guidance recipe")
        value = critic.v if critic is not None and config.mode == "unfreeze" else None
        return cls(config, critic=critic.q if critic is not None else None, value=value)

    @classmethod
    def random_guidance(cls, config: Any) -> GivenCritic:
        """Unfreeze continues IQL training: a random value network of the recorded architecture too."""
        return GivenCritic(TwinQ(config.critic), VNetwork(config.iql.value) if config.iql is not None else None)

    def trained_critic(self) -> GivenCritic | None:
        return GivenCritic(self.iql.critic, self.iql.value) if self.iql is not None else None

    def __init__(self, config: IDQLConfig, *, critic: TwinQ | None = None, value: VNetwork | None = None) -> None:
        if config.mode in ("joint", "bc") and value is not None:
            raise ConfigError(f"IDQL mode {config.mode!r} takes no given value network")
        super().__init__(config, critic=critic)
        self.iql: IQL | None = None
        if config.mode in CRITIC_TRAINING_MODES:
            assert config.iql is not None
            if config.mode == "unfreeze" and value is None:
                raise ConfigError("IDQL unfreeze continues IQL training: give the pretrained value network too")
            self.iql = IQL(config.iql, critic=critic, value=value)
            self.critic, self.critic_target = self.iql.critic, self.iql.critic_target
            self.adopt(self.iql)
        elif critic is not None:  # gfdt, gai: frozen once; used only by act()
            self._hold_frozen(critic)

    @property
    def grad_clip(self) -> dict[str, float]:
        out = super().grad_clip
        if self.iql is not None:
            out.update(self.iql.grad_clip)
        return out

    def update(self, batch: Mapping[str, Tensor], step: int) -> dict[str, Tensor]:
        """Actor BC step, then (joint/unfreeze) the IQL V and Q steps, in IDQL's order."""
        bc = self.actor.bc_terms(batch["obs"], batch["act"]).loss
        self.actor.step(bc)
        metrics = {"bc_loss": bc.detach()}
        if self.iql is not None:
            metrics.update(self.iql.update(batch, step))
        return metrics
