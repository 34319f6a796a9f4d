"""``modhub bench speed``: how fast each piece runs on this machine, and how far from the hardware limit.

Why a harness and not numbers in a note: CPU speed depends on the machine, its load and torch's
build, so every figure here is produced by :func:`run_speed` (``modhub bench speed``), which
anyone can rerun; nothing is hard-coded. Each measurement runs on its own (never two at once),
after warm-up, several times; a record keeps the median and the min/max over the repeats.

What is measured (issue 6, "Speed"; issue 4, "Speed"), at the published sizes (hidden 256,
T = 5, batch 256, Hopper dimensions obs 11 / act 3, one torch thread unless told otherwise):

- ``limit``: this CPU's matrix-multiply rate (fp32 and bf16) at the step's shape (256 rows by a
  256×256 weight) and for a large square product: the physical ceiling a step can approach.
- ``sampling``: :class:`modhub.data.BatchSampler` batches/s over a synthetic Hopper-shaped dataset.
- ``train``: steps/s of every recipe in every mode (``dql``/``edp``/``idql`` × ``joint``/``gfdt``/
  ``unfreeze``/``bc``, the ``iql`` critic, the ``td`` critic as stage 1 and for a given policy),
  driven by :func:`modhub.training.loop.train` itself (sampling, update, EMA steps, clipping
  hooks, divergence guard), so the figure is what a user's run gets. Each training record also
  carries the step's matmul FLOPs (counted by ``torch.utils.flop_counter`` from the shapes of the
  matrix products actually executed, forward and backward), the GFLOP/s it reaches, its share
  of the measured matmul rate at the step's shape in the same precision, and (for the
  diffusion recipes) its cost relative to the same recipe's joint step. ``bf16`` adds every case
  again under CPU bf16 autocast (fp32 master weights), with its speed-up over fp32; ``compile``
  adds every case again in fp32 with each network's forward compiled by ``torch.compile``
  (inductor, ``nn.Module.compile`` so checkpoint keys do not change), with its speed-up over eager
  and the seconds the first compiled steps took; its memory is not tracked (saved-tensor hooks
  and FLOP counting see a compiled graph differently), and its FLOPs are the eager step's. Each repeat
  is a fresh ``train`` call from step 0, so DQL/EDP's actor EMA (from step 1000, every 5 steps)
  is not active during the measured window.
- ``memory`` per training case: ``state_mb`` (exact tensor bytes of parameters, gradients,
  optimiser moments, EMA/target copies and frozen modules), ``activations_peak_mb`` (the peak of
  tensor bytes autograd holds for backward during one step, tracked by saved-tensor hooks;
  temporaries that are not saved for backward are not counted), and ``rss_peak_mb`` /
  ``rss_delta_mb`` (``ru_maxrss``: the process's high-water mark, and how much the case raised
  it above the process after imports and data). With ``isolate`` (the default outside
  ``quick``) every training case runs in a fresh process, so the RSS figures are that case's
  own; in-process, a delta is only how much the case raised the shared high-water mark.
- ``profile`` (issue 12): the single-seed DQL joint and GFDT steps under ``torch.profiler`` (CPU,
  ``profile_steps`` steps through the loop after warm-up): the ``profile_top`` operators by self
  CPU time, each with its milliseconds and calls per step and its share of the step's self time,
  so the table says what stands between the step and the matmul rate.
- ``members`` (issue 12): for DQL and EDP joint and GFDT, IDQL, IQL and stage-1 TD, S seeds
  trained as one stacked model (:class:`modhub.algos.members.Members`) at each size in
  ``members`` (S = 1 is one ordinary single-seed run), all in one process with one thread, the
  sizes' repeats interleaved so that drift in the machine's load hits them alike.
  ``member_steps_per_s`` is S × stacked steps/s; ``ratio_vs_single`` divides it by the
  single-seed run's steps/s (per core: the same thread count); the FLOPs and the share of the
  matmul rate are counted as for ``train``.
- ``latency``: one ``act`` call per recipe's inference rule at batch 1 and 256, the composer's
  gradient shift (:class:`modhub.compose.policy.ComposedPolicy`), and IDQL's candidate selection
  with N = 16/64/256 at batch 1; then issue 12's four targets (DQL's rule at 1 state ≤ 1.5 ms,
  1 action ≤ 0.4 ms, 256 states ≤ 5 ms, IDQL's 256-candidate rule ≤ 10 ms), each timed on every
  backend of ``latency_backends`` (:mod:`modhub.guidance.fast`: ``reference`` is the generic
  path, ``auto`` the default) with policies built once, and each backend's actions checked
  identical to the reference's for a fixed generator (``identical``). Each target also records its
  matmul FLOPs (``gflop_per_call``, counted on the generic path) and, with ``limit``, the
  arithmetic floor ``matmul_floor_ms`` those FLOPs take at the measured rate.
- the ``Targets`` table (:func:`issue_targets`, computed, not measured): issue 12's step,
  share-of-rate, members, latency and memory targets against the records above, each missed one
  with what stands in its way (a goal beyond the arithmetic bound, the profile's non-matmul share).
- ``device`` (``--device``): networks, batches and the matmul limit on that device, every
  timing synchronised on CUDA; ``cuda_graphs`` compiles the training cases' networks with CUDA
  graphs (:mod:`modhub.training.device`). ``eval`` stays on the CPU (its cost is the simulator).
- ``eval``: environment steps/s of :func:`modhub.eval.run_episodes` on Hopper-v5 with a small MLP
  policy at 1/8/32 environments (the figure ``run_episodes`` reports, env construction included).

Weights are freshly initialised (a pretrained critic for ``gfdt``/``unfreeze`` is a random one of
the recorded architecture): none of the measured costs depend on the values of the weights.
"""

from __future__ import annotations

import math
import os
import platform
import statistics
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from multiprocessing import get_context
from typing import Any, Literal, cast

import numpy as np
import torch
from pydantic import Field
from torch import Tensor, nn

from modhub.algos.recipes import Recipe, get_recipe, recipes
from modhub.config import FrozenConfig, code_version, resolve_device, set_threads
from modhub.data import BatchSampler, OfflineDataset
from modhub.errors import ConfigError, ModhubError
from modhub.training.device import place
from modhub.training.loop import Precision

Section = Literal["limit", "sampling", "train", "profile", "members", "latency", "eval"]
SECTIONS: tuple[str, ...] = ("limit", "sampling", "train", "profile", "members", "latency", "eval")
#: The single steps whose operators ``profile`` lists (issue 12, section 2).
PROFILE_CASES: tuple[tuple[str, str], ...] = (("dql", "joint"), ("dql", "gfdt"))

# What the timed lambdas are. Each binds its loop variables as default arguments, and mypy cannot infer
# a lambda with defaults against a Callable it is passed to (only on its own), hence the casts to these.
_Call = Callable[[], object]
_Act = Callable[[Tensor], Tensor]


def _registered() -> list[Recipe]:
    """The registered recipes, diffusion recipes first, each kind by name (the order of every table here)."""
    return list(recipes().values())


#: Every recipe measured (the registry's, :mod:`modhub.algos.recipes`).
ALGOS: tuple[str, ...] = tuple(r.name for r in _registered())
#: Every training case: (algo, mode), each recipe's own ``cases`` (``td``'s are its two sources of next actions).
TRAIN_CASES: tuple[tuple[str, str | None], ...] = tuple((r.name, case) for r in _registered() for case in r.cases)
#: The members cases (issue 12): S seeds as one stacked model against one single-seed run.
MEMBER_CASES: tuple[tuple[str, str | None], ...] = (
    ("dql", "joint"), ("dql", "gfdt"), ("edp", "joint"), ("edp", "gfdt"), ("idql", "joint"), ("iql", None),
    ("td", "stage1"),
)
#: Latency rules timed on one recipe's networks beyond its own inference rule (issue 12: BC sampling and the
#: composer's gradient shift on DQL's denoiser), the recipe whose selection rule is timed at N candidates, and
#: the recipes issue 12's four targets are defined on.
EXTRA_LATENCY_RULES: dict[str, tuple[str, ...]] = {"dql": ("bc", "compose")}
SELECTION_RECIPE = "idql"
TARGET_RECIPES: tuple[str, str] = ("dql", "idql")
#: The matmul shape a training step is made of: (rows, in, out) = (batch, hidden, hidden).
STEP_SHAPE = "step"


