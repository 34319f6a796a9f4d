"""``modhub sweep``: a grid of training and evaluation cells, run as idempotent tasks on a local pool or Ray.

Why a task graph and not a loop over cells: GFDT's point is that a guidance module is trained once
and reused, so a grid is not a set of independent runs. Each cell resolves into tasks with
dependencies, **dataset → guidance → diffusion → eval**, and each task is keyed by the sha256 of
its resolved config (its own settings plus the keys of the tasks it depends on). Two cells that
need the same guidance (DQL and EDP in GFDT mode on the same dataset and seed, or every
cross-dataset cell that borrows it) name the same task, which runs once.

Idempotence and resume. A finished task writes one record, ``$MODHUB_HOME/sweeps/tasks/<key>.json``
(atomically, from the worker that ran it, so a crash of the scheduler loses nothing). A rerun
skips every task whose record exists and whose artifacts still resolve in the hub (pinned by
sha256); an interrupted sweep therefore resumes where it stopped, and a training task that was
cut off mid-run continues from its last checkpoint (the hub pins run folders by their settings,
:mod:`modhub.hub.training`). Training tasks keep their run folders, so that a longer budget
continues them: a task that differs from a finished one only in ``steps`` (its *family*,
:meth:`Task.family`) starts from that run's last checkpoint instead of step 0
(:func:`modhub.training.run.continue_run` refuses recipes whose settings depend on the budget).
Evaluations are also stored answers in the hub (``eval_results``), so even a lost record never
rolls the same policy out twice. The records live beside the blob store because they name its
artifacts: with PostgreSQL every worker must share ``MODHUB_HOME`` anyway. A sweep moves to
another machine with its state (records, finished tasks' artifacts, runs under way) through
``modhub bench pack`` / ``unpack`` (:mod:`modhub.bench.pack`).

A ``gai`` cell of DQL or EDP trains nothing: their gai run is their bc run weight for weight
(:attr:`modhub.algos.base.GuidedDiffusion.gai_is_bc`), so the cell is an eval task of the same seed's bc
model composed with the seed's guidance under the recipe's gai rule (:meth:`Hub.native_settings`); its
:class:`Cell` says which cell's run it ``reuses``, and that run's curve is not reported as its own.

Backends: ``local`` (default) runs ``--workers N`` processes (spawned, one torch thread each), or
in-process when N = 1; ``ray`` submits the same task function as Ray tasks (one CPU each) and
only lets Ray schedule them. On a cluster (``--address``) the registry must be PostgreSQL and
``MODHUB_HOME`` a filesystem every node mounts: SQLite is refused there with a clear error.

Config (TOML or JSON, validated by :class:`SweepConfig`, unknown keys rejected)::

    name = "hopper-gfdt"
    envs = ["hopper"]
    datasets = ["medium", "medium-replay"]
    dataset_size = 50000
    seeds = [0, 1, 2]
    algos = {dql = ["joint", "gfdt", "gai", "bc", "unfreeze"], idql = ["joint"]}
    [guidance]              # the pretrained critics (td for DQL/EDP, iql for IDQL)
    steps = 5000
    [train]
    steps = 5000
    eval_every = 1000       # learning curve (details.evals of each diffusion model)
    [eval]
    episodes = 10
    [[swaps]]               # plug-and-play: a trained critic with another cell's diffusion model
    name = "dgid"
    guidance = {algo = "dql", mode = "joint"}
    diffusion = {algo = "idql", mode = "joint"}
    [cross]                 # section 5: guidance from one dataset guiding training on another
    algo = "dql"
    guidance_datasets = ["expert", "random"]   # made and pretrained on only, to guide the grid datasets
    [eta_sweep]             # Table 8: one guided cell at several guidance weights (cells joint-eta0.05, ...)
    algo = "dql"
    mode = "joint"
    etas = [0.05, 0.1, 1.0]

Adroit families (``pen``, ``door``, ``hammer``, ``relocate``, levels ``human``/``cloned``/``expert``)
cannot be made here: their dataset tasks take the user's import of D4RL's file
(:meth:`modhub.hub.Hub.imported_dataset`), and ``dataset_size`` must stay unset.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import threading
import time
import tomllib
import traceback
import uuid
import warnings
from collections.abc import Callable, Container, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Annotated, Any, Literal, get_args

from pydantic import AfterValidator, Field, ValidationError, model_validator

from modhub.algos.recipes import Mode, Writes, get_recipe, recipes
from modhub.compose.settings import native_settings
from modhub.config import FrozenConfig, canonical_digest, code_version
from modhub.errors import ConfigError, MissingDependency, ModhubError

#: locomotion, AntMaze and the Adroit hand tasks (whose data are imported: ``data make`` cannot make them)
Family = Literal["hopper", "halfcheetah", "walker2d", "antmaze", "pen", "door", "hammer", "relocate"]
#: locomotion levels (hopper, halfcheetah, walker2d), AntMaze's (``antmaze-umaze`` ... as D4RL names them), Adroit's
Level = Literal["random", "medium", "medium-replay", "expert", "medium-expert",
                "umaze", "umaze-diverse", "medium-play", "medium-diverse", "large-play", "large-diverse",
                "human", "cloned"]
LOCOMOTION_LEVELS: tuple[str, ...] = ("random", "medium", "medium-replay", "expert", "medium-expert")
TrainMode = Mode
Backend = Literal["local", "ray"]
TASK_KINDS: tuple[str, ...] = ("dataset", "members", "guidance", "diffusion", "eval")
SWEEPS_DIR = "sweeps"


def _recipe_of(kind: Literal["guidance", "diffusion"]) -> Any:
    """A validator: the name of a registered recipe of ``kind`` (the registry's error names the known ones)."""

    def check(name: str) -> str:
        try:
            get_recipe(name, kind)
        except ConfigError as exc:
            raise ValueError(str(exc)) from None
        return name

    return AfterValidator(check)


#: a registered diffusion recipe's name (dql, edp, idql, ...)
DiffAlgo = Annotated[str, _recipe_of("diffusion")]
#: a registered guidance recipe's name (td, iql, ...)
GuidanceAlgo = Annotated[str, _recipe_of("guidance")]


def gai_is_bc(algo: str) -> bool:
    """Whether ``algo``'s gai run would train its bc model (then a sweep's GAI cell reuses that model)."""
    return bool(getattr(get_recipe(algo, "diffusion").cls, "gai_is_bc", False))


def needs_guidance(algo: str, mode: str) -> bool:
    """Whether ``algo``'s ``mode`` starts from (or attaches) a pretrained guidance: its registry entry says."""
    return get_recipe(algo).needs(mode) is not None


def default_guidance_algo() -> dict[str, str]:
    """The guidance each diffusion recipe pairs with by default (its registry entry: the paper's stage 1 TD critic
    for DQL/EDP, IQL for IDQL)."""
    return {name: r.guidance for name, r in recipes("diffusion").items() if r.guidance is not None}


# ---------------------------------------------------------------------------------------------- config
class GuidanceSpec(FrozenConfig):
    """How every pretrained guidance of the sweep is trained (``Hub.train_guidance``)."""

    steps: int = Field(ge=1)
    batch_size: int = Field(256, ge=1)
    hidden: int | None = Field(None, ge=1)
    conventions: Literal["original", "cleandiffuser"] = "original"
    algo: dict[DiffAlgo, GuidanceAlgo] = Field(default_factory=default_guidance_algo,
                                               description="guidance recipe per diffusion algorithm")


class TrainSpec(FrozenConfig):
    """How every diffusion model of the sweep is trained (``Hub.train_diffusion``)."""

    steps: int = Field(ge=1)
    batch_size: int | None = Field(256, ge=1, description="None: each recipe's published batch (IDQL 512)")
    hidden: int | None = Field(None, ge=1)
    diffusion_steps: int | None = Field(None, ge=1)
    conventions: Literal["original", "cleandiffuser"] = "original"
    warmup: int = Field(0, ge=0, description="η warm-up steps (DQL/EDP guided modes only)")
    eta: float | None = Field(None, ge=0.0, description="guidance weight η of every guided cell (None: each "
                                                        "recipe's published value)")
    eval_every: int | None = Field(None, ge=1, description="learning-curve period (None: no curve)")
    eval_episodes: int = Field(5, ge=1)
    eval_envs: int = Field(5, ge=1)
    ckpt_every: int | None = Field(None, ge=1, description="checkpoint period (None: the training default)")
    overrides: dict[str, Any] = Field(default_factory=dict,
                                      description="recipe config keys, dotted (actor.ema.decay), for every algo")
    precision: Literal["fp32", "bf16"] = Field("fp32", description="bf16: CPU bf16 autocast, fp32 master weights")


class EvalSpec(FrozenConfig):
    """The final evaluation of every cell (``Hub.evaluate``: stored, never rolled out twice)."""

    episodes: int = Field(10, ge=1)
    num_envs: int = Field(5, ge=1)
    seed: int = Field(0, ge=0)


class CellRef(FrozenConfig):
    """Which trained part a swap takes: a grid cell's diffusion model or critic, or a pretrained guidance."""

    algo: str
    mode: TrainMode | None = Field(None, description="the grid cell (algo, mode); None: the pretrained guidance")

    @model_validator(mode="after")
    def _known(self) -> CellRef:
        kind: Writes = "guidance" if self.mode is None else "diffusion"
        try:
            get_recipe(self.algo, kind)
        except ConfigError as exc:
            what = "a pretrained guidance is named by its recipe" if self.mode is None else "a grid cell's algo"
            raise ValueError(f"{what}: {exc}") from None
        return self


class SwapSpec(FrozenConfig):
    """A plug-and-play pair evaluated without training: one cell's critic guiding another cell's diffusion model.

    ``settings`` are :class:`modhub.compose.ComposeSettings`; when omitted the diffusion model's own
    stored inference rule is used with the swapped-in critic (candidates, selection, temperature).
    """

    name: str = Field(pattern=r"^[a-z][a-z0-9_-]{0,31}$")
    guidance: CellRef
    diffusion: CellRef
    settings: dict[str, Any] | None = None

    @model_validator(mode="after")
    def _diffusion_is_cell(self) -> SwapSpec:
        if self.diffusion.mode is None:
            raise ValueError(f"swap {self.name}: the diffusion side must be a grid cell (algo and mode)")
        if self.guidance.mode is not None and self.guidance.mode in ("bc",):
            raise ValueError(f"swap {self.name}: a bc cell trains no critic to take")
        return self


class CrossSpec(FrozenConfig):
    """Section 5: a guidance pretrained on one dataset guiding training on another of the same environment.

    Every ordered pair of the sweep's datasets (or ``pairs``, ``[guidance_level, diffusion_level]``)
    becomes a cell; the training is forced past a FAIL alignment verdict, which is recorded.
    ``guidance_datasets`` are levels made only to pretrain guidance on (no grid cells: the paper's
    section 5 borrows expert and random critics without training diffusion there); each of them
    guides every grid dataset unless ``pairs`` says otherwise.
    """

    algo: DiffAlgo = "dql"
    mode: Literal["gfdt", "unfreeze"] = "gfdt"
    pairs: list[tuple[str, str]] | None = None
    guidance_datasets: list[Level] = Field(default_factory=list)


class ExtraGuided(FrozenConfig):
    """A guided cell trained with another guidance recipe than ``guidance.algo``'s (e.g. DQL GFDT with IQL guidance).

    Its cell's mode reads ``<mode>-<guidance>`` (``gfdt-iql``) in tables; the diffusion task is the
    ordinary ``mode`` run with that guidance.
    """

    algo: DiffAlgo
    mode: Literal["gfdt", "unfreeze", "gai"] = "gfdt"
    guidance: GuidanceAlgo

    @property
    def label(self) -> str:
        return f"{self.mode}-{self.guidance}"


class EtaSweep(FrozenConfig):
    """The paper's Table 8: one guided cell trained at several guidance weights η (DQL joint on expert Adroit).

    Each η is a cell whose mode reads ``<mode>-eta<η>`` (``joint-eta0.05``) in tables; the diffusion
    task is the ordinary ``mode`` run with ``eta`` set (recorded in its config). The η = 0 row of the
    paper is "BC": train the algorithm's ``bc`` mode beside it (a joint run at η = 0 would still rank
    its samples with the critic it learned, which is not behaviour cloning).
    """

    algo: DiffAlgo = "dql"
    mode: Literal["joint", "gfdt", "unfreeze"] = "joint"
    etas: list[Annotated[float, Field(ge=0.0)]] = Field(min_length=1)

    @model_validator(mode="after")
    def _has_eta(self) -> EtaSweep:
        if "eta" not in get_recipe(self.algo).config.model_fields:
            raise ValueError(f"eta_sweep: {self.algo} has no guidance weight eta to sweep")
        if len(set(self.etas)) != len(self.etas):
            raise ValueError(f"eta_sweep lists an eta twice: {self.etas}")
        return self

    def label(self, eta: float) -> str:
        return f"{self.mode}-eta{eta:g}"


class SweepConfig(FrozenConfig):
    """A sweep: envs × datasets × algos × modes × seeds, plus swaps and cross-dataset cells."""

    name: str = Field(pattern=r"^[a-z0-9][a-z0-9._-]{0,63}$")
    envs: list[Family] = Field(min_length=1)
    datasets: list[Level] = Field(min_length=1)
    dataset_size: int | None = Field(None, ge=1, description="transitions (None: D4RL's size)")
    dataset_seed: int = Field(0, ge=0)
    seeds: list[int] = Field(min_length=1)
    algos: dict[DiffAlgo, list[TrainMode]] = Field(min_length=1,
                                                   description="diffusion algorithm -> modes to train")
    guidance: GuidanceSpec
    train: TrainSpec
    eval: EvalSpec = Field(default_factory=EvalSpec)
    swaps: list[SwapSpec] = Field(default_factory=list)
    cross: CrossSpec | None = None
    members: bool = Field(False, description="train the cells that differ only in seed as one stacked members run "
                                             "(one task, one process; issue 12): pretrained guidance and every "
                                             "diffusion cell; in a guided cell (gfdt, unfreeze, gai, cross) each "
                                             "member is guided by its own seed's guidance")
    extra_guided: list[ExtraGuided] = Field(default_factory=list,
                                            description="guided cells with another guidance recipe")
    eta_sweep: EtaSweep | None = Field(None, description="one guided cell at several guidance weights (Table 8)")
    dataset_order: list[str] | None = Field(
        None, description="dataset names (env-level) kept from envs × datasets, in the order their cells run: "
                          "each dataset's cells (and what they need) are scheduled before the next one's; "
                          "None keeps every pair, tasks grouped by kind")
    only_on: dict[str, list[str]] = Field(
        default_factory=dict, description="cells trained only on these datasets, keyed by algo (idql), "
                                          "algo/mode (dql/unfreeze), algo/<mode>-<guidance> or a swap's name")

    def kept(self, env: str, level: str) -> bool:
        """Whether the dataset ``env-level`` is in the sweep (``dataset_order`` restricts the product)."""
        return self.dataset_order is None or _dataset_name(env, level) in self.dataset_order

    def on(self, dataset: str, *keys: str) -> bool:
        """Whether a cell named by any of ``keys`` (algo, algo/mode, swap) is trained on ``dataset``."""
        return all(dataset in self.only_on[k] for k in keys if k in self.only_on)

    @model_validator(mode="before")
    @classmethod
    def _modes_key(cls, data: Any) -> Any:
        """``algos = ["dql", "edp"]`` with ``modes = [...]`` is the plain product form (modes default: joint)."""
        if isinstance(data, dict) and isinstance(data.get("algos"), list | tuple) and "modes" not in data:
            data = {**data, "modes": ["joint"]}
        if isinstance(data, dict) and "modes" in data:
            data = dict(data)
            modes = data.pop("modes")
            algos = data.get("algos")
            if isinstance(algos, list | tuple):
                data["algos"] = {a: list(modes) for a in algos}
            else:
                raise ValueError("'modes' goes with a list of algos (algos = [\"dql\"]); with an algos table give "
                                 "each algorithm its own modes")
        return data

    @model_validator(mode="after")
    def _consistent(self) -> SweepConfig:
        from modhub.data.domains import adroit_task

        for name, values in (("envs", self.envs), ("datasets", self.datasets), ("seeds", self.seeds)):
            if len(set(values)) != len(values):
                raise ValueError(f"{name} lists a value twice: {values}")
        for algo, modes in self.algos.items():
            if not modes:
                raise ValueError(f"algos.{algo} lists no modes")
            if len(set(modes)) != len(modes):
                raise ValueError(f"algos.{algo} lists a mode twice: {modes}")
            for m in modes:
                try:
                    get_recipe(algo).check_mode(m)
                except ConfigError as exc:
                    raise ValueError(str(exc)) from None
            if algo not in self.guidance.algo and any(needs_guidance(algo, m) for m in modes):
                raise ValueError(f"guidance.algo has no recipe for {algo}, which modes {modes} need")
        names = [s.name for s in self.swaps]
        if len(set(names)) != len(names):
            raise ValueError(f"two swaps share a name: {names}")
        for s in self.swaps:
            for side in (s.guidance, s.diffusion):
                if side.mode is not None and side.mode not in self.algos.get(side.algo, []):
                    raise ValueError(f"swap {s.name} takes the cell {side.algo}/{side.mode}, which the grid does not "
                                     f"train (algos.{side.algo} = {self.algos.get(side.algo)})")
            if s.guidance.mode is not None and s.guidance.mode not in ("joint", "unfreeze"):
                raise ValueError(f"swap {s.name}: cell {s.guidance.algo}/{s.guidance.mode} trains no critic of its "
                                 "own (joint and unfreeze do); name a pretrained guidance with {algo = \"td\"}")
        names = [_dataset_name(e, lv) for e in self.envs for lv in self.datasets]
        if self.dataset_order is not None:
            unknown = [d for d in self.dataset_order if d not in names]
            if unknown or len(set(self.dataset_order)) != len(self.dataset_order) or not self.dataset_order:
                raise ValueError(f"dataset_order {self.dataset_order} must list distinct datasets of envs × datasets "
                                 f"({names}); unknown: {unknown}")
        levels = [*self.datasets, *(self.cross.guidance_datasets if self.cross else [])]
        made = [_dataset_name(e, lv) for e in self.envs for lv in levels if self.kept(e, lv) or lv not in self.datasets]
        imported = [n for n in made if adroit_task(n) is not None]
        if imported and self.dataset_size is not None:
            raise ValueError(f"{', '.join(imported)} are imported, not made: dataset_size {self.dataset_size} cannot "
                             "apply to them (leave it unset)")
        wrong = [n for n in made if not _known_dataset(n)]
        if wrong:
            raise ValueError(f"{', '.join(wrong)}: no such dataset (locomotion levels: {', '.join(LOCOMOTION_LEVELS)}; "
                             "AntMaze: antmaze-umaze, -umaze-diverse, -medium-play, -medium-diverse, -large-play, "
                             "-large-diverse; Adroit, imported: pen, door, hammer, relocate at human, cloned, expert); "
                             "restrict the product with dataset_order")
        keys = {*self.algos, *(f"{a}/{m}" for a, ms in self.algos.items() for m in ms), *names,
                *(s.name for s in self.swaps), *(f"{x.algo}/{x.label}" for x in self.extra_guided),
                *(x.algo for x in self.extra_guided), *([self.eta_sweep.algo] if self.eta_sweep else [])}
        for key, where in self.only_on.items():
            if key not in keys:
                raise ValueError(f"only_on names {key!r}, which is no algo, algo/mode or swap of this sweep")
            if not set(where) <= set(names):
                raise ValueError(f"only_on.{key} names datasets {sorted(set(where) - set(names))} the sweep lacks")
        w = self.eta_sweep
        if w is not None and needs_guidance(w.algo, w.mode) and w.algo not in self.guidance.algo:
            raise ValueError(f"guidance.algo has no recipe for {w.algo}, which eta_sweep's mode {w.mode} needs")
        for x in self.extra_guided:
            if x.guidance == self.guidance.algo.get(x.algo) and x.mode in self.algos.get(x.algo, []):
                raise ValueError(f"extra_guided {x.algo}/{x.mode} with {x.guidance} is the grid's own cell")
        if self.cross is not None:
            if len(self.datasets) < 2 and not self.cross.pairs and not self.cross.guidance_datasets:
                raise ValueError("cross-dataset cells need at least two datasets (or cross.guidance_datasets)")
            extra = self.cross.guidance_datasets
            if len(set(extra)) != len(extra) or set(extra) & set(self.datasets):
                raise ValueError(f"cross.guidance_datasets {extra} repeats a level or one of datasets "
                                 f"{self.datasets} (those guide each other already)")
            for g, d in self.cross.pairs or []:
                if g not in [*self.datasets, *extra] or d not in self.datasets:
                    raise ValueError(f"cross pair ({g}, {d}) names a dataset the sweep does not make "
                                     f"(guidance from {[*self.datasets, *extra]}, diffusion on {self.datasets})")
                if g == d:
                    raise ValueError(f"cross pair ({g}, {d}) is in-distribution; name two different datasets")
            if self.cross.algo not in self.guidance.algo:
                raise ValueError(f"guidance.algo has no recipe for cross.algo {self.cross.algo}")
        return self


def load_config(path: str | os.PathLike[str]) -> SweepConfig:
    """Read a TOML (``.toml``) or JSON file into a validated :class:`SweepConfig`; errors name the field."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise ConfigError(f"cannot read sweep config {p}: {exc.strerror or exc}") from None
    try:
        data = tomllib.loads(raw.decode("utf-8")) if p.suffix.lower() != ".json" else json.loads(raw)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{p} is not valid {'JSON' if p.suffix.lower() == '.json' else 'TOML'}: {exc}") from None
    return parse_config(data, source=str(p))


def parse_config(data: Any, *, source: str = "sweep config") -> SweepConfig:
    """Validate a mapping; every problem is listed as ``field.path: message``."""
    try:
        return SweepConfig.model_validate(data)
    except ValidationError as exc:
        lines = [f"{'.'.join(str(x) for x in e['loc']) or '(top)'}: {e['msg']}" for e in exc.errors()]
        raise ConfigError(f"invalid {source}: " + "; ".join(lines)) from None


# ---------------------------------------------------------------------------------------------- tasks
@dataclass(frozen=True)
class Task:
    """One idempotent unit of work. ``key`` = sha256 of ``{kind, spec, deps}`` (deps by role -> task key)."""

    kind: str
    spec: Mapping[str, Any]
    deps: Mapping[str, str]
    label: str
    key: str = field(default="")

    @staticmethod
    def make(kind: str, spec: Mapping[str, Any], deps: Mapping[str, str], label: str) -> Task:
        key = canonical_digest({"kind": kind, "spec": dict(spec), "deps": dict(deps)})
        return Task(kind=kind, spec=dict(spec), deps=dict(deps), label=label, key=key)

    def to_json(self) -> dict[str, Any]:
        return {"key": self.key, "kind": self.kind, "spec": dict(self.spec), "deps": dict(self.deps),
                "label": self.label}

    def run_name(self, dataset_name: str) -> tuple[str, str]:
        """What a training task writes and the artifact name its run is kept under: ``(kind, name)``.

        The name carries the task key, so a run folder (``runs/<kind>-<name>-*``) belongs to one task;
        ``dataset_name`` is the name of the dataset the task trains on, as its dataset task registered it.
        """
        s, tag = self.spec, self.key[:8]
        if self.kind == "members":
            if s["of"] == "guidance":
                return "guidance", f"{dataset_name}-{s['algo']}-m-{tag}"
            return "diffusion", f"{dataset_name}-{s['algo']}-{s['mode']}-m-{tag}"
        if self.kind == "guidance":
            return "guidance", f"{dataset_name}-{s['algo']}-s{s['seed']}-{tag}"
        if self.kind == "diffusion":
            return "diffusion", f"{dataset_name}-{s['algo']}-{s['mode']}-s{s['seed']}-{tag}"
        raise ConfigError(f"a {self.kind} task trains nothing (training tasks: {', '.join(TRAIN_KINDS)})")

    def family(self) -> str:
        """The key without the step budget: tasks that differ only in ``steps`` share it (a longer run continues)."""
        return canonical_digest({"kind": self.kind, "spec": {k: v for k, v in self.spec.items() if k != "steps"},
                                 "deps": dict(self.deps)})


@dataclass(frozen=True)
class Cell:
    """One row of a result table: which grid point it is and the eval task that scores it."""

    kind: Literal["grid", "swap", "cross"]
    env: str
    dataset: str
    seed: int
    algo: str
    mode: str
    eval_key: str
    diffusion_key: str
    guidance_dataset: str | None = None
    swap: str | None = None
    #: the mode whose trained model this cell scores, when it trains none of its own (GAI on a recipe whose
    #: gai run is its bc run): the diffusion task is that mode's, so its curve and speed are not this cell's
    reuses: str | None = None


@dataclass
class Plan:
    """Every task (dependencies first) and every cell of a sweep."""

    config: SweepConfig
    tasks: dict[str, Task]
    cells: list[Cell]

    def count(self, kind: str) -> int:
        return sum(1 for t in self.tasks.values() if t.kind == kind)


def _dataset_name(env: str, level: str) -> str:
    return f"{env}-{level}"


def _known_dataset(name: str) -> bool:
    """Whether a sweep can get ``name``: ``data make`` knows it (a locomotion family at a locomotion level, an
    AntMaze task) or it is an Adroit task, whose data a user imports (:meth:`Hub.imported_dataset`)."""
    from modhub.data.domains import ADROIT_ENVS, ANTMAZE_TASKS, adroit_task

    env, _, level = name.partition("-")
    if env == "antmaze":
        return name in ANTMAZE_TASKS
    if env in ADROIT_ENVS:
        return adroit_task(name) is not None
    return level in LOCOMOTION_LEVELS


def plan(config: SweepConfig) -> Plan:
    """Resolve a config into tasks and cells. Deterministic: the same config gives the same keys."""
    tasks: dict[str, Task] = {}

    def add(t: Task) -> str:
        tasks.setdefault(t.key, t)
        return t.key

    g_spec, t_spec, e_spec = config.guidance, config.train, config.eval
    stack_seeds = config.members and len(config.seeds) > 1
    cells: list[Cell] = []
    for env in config.envs:
        levels = [lv for lv in config.datasets if config.kept(env, lv)]
        ds_keys: dict[str, str] = {
            lvl: add(Task.make("dataset", {"name": _dataset_name(env, lvl), "size": config.dataset_size,
                                           "seed": config.dataset_seed}, {}, _dataset_name(env, lvl)))
            for lvl in [*levels, *(config.cross.guidance_datasets if config.cross else [])]}

        def grouped(of: str, spec: Mapping[str, Any], deps: dict[str, str], label: str) -> dict[str, str]:
            """``deps`` plus the members task that trains every seed of ``spec`` at once (when the sweep groups)."""
            if not stack_seeds:
                return deps
            group = {"of": of, **{k: v for k, v in spec.items() if k != "seed"}, "seeds": list(config.seeds)}
            key = add(Task.make("members", group, deps, f"{label} s{','.join(map(str, config.seeds))}"))
            return {**deps, "members": key}

        def guidance_key(level: str, recipe: str, seed: int, _env: str = env,
                         _ds: Mapping[str, str] = ds_keys) -> str:
            spec = {"algo": recipe, "steps": g_spec.steps, "seed": seed, "batch_size": g_spec.batch_size,
                    "hidden": g_spec.hidden, "conventions": g_spec.conventions}
            label = f"{_dataset_name(_env, level)} {recipe}"
            return add(Task.make("guidance", spec, grouped("guidance", spec, {"dataset": _ds[level]}, label),
                                 f"{label} s{seed}"))

        def diffusion_key(level: str, algo: str, mode: str, seed: int, guidance_level: str | None = None,
                          recipe: str | None = None, eta: float | None = None, _env: str = env,
                          _ds: Mapping[str, str] = ds_keys) -> str:
            spec = {"algo": algo, "mode": mode, "seed": seed, **t_spec.model_dump(mode="json"),
                    "force": guidance_level is not None and guidance_level != level}
            if eta is not None:
                spec["eta"] = eta
            for later, default in (("overrides", {}), ("precision", "fp32"), ("eta", None)):  # added after release:
                if spec[later] == default:  # at their defaults they leave the keys what they were
                    del spec[later]
            deps = {"dataset": _ds[level]}
            what = f"{_dataset_name(_env, level)} {algo} {mode}{f' eta={eta:g}' if eta is not None else ''}"
            label = f"{what}{f' ({recipe} guidance)' if recipe else ''} s{seed}"
            if guidance_level is not None and guidance_level != level:
                label += f" (guidance from {guidance_level})"
                what += f" (guidance from {guidance_level})"
            if needs_guidance(algo, mode):
                g_level, g_recipe = guidance_level or level, recipe or config.guidance.algo[algo]
                deps["guidance"] = guidance_key(g_level, g_recipe, seed)
                if stack_seeds:  # the seeds as one members run, each member on its own seed's guidance
                    own = {f"guidance:{s}": guidance_key(g_level, g_recipe, s) for s in config.seeds}
                    members = grouped("diffusion", spec, {"dataset": _ds[level], **own},
                                      f"{what}{f' ({recipe} guidance)' if recipe else ''}")
                    deps["members"] = members["members"]
            else:
                deps = grouped("diffusion", spec, deps, what)
            return add(Task.make("diffusion", spec, deps, label))

        def eval_key(diff: str, label: str, guidance: tuple[str, str] | None = None,
                     settings: Mapping[str, Any] | None = None, rule: Literal["gai"] | None = None) -> str:
            spec: dict[str, Any] = {**e_spec.model_dump(mode="json"), "settings": dict(settings or {}) or None}
            if rule is not None:  # only when set: every other eval task keeps the key it had
                spec["rule"] = rule
            deps = {"diffusion": diff}
            if guidance is not None:
                deps["guidance"] = guidance[0]
                spec["guidance_output"] = guidance[1]
            return add(Task.make("eval", spec, deps, label))

        def gai_cell(level: str, algo: str, seed: int, mode_label: str, recipe: str | None = None,
                     _env: str = env) -> Cell:
            """GAI without a run of its own: this seed's bc model, its guidance, the recipe's gai rule."""
            d = diffusion_key(level, algo, "bc", seed)
            g = guidance_key(level, recipe or config.guidance.algo[algo], seed)
            name = _dataset_name(_env, level)
            e = eval_key(d, f"{name} {algo} {mode_label} s{seed}", (g, "ref"), rule="gai")
            return Cell("grid", _env, name, seed, algo, mode_label, e, d, reuses="bc")

        for level in levels:
            name = _dataset_name(env, level)
            for seed in config.seeds:
                for algo, modes in config.algos.items():
                    for mode in modes:
                        if not config.on(name, algo, f"{algo}/{mode}"):
                            continue
                        if mode == "gai" and gai_is_bc(algo):
                            cells.append(gai_cell(level, algo, seed, mode))
                            continue
                        d = diffusion_key(level, algo, mode, seed)
                        e = eval_key(d, f"{name} {algo} {mode} s{seed}")
                        cells.append(Cell("grid", env, name, seed, algo, mode, e, d))
                for x in config.extra_guided:
                    if not config.on(name, x.algo, f"{x.algo}/{x.label}"):
                        continue
                    if x.mode == "gai" and gai_is_bc(x.algo):
                        cells.append(gai_cell(level, x.algo, seed, x.label, recipe=x.guidance))
                        continue
                    d = diffusion_key(level, x.algo, x.mode, seed, recipe=x.guidance)
                    e = eval_key(d, f"{name} {x.algo} {x.label} s{seed}")
                    cells.append(Cell("grid", env, name, seed, x.algo, x.label, e, d))
                w = config.eta_sweep
                if w is not None and config.on(name, w.algo):
                    for eta in w.etas:
                        d = diffusion_key(level, w.algo, w.mode, seed, eta=eta)
                        e = eval_key(d, f"{name} {w.algo} {w.label(eta)} s{seed}")
                        cells.append(Cell("grid", env, name, seed, w.algo, w.label(eta), e, d))
                for s in config.swaps:
                    if not config.on(name, s.name):
                        continue
                    assert s.diffusion.mode is not None
                    d = diffusion_key(level, s.diffusion.algo, s.diffusion.mode, seed)
                    if s.guidance.mode is None:
                        src = (guidance_key(level, s.guidance.algo, seed), "ref")
                    else:
                        src = (diffusion_key(level, s.guidance.algo, s.guidance.mode, seed), "critic")
                    e = eval_key(d, f"{_dataset_name(env, level)} swap {s.name} s{seed}", src, s.settings)
                    cells.append(Cell("swap", env, _dataset_name(env, level), seed, s.diffusion.algo,
                                      s.diffusion.mode, e, d, swap=s.name))
        if config.cross is not None:
            c = config.cross
            pairs = c.pairs or [(g, d) for g in [*levels, *c.guidance_datasets] for d in levels if g != d]
            for g_level, d_level in pairs:
                for seed in config.seeds:
                    d = diffusion_key(d_level, c.algo, c.mode, seed, guidance_level=g_level)
                    e = eval_key(d, f"{_dataset_name(env, d_level)} {c.algo} {c.mode} s{seed} "
                                    f"(guidance from {g_level})")
                    cells.append(Cell("cross", env, _dataset_name(env, d_level), seed, c.algo, c.mode, e, d,
                                      guidance_dataset=_dataset_name(env, g_level)))
    seq: dict[str, Task] = {}

    def visit(key: str) -> None:  # dependencies first, each task once
        if key in seq:
            return
        for dep in tasks[key].deps.values():
            visit(dep)
        seq[key] = tasks[key]

    if config.dataset_order is None:
        # grouped by kind, each task after its dependencies (a guided members task needs per-seed guidance tasks)
        order = {k: i for i, k in enumerate(TASK_KINDS)}
        for key in sorted(tasks, key=lambda k: order[tasks[k].kind]):
            visit(key)
        return Plan(config=config, tasks=seq, cells=cells)
    # by dataset: every cell of the first dataset (grid, extra, swaps), then the next; cross cells last
    rank = {d: i for i, d in enumerate(config.dataset_order)}
    cells.sort(key=lambda c: (c.kind == "cross", rank[c.dataset]))
    for cell in cells:
        visit(cell.eval_key)
    for key in tasks:  # tasks no cell reaches (none in a valid plan), kept so nothing is dropped
        visit(key)
    return Plan(config=config, tasks=seq, cells=cells)


# ---------------------------------------------------------------------------------------------- records
def sweeps_dir(home: str | os.PathLike[str]) -> Path:
    return Path(home) / SWEEPS_DIR


def _record_path(home: str | os.PathLike[str], key: str) -> Path:
    return sweeps_dir(home) / "tasks" / f"{key}.json"


def read_record(home: str | os.PathLike[str], key: str) -> dict[str, Any] | None:
    """A finished task's record, or None (a damaged record counts as unfinished)."""
    path = _record_path(home, key)
    try:
        rec = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return rec if isinstance(rec, dict) and rec.get("key") == key and "result" in rec else None


def _write_record(home: str | os.PathLike[str], task: Task, result: Mapping[str, Any], started: float) -> None:
    path = _record_path(home, task.key)
    path.parent.mkdir(parents=True, exist_ok=True)
    rec = {**task.to_json(), "family": task.family(), "result": dict(result), "wall_s": time.time() - started,
           "finished_at": datetime.now(UTC).isoformat(), "code_version": code_version(), "pid": os.getpid()}
    tmp = path.with_name(f".{path.name}.{os.getpid()}-{uuid.uuid4().hex[:8]}.partial")
    tmp.write_text(json.dumps(rec, indent=1, sort_keys=True, default=str), encoding="utf-8")
    os.replace(tmp, path)


#: the task kinds that train (and keep their run folders for a longer budget to continue)
TRAIN_KINDS = ("members", "guidance", "diffusion")


def shorter_run(home: str | os.PathLike[str], task: Task) -> Path | None:
    """The kept run folder of the longest finished task of ``task``'s family with fewer steps, if any."""
    steps = task.spec.get("steps")
    if task.kind not in TRAIN_KINDS or not isinstance(steps, int):
        return None
    family, best = task.family(), None
    for path in (sweeps_dir(home) / "tasks").glob("*.json"):
        try:
            rec = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            continue
        if not isinstance(rec, dict) or rec.get("family") != family or rec.get("kind") != task.kind:
            continue
        folder, done = (rec.get("result") or {}).get("run_folder"), (rec.get("spec") or {}).get("steps")
        if isinstance(folder, str) and isinstance(done, int) and done < steps and Path(folder).is_dir() \
                and (best is None or done > best[0]):
            best = (done, Path(folder))
    return best[1] if best else None


def abandoned_run(home: str | os.PathLike[str], task: Task, dataset_name: str) -> Path | None:
    """A kept run folder of ``task``'s family at a smaller budget whose task never finished, if any.

    Why: a budget raised while a run is under way (the campaign's guidance budget went from 100k to
    the reference code's 200k with its TD critics at 71.5k) continues that run from its newest
    checkpoint instead of starting over. That task left the plan unfinished, so no record names its
    folder (:func:`shorter_run` finds only finished ones); the folder is found by its name instead:
    its task-key tag must be the key of ``task`` at the folder's own budget (``run.json``), so only
    the same task at another budget matches. The newest checkpoint wins.
    """
    from modhub.config import latest_step
    from modhub.hub.training import kept_runs
    from modhub.training.checkpoint import CHECKPOINTS
    from modhub.training.run import RUN_FILE

    steps = task.spec.get("steps")
    if task.kind not in TRAIN_KINDS or not isinstance(steps, int):
        return None
    kind, name = task.run_name(dataset_name)
    stem = name[: -len(task.key[:8])]  # a training task's name ends with its key's tag
    best: tuple[int, Path] | None = None
    for folder in kept_runs(home, kind, f"{stem}*"):
        tag = folder.name[len(f"{kind}-{stem}"):].split("-", 1)[0]
        try:
            budget = json.loads((folder / RUN_FILE).read_text(encoding="utf-8"))["run"]["options"]["steps"]
        except (OSError, ValueError, KeyError, TypeError):
            continue
        if not isinstance(budget, int) or budget >= steps or \
                Task.make(task.kind, {**task.spec, "steps": budget}, task.deps, task.label).key[:8] != tag:
            continue
        step = latest_step(folder / "checkpoints", CHECKPOINTS)
        if step is not None and (best is None or step > best[0]):
            best = (step, folder)
    return best[1] if best else None


def _continuation(hub: Any, task: Task, dataset_name: str) -> tuple[Path | None, Path | None]:
    """Where ``task`` starts from (a finished shorter run, else an abandoned one) and the abandoned one, if taken."""
    finished = shorter_run(hub.home, task)
    if finished is not None:
        return finished, None
    abandoned = abandoned_run(hub.home, task, dataset_name)
    return abandoned, abandoned


def _drop_abandoned(folder: Path | None) -> None:
    """Remove an abandoned run once the task that continued it has finished: its state lives on in that run."""
    if folder is not None:
        shutil.rmtree(folder, ignore_errors=True)


def _kept_folder(hub: Any, writes: str, name: str) -> str | None:
    """The run folder a training call named ``name`` kept (one per name: sweep names carry the task key)."""
    found = hub.kept_runs(writes, name)
    return str(found[0]) if len(found) == 1 else None


def refs_of(result: Mapping[str, Any]) -> list[str]:
    """The artifact refs a task's result names: the ones that must still resolve for the task to count as done."""
    refs = [v for k, v in result.items() if k in ("ref", "critic") and isinstance(v, str)]
    return refs + [v for v in result.get("refs", ()) if isinstance(v, str)]  # a members task names every member


def finished(hub: Any, key: str) -> dict[str, Any] | None:
    """The record of ``key`` when the task is done *and* every artifact it names still resolves (same sha256)."""
    rec = read_record(hub.home, key)
    if rec is None:
        return None
    for ref in refs_of(rec["result"]):
        try:
            hub.resolve(ref)
        except ModhubError:
            return None
    return rec


# ---------------------------------------------------------------------------------------------- running one task
def _alignment(report: Any) -> dict[str, Any]:
    """A compatibility report in the form tables need: verdict and every check's value."""
    return {"verdict": report.verdict.value, "summary": report.summary(),
            "checks": {c.name: {"status": c.status.value, "value": c.value} for c in report.checks}}


def _run_dataset(hub: Any, task: Task, deps: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    from modhub.data.domains import adroit_task

    s = task.spec
    if adroit_task(s["name"]) is not None:  # cannot be made here: the user's import of D4RL's file
        v = hub.imported_dataset(s["name"])
        return {"ref": v.pinned_ref, "name": v.name}
    made = hub.made_dataset(s["name"], size=s["size"], seed=s["seed"])  # registered by `data make` already
    v = made or hub.make_dataset(s["name"], size=s["size"], seed=s["seed"])
    return {"ref": v.pinned_ref, "name": v.name, "reused": made is not None}


def _member_result(task: Task, deps: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """A grouped task's result: its seed's entry in the members task's record."""
    found = deps["members"]["members"].get(str(task.spec["seed"]))
    if found is None:
        raise ConfigError(f"{task.label}: the members run stored nothing for seed {task.spec['seed']} "
                          "(that member diverged; see the run's metrics.json)")
    return dict(found)


def _run_members(hub: Any, task: Task, deps: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """Every seed of one guidance or diffusion task as one stacked members run; results by seed."""
    s = dict(task.spec)
    of, seeds = s.pop("of"), s.pop("seeds")
    ds = deps["dataset"]
    results: dict[str, dict[str, Any]] = {}
    source, abandoned = _continuation(hub, task, ds["name"])
    keep = {"keep_run": True, "continue_from": source}
    _, name = task.run_name(ds["name"])
    if of == "guidance":
        versions = hub.train_guidance_members(ds["ref"], algo=s["algo"], steps=s["steps"], seeds=seeds, name=name,
                                              batch_size=s["batch_size"], hidden=s["hidden"],
                                              conventions=s["conventions"], **keep)
        for v in versions:
            results[str(v.manifest.seed)] = {"ref": v.pinned_ref, "dataset": ds["ref"],
                                             "metrics": dict(v.manifest.metrics)}
    else:
        # a guided cell: each member on its own seed's guidance, each pairing checked as a single task checks it
        guides = [deps[f"guidance:{seed}"] for seed in seeds] if f"guidance:{seeds[0]}" in deps else []
        checks = [_alignment(hub.check_training_alignment(g["ref"], ds["ref"])) for g in guides]
        out = hub.train_diffusion(ds["ref"], algo=s["algo"], mode=s["mode"], steps=s["steps"], seeds=seeds,
                                  name=name, guidance_ref=[g["ref"] for g in guides] or None,
                                  force=s.get("force", False), **keep, **_diffusion_options(s))
        by_seed: dict[int, list[Any]] = {}
        for v in out:
            by_seed.setdefault(int(v.manifest.seed), []).append(v)
        for seed, versions in by_seed.items():
            i = list(seeds).index(seed)
            results[str(seed)] = _diffusion_result(versions, ds, guides[i] if guides else None,
                                                   checks[i] if checks else None)
    refs = [r["ref"] for r in results.values()] + [r["critic"] for r in results.values() if r.get("critic")]
    _drop_abandoned(abandoned)
    return {"members": results, "refs": refs, "run_folder": _kept_folder(hub, of, name)}


def _run_guidance(hub: Any, task: Task, deps: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    if "members" in deps:
        return _member_result(task, deps)
    s = task.spec
    ds = deps["dataset"]
    _, name = task.run_name(ds["name"])
    source, abandoned = _continuation(hub, task, ds["name"])
    v = hub.train_guidance(ds["ref"], algo=s["algo"], steps=s["steps"], seed=s["seed"], name=name,
                           batch_size=s["batch_size"], hidden=s["hidden"], conventions=s["conventions"],
                           keep_run=True, continue_from=source)
    _drop_abandoned(abandoned)
    return {"ref": v.pinned_ref, "dataset": ds["ref"], "metrics": dict(v.manifest.metrics),
            "run_folder": _kept_folder(hub, "guidance", name)}


def _diffusion_options(s: Mapping[str, Any]) -> dict[str, Any]:
    """``Hub.train_diffusion`` keyword options of a diffusion task's spec."""
    options: dict[str, Any] = {"batch_size": s["batch_size"], "hidden": s["hidden"],
                               "diffusion_steps": s["diffusion_steps"], "conventions": s["conventions"],
                               "warmup_steps": s["warmup"]}
    if s["eval_every"] is not None:
        options.update(eval_every=s["eval_every"], eval_episodes=s["eval_episodes"], eval_envs=s["eval_envs"])
    if s["ckpt_every"] is not None:
        options["ckpt_every"] = s["ckpt_every"]
    if s.get("overrides"):
        options["overrides"] = s["overrides"]
    if s.get("eta") is not None:
        options["eta"] = s["eta"]
    options["precision"] = s.get("precision", "fp32")
    return options


def _diffusion_result(out: Sequence[Any], ds: Mapping[str, Any], guidance: Mapping[str, Any] | None,
                      alignment: dict[str, Any] | None) -> dict[str, Any]:
    """A diffusion task's record from its pushed versions (diffusion first, then a critic it trained)."""
    diffusion = out[0]
    details = diffusion.manifest.details
    evals = details.get("evals") or {}
    return {"ref": diffusion.pinned_ref, "critic": out[1].pinned_ref if len(out) > 1 else None,
            "dataset": ds["ref"], "guidance": guidance["ref"] if guidance else None, "alignment": alignment,
            "evals": list(evals.get("points") or []), "metrics": dict(diffusion.manifest.metrics),
            "inference": details.get("inference")}


def _run_diffusion(hub: Any, task: Task, deps: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    if "members" in deps:
        return _member_result(task, deps)
    s = task.spec
    ds = deps["dataset"]
    guidance = deps.get("guidance")
    options = _diffusion_options(s)
    alignment = None
    if guidance is not None:
        alignment = _alignment(hub.check_training_alignment(guidance["ref"], ds["ref"]))
    _, name = task.run_name(ds["name"])
    source, abandoned = _continuation(hub, task, ds["name"])
    out = hub.train_diffusion(ds["ref"], algo=s["algo"], mode=s["mode"], steps=s["steps"], seed=s["seed"],
                              guidance_ref=guidance["ref"] if guidance else None, force=s["force"], name=name,
                              keep_run=True, continue_from=source, **options)
    _drop_abandoned(abandoned)
    return {**_diffusion_result(out, ds, guidance, alignment), "run_folder": _kept_folder(hub, "diffusion", name)}


def _run_eval(hub: Any, task: Task, deps: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    from modhub.compose.policy import ComposeSettings

    s = task.spec
    diff = deps["diffusion"]
    target: str | tuple[str, str] = diff["ref"]
    settings = None
    alignment = None
    g_ref: str | None = None
    if "guidance" in deps:
        g_ref = deps["guidance"][s["guidance_output"]]
        if not g_ref:
            raise ConfigError(f"{task.label}: the guidance task produced no {s['guidance_output']!r}")
        if s.get("rule") == "gai":  # a bc model's own rule, composed with a guidance, is its recipe's gai rule
            settings = hub.native_settings(diff["ref"])
    elif diff.get("critic") and diff.get("guidance"):
        # unfreeze: the model is guided_by both the pretrained guidance and the critic it kept training;
        # its own rule uses the critic as trained, so name that one explicitly
        g_ref = diff["critic"]
    if g_ref is not None:
        if settings is None:
            settings = ComposeSettings.model_validate(s["settings"] or native_settings(diff.get("inference")))
        target = (g_ref, diff["ref"])
        alignment = _alignment(hub.compat(g_ref, diff["ref"], settings=settings))
    rec = hub.evaluate(target, episodes=s["episodes"], seed=s["seed"], num_envs=s["num_envs"], settings=settings,
                       force=True)
    return {"score": rec.normalized_score, "std": rec.normalized_std,
            "ci95": list(rec.normalized_ci95) if rec.normalized_ci95 else None, "return_mean": rec.return_mean,
            "return_std": rec.return_std, "episodes": rec.episodes, "eval_key": rec.eval_key, "target": rec.target,
            "diffusion": diff["ref"], "guidance": rec.guidance_ref, "alignment": alignment,
            "settings": settings.model_dump(mode="json") if settings is not None else None}


RUNNERS: dict[str, Callable[[Any, Task, Mapping[str, Mapping[str, Any]]], dict[str, Any]]] = {
    "dataset": _run_dataset, "members": _run_members, "guidance": _run_guidance, "diffusion": _run_diffusion,
    "eval": _run_eval}


def execute_task(home: str, db_url: str | None, task_json: Mapping[str, Any],
                 dep_results: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """Run one task in this process and write its record; the function every backend calls.

    Opens its own hub (a worker shares nothing with the scheduler but the home and the database),
    and answers from the record when another worker finished the same task meanwhile.
    """
    from modhub.config import set_threads
    from modhub.hub import Hub

    set_threads(None)  # MODHUB_THREADS (default 1): small networks on a shared CPU
    task = Task(**task_json)
    with Hub(home=home, db_url=db_url) as hub:
        done = finished(hub, task.key)
        if done is not None:
            return dict(done["result"])
        started = time.time()
        result = RUNNERS[task.kind](hub, task, dep_results)
        _write_record(home, task, result, started)
    return result


# ---------------------------------------------------------------------------------------------- backends
class _Inline:
    """``--workers 1``: run tasks one by one in this process (no pool to start; what tests use)."""

    def __init__(self) -> None:
        self._done: dict[int, tuple[str, Any]] = {}
        self._next = 0

    def submit(self, task: Task, deps: Mapping[str, Mapping[str, Any]], home: str, db_url: str | None) -> Any:
        self._next += 1
        self._done[self._next] = _pool_call(home, db_url, task.to_json(), deps)
        return self._next

    def wait(self, handles: Sequence[Any]) -> list[tuple[Any, tuple[str, Any]]]:
        return [(h, self._done.pop(h)) for h in handles]

    def close(self) -> None:
        pass


def _worker_init() -> None:
    os.environ.setdefault("MODHUB_THREADS", "1")
    os.environ.setdefault("OMP_NUM_THREADS", "1")


def _describe(exc: BaseException) -> str:
    tb = traceback.extract_tb(exc.__traceback__)
    where = f" ({tb[-1].filename.rsplit('/', 1)[-1]}:{tb[-1].lineno})" if tb else ""
    return f"{type(exc).__name__}: {exc}{where}"


def _pool_call(home: str, db_url: str | None, task_json: Mapping[str, Any],
               deps: Mapping[str, Mapping[str, Any]]) -> tuple[str, Any]:
    try:
        return "ok", execute_task(home, db_url, task_json, deps)
    except Exception as exc:  # crosses a process boundary as text
        return "error", _describe(exc)


class _Pool:
    """``--workers N``: spawned processes (fork would copy torch's thread pools and open connections)."""

    def __init__(self, workers: int) -> None:
        from concurrent.futures import ProcessPoolExecutor
        from multiprocessing import get_context

        self.pool = ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn"), initializer=_worker_init)

    def submit(self, task: Task, deps: Mapping[str, Mapping[str, Any]], home: str, db_url: str | None) -> Any:
        return self.pool.submit(_pool_call, home, db_url, task.to_json(), deps)

    def wait(self, handles: Sequence[Any]) -> list[tuple[Any, tuple[str, Any]]]:
        from concurrent.futures import FIRST_COMPLETED
        from concurrent.futures import wait as cf_wait

        done, _ = cf_wait(handles, return_when=FIRST_COMPLETED)
        out = []
        for h in done:
            try:
                out.append((h, h.result()))
            except Exception as exc:  # a worker died (killed, out of memory)
                out.append((h, ("error", _describe(exc))))
        return out

    def close(self) -> None:
        self.pool.shutdown(wait=True, cancel_futures=True)


class _Ray:
    """``--backend ray``: the same task function as Ray tasks of one CPU each; Ray only schedules."""

    def __init__(self, workers: int, address: str | None) -> None:
        try:
            import ray
        except ImportError as exc:
            raise MissingDependency(f"--backend ray needs Ray ({exc}): pip install 'modhub[ray]'") from None
        self.ray = ray
        env = {"env_vars": {"MODHUB_THREADS": os.environ.get("MODHUB_THREADS", "1"), "OMP_NUM_THREADS": "1"}}
        # ray.init installs its own SIGTERM handler in this (driver) process and shutdown leaves it there;
        # the caller's handler comes back at close, so a sweep run inside a program does not change how it stops
        self._sigterm = signal.getsignal(signal.SIGTERM) if threading.current_thread() is threading.main_thread() \
            else None
        if not ray.is_initialized():
            if address:
                ray.init(address=address, runtime_env=env, log_to_driver=False)
            else:
                ray.init(num_cpus=workers, runtime_env=env, include_dashboard=False, log_to_driver=False)
            self._owns = True
        else:
            self._owns = False
        self.remote = ray.remote(num_cpus=1, max_retries=0)(_pool_call)

    def submit(self, task: Task, deps: Mapping[str, Mapping[str, Any]], home: str, db_url: str | None) -> Any:
        return self.remote.remote(home, db_url, task.to_json(), dict(deps))

    def wait(self, handles: Sequence[Any]) -> list[tuple[Any, tuple[str, Any]]]:
        done, _ = self.ray.wait(list(handles), num_returns=1)
        out = []
        for h in done:
            try:
                out.append((h, self.ray.get(h)))
            except Exception as exc:  # a worker died or the node was lost
                out.append((h, ("error", _describe(exc))))
        return out

    def close(self) -> None:
        if self._owns:
            self.ray.shutdown()
        if self._sigterm is not None and signal.getsignal(signal.SIGTERM) is not self._sigterm:
            signal.signal(signal.SIGTERM, self._sigterm)


def check_cluster_storage(backend: str, address: str | None, db_url: str, home: Path) -> list[str]:
    """Refuse SQLite on a Ray cluster; return warnings for what cannot be checked from here.

    SQLite (WAL) must be on one machine's local disk, so workers on other nodes would each see a
    different (or a corrupted) registry; PostgreSQL is one database for all, and the blob store
    under ``MODHUB_HOME`` must then be one filesystem that every node mounts at the same path.
    """
    if backend != "ray" or not address or address == "local":
        return []
    if db_url.startswith("sqlite"):
        raise ConfigError(f"--backend ray --address {address}: the registry is SQLite ({db_url}), which only works "
                          "on one machine's local disk; set MODHUB_DB_URL=postgresql://... (one database for every "
                          "node) and put MODHUB_HOME on a filesystem every node mounts (the blob store), or run "
                          "without --address (a local Ray instance)")
    from modhub.registry.db import NETWORK_FILESYSTEMS, filesystem_type

    kind = filesystem_type(home)
    if kind is not None and kind not in NETWORK_FILESYSTEMS:
        return [f"Ray cluster: MODHUB_HOME {home} is on a {kind} filesystem, which looks local to this machine; "
                "every node must see the blob store at the same path (a shared mount), or its tasks will fail "
                "to find their inputs"]
    return [f"Ray cluster: every node must see the blob store at the same path, {home} (MODHUB_HOME); "
            "modhub cannot check that from the driver"]


# ---------------------------------------------------------------------------------------------- the scheduler
@dataclass
class SweepReport:
    """What a run did: tasks skipped (already finished), run, failed, and blocked behind a failure."""

    name: str
    planned: int
    skipped: int = 0
    ran: dict[str, int] = field(default_factory=lambda: dict.fromkeys(
        (k for k in TASK_KINDS if k != "members"), 0))  # a members task is counted once one has run
    failed: dict[str, str] = field(default_factory=dict)
    blocked: list[str] = field(default_factory=list)
    results: dict[str, dict[str, Any]] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    wall_s: float = 0.0

    @property
    def ok(self) -> bool:
        return not self.failed and not self.blocked

    def to_json(self) -> dict[str, Any]:
        return {"name": self.name, "planned": self.planned, "skipped": self.skipped, "ran": self.ran,
                "failed": self.failed, "blocked": self.blocked, "warnings": self.warnings, "wall_s": self.wall_s,
                "ok": self.ok}

    def summary(self) -> str:
        ran = ", ".join(f"{k} {v}" for k, v in self.ran.items() if v) or "nothing"
        out = f"sweep {self.name}: {self.planned} tasks, {self.skipped} already done, ran {ran} in {self.wall_s:.0f} s"
        if self.failed:
            out += f"; {len(self.failed)} failed, {len(self.blocked)} blocked behind them (rerun to resume)"
        return out


def quick(task: Task) -> bool:
    """A task that takes seconds or minutes: an evaluation, or a seed's result read off its finished members run."""
    return task.kind == "eval" or "members" in task.deps


def ready_order(p: Plan, pending: Sequence[str], done: Container[str]) -> list[str]:
    """The pending tasks whose dependencies are all done, quick ones first, each group in plan order.

    Why: the plan's order runs a dataset's cells seed by seed, so seed 1's evaluation of a finished cell would
    wait behind every training task of seed 0 (hours each); scored first, a cell's row is in the tables as
    soon as its training ends, and a worker is never held long by them.
    """
    ready = [k for k in pending if all(d in done for d in p.tasks[k].deps.values())]
    return [k for k in ready if quick(p.tasks[k])] + [k for k in ready if not quick(p.tasks[k])]


def run_sweep(config: SweepConfig | Plan, *, home: str | os.PathLike[str] | None = None, db_url: str | None = None,
              workers: int = 1, backend: Backend = "local", address: str | None = None,
              log: Callable[[str], None] | None = None) -> SweepReport:
    """Run every unfinished task of a sweep, dependencies first, ``workers`` at a time.

    Finished tasks (record present, artifacts resolving) are skipped; a failing task is reported
    and the tasks that need it are not started, the others go on. Rerunning the same call resumes.
    """
    from modhub.settings import get_settings

    if workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {workers}")
    if backend not in get_args(Backend):
        raise ConfigError(f"unknown backend {backend!r}; choose local or ray")
    p = config if isinstance(config, Plan) else plan(config)
    settings = get_settings(home=home, db_url=db_url)
    report = SweepReport(name=p.config.name, planned=len(p.tasks))
    report.warnings = check_cluster_storage(backend, address, settings.db_url, settings.home)
    say = log or (lambda _msg: None)
    for w in report.warnings:
        warnings.warn(w, stacklevel=2)
        say(f"warning: {w}")
    t0 = time.time()
    home_s, url = str(settings.home), settings.db_url
    from modhub.hub import Hub

    results: dict[str, dict[str, Any]] = {}
    with Hub(home=home_s, db_url=url) as hub:
        for key in p.tasks:
            rec = finished(hub, key)
            if rec is not None:
                results[key] = dict(rec["result"])
    report.skipped = len(results)
    pending = [k for k in p.tasks if k not in results]
    if pending:
        say(f"{len(results)} of {len(p.tasks)} tasks already done; running {len(pending)} "
            f"({backend}, {workers} worker{'s' if workers > 1 else ''})")
    executor: Any
    executor = _Ray(workers, address) if backend == "ray" else _Inline() if workers == 1 else _Pool(workers)
    running: dict[Any, str] = {}
    bad: set[str] = set()
    try:
        while pending or running:
            blocked = True
            while blocked:  # to a fixed point: a task is blocked when any task it needs failed or is blocked
                blocked = False
                for key in list(pending):
                    if any(d in bad for d in p.tasks[key].deps.values()):
                        pending.remove(key)
                        bad.add(key)
                        report.blocked.append(p.tasks[key].label)
                        blocked = True
            for key in ready_order(p, pending, results):
                if len(running) >= workers:
                    break
                task = p.tasks[key]
                pending.remove(key)
                say(f"start {task.kind}: {task.label}")
                running[executor.submit(task, {r: results[d] for r, d in task.deps.items()}, home_s, url)] = key
            if not running:
                if pending:  # cannot happen with a valid plan: every dep is a planned task
                    raise ConfigError(f"sweep {p.config.name}: {len(pending)} tasks wait on tasks outside the plan")
                break
            for handle, (status, value) in executor.wait(list(running)):
                key = running.pop(handle)
                task = p.tasks[key]
                if status == "ok":
                    results[key] = value
                    report.ran[task.kind] = report.ran.get(task.kind, 0) + 1
                    say(f"done  {task.kind}: {task.label}")
                else:
                    bad.add(key)
                    report.failed[task.label] = str(value)
                    say(f"FAILED {task.kind}: {task.label}: {value}")
    finally:
        executor.close()
    report.results = results
    report.wall_s = time.time() - t0
    return report


def cell_results(plan_: Plan, home: str | os.PathLike[str]) -> Iterator[tuple[Cell, dict[str, Any] | None,
                                                                            dict[str, Any] | None]]:
    """Each cell with its eval record's result and its diffusion task's result (None where unfinished)."""
    for cell in plan_.cells:
        ev = read_record(home, cell.eval_key)
        diff = read_record(home, cell.diffusion_key)
        result = diff["result"] if diff else None
        if result is not None and cell.reuses:  # another cell's run: its curve and speed are not this cell's
            result = {**result, "evals": [], "metrics": {}}
        yield cell, ev["result"] if ev else None, result


@dataclass(frozen=True)
class RunProgress:
    """A training task started but not finished: how far its kept run folder has got."""

    label: str
    folder: Path
    steps: int  # the steps its last checkpoint holds
    planned: int
    curve: tuple[int, float] | None  # its last learning-curve point (a members run: the members' mean)
    steps_per_s: float | None  # its own process's rate, on whatever shared machine ran it


def runs_under_way(plan_: Plan, home: str | os.PathLike[str]) -> list[RunProgress]:
    """Every unfinished training task of the plan that has a kept run folder, in plan order.

    Why: a campaign runs for days and its tables fill only as tasks finish; this says where each task
    that is training (or was stopped with the machine) stands, read from its checkpoints' metrics
    (files only: a report opens no database).
    """
    from modhub.bench.budget import metrics_curve
    from modhub.config import latest_step
    from modhub.hub.training import kept_runs
    from modhub.training.checkpoint import CHECKPOINTS

    out: list[RunProgress] = []
    for task in plan_.tasks.values():
        if task.kind not in TRAIN_KINDS or "members" in task.deps or read_record(home, task.key) is not None:
            continue
        ds = read_record(home, task.deps["dataset"])
        if ds is None:
            continue
        for folder in kept_runs(home, *task.run_name(ds["result"]["name"])):
            try:
                saved = json.loads((folder / "checkpoints" / "metrics.json").read_text(encoding="utf-8"))
            except (OSError, ValueError):
                # a continued run holds the checkpoint it started from before its loop writes metrics.json
                step = latest_step(folder / "checkpoints", CHECKPOINTS)
                if step is not None:
                    out.append(RunProgress(task.label, folder, step, int(task.spec["steps"]), None, None))
                continue  # else not checkpointed yet
            _, points = metrics_curve(folder.name, saved)
            last = points[-1] if points else None
            rate = (saved.get("summary") or {}).get("steps_per_s")
            out.append(RunProgress(task.label, folder, int(saved.get("steps") or 0), int(task.spec["steps"]),
                                   (int(last["step"]), float(last["eval/score"])) if last else None,
                                   float(rate) if isinstance(rate, int | float) else None))
    return out


__all__ = [
    "Cell",
    "CrossSpec",
    "EvalSpec",
    "GuidanceSpec",
    "Plan",
    "RunProgress",
    "SwapSpec",
    "SweepConfig",
    "SweepReport",
    "Task",
    "TrainSpec",
    "abandoned_run",
    "cell_results",
    "check_cluster_storage",
    "execute_task",
    "finished",
    "load_config",
    "native_settings",
    "parse_config",
    "plan",
    "read_record",
    "run_sweep",
    "runs_under_way",
]
