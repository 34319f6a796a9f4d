"""The recipe registry: every training recipe registers itself here, and every caller looks it up by name.

Why a registry: the command line, :class:`modhub.Hub`, :mod:`modhub.training.run`, ``bench speed``
and the sweep all need to know which recipes exist, what each one writes, which modes it trains
and what a given guidance must offer in each mode. When that knowledge lived in ``if algo ==``
branches and enums in each of them, a new recipe meant editing five files. Now a recipe is one
file: its module declares ``@recipe("name", ...)`` on its algorithm class (d3rlpy's
``register_learnable`` is the model), and :func:`get_recipe` finds it. The built-in recipes are
the modules of :mod:`modhub.algos`; they are imported on the first lookup (they need torch),
so importing this module stays cheap: the CLI builds its commands from it without torch.

A recipe class provides three class methods, the only ways the rest of modhub makes one:

- ``configure(spec, facts)``: its config from the settings asked for (:class:`RecipeSpec`) and
  the facts of the data and the given guidance (:class:`RunFacts`); the recipe refuses settings
  it has no use for, with the reason.
- ``build(config, critic=None, *, policy=None)``: the algorithm (``modhub.nn.algorithm.Algorithm``)
  from its config, a given pretrained guidance (:class:`GivenCritic`) for the modes that take
  one, and (TD) the policy whose critic it learns.
- ``example(obs_dim, act_dim, *, case, hidden, steps)``: a freshly initialised algorithm for one
  benchmark case (a given guidance is a random one of the recorded architecture), for ``bench speed``.

Modes (:data:`MODES`) are the shared vocabulary of the diffusion recipes; each recipe says which
it trains and, for each, the critic capabilities (:mod:`modhub.guidance.capabilities`) a given
guidance must offer, or ``None`` when the mode takes no guidance.
"""

from __future__ import annotations

import importlib
import pkgutil
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal, TypeVar, get_args

from pydantic import Field

from modhub.config import FrozenConfig
from modhub.errors import ConfigError
from modhub.guidance.capabilities import CAPABILITIES

if TYPE_CHECKING:
    from modhub.algos.common import DataConventions
    from modhub.nn.critics import TwinQ, TwinQConfig, VNetwork, VNetworkConfig

#: The training modes of a diffusion recipe (the paper's Tables 3/4; :mod:`modhub.algos.common` says what each means).
Mode = Literal["joint", "gfdt", "unfreeze", "bc", "gai"]
MODES: tuple[str, ...] = get_args(Mode)
#: Which reference's code a recipe's defaults follow: the algorithm authors' or CleanDiffuser's (the paper's).
Conventions = Literal["original", "cleandiffuser"]
CONVENTIONS: tuple[str, ...] = get_args(Conventions)
#: TD backups: ``policy`` = ``min_i Q'_i(s', a')`` at one ``a' ~ π`` (DQL's default); ``max-q`` = the paper's
#: Algorithm 1 (max over sampled a', DQL's ``max_q_backup``: 10 samples, max per head, then min)
Backup = Literal["policy", "max-q"]
BACKUPS: tuple[str, ...] = get_args(Backup)
#: What a recipe's run writes: a guidance (critic) artifact, or a diffusion artifact (plus the critic it trained).
Writes = Literal["guidance", "diffusion"]
#: The datasets' domains whose published settings differ (:mod:`modhub.algos.domains`).
Domain = Literal["locomotion", "antmaze", "adroit", "kitchen"]
DOMAINS: tuple[str, ...] = get_args(Domain)
F = TypeVar("F", bound=FrozenConfig)
#: The batch a recipe trains with when neither it nor the run names one (every reference but IDQL).
DEFAULT_BATCH = 256


