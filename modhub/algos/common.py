"""What every training recipe in ``modhub.algos`` shares: modes, conventions, optimisers, warm-up.

Why one small module: the recipes (``iql``, ``td``, ``dql``, ``edp``, ``idql``) must agree on what a
mode means and on how an optimiser is recorded, or two artifacts that claim the same settings
would have been trained differently. Each choice below is a config value, stored with the
weights (schedule, critic architecture, normaliser and reward scale, optimiser: the references all
differ on them), never a code default read back later.

Modes (issue 4, the paper's Tables 3/4):

- ``joint``: critic and diffusion trained together (the published baseline).
- ``gfdt``: a pretrained critic, frozen; the step computes only the BC loss and the Q-loss
  through that critic: no critic loss, no target network, no next-action sampling,
  and no critic optimiser exists at all.
- ``unfreeze``: the pretrained critic keeps training with its own loss, target and optimiser.
- ``bc``: no guidance.
- ``gai``: trained exactly as ``bc``; a critic is attached for inference only.

Conventions: ``original`` (the algorithm authors' code, the default) or ``cleandiffuser`` (the
paper's framework: swapped target rule, cosine schedule, LayerNorm critics, AdamW with weight
decay 0.01, z-scored observations, rewards × 1000/(max − min episode return)).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Literal, TypeVar

import torch
from pydantic import Field, model_validator
from torch import Tensor, nn
from torch.optim import Optimizer
from torch.optim.lr_scheduler import CosineAnnealingLR, LRScheduler

from modhub.algos.recipes import MODES as MODES
from modhub.algos.recipes import Conventions as Conventions
from modhub.algos.recipes import Mode as Mode
from modhub.config import FrozenConfig
from modhub.data.normstats import ObsConvention, RewardConvention
from modhub.errors import ConfigError, ShapeMismatch
from modhub.nn.ema import EMA
from modhub.rng import Source

#: learning-rate schedule of a recipe's optimisers: the references' constant rate, or cosine to 0 over the run
LRSchedule = Literal["constant", "cosine"]
#: Modes whose training step uses a critic (the others train the diffusion model by BC alone).
GUIDED_TRAINING_MODES: frozenset[str] = frozenset({"joint", "gfdt", "unfreeze"})
#: Modes that start from a given, pretrained critic.
PRETRAINED_CRITIC_MODES: frozenset[str] = frozenset({"gfdt", "unfreeze"})
#: Modes in which the recipe trains a critic of its own.
CRITIC_TRAINING_MODES: frozenset[str] = frozenset({"joint", "unfreeze"})


class OptimConfig(FrozenConfig):
    """One optimiser, its learning-rate schedule and the gradient clipping the loop applies to it."""

    kind: Literal["adam", "adamw"] = "adam"
    lr: float = Field(3e-4, gt=0.0)
    weight_decay: float = Field(0.0, ge=0.0)
    schedule: Literal["constant", "cosine"] = "constant"
    decay_steps: int | None = Field(None, ge=1, description="cosine: steps over which lr anneals to min_lr")
    min_lr: float = Field(0.0, ge=0.0)
    grad_clip: float | None = Field(None, gt=0.0, description="max global grad norm, applied by the training loop")

    @model_validator(mode="after")
    def _schedule_needs_length(self) -> OptimConfig:
        if self.schedule == "cosine" and self.decay_steps is None:
            raise ValueError("a cosine schedule needs decay_steps (usually the run's total steps)")
        return self

    @classmethod
    def cleandiffuser(cls, lr: float = 3e-4, decay_steps: int | None = None) -> OptimConfig:
        """AdamW with torch's default weight decay 0.01 (CD's lr-only dict), cosine to 0 when a length is known."""
        return cls(kind="adamw", lr=lr, weight_decay=0.01, schedule="cosine" if decay_steps else "constant",
                   decay_steps=decay_steps)

    def build(self, params: Iterable[nn.Parameter]) -> Optimizer:
        """A fresh optimiser over ``params`` (Adam ignores nothing: weight_decay is L2 there, decoupled in AdamW)."""
        plist = list(params)
        if not plist:
            raise ConfigError("an optimiser needs at least one parameter")
        if self.kind == "adam":
            return torch.optim.Adam(plist, lr=self.lr, weight_decay=self.weight_decay)
        return torch.optim.AdamW(plist, lr=self.lr, weight_decay=self.weight_decay)

    def build_scheduler(self, optimizer: Optimizer) -> LRScheduler | None:
        """Stepped once per update by the recipe; ``None`` for a constant rate."""
        if self.schedule == "constant":
            return None
        assert self.decay_steps is not None
        return CosineAnnealingLR(optimizer, T_max=self.decay_steps, eta_min=self.min_lr)


def lr_schedule_fields(schedule: LRSchedule, total_steps: int | None) -> tuple[LRSchedule, int | None]:
    """``(schedule, decay_steps)`` of an :class:`OptimConfig` for a recipe's ``lr_schedule`` choice.

    Constant is the reference (DQL and EDP): a schedule that decays over the run makes a learning
    curve's shape depend on its budget. Cosine needs the run's length and says so.
    """
    if schedule == "constant":
        return "constant", None
    if schedule != "cosine":
        raise ConfigError(f"unknown lr schedule {schedule!r}; choose constant or cosine")
    if total_steps is None:
        raise ConfigError("lr_schedule='cosine' anneals over the run: give total_steps")
    return "cosine", total_steps


class DataConventions(FrozenConfig):
    """Which observation normaliser and reward transform the batches went through.

    The references differ (raw, z-scored, x1000/(max - min return), min-max to [-1, 1]), and a
    guidance only transfers between policies that saw the same ones, so both are recorded.

    Applied by the data layer (``modhub.data.sampler.BatchSampler`` with a ``NormStats``), recorded
    here so that a checkpoint says what frame its inputs and Q values live in.
    """

    obs: ObsConvention = "raw"
    reward: RewardConvention = "raw"

    @classmethod
    def cleandiffuser(cls) -> DataConventions:
        return cls(obs="zscore", reward="return_range")


class WarmupConfig(FrozenConfig):
    """Guidance warm-up (the paper's future work): η ramps linearly from 0 over ``steps``; 0 = off."""

    steps: int = Field(0, ge=0)

    def scale(self, step: int) -> float:
        """Multiplier of η at 0-based ``step``: ``min(1, step / steps)``, 1 when off."""
        if self.steps == 0:
            return 1.0
        return min(1.0, step / self.steps)


def freeze(module: nn.Module) -> nn.Module:
    """Eval mode and no parameter gradients, once (not every step): a frozen guidance never changes."""
    module.requires_grad_(False)
    module.eval()
    return module


def flat(x: Tensor, name: str, batch: int | tuple[int, ...]) -> Tensor:
    """``(*batch, 1)`` or ``(*batch,)`` → ``(*batch,)`` (``batch``: ``B``, or ``(S, B)`` for members).

    Critics return ``(heads, *batch)``; a stray ``(B, 1)`` reward would broadcast the TD error to ``(B, B)``.
    """
    shape = (batch,) if isinstance(batch, int) else tuple(batch)
    if x.numel() != math.prod(shape):
        raise ShapeMismatch(f"batch['{name}'] has {x.numel()} entries for a batch of {math.prod(shape)}")
    return x.reshape(shape)


def check_dims(module: nn.Module, obs_dim: int, act_dim: int | None, what: str) -> None:
    """A given network must fit the recipe's dimensions; say which differ."""
    cfg = getattr(module, "config", None)
    got_obs, got_act = getattr(cfg, "obs_dim", None), getattr(cfg, "act_dim", None)
    if got_obs is not None and got_obs != obs_dim:
        raise ShapeMismatch(f"{what}: obs_dim {got_obs} but the recipe has obs_dim {obs_dim}")
    if act_dim is not None and got_act is not None and got_act != act_dim:
        raise ShapeMismatch(f"{what}: act_dim {got_act} but the recipe has act_dim {act_dim}")


class Parts:
    """The named collections the training loop reads (``modhub.nn.algorithm.Algorithm``), filled per member.

    Why one class: every recipe registers a trained network the same way (module, optimiser,
    scheduler when there is one, EMA copy or target), and a frozen guidance the same way
    (frozen once, listed in ``frozen``); the names are checkpoint keys, so the logic that files
    them exists once.
    """

    #: Where this recipe's training noise comes from (:mod:`modhub.rng`): the global generator, or members'.
    rng: Source = None

    def __init__(self) -> None:
        self.modules: dict[str, nn.Module] = {}
        self.optimizers: dict[str, Optimizer] = {}
        self.schedulers: dict[str, LRScheduler] = {}
        self.emas: dict[str, EMA] = {}
        self.frozen: frozenset[str] = frozenset()

    def add_trained(self, name: str, module: nn.Module, optimizer: Optimizer, scheduler: LRScheduler | None,
                    ema: tuple[str, EMA] | None = None) -> None:
        """A network this recipe trains, with its optimiser, its scheduler and (``(name, ema)``) its EMA copy."""
        self.modules[name] = module
        self.optimizers[name] = optimizer
        if scheduler is not None:
            self.schedulers[name] = scheduler
        if ema is not None:
            self.emas[ema[0]] = ema[1]

    def add_frozen(self, name: str, module: nn.Module) -> None:
        """A given network that must not change: frozen once here, and listed so the loop checks it."""
        self.modules[name] = freeze(module)
        self.frozen = self.frozen | {name}

    def set_rng(self, source: Source) -> None:
        """Draw training noise from ``source`` (a members run's :class:`~modhub.rng.MemberGenerators`)."""
        self.rng = source

    def adopt(self, other: Parts) -> None:
        """Take over every member of a sub-recipe (e.g. IDQL's IQL critic)."""
        self.modules.update(other.modules)
        self.optimizers.update(other.optimizers)
        self.schedulers.update(other.schedulers)
        self.emas.update(other.emas)
        self.frozen = self.frozen | other.frozen


W = TypeVar("W", bound=FrozenConfig)


def widen(config: W, hidden: int | None) -> W:
    """``config`` with every hidden layer ``hidden`` wide (an MLP config's ``hidden`` tuple); ``None`` keeps it."""
    if hidden is None:
        return config
    layers = config.hidden  # type: ignore[attr-defined]
    return config.model_copy(update={"hidden": (hidden,) * len(layers)})