class SpeedConfig(FrozenConfig):
    """What to measure and how hard; the defaults are the published sizes (issue 4)."""

    hidden: int = Field(256, ge=1)
    diffusion_steps: int = Field(5, ge=1, description="T")
    batch: int = Field(256, ge=1)
    obs_dim: int = Field(11, ge=1)
    act_dim: int = Field(3, ge=1)
    dataset_size: int = Field(1_000_000, ge=2, description="synthetic Hopper-shaped transitions")
    threads: int = Field(1, ge=1, description="torch intra-op threads")
    repeats: int = Field(5, ge=1, description="timed repeats per measurement (median and min/max reported)")
    warmup: int = Field(3, ge=1, description="untimed calls (training: steps) before timing")
    target_s: float = Field(1.0, ge=0.0, description="aim for each timed repeat to last about this long")
    min_calls: int = Field(3, ge=1, description="at least this many calls (training: steps) per repeat")
    large_matmul: int = Field(2048, ge=1, description="side of the large square matmul")
    eval_envs: tuple[int, ...] = (1, 8, 32)
    eval_episodes_per_env: int = Field(3, ge=1)
    env_id: str = "Hopper-v5"
    latency_batches: tuple[int, ...] = (1, 256)
    candidates: tuple[int, ...] = (16, 64, 256)
    algos: tuple[str, ...] = ALGOS
    modes: tuple[str, ...] | None = Field(None, description="restrict training cases to these modes")
    sections: tuple[str, ...] = SECTIONS
    isolate: bool = Field(True, description="each training case in a fresh process (per-case peak RSS)")
    bf16: bool = Field(False, description="also measure every training case under bf16 autocast (fp32 master weights)")
    compile: bool = Field(False, description="also measure every training case with torch.compile'd networks (fp32)")
    profile_steps: int = Field(10, ge=1, description="profile section: steps recorded by torch.profiler")
    profile_top: int = Field(12, ge=1, description="profile section: operators listed per case")
    members: tuple[int, ...] = Field((1, 3, 8), description="members section: stack sizes S (1 = one single-seed "
                                                             "run, no stacking), measured in one process")
    member_guidance: Literal["own", "shared"] = Field(
        "own", description="members section, modes with a frozen guidance (gfdt): each member guided by its own "
                           "critic (stacked frozen, as the paper sweep's cells pair seed s with seed s's guidance) or "
                           "all by one (unstacked)")
    device: str = Field("cpu", description="where networks and batches live: auto, cpu, cuda, cuda:N (eval stays on "
                                           "the CPU: its cost is the simulator's)")
    cuda_graphs: bool = Field(False, description="CUDA only: training cases with every network compiled with CUDA "
                                                 "graphs (torch.compile mode reduce-overhead)")
    latency_backends: tuple[str, ...] = Field(("reference", "auto"), description="prepared-policy backends timed "
                                              "for the latency targets (modhub.guidance.fast.BACKENDS)")

    @classmethod
    def quick_preset(cls, **overrides: Any) -> SpeedConfig:
        """Tiny repeat counts and data, in-process: a smoke run for tests, not figures to report."""
        base: dict[str, Any] = {"dataset_size": 4096, "repeats": 2, "warmup": 1, "target_s": 0.0, "min_calls": 2,
                                "large_matmul": 256, "eval_envs": (1,), "eval_episodes_per_env": 1,
                                "candidates": (16,), "isolate": False}
        return cls.model_validate({**base, **overrides})

    def model_post_init(self, _: Any) -> None:
        if not self.members or any(s < 1 for s in self.members) or len(set(self.members)) != len(self.members):
            raise ConfigError(f"members sizes must be distinct positive integers, got {list(self.members)}")
        from modhub.guidance.fast import BACKENDS

        for name, allowed, given in (("section", SECTIONS, self.sections), ("algo", ALGOS, self.algos),
                                     ("latency backend", BACKENDS, self.latency_backends)):
            bad = sorted(set(given) - set(allowed))
            if bad:
                raise ConfigError(f"unknown {name} {', '.join(bad)}; expected some of {', '.join(allowed)}")


@dataclass
class Record:
    """One measured figure. ``value`` is the median over ``repeats``; ``min``/``max`` bound the repeats."""

    section: str
    metric: str
    value: float
    unit: str
    algo: str | None = None
    mode: str | None = None
    min: float | None = None
    max: float | None = None
    repeats: int | None = None
    steps_per_s: float | None = None
    params: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {k: v for k, v in asdict(self).items() if v is not None and v != {}}


@dataclass
class SpeedReport:
    """All records of one run plus the facts needed to judge them (machine, load, code version)."""

    records: list[Record]
    machine: dict[str, Any]
    config: dict[str, Any]
    notes: list[str]
    wall_s: float

    def to_json(self) -> dict[str, Any]:
        return {"records": [r.to_json() for r in self.records], "machine": self.machine, "config": self.config,
                "notes": self.notes, "wall_s": self.wall_s}

    def find(self, section: str, metric: str, **params: Any) -> list[Record]:
        """Records of ``section``/``metric`` whose ``algo``/``mode``/``params`` match the given values."""
        out = []
        for r in self.records:
            if r.section != section or r.metric != metric:
                continue
            flat = {"algo": r.algo, "mode": r.mode, **r.params}
            if all(flat.get(k) == v for k, v in params.items()):
                out.append(r)
        return out


# --------------------------------------------------------------------------- timing


@dataclass(frozen=True)
class Timing:
    """Seconds per call in each repeat."""

    per_call: tuple[float, ...]

    @property
    def median(self) -> float:
        return statistics.median(self.per_call)

    def rate_record(self, section: str, metric: str, unit: str, *, scale: float = 1.0, **kw: Any) -> Record:
        """As a rate (``scale`` units per call per second): median, and min/max from the slowest/fastest repeat."""
        return Record(section, metric, scale / self.median, unit, min=scale / max(self.per_call),
                      max=scale / min(self.per_call), repeats=len(self.per_call), **kw)

    def ms_record(self, section: str, metric: str, **kw: Any) -> Record:
        return Record(section, metric, 1e3 * self.median, "ms", min=1e3 * min(self.per_call),
                      max=1e3 * max(self.per_call), repeats=len(self.per_call), **kw)


def _synchronizer(device: str) -> Callable[[], None]:
    """What makes a clock reading mean "the work is done": a CUDA synchronise on a GPU, nothing on the CPU."""
    if device.startswith("cuda"):
        return lambda: torch.cuda.synchronize(device)
    return lambda: None


def time_calls(fn: Callable[[], object], cfg: SpeedConfig, *, max_calls: int = 1_000_000) -> Timing:
    """Warm up, pick a call count so a repeat lasts about ``target_s``, then time ``repeats`` repeats.

    On CUDA every reading waits for the queued kernels (a launch returns before the work is done).
    """
    perf = time.perf_counter
    sync = _synchronizer(cfg.device)
    t0 = perf()
    for _ in range(cfg.warmup):
        fn()
    sync()
    one = (perf() - t0) / cfg.warmup
    calls = max(cfg.min_calls, min(max_calls, math.ceil(cfg.target_s / one) if one > 0 else max_calls))
    out = []
    for _ in range(cfg.repeats):
        t = perf()
        for _ in range(calls):
            fn()
        sync()
        out.append((perf() - t) / calls)
    return Timing(tuple(out))


# --------------------------------------------------------------------------- data and cases


def hopper_shaped_dataset(size: int, obs_dim: int = 11, act_dim: int = 3, *, seed: int = 0) -> OfflineDataset:
    """Random transitions with Hopper's dimensions and D4RL-like episode ends; sampling cost needs no physics.

    ``next_observations`` are the next row's observations (episodes are contiguous), episodes are
    cut by a time limit every 1000 steps and terminate at random with probability 1e-3 per step.
    """
    rng = np.random.default_rng(seed)
    obs = rng.standard_normal((size + 1, obs_dim), dtype=np.float32)
    terminals = rng.random(size) < 1e-3
    timeouts = np.zeros(size, dtype=bool)
    timeouts[999::1000] = True
    timeouts &= ~terminals
    return OfflineDataset(observations=obs[:-1], actions=rng.uniform(-1, 1, (size, act_dim)).astype(np.float32),
                          rewards=rng.standard_normal(size, dtype=np.float32), next_observations=obs[1:],
                          terminals=terminals, timeouts=timeouts, env_id="Hopper-v5",
                          metadata={"generator": "modhub.bench.speed.hopper_shaped_dataset", "seed": seed})