def cli(flag: str, help: str, *, metavar: str | None = None, show_default: bool = True,
        cli_default: Any = None, cli_type: str | None = None) -> dict[str, Any]:
    """A field's command-line option (its ``json_schema_extra``): flag and help text, read by ``modhub.cli.train``.

    ``cli_default`` is the command line's default where it differs from the field's (``--device auto``);
    ``cli_type`` says how the command line spells a value the field parses itself (``str``: ``--seeds 0,1``;
    ``sets``: repeated ``--set KEY=VALUE``).
    """
    out: dict[str, Any] = {"flag": flag, "help": help, "show_default": show_default}
    for key, value in (("metavar", metavar), ("cli_default", cli_default), ("cli_type", cli_type)):
        if value is not None:
            out[key] = value
    return {"cli": out}


class RecipeSpec(FrozenConfig):
    """The recipe part of a training request: which recipe, and the settings asked for on top of its defaults.

    The recipe turns it into its full config with the data's facts (``Recipe.configure``); every
    field a recipe cannot use is refused there with the reason, so a setting is never silently
    dropped. ``eta`` is the guidance weight η (DQL, EDP): it goes into the recipe config's one
    ``eta`` field, the only place η is stored; ``warmup_steps`` ramps it from 0.
    """

    algo: str = Field(min_length=1, description="the registered recipe's name", json_schema_extra=cli(
        "--algo", "A registered recipe (`modhub recipes` lists them).", show_default=False))
    mode: Mode | None = Field(None, description="diffusion recipes: the training mode", json_schema_extra=cli(
        "--mode", "joint: critic trained alongside; gfdt: frozen --guidance; unfreeze: --guidance keeps training; "
        "bc: no guidance; gai: BC, --guidance at inference only.", show_default=False))
    conventions: Conventions = Field("original", json_schema_extra=cli(
        "--conventions", "original: the algorithm authors' code; cleandiffuser: the paper's framework."))
    hidden: int | None = Field(None, ge=1, description="width of every hidden layer (None: the published sizes)",
                               json_schema_extra=cli("--hidden", "Width of every hidden layer (default: the "
                                                     "algorithm's published sizes).", show_default=False))
    diffusion_steps: int | None = Field(None, ge=1, description="denoising steps T (None: the recipe's)",
                                        json_schema_extra=cli("--diffusion-steps", "Denoising steps T (default: the "
                                                              "algorithm's).", show_default=False))
    eta: float | None = Field(None, ge=0.0, description="guidance weight η (None: the recipe's, per task)",
                              json_schema_extra=cli("--eta", "Guidance weight η of the Q-loss (default: the "
                                                    "recipe's published value for the task; same as --set eta=X).",
                                                    show_default=False))
    warmup_steps: int = Field(0, ge=0, description="η ramps linearly from 0 over this many steps",
                              json_schema_extra=cli("--warmup", "Ramp the guidance weight η linearly from 0 over "
                                                    "this many steps (0 = off)."))
    backup: Backup | None = Field(None, description="td only: the TD target", json_schema_extra=cli(
        "--backup", "td only: the TD target. policy: min of the twin Q at one a' ~ π (DQL's default); max-q: max "
        "over 10 sampled a' (the paper's Algorithm 1).", show_default=False))
    domain: Domain | None = Field(None, description="whose published settings apply (None: the dataset's domain)",
                                  json_schema_extra=cli("--domain", "Apply this domain's published settings "
                                                        "(modhub.algos.domains) instead of the dataset's.",
                                                        show_default=False))
    overrides: dict[str, Any] = Field(default_factory=dict, description="recipe config keys (dotted paths), last",
                                      json_schema_extra=cli("--set", "Override a recipe config key (dotted path, "
                                                            "JSON value), e.g. --set expectile=0.9 (repeatable).",
                                                            metavar="KEY=VALUE", show_default=False,
                                                            cli_type="sets"))

    def refuse(self, *names: str, why: str = "") -> None:
        """Raise :class:`ConfigError` if any of ``names`` was asked for: this recipe has no use for it."""
        for name in names:
            value = getattr(self, name)
            if value is not None and value != type(self).model_fields[name].get_default(call_default_factory=True):
                raise ConfigError(why or f"recipe {self.algo!r} takes no {name.replace('_', '-')} "
                                         f"(got {value!r})")


