"""Soft Actor-Critic: the online learner behind modhub's behaviour policies (D4RL made its data with SAC).

Only what the dataset recipes need: a tanh-Gaussian actor, twin Q critics with Polyak-averaged
targets, and a fixed or auto-tuned temperature. Defaults are the settings measured to work on
Hopper-v5 here (lr 1e-3 for actor and critic, α = 0.2 fixed, Tianshou's MuJoCo SAC settings): in two
25-minute runs of the same code these reached return 2865 by 70k steps, as Tianshou's published
curve does, while the SB3/CleanRL-style lr 3e-4 + auto-α stalled near return 400.

All randomness goes through an explicit ``torch.Generator`` handed in by the caller, never the
global RNG, so a training run can checkpoint the generator and resume bit-exactly.

The actor is exportable on its own (:meth:`TanhGaussianActor.save` / :func:`load_actor`): a
safetensors file whose metadata carries the :class:`SACActorConfig`, so a shipped behaviour policy is
rebuilt from its file alone, never from code defaults.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from pydantic import Field, ValidationError, model_validator
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import nn

from modhub.config import FrozenConfig
from modhub.errors import ArtifactCorrupt, ConfigError, NotFound, ShapeMismatch, TrainingDiverged
from modhub.nn.mlp import mlp

ACTOR_FORMAT = "modhub.sac.actor/1"


class SACActorConfig(FrozenConfig):
    """Everything needed to rebuild a tanh-Gaussian SAC actor from its weights.

    Not :class:`modhub.algos.actor.ActorConfig`, which configures a diffusion actor (denoiser,
    schedule, sampler, EMA): the two share a word, not a meaning.
    """

    obs_dim: int = Field(gt=0)
    act_dim: int = Field(gt=0)
    hidden: tuple[int, ...] = (256, 256)
    activation: str = "relu"
    log_std_min: float = -20.0
    log_std_max: float = 2.0
    action_low: tuple[float, ...]
    action_high: tuple[float, ...]

    @model_validator(mode="after")
    def _check_bounds(self) -> SACActorConfig:
        if len(self.action_low) != self.act_dim or len(self.action_high) != self.act_dim:
            raise ConfigError(
                f"action bounds must have act_dim={self.act_dim} entries, got "
                f"{len(self.action_low)} low and {len(self.action_high)} high"
            )
        pairs = zip(self.action_low, self.action_high, strict=True)
        if any(not (lo < hi) or math.isinf(lo) or math.isinf(hi) for lo, hi in pairs):
            raise ConfigError("SAC needs finite action bounds with low < high in every dimension")
        if self.log_std_min >= self.log_std_max:
            raise ConfigError(f"log_std_min ({self.log_std_min}) must be below log_std_max ({self.log_std_max})")
        return self


class SACConfig(FrozenConfig):
    """SAC hyperparameters. Defaults: Tianshou's MuJoCo SAC (2×256, batch 256, τ 0.005, γ 0.99, lr 1e-3, α 0.2)."""

    actor: SACActorConfig
    critic_hidden: tuple[int, ...] = (256, 256)
    critic_activation: str = "relu"
    actor_lr: float = Field(1e-3, gt=0)
    critic_lr: float = Field(1e-3, gt=0)
    gamma: float = Field(0.99, ge=0, le=1)
    tau: float = Field(0.005, gt=0, le=1)
    batch_size: int = Field(256, gt=0)
    alpha: float = Field(0.2, gt=0)
    auto_alpha: bool = False
    alpha_lr: float = Field(3e-4, gt=0)
    target_entropy: float | None = None  # None: -act_dim (the usual heuristic), used only with auto_alpha