def build_algorithm(algo: str, mode: str | None, cfg: SpeedConfig) -> Any:
    """The registered recipe's algorithm for one case, at the configured sizes (``Recipe.example``).

    A guidance a mode needs is a freshly initialised one of the recorded architecture.
    """
    return get_recipe(algo).example(cfg.obs_dim, cfg.act_dim, case=mode, hidden=cfg.hidden,
                                    steps=cfg.diffusion_steps)


def _import_recipes() -> None:
    """Load the recipes' code and torch's lazily imported parts (the first optimiser imports ``torch._dynamo``)."""
    torch.optim.Adam([nn.Parameter(torch.zeros(1))])
    recipes()
    import modhub.training.loop  # noqa: F401


def step_flops(algorithm: Any, batch: Mapping[str, Tensor], step: int) -> int:
    """Matmul FLOPs of one ``algorithm.update`` (forward and backward), counted from the executed products' shapes.

    ``torch.utils.flop_counter`` charges 2·m·k·n per (m×k)·(k×n) product, so a Linear layer costs
    2·in·out per sample forward and, in backward, 2·in·out for the weight gradient plus 2·in·out
    for the input gradient when the input needs one: the textbook "backward ≈ 2× forward".
    Elementwise work (activations, Adam) is not counted; it is not what the matmul limit bounds.
    """
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        algorithm.update(batch, step)
    return int(counter.get_total_flops())


def _train_cases(cfg: SpeedConfig) -> list[tuple[str, str | None]]:
    return [(a, m) for a, m in TRAIN_CASES if a in cfg.algos and (cfg.modes is None or m is None or m in cfg.modes)]


# --------------------------------------------------------------------------- memory


def _storage_key(t: Tensor) -> int:
    return t.untyped_storage().data_ptr()


def state_bytes(algorithm: Any) -> int:
    """Bytes of every distinct tensor storage an algorithm holds between steps.

    Parameters, buffers and gradients of ``modules``, the EMA/target shadows of ``emas`` and the
    optimiser state (Adam's moments); shared storages are counted once.
    """
    seen: dict[int, int] = {}

    def add(t: Tensor | None) -> None:
        if isinstance(t, Tensor) and t.numel():
            seen.setdefault(_storage_key(t), t.untyped_storage().nbytes())

    nets: list[nn.Module] = list(algorithm.modules.values()) + [e.module for e in algorithm.emas.values()]
    for net in nets:
        for p in net.parameters():
            add(p)
            add(p.grad)
        for b in net.buffers():
            add(b)
    for opt in algorithm.optimizers.values():
        for st in opt.state.values():
            for v in st.values():
                add(v)
    return sum(seen.values())


class _Saved:
    """A tensor autograd saved for backward; releasing it (graph freed) lowers the live count."""

    __slots__ = ("key", "owner", "tensor")

    def __init__(self, owner: SavedTensorTracker, key: int, tensor: Tensor) -> None:
        self.owner, self.key, self.tensor = owner, key, tensor

    def __del__(self) -> None:
        self.owner.release(self.key)


class SavedTensorTracker:
    """Peak bytes of tensors held for backward (activations), via ``torch.autograd.graph.saved_tensors_hooks``.

    Why hooks: CPU torch keeps no allocator statistics, and ``ru_maxrss`` cannot be reset, so the
    activation memory of one step is measured directly as the storages autograd keeps alive,
    each counted once however many ops save it. Storages in ``exclude`` (parameters) are skipped.
    """

    def __init__(self, exclude: set[int]) -> None:
        self.exclude = exclude
        self.live: dict[int, list[int]] = {}  # storage -> [nbytes, references]
        self.now = 0
        self.peak = 0

    def pack(self, t: Tensor) -> Any:
        key = _storage_key(t)
        if key in self.exclude or not t.numel():
            return t
        entry = self.live.get(key)
        if entry is None:
            nbytes = t.untyped_storage().nbytes()
            self.live[key] = [nbytes, 1]
            self.now += nbytes
            self.peak = max(self.peak, self.now)
        else:
            entry[1] += 1
        return _Saved(self, key, t)

    @staticmethod
    def unpack(packed: Any) -> Tensor:
        return packed.tensor if isinstance(packed, _Saved) else packed

    def release(self, key: int) -> None:
        entry = self.live.get(key)
        if entry is None:
            return
        entry[1] -= 1
        if entry[1] == 0:
            self.now -= entry[0]
            del self.live[key]


# --------------------------------------------------------------------------- sections


def _matmul_timing(m: int, k: int, n: int, dtype: torch.dtype, cfg: SpeedConfig) -> Timing:
    gen = torch.Generator().manual_seed(0)
    a = torch.randn(m, k, generator=gen).to(cfg.device, dtype)
    b = torch.randn(k, n, generator=gen).to(cfg.device, dtype)
    out = torch.empty(m, n, dtype=dtype, device=cfg.device)
    return time_calls(lambda: torch.mm(a, b, out=out), cfg)