@dataclass(frozen=True)
class RunFacts:
    """What a recipe's config depends on beyond the settings asked for: the data, the run, a given guidance."""

    obs_dim: int
    act_dim: int
    total_steps: int | None = None
    batch_size: int | None = None
    env_id: str = ""
    task: str | None = None
    critic: TwinQConfig | None = None
    value: VNetworkConfig | None = None
    frame: DataConventions | None = None
    policy: bool = False  # td: a policy whose critic to learn was given (no stage-1 actor)


@dataclass(frozen=True)
class GivenCritic:
    """A pretrained guidance handed to a recipe: its twin Q and, for IQL critics, its value network."""

    q: TwinQ
    v: VNetwork | None = None


@dataclass(frozen=True)
class Recipe:
    """One registered recipe: its algorithm class, config class and what the rest of modhub needs to know of it."""

    name: str
    cls: Any
    config: type[FrozenConfig]
    writes: Writes
    summary: str
    modes: Mapping[str, frozenset[str] | None] = field(default_factory=dict)
    critic: str | None = None
    guidance: str | None = None
    cases: tuple[str | None, ...] = (None,)

    def configure(self, spec: RecipeSpec, facts: RunFacts) -> Any:
        """The recipe's config for ``spec`` on data with ``facts`` (overrides applied last)."""
        if spec.algo != self.name:
            raise ConfigError(f"a {spec.algo!r} request was handed to recipe {self.name!r}")
        self.check_mode(spec.mode)
        return self.cls.configure(spec, facts)

    def build(self, config: Any, critic: GivenCritic | None = None, *, policy: Any = None) -> Any:
        """The algorithm for ``config`` (a given guidance for gfdt/unfreeze/gai; TD: the policy it evaluates)."""
        return self.cls.build(config, critic, policy=policy)

    def example(self, obs_dim: int, act_dim: int, *, case: str | None, hidden: int | None = None,
                steps: int | None = None) -> Any:
        """A freshly initialised algorithm for a benchmark case (one of :attr:`cases`)."""
        if case not in self.cases:
            raise ConfigError(f"recipe {self.name!r} has no case {case!r}; its cases are "
                              f"{', '.join(str(c) for c in self.cases)}")
        return self.cls.example(obs_dim, act_dim, case=case, hidden=hidden, steps=steps)

    def check_mode(self, mode: str | None) -> None:
        """A diffusion recipe needs one of its modes; a guidance recipe takes none."""
        if not self.modes:
            if mode is not None:
                raise ConfigError(f"recipe {self.name!r} trains a {self.writes} and has no modes; got --mode {mode}")
            return
        if mode is None:
            raise ConfigError(f"recipe {self.name!r} needs a mode: one of {', '.join(self.modes)}")
        if mode not in self.modes:
            raise ConfigError(f"unknown mode {mode!r} for {self.name}; choose one of {', '.join(self.modes)}")

    def needs(self, mode: str | None) -> frozenset[str] | None:
        """The critic capabilities a given guidance must offer in ``mode``; None: the mode takes no guidance."""
        return self.modes.get(mode) if mode is not None else None


def apply_overrides(config: F, overrides: Mapping[str, Any] | None) -> F:
    """``config`` with ``overrides`` merged in and re-validated; keys may be dotted paths (``actor.optim.lr``).

    Unknown keys are rejected by the config itself (every config forbids extras), so a typo
    fails loudly instead of training with the default.
    """
    if not overrides:
        return config
    data = config.model_dump(mode="json")
    for key, value in overrides.items():
        parts = key.split(".")
        node = data
        for i, part in enumerate(parts[:-1]):
            child = node.get(part)
            if not isinstance(child, dict):
                raise ConfigError(f"override {key!r}: {'.'.join(parts[:i + 1])} is not a section of the "
                                  f"{type(config).__name__} config")
            node = child
        leaf = parts[-1]
        node[leaf] = _merge(node.get(leaf), value)
    try:
        return type(config).model_validate(data)
    except ValueError as exc:
        raise ConfigError(f"invalid override(s) {dict(overrides)!r} for {type(config).__name__}: {exc}") from None