class TanhGaussianActor(nn.Module):
    """π(a|s) = tanh(N(μ(s), σ(s))) rescaled to the action bounds."""

    # registered as (non-persistent) buffers in __init__
    action_scale: torch.Tensor
    action_bias: torch.Tensor

    def __init__(self, config: SACActorConfig) -> None:
        super().__init__()
        self.config = config
        self.net = mlp(config.obs_dim, 2 * config.act_dim, config.hidden, config.activation)
        low = torch.tensor(config.action_low, dtype=torch.float32)
        high = torch.tensor(config.action_high, dtype=torch.float32)
        self.register_buffer("action_scale", (high - low) / 2, persistent=False)
        self.register_buffer("action_bias", (high + low) / 2, persistent=False)

    def _dist_params(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = self.net(obs).chunk(2, dim=-1)
        log_std = log_std.clamp(self.config.log_std_min, self.config.log_std_max)
        return mean, log_std

    def sample(self, obs: torch.Tensor, generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Reparameterised action and its log-probability (with the tanh and scale Jacobians)."""
        mean, log_std = self._dist_params(obs)
        noise = torch.randn(mean.shape, generator=generator, dtype=mean.dtype, device=mean.device)
        return self._squash(mean, log_std, noise)

    def _squash(
        self, mean: torch.Tensor, log_std: torch.Tensor, noise: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        std = log_std.exp()
        u = mean + std * noise
        log_prob = (-0.5 * noise.pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        # log(1 - tanh(u)^2) in a numerically stable form.
        log_prob = log_prob - (2 * (math.log(2) - u - F.softplus(-2 * u))).sum(-1)
        log_prob = log_prob - torch.log(self.action_scale).sum()
        return torch.tanh(u) * self.action_scale + self.action_bias, log_prob

    def deterministic(self, obs: torch.Tensor) -> torch.Tensor:
        """The mode's image tanh(μ(s)): what an evaluation with deterministic actions uses."""
        mean, _ = self._dist_params(obs)
        return torch.tanh(mean) * self.action_scale + self.action_bias

    @torch.no_grad()
    def act(self, obs: np.ndarray, *, deterministic: bool, generator: torch.Generator | None = None) -> np.ndarray:
        """NumPy in, NumPy out, for one observation ``(obs_dim,)`` or a batch ``(n, obs_dim)``."""
        x = torch.as_tensor(np.asarray(obs, dtype=np.float32))
        a = self.deterministic(x) if deterministic else self.sample(x, generator)[0]
        return a.numpy()

    @torch.no_grad()
    def act_with_noise(self, obs: np.ndarray, noise: np.ndarray) -> np.ndarray:
        """A sampled action for given standard-normal ``noise`` (same shape as the action).

        Lets a caller own the noise stream, e.g. one generator per episode, so that a rollout
        with sampled actions does not depend on how episodes are batched.
        """
        x = torch.as_tensor(np.asarray(obs, dtype=np.float32))
        mean, log_std = self._dist_params(x)
        eps = torch.as_tensor(np.asarray(noise, dtype=np.float32))
        if eps.shape != mean.shape:
            raise ShapeMismatch(f"noise has shape {tuple(eps.shape)}, actions have {tuple(mean.shape)}")
        return self._squash(mean, log_std, eps)[0].numpy()

    def save(self, path: str | Path, extra_metadata: Mapping[str, str] | None = None) -> Path:
        """Write weights + config as one safetensors file (atomic: tmp then rename)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        meta = {"format": ACTOR_FORMAT, "actor_config": self.config.model_dump_json()}
        meta.update(extra_metadata or {})
        tensors = {k: v.detach().contiguous().clone() for k, v in self.state_dict().items()}
        tmp = path.with_name(path.name + ".tmp")
        save_file(tensors, str(tmp), metadata=meta)
        tmp.replace(path)
        return path


def read_actor_metadata(path: str | Path) -> dict[str, str]:
    """The string metadata of an actor file, without loading its tensors."""
    from safetensors import safe_open

    path = Path(path)
    if not path.is_file():
        raise NotFound(f"actor file {path} does not exist")
    try:
        with safe_open(str(path), framework="pt") as f:
            return dict(f.metadata() or {})
    except (SafetensorError, OSError, ValueError) as exc:
        raise ArtifactCorrupt(f"{path} is not a readable safetensors file: {exc}") from exc


def actor_config_of(meta: Mapping[str, str], source: str | Path) -> SACActorConfig:
    """The config a saved actor's safetensors metadata records (its format checked first).

    The one reader of that metadata: :func:`load_actor` and the hub's behaviour-policy import both use it.
    """
    if meta.get("format") != ACTOR_FORMAT or "actor_config" not in meta:
        raise ArtifactCorrupt(f"{source} is not a modhub SAC actor (metadata format={meta.get('format')!r})")
    try:
        return SACActorConfig.model_validate_json(meta["actor_config"])
    except ValidationError as exc:
        raise ArtifactCorrupt(f"{source}: its recorded actor config is invalid: {exc}") from None


def load_actor(path: str | Path) -> TanhGaussianActor:
    """Rebuild an actor saved by :meth:`TanhGaussianActor.save` (safetensors only, nothing unpickled)."""
    actor = TanhGaussianActor(actor_config_of(read_actor_metadata(path), path))
    try:
        state = load_file(str(path))
        actor.load_state_dict(state, strict=True)
    except (SafetensorError, RuntimeError) as exc:
        raise ArtifactCorrupt(f"{path}: weights do not match its recorded actor config: {exc}") from exc
    actor.eval()
    return actor


class TwinQ(nn.Module):
    """Two independent Q(s, a) heads; the minimum fights overestimation (clipped double Q)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...], activation: str) -> None:
        super().__init__()
        self.q1 = mlp(obs_dim + act_dim, 1, hidden, activation)
        self.q2 = mlp(obs_dim + act_dim, 1, hidden, activation)

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = torch.cat([obs, act], dim=-1)
        return self.q1(x).squeeze(-1), self.q2(x).squeeze(-1)