def _cpu_flags() -> set[str]:
    """The CPU's feature flags from /proc/cpuinfo (empty where there is none)."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.startswith("flags"):
                    return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def native_bf16(device: str = "cpu") -> bool:
    """Whether bf16 matmuls run natively here: CUDA, or a CPU with AVX512-BF16 or AMX-BF16.

    Elsewhere torch emulates them (one large bf16 square took minutes on an AVX2 EPYC), so the
    large bf16 square is not timed and the environment record says ``bf16: emulated``.
    """
    if device != "cpu":
        return True
    return bool({"avx512_bf16", "amx_bf16"} & _cpu_flags())


def measure_limit(cfg: SpeedConfig) -> list[Record]:
    """Matmul GFLOP/s (2·m·k·n per product) at the step's shape and for a large square, fp32 and bf16.

    The large bf16 square is left out where bf16 is emulated (:func:`native_bf16`).
    """
    shapes = {STEP_SHAPE: (cfg.batch, cfg.hidden, cfg.hidden), "large": (cfg.large_matmul,) * 3}
    native = native_bf16(cfg.device)
    out = []
    for name, (m, k, n) in shapes.items():
        for dtype, label in ((torch.float32, "fp32"), (torch.bfloat16, "bf16")):
            if label == "bf16" and name == "large" and not native:
                continue
            t = _matmul_timing(m, k, n, dtype, cfg)
            out.append(t.rate_record("limit", "matmul_gflops", "GFLOP/s", scale=2e-9 * m * k * n,
                                     params={"shape": name, "m": m, "k": k, "n": n, "dtype": label}))
    return out


def measure_sampling(cfg: SpeedConfig, dataset: OfflineDataset) -> list[Record]:
    sampler = BatchSampler(dataset, cfg.batch, seed=0, device=cfg.device)
    t = time_calls(sampler.sample, cfg)
    p = {"batch": cfg.batch, "dataset_size": len(dataset)}
    return [t.rate_record("sampling", "batches_per_s", "batches/s", params=p),
            t.rate_record("sampling", "transitions_per_s", "transitions/s", scale=float(cfg.batch), params=p)]


def measure_train_case(algo: str, mode: str | None, cfg: SpeedConfig, dataset: OfflineDataset | None = None,
                       precision: Precision = "fp32", compiled: bool = False) -> list[Record]:
    """Steps/s through ``modhub.training.loop.train``, the step's FLOPs, and its memory.

    ``precision="bf16"`` runs every step under ``torch.autocast("cpu", torch.bfloat16)``: matmuls
    in bf16, weights, gradients and optimiser state stay fp32 (the recipes are unchanged).
    ``compiled`` compiles every network (EMA copies included) before the warm-up; the first warm-up
    pays for compilation and is timed apart (``compile_s``), a second one sizes the repeats.
    """
    from modhub.training.loop import LoopConfig, peak_rss_mb, precision_context, train

    set_threads(cfg.threads)
    if dataset is None:
        dataset = hopper_shaped_dataset(cfg.dataset_size, cfg.obs_dim, cfg.act_dim)
    sampler = BatchSampler(dataset, cfg.batch, seed=0, device=cfg.device)
    dataset_size = len(dataset)
    # as a hub run does (modhub.training.run._sampler): the arrays go once the sampler has its copy
    # (in an isolated case this is the last reference; in-process the caller keeps its own)
    del dataset
    _import_recipes()  # so the RSS baseline already holds the code, and the delta is the case's own
    rss_before = peak_rss_mb()
    algorithm = build_algorithm(algo, mode, cfg)
    place(algorithm, cfg.device, graphs=cfg.cuda_graphs)
    clip = getattr(algorithm, "grad_clip", None) or None
    if compiled:
        with precision_context(precision):  # counted on the eager networks: compiling does not change the products
            flops = step_flops(algorithm, sampler.sample(), 0)
        for net in [*algorithm.modules.values(), *(e.module for e in algorithm.emas.values())]:
            net.compile()

    def run(steps: int) -> dict[str, Any]:
        loop = LoopConfig(steps=steps, batch_size=cfg.batch, log_every=steps, threads=cfg.threads, grad_clip=clip,
                          precision=precision)
        return train(algorithm, sampler, loop, progress=False).summary

    compile_s = None
    if compiled:
        try:
            compile_s = float(run(cfg.warmup)["wall_s"])
        except Exception as exc:  # inductor needs a C++ compiler and a platform it supports
            raise ConfigError(f"torch.compile failed for {algo}/{mode} ({type(exc).__name__}: {exc}); measure "
                              "without --compile") from exc
    warm = run(cfg.warmup)
    step_s = warm["wall_s"] / cfg.warmup
    steps = max(cfg.min_calls, math.ceil(cfg.target_s / step_s) if step_s > 0 else cfg.min_calls)
    rates = [float(run(steps)["steps_per_s"]) for _ in range(cfg.repeats)]
    med = statistics.median(rates)

    common: dict[str, Any] = {"algo": algo, "mode": mode}
    size = {"hidden": cfg.hidden, "T": cfg.diffusion_steps, "batch": cfg.batch, "threads": cfg.threads,
            "precision": precision, "compiled": compiled, "device": cfg.device}
    if cfg.cuda_graphs:
        size["cuda_graphs"] = True
    if not compiled:
        with precision_context(precision):
            flops = step_flops(algorithm, sampler.sample(), cfg.warmup + steps * cfg.repeats)
    train_rec = Record("train", "train_steps_per_s", med, "steps/s", min=min(rates), max=max(rates),
                       repeats=len(rates), steps_per_s=med,
                       params={**size, "steps_per_repeat": steps, "gflop_per_step": flops / 1e9,
                               "achieved_gflops": flops * med / 1e9}, **common)
    if compiled:
        train_rec.params["compile_s"] = compile_s
        return [train_rec]

    params = {p.untyped_storage().data_ptr() for net in algorithm.modules.values() for p in net.parameters()}
    params |= {p.untyped_storage().data_ptr() for e in algorithm.emas.values() for p in e.module.parameters()}
    tracker = SavedTensorTracker(params)
    with precision_context(precision), torch.autograd.graph.saved_tensors_hooks(tracker.pack, tracker.unpack):
        algorithm.update(sampler.sample(), cfg.warmup + steps * cfg.repeats + 1)
    rss_after = peak_rss_mb()
    mem = {"isolated": cfg.isolate, "precision": precision, "dataset_size": dataset_size}
    return [
        train_rec,
        Record("memory", "state_mb", state_bytes(algorithm) / 2**20, "MiB", params=mem, **common),
        Record("memory", "activations_peak_mb", tracker.peak / 2**20, "MiB", params=mem, **common),
        Record("memory", "rss_peak_mb", rss_after, "MiB", params=mem, **common),
        Record("memory", "rss_delta_mb", max(rss_after - rss_before, 0.0), "MiB", params=mem, **common),
    ]


def _train_case_worker(algo: str, mode: str | None, config: dict[str, Any], precision: Precision,
                       compiled: bool) -> list[dict[str, Any]]:
    """Entry point of an isolated case (a fresh spawned process): records as plain dicts."""
    cfg = SpeedConfig.model_validate(config)
    return [asdict(r) for r in measure_train_case(algo, mode, cfg, precision=precision, compiled=compiled)]


def build_members(algo: str, mode: str | None, cfg: SpeedConfig, size: int) -> Any:
    """``size`` recipes of one case stacked as members (seeds 0..size-1); ``size = 1``: the plain recipe."""
    from modhub.algos.members import Members
    from modhub.config import seed_everything

    if size == 1:
        seed_everything(0)
        return build_algorithm(algo, mode, cfg)
    recipes = []
    given = None
    for seed in range(size):
        seed_everything(seed)
        recipe = build_algorithm(algo, mode, cfg)
        if "critic" in recipe.frozen and cfg.member_guidance == "shared":  # every member guided by one critic
            given = given if given is not None else recipe.modules["critic"]
            recipe.modules["critic"] = given
        recipes.append(recipe)
    return Members(recipes, list(range(size)))


def measure_members_case(algo: str, mode: str | None, cfg: SpeedConfig,
                         dataset: OfflineDataset | None = None) -> list[Record]:
    """Member-steps/s of each stack size in ``cfg.members``, one process, repeats interleaved across sizes."""
    from modhub.data.sampler import MemberBatchSampler
    from modhub.training.loop import LoopConfig, train

    set_threads(cfg.threads)
    if dataset is None:
        dataset = hopper_shaped_dataset(cfg.dataset_size, cfg.obs_dim, cfg.act_dim)
    _import_recipes()
    runs: dict[int, tuple[Any, Any]] = {}
    for size in cfg.members:
        algorithm = build_members(algo, mode, cfg, size)
        sampler = BatchSampler(dataset, cfg.batch, seed=0) if size == 1 else \
            MemberBatchSampler(dataset, cfg.batch, seeds=list(range(size)))
        runs[size] = (algorithm, sampler)

    def run(size: int, steps: int) -> float:
        algorithm, sampler = runs[size]
        clip = dict(getattr(algorithm, "grad_clip", {}) or {}) or None
        loop = LoopConfig(steps=steps, batch_size=cfg.batch, log_every=steps, threads=cfg.threads, grad_clip=clip)
        return float(train(algorithm, sampler, loop, progress=False).summary["steps_per_s"])

    steps: dict[int, int] = {}
    for size in cfg.members:
        warm = run(size, cfg.warmup)
        steps[size] = max(cfg.min_calls, math.ceil(cfg.target_s * warm) if warm > 0 else cfg.min_calls)
    rates: dict[int, list[float]] = {size: [] for size in cfg.members}
    for _ in range(cfg.repeats):
        for size in cfg.members:
            rates[size].append(run(size, steps[size]))
    single = statistics.median(rates[1]) if 1 in rates else None
    out = []
    for size in cfg.members:
        algorithm, sampler = runs[size]
        flops = step_flops(algorithm, sampler.sample(), cfg.warmup + steps[size] * cfg.repeats)
        med = statistics.median(rates[size])
        member_rates = [size * r for r in rates[size]]
        params: dict[str, Any] = {
            "members": size, "hidden": cfg.hidden, "T": cfg.diffusion_steps, "batch": cfg.batch,
            "threads": cfg.threads, "precision": "fp32", "compiled": False, "steps_per_repeat": steps[size],
            "stacked_steps_per_s": med, "gflop_per_step": flops / 1e9, "achieved_gflops": flops * med / 1e9,
            "member_of": "bench.speed.members"}
        if size > 1 and "critic" in getattr(algorithm, "frozen", ()):
            params["member_guidance"] = cfg.member_guidance
        if single is not None:
            params["ratio_vs_single"] = size * med / single
        out.append(Record("members", "member_steps_per_s", size * med, "member-steps/s", algo=algo, mode=mode,
                          min=min(member_rates), max=max(member_rates), repeats=len(member_rates),
                          steps_per_s=med, params=params))
    return out


#: the operators the matmul limit bounds (``matmul_share_of_step`` sums their self time)
MATMUL_OPS = frozenset({"aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm"})


def measure_profile(cfg: SpeedConfig, dataset: OfflineDataset) -> list[Record]:
    """The top operators (self CPU time) of the single-seed DQL joint and GFDT steps, per step."""
    from torch.profiler import ProfilerActivity, profile

    from modhub.training.loop import LoopConfig, train

    set_threads(cfg.threads)
    _import_recipes()
    out: list[Record] = []
    for algo, mode in PROFILE_CASES:
        if algo not in cfg.algos or (cfg.modes is not None and mode not in cfg.modes):
            continue
        algorithm = build_algorithm(algo, mode, cfg)
        sampler = BatchSampler(dataset, cfg.batch, seed=0)
        clip = getattr(algorithm, "grad_clip", None) or None

        def run(steps: int, _a: Any = algorithm, _s: Any = sampler, _c: Any = clip) -> None:
            train(_a, _s, LoopConfig(steps=steps, batch_size=cfg.batch, log_every=steps, threads=cfg.threads,
                                     grad_clip=_c), progress=False)

        run(cfg.warmup)
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            run(cfg.profile_steps)
        events = [e for e in prof.key_averages() if e.self_cpu_time_total > 0]
        total = sum(e.self_cpu_time_total for e in events)
        events.sort(key=lambda e: e.self_cpu_time_total, reverse=True)
        matmul = sum(e.self_cpu_time_total for e in events if e.key in MATMUL_OPS)
        out.append(Record("profile", "matmul_share_of_step", matmul / total if total else 0.0, "share", algo=algo,
                          mode=mode, params={"ops": sorted(MATMUL_OPS), "steps": cfg.profile_steps,
                                             "step_ms": total / 1e3 / cfg.profile_steps, "threads": cfg.threads}))
        for rank, e in enumerate(events[:cfg.profile_top], start=1):
            out.append(Record("profile", "op_self_ms_per_step", e.self_cpu_time_total / 1e3 / cfg.profile_steps,
                              "ms", algo=algo, mode=mode,
                              params={"op": e.key, "rank": rank, "calls_per_step": e.count / cfg.profile_steps,
                                      "share_of_step": e.self_cpu_time_total / total if total else 0.0,
                                      "steps": cfg.profile_steps, "threads": cfg.threads}))
    return out


def _members_case_worker(algo: str, mode: str | None, config: dict[str, Any]) -> list[dict[str, Any]]:
    """Entry point of an isolated members case (a fresh spawned process)."""
    cfg = SpeedConfig.model_validate(config)
    return [asdict(r) for r in measure_members_case(algo, mode, cfg)]


def measure_members(cfg: SpeedConfig, dataset: OfflineDataset, log: Callable[[str], None]) -> list[Record]:
    """Every selected members case, each in its own process when ``isolate`` (all its sizes in that one)."""
    records: list[Record] = []
    for algo, mode in MEMBER_CASES:
        if algo not in cfg.algos or (cfg.modes is not None and mode is not None and mode not in cfg.modes
                                     and mode != "stage1"):
            continue
        log(f"members {algo}{'/' + mode if mode else ''} S={','.join(map(str, cfg.members))}")
        if cfg.isolate:
            with ProcessPoolExecutor(max_workers=1, mp_context=get_context("spawn")) as pool:
                job = pool.submit(_members_case_worker, algo, mode, cfg.model_dump(mode="json"))
                records.extend(Record(**r) for r in job.result())
        else:
            records.extend(measure_members_case(algo, mode, cfg, dataset))
    return records


def measure_training(cfg: SpeedConfig, dataset: OfflineDataset, log: Callable[[str], None]) -> list[Record]:
    """Every selected case, one after the other; then each diffusion recipe's cost relative to its joint step."""
    records: list[Record] = []
    variants: list[tuple[Precision, bool]] = [("fp32", False)]
    variants += [("bf16", False)] if cfg.bf16 else []
    variants += [("fp32", True)] if cfg.compile else []
    for algo, mode in _train_cases(cfg):
        for precision, compiled in variants:
            log(f"train {algo}{'/' + mode if mode else ''} {_variant({'precision': precision, 'compiled': compiled})}")
            if cfg.isolate:
                # One fresh process per case (never two at once): its own allocator and its own ru_maxrss.
                with ProcessPoolExecutor(max_workers=1, mp_context=get_context("spawn")) as pool:
                    job = pool.submit(_train_case_worker, algo, mode, cfg.model_dump(mode="json"), precision,
                                      compiled)
                    records.extend(Record(**r) for r in job.result())
            else:
                records.extend(measure_train_case(algo, mode, cfg, dataset, precision, compiled))
    train = [r for r in records if r.metric == "train_steps_per_s"]
    joint = {(r.algo, _variant(r.params)): r.value for r in train if r.mode == "joint"}
    fp32 = {(r.algo, r.mode): r.value for r in train if _variant(r.params) == "fp32"}
    for r in train:
        base = joint.get((r.algo, _variant(r.params)))
        if base is not None:
            r.params["cost_vs_joint"] = base / r.value
        if _variant(r.params) != "fp32":
            r.params["speedup_vs_fp32"] = r.value / fp32[(r.algo, r.mode)]
    return records