def _merge(old: Any, new: Any) -> Any:
    if isinstance(old, dict) and isinstance(new, Mapping):
        out = dict(old)
        for k, v in new.items():
            out[k] = _merge(out.get(k), v)
        return out
    return new


_REGISTRY: dict[str, Recipe] = {}
_DISCOVERED = False
C = TypeVar("C")


def recipe(name: str, *, config: type[FrozenConfig], writes: Writes, summary: str,
           modes: Mapping[str, frozenset[str] | None] | None = None, critic: str | None = None,
           guidance: str | None = None, cases: Sequence[str | None] = (None,)) -> Callable[[C], C]:
    """Register the decorated algorithm class as recipe ``name`` (see the module docstring for what it provides).

    ``critic`` names the recipe recorded on the critic artifact a run of it trains alongside (joint,
    unfreeze); ``guidance`` the guidance recipe its pretrained modes pair with by default.
    """

    def deco(cls: C) -> C:
        for method in ("configure", "build", "example"):
            if not callable(getattr(cls, method, None)):
                raise ConfigError(f"recipe {name!r}: {getattr(cls, '__name__', cls)!r} has no {method}()")
        bad = sorted(set(modes or {}) - set(MODES))
        if bad:
            raise ConfigError(f"recipe {name!r} declares unknown mode(s) {bad}; modes are {', '.join(MODES)}")
        caps = sorted({c for need in (modes or {}).values() if need for c in need} - CAPABILITIES)
        if caps:
            raise ConfigError(f"recipe {name!r} needs unknown critic capabilities {caps}; a critic offers "
                              f"{', '.join(sorted(CAPABILITIES))}")
        cls.recipe_name = name  # type: ignore[attr-defined]  # the class knows its registered name
        cls.config_class = config  # type: ignore[attr-defined]
        entry = Recipe(name=name, cls=cls, config=config, writes=writes, summary=summary, modes=dict(modes or {}),
                       critic=critic, guidance=guidance, cases=tuple(cases))
        old = _REGISTRY.get(name)
        if old is not None and old.cls.__qualname__ != entry.cls.__qualname__:
            raise ConfigError(f"recipe {name!r} is already registered by {old.cls.__module__}.{old.cls.__qualname__}")
        _REGISTRY[name] = entry
        return cls

    return deco


def unregister(name: str) -> None:
    """Remove a recipe (tests register toy recipes and take them away again)."""
    _REGISTRY.pop(name, None)


def _discover() -> None:
    """Import every module of :mod:`modhub.algos` once: the built-in recipes register themselves on import."""
    global _DISCOVERED
    if _DISCOVERED:
        return
    import modhub.algos as package

    for info in pkgutil.iter_modules(package.__path__):
        importlib.import_module(f"{package.__name__}.{info.name}")
    _DISCOVERED = True


def recipes(writes: Writes | None = None) -> dict[str, Recipe]:
    """Every registered recipe by name (only those writing ``writes`` when given): diffusion recipes first, by name."""
    _discover()
    found = sorted(_REGISTRY.values(), key=lambda r: (r.writes != "diffusion", r.name))
    return {r.name: r for r in found if writes is None or r.writes == writes}


def get_recipe(name: str, writes: Writes | None = None) -> Recipe:
    """The recipe ``name``; a clear error naming the known ones when there is none (of that kind)."""
    known = recipes(writes)
    found = known.get(name)
    if found is None:
        what = {"guidance": "guidance", "diffusion": "diffusion"}.get(writes or "", "")
        raise ConfigError(f"unknown {what + ' ' if what else ''}algorithm {name!r}; choose one of "
                          f"{', '.join(known) or '(none registered)'}")
    return found


__all__ = [
    "BACKUPS",
    "CONVENTIONS",
    "DEFAULT_BATCH",
    "DOMAINS",
    "MODES",
    "Backup",
    "Conventions",
    "Domain",
    "GivenCritic",
    "Mode",
    "Recipe",
    "RecipeSpec",
    "RunFacts",
    "Writes",
    "apply_overrides",
    "cli",
    "get_recipe",
    "recipe",
    "recipes",
    "unregister",
]