class SAC:
    """Actor, twin critics, target critics, optimisers and temperature, with one :meth:`update` step.

    ``state_tensors`` / ``load_state_tensors`` flatten every learnable and optimiser tensor to a
    flat name -> tensor dict (safetensors-ready) plus a JSON-able dict of the non-tensor parts, so
    checkpoints never need pickle.
    """

    def __init__(self, config: SACConfig, *, init_seed: int | None = None) -> None:
        """``init_seed`` seeds the weight initialisation (without touching the global RNG's state)."""
        self.config = config
        a = config.actor
        with torch.random.fork_rng(devices=[]):
            if init_seed is not None:
                torch.manual_seed(init_seed)
            self.actor = TanhGaussianActor(a)
            self.critic = TwinQ(a.obs_dim, a.act_dim, config.critic_hidden, config.critic_activation)
            self.critic_target = TwinQ(a.obs_dim, a.act_dim, config.critic_hidden, config.critic_activation)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.requires_grad_(False)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=config.actor_lr)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=config.critic_lr)
        self.log_alpha = torch.tensor(math.log(config.alpha), requires_grad=config.auto_alpha)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=config.alpha_lr) if config.auto_alpha else None
        self.target_entropy = config.target_entropy if config.target_entropy is not None else -float(a.act_dim)

    @property
    def alpha(self) -> float:
        return float(self.log_alpha.detach().exp())

    def update(self, batch: Mapping[str, torch.Tensor], generator: torch.Generator | None = None) -> dict[str, float]:
        """One gradient step on critics, actor (and α), then the Polyak target update.

        ``batch`` holds ``obs, act, rew, next_obs, done`` where ``done`` marks true terminations
        only: a time-limit truncation still bootstraps.
        """
        cfg = self.config
        obs, act, rew, next_obs, done = batch["obs"], batch["act"], batch["rew"], batch["next_obs"], batch["done"]
        alpha = self.log_alpha.detach().exp()
        with torch.no_grad():
            next_act, next_logp = self.actor.sample(next_obs, generator)
            tq1, tq2 = self.critic_target(next_obs, next_act)
            target = rew + cfg.gamma * (1.0 - done) * (torch.min(tq1, tq2) - alpha * next_logp)
        q1, q2 = self.critic(obs, act)
        critic_loss = F.mse_loss(q1, target) + F.mse_loss(q2, target)
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()  # type: ignore[no-untyped-call]  # torch leaves Tensor.backward unannotated
        self.critic_opt.step()

        self.critic.requires_grad_(False)
        new_act, logp = self.actor.sample(obs, generator)
        pq1, pq2 = self.critic(obs, new_act)
        actor_loss = (alpha * logp - torch.min(pq1, pq2)).mean()
        self.actor_opt.zero_grad(set_to_none=True)
        actor_loss.backward()
        self.actor_opt.step()
        self.critic.requires_grad_(True)

        stats = {
            "critic_loss": critic_loss.item(),
            "actor_loss": actor_loss.item(),
            "q_mean": float(q1.detach().mean()),
            "entropy": float(-logp.detach().mean()),
        }
        if self.alpha_opt is not None:
            alpha_loss = -(self.log_alpha * (logp.detach() + self.target_entropy)).mean()
            self.alpha_opt.zero_grad(set_to_none=True)
            alpha_loss.backward()  # type: ignore[no-untyped-call]  # torch leaves Tensor.backward unannotated
            self.alpha_opt.step()
        stats["alpha"] = self.alpha

        with torch.no_grad():
            for p, tp in zip(self.critic.parameters(), self.critic_target.parameters(), strict=True):
                tp.lerp_(p, cfg.tau)
        if not math.isfinite(stats["critic_loss"]) or not math.isfinite(stats["actor_loss"]):
            raise TrainingDiverged(f"SAC loss is not finite: {stats}")
        return stats

    # ---- checkpoint support -------------------------------------------------------------------

    def _optimisers(self) -> dict[str, torch.optim.Optimizer]:
        opts: dict[str, torch.optim.Optimizer] = {"actor_opt": self.actor_opt, "critic_opt": self.critic_opt}
        if self.alpha_opt is not None:
            opts["alpha_opt"] = self.alpha_opt
        return opts

    def state_tensors(self) -> tuple[dict[str, torch.Tensor], dict[str, object]]:
        """(tensors, json_state): every tensor of the learner under a flat name, and the rest as JSON."""
        tensors: dict[str, torch.Tensor] = {}
        for prefix, module in (("actor", self.actor), ("critic", self.critic), ("critic_target", self.critic_target)):
            for k, v in module.state_dict().items():
                tensors[f"{prefix}.{k}"] = v.detach().clone().contiguous()
        tensors["log_alpha"] = self.log_alpha.detach().clone().reshape(1)
        json_state: dict[str, object] = {}
        for name, opt in self._optimisers().items():
            sd = opt.state_dict()
            json_state[name] = {"param_groups": sd["param_groups"], "state_keys": {}}
            for idx, st in sd["state"].items():
                keys = []
                for key, val in st.items():
                    if isinstance(val, torch.Tensor):
                        tensors[f"{name}.{idx}.{key}"] = val.detach().clone().contiguous().reshape(val.shape)
                        keys.append(key)
                json_state[name]["state_keys"][str(idx)] = keys  # type: ignore[index]
        return tensors, json_state

    def load_state_tensors(self, tensors: Mapping[str, torch.Tensor], json_state: Mapping[str, object], *,
                           with_this_config: bool = False) -> None:
        """Inverse of :meth:`state_tensors`; raises :class:`ArtifactCorrupt` on any mismatch.

        ``with_this_config`` loads a learner saved under other hyperparameters (a forked run) and
        goes on with this object's: learning rates are set from this config (an optimiser's saved
        state carries its own), an optimiser the saved learner did not have (``alpha_opt`` when α
        becomes learned) starts fresh, and α starts at the saved value only when it was and stays
        learned, otherwise at this config's ``alpha``. Networks, targets and Adam moments carry over.
        """
        try:
            for prefix, module in (
                ("actor", self.actor), ("critic", self.critic), ("critic_target", self.critic_target)
            ):
                # "critic_target.x" does not start with "critic.", so the prefixes never overlap.
                sd = {k[len(prefix) + 1 :]: v for k, v in tensors.items() if k.startswith(prefix + ".")}
                module.load_state_dict(sd, strict=True)
            keep_alpha = not with_this_config or (self.config.auto_alpha and "alpha_opt" in json_state)
            with torch.no_grad():
                if keep_alpha:
                    self.log_alpha.copy_(tensors["log_alpha"].reshape(()))
                else:
                    self.log_alpha.fill_(math.log(self.config.alpha))
            lrs = {"actor_opt": self.config.actor_lr, "critic_opt": self.config.critic_lr,
                   "alpha_opt": self.config.alpha_lr}
            for name, opt in self._optimisers().items():
                if with_this_config and name not in json_state:
                    continue
                info = json_state[name]
                assert isinstance(info, Mapping)
                state = {
                    int(idx): {key: tensors[f"{name}.{idx}.{key}"] for key in keys}
                    for idx, keys in info["state_keys"].items()
                }
                opt.load_state_dict({"state": state, "param_groups": info["param_groups"]})
                if with_this_config:
                    for group in opt.param_groups:
                        group["lr"] = lrs[name]
        except (KeyError, RuntimeError, ValueError) as exc:
            raise ArtifactCorrupt(f"SAC checkpoint does not match this SAC config: {exc!r}") from exc