def _variant(params: Mapping[str, Any]) -> str:
    """How a training case ran, from its record's params: ``fp32``, ``bf16`` or ``fp32 compiled``."""
    return f"{params['precision']} compiled" if params.get("compiled") else str(params["precision"])


def _latency_policies(cfg: SpeedConfig) -> list[tuple[str, str, Callable[[Tensor], Tensor]]]:
    """(algo, rule, act) for each recipe's own inference rule, plus BC and the composer's gradient shift."""
    from modhub.compose.policy import ComposedPolicy, ComposeSettings, DiffusionParts
    from modhub.data.normstats import NormStats
    from modhub.guidance.critic import Critic
    from modhub.guidance.inference import build_inference

    out: list[tuple[str, str, Callable[[Tensor], Tensor]]] = []
    gen = torch.Generator().manual_seed(0)
    for algo in (r.name for r in _registered() if r.writes == "diffusion"):
        if algo not in cfg.algos:
            continue
        rec = build_algorithm(algo, "joint", cfg)
        place(rec, cfg.device)
        inf = rec.config.inference
        rule = f"{inf.candidates} candidates, {inf.selection}"
        out.append((algo, rule, cast(_Act, lambda s, r=rec: r.act(s, gen))))
        extra = EXTRA_LATENCY_RULES.get(algo, ())
        if "bc" in extra:
            bc = rec.policy(inference=inf.without_critic())
            out.append((algo, "bc: 1 sample", cast(_Act, lambda s, p=bc: p.act(s, gen))))
        if "compose" in extra:
            settings = ComposeSettings(mode="gradient")
            parts = DiffusionParts(denoiser=rec.actor.ema.module, schedule=rec.actor.schedule,
                                   sampler=rec.config.actor.sampler, inference=None,
                                   normstats=NormStats.identity(cfg.obs_dim, -np.ones(cfg.act_dim),
                                                                np.ones(cfg.act_dim)),
                                   act_dim=cfg.act_dim)
            critic = Critic(rec.critic).eval()
            composed = ComposedPolicy(parts, build_inference(settings.inference_config(1)), [critic])
            out.append(("compose", f"gradient shift (lambda {settings.lam}, every step)", composed.act_tensor))
    return out


#: Issue 12's latency targets, one thread: (key, what is measured, target ms).
LATENCY_TARGETS: tuple[tuple[str, str, float], ...] = (
    ("dql_rule", "DQL's rule: 1 state, 50 candidates, T = 5, softmax(min Q)", 1.5),
    ("one_action", "1 state, 1 action (DQL denoiser, T = 5)", 0.4),
    ("batch_256", "256 states, 1 action each (DQL denoiser, T = 5)", 5.0),
    ("idql_rule", "IDQL's rule: 1 state, 256 candidates, argmax min Q", 10.0),
)


def _target_policies(cfg: SpeedConfig, backend: str) -> dict[str, tuple[Any, Tensor]]:
    """The four targets' policies built once on ``backend`` (fresh weights, seeded: the same for every backend)."""
    from modhub.algos.policy import DiffusionPolicy, InferenceConfig

    torch.manual_seed(0)
    dql = build_algorithm(TARGET_RECIPES[0], "joint", cfg)
    idql = build_algorithm(TARGET_RECIPES[1], "joint", cfg)
    place(dql, cfg.device)
    place(idql, cfg.device)
    gen = torch.Generator().manual_seed(1)
    one = torch.randn(1, cfg.obs_dim, generator=gen).to(cfg.device)
    many = torch.randn(256, cfg.obs_dim, generator=gen).to(cfg.device)

    def build(rec: Any, inf: InferenceConfig) -> DiffusionPolicy:
        model = rec.actor.ema.module if inf.actor_network == "ema" else rec.actor.model
        critic = rec.inference_critic() if inf.needs_critic else None
        return DiffusionPolicy(model, rec.actor.schedule, rec.config.actor.sampler, inf, critic,
                               act_dim=cfg.act_dim, backend=backend)  # type: ignore[arg-type]

    bc = dql.config.inference.without_critic()
    rule256 = InferenceConfig(candidates=256, selection="argmax", q_network="target", actor_network="ema")
    return {"dql_rule": (build(dql, dql.config.inference), one), "one_action": (build(dql, bc), one),
            "batch_256": (build(dql, bc), many), "idql_rule": (build(idql, rule256), one)}


def top_ops(fn: Callable[[], object], calls: int = 5, k: int = 4) -> list[list[Any]]:
    """The ``k`` ATen operations with the most self time over ``calls`` calls: ``[[name, share], ...]``.

    Why in a latency record: a missed target must say what stands in the way, arithmetic
    (``aten::addmm``, ``aten::mish``) or overhead (many small operations, Python).
    """
    from torch.profiler import ProfilerActivity, profile

    fn()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(calls):
            fn()
    events = [e for e in prof.key_averages() if e.key.startswith("aten::")]
    total = sum(e.self_cpu_time_total for e in events) or 1.0
    events.sort(key=lambda e: e.self_cpu_time_total, reverse=True)
    return [[e.key, round(e.self_cpu_time_total / total, 3)] for e in events[:k]]


def measure_latency_targets(cfg: SpeedConfig) -> list[Record]:
    """Milliseconds per call of the four targets on each backend, and whether its actions equal the reference's.

    ``identical`` compares three consecutive calls from one seeded generator with the generic
    path's (``reference``); a backend that does not give identical actions must not be kept.
    """
    records = []
    built = {b: _target_policies(cfg, b) for b in cfg.latency_backends}
    reference = built.get("reference") or _target_policies(cfg, "reference")
    from torch.utils.flop_counter import FlopCounterMode

    for key, label, target in LATENCY_TARGETS:
        ref_pol, states = reference[key]
        gen = torch.Generator().manual_seed(7)
        want = [ref_pol.act(states, gen) for _ in range(3)]
        with FlopCounterMode(display=False) as counter:  # the generic path runs every product in Python's view
            ref_pol.act(states, torch.Generator().manual_seed(7))
        flops = int(counter.get_total_flops())
        for backend, pols in built.items():
            pol, st = pols[key]
            gen = torch.Generator().manual_seed(7)
            identical = all(torch.equal(w, pol.act(st, gen)) for w in want)
            run_gen = torch.Generator().manual_seed(0)
            t = time_calls(cast(_Call, lambda p=pol, x=st, g=run_gen: p.act(x, g)), cfg)
            resolved = pol.prepared.backend_for(st.shape[0] * pol.prepared.n)
            rec = t.ms_record("latency", "target_ms", params={"figure": key, "what": label, "backend": backend,
                                                              "resolved": resolved, "target_ms": target,
                                                              "gflop_per_call": flops / 1e9,
                                                              "identical": identical, "device": cfg.device})
            rec.params["met"] = rec.value <= target
            if not cfg.device.startswith("cuda"):  # CPU self time is what a CPU target is made of
                rec.params["top_ops"] = top_ops(cast(_Call, lambda p=pol, x=st, g=run_gen: p.act(x, g)))
            records.append(rec)
    return records


def measure_latency(cfg: SpeedConfig) -> list[Record]:
    """Milliseconds per ``act`` call; candidate selection (IDQL's rule) at batch 1 for each N; the targets."""
    set_threads(cfg.threads)
    gen = torch.Generator().manual_seed(1)
    records = []
    for algo, rule, act in _latency_policies(cfg):
        for b in cfg.latency_batches:
            states = torch.randn(b, cfg.obs_dim, generator=gen).to(cfg.device)
            with torch.no_grad():
                t = time_calls(cast(_Call, lambda a=act, s=states: a(s)), cfg)
            records.append(t.ms_record("latency", "act_ms", algo=algo, params={"batch": b, "rule": rule}))
    if SELECTION_RECIPE in cfg.algos:
        from modhub.algos.policy import InferenceConfig

        idql = build_algorithm(SELECTION_RECIPE, "joint", cfg)
        place(idql, cfg.device)
        state = torch.randn(1, cfg.obs_dim, generator=gen).to(cfg.device)
        for n in cfg.candidates:
            pol = idql.policy(inference=InferenceConfig(candidates=n, selection="argmax", q_network="target",
                                                        actor_network="ema"))
            with torch.no_grad():
                t = time_calls(cast(_Call, lambda p=pol: p.act(state, gen)), cfg)
            records.append(t.ms_record("latency", "select_ms", algo=SELECTION_RECIPE,
                                       params={"batch": 1, "candidates": n, "rule": "argmax min Q"}))
    if all(a in cfg.algos for a in TARGET_RECIPES):
        records += measure_latency_targets(cfg)
    return records


def measure_eval(cfg: SpeedConfig) -> list[Record]:
    """Env steps/s of ``run_episodes`` with a small tanh MLP (64, 64), as ``EpisodeStats.steps_per_s`` reports."""
    from modhub.eval import TorchPolicy, run_episodes
    from modhub.nn.mlp import mlp

    set_threads(cfg.threads)
    torch.manual_seed(0)
    policy = TorchPolicy(mlp(cfg.obs_dim, cfg.act_dim, (64, 64), "tanh", output_act="tanh"))
    records = []
    for n in cfg.eval_envs:
        episodes = n * cfg.eval_episodes_per_env
        run_episodes(policy, cfg.env_id, min(episodes, n), num_envs=n, seed=0)  # warm-up: imports, first make
        stats = [run_episodes(policy, cfg.env_id, episodes, num_envs=n, seed=1000 + i) for i in range(cfg.repeats)]
        rates = [s.steps_per_s for s in stats]
        records.append(Record("eval", "env_steps_per_s", statistics.median(rates), "steps/s", min=min(rates),
                              max=max(rates), repeats=len(rates),
                              params={"env": cfg.env_id, "envs": n, "episodes": episodes,
                                      "env_steps": int(statistics.median(s.env_steps for s in stats))}))
    return records


def machine_info() -> dict[str, Any]:
    """What the figures depend on: CPU, its matrix extensions, torch build, load when measured."""
    flags = _cpu_flags()
    model = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return {"cpu": model, "cores": os.cpu_count(),
            "matrix_extensions": sorted(f for f in flags if f.startswith("amx") or f in ("avx512_bf16", "avx512f")),
            "bf16": "native" if native_bf16() else "emulated",
            "torch": torch.__version__, "python": platform.python_version(), "code": code_version(),
            "loadavg_start": list(os.getloadavg()) if hasattr(os, "getloadavg") else None}


def run_speed(config: SpeedConfig | None = None, *, log: Callable[[str], None] | None = None) -> SpeedReport:
    """Run the selected sections in turn (never two measurements at once) and return every record."""
    cfg = config or SpeedConfig()
    cfg = cfg.model_copy(update={"device": resolve_device(cfg.device)})
    say = log or (lambda _msg: None)
    t0 = time.perf_counter()
    previous = torch.get_num_threads()
    set_threads(cfg.threads)
    machine = machine_info()
    if cfg.device.startswith("cuda"):
        machine["gpu"] = torch.cuda.get_device_name(cfg.device)
        machine["cuda"] = torch.version.cuda
    records: list[Record] = []
    notes: list[str] = []
    dataset = hopper_shaped_dataset(cfg.dataset_size, cfg.obs_dim, cfg.act_dim)
    try:
        if "limit" in cfg.sections:
            say("limit: matmul rates")
            records += measure_limit(cfg)
        if "sampling" in cfg.sections:
            say("sampling")
            records += measure_sampling(cfg, dataset)
        if "train" in cfg.sections:
            records += measure_training(cfg, dataset, say)
        if "profile" in cfg.sections:
            say("profile: dql joint and gfdt single steps")
            records += measure_profile(cfg, dataset)
        if "members" in cfg.sections:
            records += measure_members(cfg, dataset, say)
        if "latency" in cfg.sections:
            say("latency")
            records += measure_latency(cfg)
        if "eval" in cfg.sections:
            say("eval")
            try:
                records += measure_eval(cfg)
            except (ImportError, ModhubError) as exc:
                notes.append(f"eval not measured: {exc}")
    finally:
        torch.set_num_threads(previous)
    _add_limit_shares(records)
    machine["loadavg_end"] = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    return SpeedReport(records, machine, cfg.model_dump(mode="json"), notes, time.perf_counter() - t0)


def _add_limit_shares(records: Sequence[Record]) -> None:
    """Each step's achieved GFLOP/s as a share of the measured matmul rate at the step's shape, in its precision."""
    limit = {r.params["dtype"]: r.value for r in records
             if r.metric == "matmul_gflops" and r.params.get("shape") == STEP_SHAPE}
    for r in records:
        if r.metric in ("train_steps_per_s", "member_steps_per_s") and r.params["precision"] in limit:
            r.params["share_of_limit"] = r.params["achieved_gflops"] / limit[r.params["precision"]]
        if r.metric == "target_ms" and "fp32" in limit and r.params.get("gflop_per_call") is not None:
            r.params["matmul_floor_ms"] = r.params["gflop_per_call"] / limit["fp32"] * 1e3


#: issue 12's single-step targets on one thread (steps/s), and the share of the matmul rate they ask for
STEP_TARGETS: dict[tuple[str, str], float] = {("dql", "joint"): 20.0, ("dql", "gfdt"): 30.0}
STEP_SHARE_TARGET = 0.55
#: issue 12's members targets: member-steps/s of S members over the single-seed run's steps/s
MEMBER_TARGETS: dict[int, float] = {3: 1.6, 8: 2.0}
#: issue 12's memory target: peak RSS of a training run on a 1M-transition dataset
RSS_TARGET_MB = 450.0


def _eager_fp32(r: Record) -> bool:
    return r.params.get("precision") == "fp32" and not r.params.get("compiled")


def issue_targets(records: Sequence[Record]) -> list[list[str]]:
    """Issue 12's targets against this report's measurements, each missed one with what stands in its way.

    Computed from the records only (nothing is measured here): the arithmetic bound is the step's
    (or call's) matmul FLOPs at the measured matmul rate, and the profile says what else the
    step spends its time on. Rows: target, measured, goal, met, bound, what stands in the way.
    """
    limit = next((r.value for r in records if r.metric == "matmul_gflops" and r.params.get("shape") == STEP_SHAPE
                  and r.params.get("dtype") == "fp32"), None)
    profile = {(r.algo, r.mode): r for r in records if r.metric == "matmul_share_of_step"}
    top = {}
    for r in records:
        if r.metric == "op_self_ms_per_step" and r.params["op"] not in MATMUL_OPS and (r.algo, r.mode) not in top:
            top[(r.algo, r.mode)] = r
    rows: list[list[str]] = []

    def row(what: str, value: str, goal: str, met: bool, bound: str, why: str) -> None:
        rows.append([what, value, goal, "yes" if met else "no", bound, "" if met else why])

    for r in records:
        key = (r.algo or "", r.mode or "")
        if r.metric != "train_steps_per_s" or key not in STEP_TARGETS or not _eager_fp32(r):
            continue
        goal, gflop = STEP_TARGETS[key], r.params["gflop_per_step"]
        bound = limit / gflop if limit else None
        prof, other = profile.get(key), top.get(key)
        reasons = []
        if bound is not None and bound < goal:
            reasons.append(f"the goal is above the arithmetic bound: its {_fmt(gflop)} GFLOP at the measured "
                           f"{_fmt(limit)} GFLOP/s alone take {_fmt(1e3 / bound)} ms")
        if prof is not None:
            reasons.append(f"matmuls are {100 * prof.value:.0f}% of the profiled step"
                           + (f", the largest other op {other.params['op']} {100 * other.params['share_of_step']:.0f}%"
                              if other is not None else ""))
        row(f"{key[0]} {key[1]} steps/s", _fmt(r.value), f"≥ {_fmt(goal)}", r.value >= goal,
            f"{_fmt(bound)} steps/s" if bound else "", "; ".join(reasons))
        share = r.params.get("share_of_limit")
        if share is not None:
            row(f"{key[0]} {key[1]} share of the matmul rate", f"{100 * share:.0f}%",
                f"≥ {100 * STEP_SHARE_TARGET:.0f}%", share >= STEP_SHARE_TARGET, "100%",
                "the time the profile gives to non-matmul ops (activations, copies, optimiser, dispatch)"
                + (f": {100 * (1 - prof.value):.0f}% of the step" if prof is not None else ""))
    singles = {(r.algo, r.mode): r for r in records if r.metric == "member_steps_per_s" and r.params["members"] == 1}
    for r in records:
        size = r.params.get("members") if r.metric == "member_steps_per_s" else None
        if size not in MEMBER_TARGETS or r.params.get("ratio_vs_single") is None:
            continue
        goal, ratio = MEMBER_TARGETS[size], r.params["ratio_vs_single"]
        single = singles.get((r.algo, r.mode))
        s1 = single.params.get("share_of_limit") if single is not None else None
        sn = r.params.get("share_of_limit")
        why = ("stacking shares only the per-operation cost (dispatch, Python, small-kernel overhead); "
               "every member's arithmetic and elementwise work (Mish, Adam, the losses) still runs"
               + (f"; the matmul share goes from {100 * s1:.0f}% (S = 1) to {100 * sn:.0f}% (S = {size})"
                  if s1 is not None and sn is not None else ""))
        row(f"{r.algo} {r.mode or ''} members S = {size}".replace("  ", " "), f"{_fmt(ratio)}×", f"≥ {_fmt(goal)}×",
            ratio >= goal, f"{_fmt(1 / s1)}× (S = 1 at the rate)" if s1 else "", why)
    for r in records:
        if r.metric != "target_ms":
            continue
        floor = r.params.get("matmul_floor_ms")
        ops = ", ".join(f"{n[6:]} {100 * sh:.0f}%" for n, sh in r.params.get("top_ops", [])[:2])
        why = (f"the goal is below the arithmetic floor ({_fmt(floor)} ms)" if floor is not None and floor > r.params[
            "target_ms"] else f"{_fmt(r.value / floor)}× the arithmetic floor" if floor else "") + (
            f"; top ops {ops}" if ops else "")
        row(f"{r.params['what']} [{r.params['backend']}]", f"{_fmt(r.value)} ms", f"≤ {_fmt(r.params['target_ms'])} ms",
            bool(r.params["met"]), f"{_fmt(floor)} ms" if floor is not None else "", why)
    rss = [r for r in records if r.metric == "rss_peak_mb" and _eager_fp32(r)]
    if rss:
        worst = max(rss, key=lambda r: r.value)
        delta = next((d.value for d in records if d.metric == "rss_delta_mb" and (d.algo, d.mode) == (worst.algo,
                      worst.mode) and _eager_fp32(d)), None)
        size = worst.params.get("dataset_size")
        why = (f"before the case the process already holds {_fmt(worst.value - delta)} MiB (torch and modhub "
               f"imported; the {_fmt(size)}-transition dataset made, then only the sampler's copy of it kept); "
               f"the case adds {_fmt(delta)} MiB (networks, optimiser state with the torch._dynamo import "
               "torch.optim makes, activations)" if delta is not None else "")
        row(f"peak RSS, worst training case ({worst.algo} {worst.mode or ''})".replace(" )", ")"),
            f"{_fmt(worst.value)} MiB", f"≤ {_fmt(RSS_TARGET_MB)} MiB", worst.value <= RSS_TARGET_MB, "", why)
    return rows


# --------------------------------------------------------------------------- rendering


def _fmt(x: float | None) -> str:
    if x is None:
        return ""
    if x == 0 or not math.isfinite(x):
        return f"{x:g}"
    mag = abs(x)
    return f"{x:.3g}" if mag < 1000 else f"{x:,.0f}"


def tables(report: SpeedReport) -> list[tuple[str, list[str], list[list[str]]]]:
    """The report as (title, header, rows) tables: one renderer feeds both the terminal and Markdown."""
    recs = report.records
    out: list[tuple[str, list[str], list[list[str]]]] = []

    def spread(r: Record) -> str:
        return f"{_fmt(r.min)}–{_fmt(r.max)}" if r.min is not None else ""

    lim = [r for r in recs if r.section == "limit"]
    if lim:
        out.append(("Matmul rate (the physical limit)", ["shape m×k×n", "dtype", "GFLOP/s", "min–max"],
                    [[f"{r.params['shape']} {r.params['m']}×{r.params['k']}×{r.params['n']}", r.params["dtype"],
                      _fmt(r.value), spread(r)] for r in lim]))
    samp = [r for r in recs if r.section == "sampling"]
    if samp:
        out.append(("Dataset sampling (BatchSampler)", ["metric", "value", "unit", "min–max"],
                    [[r.metric, _fmt(r.value), r.unit, spread(r)] for r in samp]))
    tr = [r for r in recs if r.metric == "train_steps_per_s"]
    if tr:
        mem = {(r.algo, r.mode, r.params.get("precision"), r.metric): r.value for r in recs if r.section == "memory"}
        rows = []
        for r in tr:
            p = r.params
            share = p.get("share_of_limit")
            key = (r.algo, r.mode, p["precision"]) if not p.get("compiled") else None  # compiled: no memory
            rows.append([r.algo or "", r.mode or "", _variant(p), _fmt(r.value), spread(r),
                         _fmt(p.get("cost_vs_joint")), _fmt(p.get("speedup_vs_fp32")), _fmt(p.get("compile_s")),
                         _fmt(p["gflop_per_step"]), _fmt(p["achieved_gflops"]),
                         f"{100 * share:.0f}%" if share is not None else "",
                         *(_fmt(mem.get((*key, m))) if key else "" for m in ("state_mb", "activations_peak_mb",
                                                                             "rss_peak_mb", "rss_delta_mb"))])
        out.append(("Training steps (modhub.training.loop.train)",
                    ["algo", "mode", "precision", "steps/s", "min–max", "cost vs joint", "vs fp32 eager", "compile s",
                     "GFLOP/step", "GFLOP/s", "share of limit", "state MiB", "activations MiB", "RSS peak MiB",
                     "RSS Δ MiB"], rows))
    prof = [r for r in recs if r.metric == "op_self_ms_per_step"]
    if prof:
        out.append(("Profile of the single step (torch.profiler, self CPU time per step)",
                    ["algo", "mode", "rank", "operator", "ms/step", "calls/step", "share of step"],
                    [[r.algo or "", r.mode or "", str(r.params["rank"]), str(r.params["op"]), _fmt(r.value),
                      _fmt(r.params["calls_per_step"]), f"{100 * r.params['share_of_step']:.1f}%"] for r in prof]))
    mem_recs = [r for r in recs if r.metric == "member_steps_per_s"]
    if mem_recs:
        rows = []
        for r in mem_recs:
            p = r.params
            share = p.get("share_of_limit")
            guided = f" ({p['member_guidance']} guidance)" if p.get("member_guidance") else ""
            rows.append([r.algo or "", (r.mode or "") + guided, str(p["members"]), _fmt(r.value), spread(r),
                         _fmt(p["stacked_steps_per_s"]), _fmt(p.get("ratio_vs_single")), _fmt(p["gflop_per_step"]),
                         _fmt(p["achieved_gflops"]), f"{100 * share:.0f}%" if share is not None else ""])
        out.append(("Members: S seeds as one stacked model (one process, one thread)",
                    ["algo", "mode", "S", "member-steps/s", "min–max", "stacked steps/s", "ratio vs single",
                     "GFLOP/step", "GFLOP/s", "share of limit"], rows))
    tgt = [r for r in recs if r.metric == "target_ms"]
    if tgt:
        out.append(("Latency targets (issue 12; one thread)",
                    ["figure", "backend", "ms", "min–max", "target ms", "met", "identical to reference",
                     "top ops (share of ATen self time)"],
                    [[r.params["what"], r.params["backend"] + (f" ({r.params['resolved']})"
                                                              if r.params["resolved"] != r.params["backend"] else ""),
                      _fmt(r.value), spread(r), _fmt(r.params["target_ms"]), "yes" if r.params["met"] else "no",
                      "yes" if r.params["identical"] else "NO",
                      ", ".join(f"{n[6:]} {100 * sh:.0f}%" for n, sh in r.params.get("top_ops", []))] for r in tgt]))
    lat = [r for r in recs if r.section == "latency" and r.metric != "target_ms"]
    if lat:
        out.append(("Action latency", ["algo", "rule", "batch", "ms", "min–max"],
                    [[r.algo or "", str(r.params.get("rule", "")) if r.metric == "act_ms"
                      else f"select N={r.params['candidates']} ({r.params['rule']})", str(r.params["batch"]),
                      _fmt(r.value), spread(r)] for r in lat]))
    targets = issue_targets(recs)
    if targets:
        out.append(("Targets (issue 12) and what stands in the way",
                    ["target", "measured", "goal", "met", "arithmetic bound", "what stands in the way"], targets))
    ev = [r for r in recs if r.section == "eval"]
    if ev:
        out.append(("Evaluation (run_episodes)", ["env", "envs", "episodes", "env steps/s", "min–max"],
                    [[r.params["env"], str(r.params["envs"]), str(r.params["episodes"]), _fmt(r.value), spread(r)]
                     for r in ev]))
    return out


def render_markdown(report: SpeedReport, command: str) -> str:
    """The results file: the command that made it, the machine and its load, every table."""
    m = report.machine
    lines = ["# modhub bench speed", "", f"Made by `{command}` ({report.wall_s:.0f} s).", "",
             f"- machine: {m['cpu']}, {m['cores']} cores, extensions {', '.join(m['matrix_extensions']) or 'none'}, "
             f"bf16 {m.get('bf16', '?')}" + (" (the large bf16 square is not timed; bf16 cases run emulated)"
                                         if m.get("bf16") == "emulated" else ""),
             f"- torch {m['torch']}, Python {m['python']}, modhub {m['code']}, threads {report.config['threads']}, "
             f"device {report.config.get('device', 'cpu')}" + (f" ({m['gpu']}, CUDA {m.get('cuda')})" if m.get("gpu")
                                                             else ""),
             f"- load average (1/5/15 min) at start {m.get('loadavg_start')}, at end {m.get('loadavg_end')}",
             f"- sizes: hidden {report.config['hidden']}, T {report.config['diffusion_steps']}, batch "
             f"{report.config['batch']}, obs {report.config['obs_dim']}, act {report.config['act_dim']}; "
             f"{report.config['repeats']} repeats, median and min–max over repeats",
             ""]
    lines += [f"- note: {n}" for n in report.notes]
    for title, header, rows in tables(report):
        lines += [f"## {title}", "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        lines += ["| " + " | ".join(row) + " |" for row in rows]
        lines.append("")
    lines += ["Definitions: see the docstring of `modhub/bench/speed.py` (what each column measures).", ""]
    return "\n".join(lines)


def records_json(report: SpeedReport) -> list[dict[str, Any]]:
    """``--json``: the list of records (each names algo/mode where relevant, metric, value, unit)."""
    return [r.to_json() for r in report.records]


def summary_line(records: Sequence[Record]) -> str | None:
    """One line for the terminal: the GFDT step cost relative to joint, per diffusion recipe."""
    parts = [f"{r.algo} gfdt step = {r.params['cost_vs_joint']:.2f}× joint "
             f"({_variant(r.params)})" for r in records
             if r.metric == "train_steps_per_s" and r.mode == "gfdt" and "cost_vs_joint" in r.params]
    return "; ".join(parts) or None


__all__ = [
    "ALGOS",
    "LATENCY_TARGETS",
    "MATMUL_OPS",
    "MEMBER_CASES",
    "MEMBER_TARGETS",
    "PROFILE_CASES",
    "RSS_TARGET_MB",
    "SECTIONS",
    "STEP_TARGETS",
    "TRAIN_CASES",
    "Record",
    "SavedTensorTracker",
    "SpeedConfig",
    "SpeedReport",
    "Timing",
    "build_algorithm",
    "build_members",
    "hopper_shaped_dataset",
    "issue_targets",
    "machine_info",
    "measure_latency_targets",
    "measure_members_case",
    "measure_train_case",
    "records_json",
    "render_markdown",
    "run_speed",
    "state_bytes",
    "step_flops",
    "summary_line",
    "tables",
    "time_calls",
]
