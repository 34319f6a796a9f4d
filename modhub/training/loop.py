"""The one training loop for every offline algorithm (DQL, EDP, IDQL, IQL/TD critics, GFDT modes).

A recipe implements ``modhub.nn.algorithm.Algorithm`` (named modules, optimisers, schedulers,
EMAs, frozen names, ``update(batch, step)``); this loop owns everything around it:

- **Seeding.** A fresh run calls ``seed_everything(config.seed)``. Batches come from the
  sampler's own seeded ``torch.Generator`` (build it with the same seed and batch size); everything a
  recipe draws (noise, timesteps, dropout) comes from the global torch/NumPy/Python generators.
- **Exact resume.** Every ``ckpt_every`` steps (and at the end) the loop checkpoints the
  trainable modules, optimisers, schedulers, EMA shadows, the sampler's state, the recipe's
  ``extra_state``, the three global RNG states and its own state (history, the partial log
  window). Calling :func:`train` again with the same ``checkpoint_dir`` resumes from the newest
  checkpoint and reproduces an uninterrupted run bit for bit (tested). The checkpoint is taken
  after the step's evaluation, and evaluation hooks run with the RNG states saved and restored
  around them, so how often one evaluates never changes the trained weights.
- **Gradient clipping** per optimiser name (``grad_clip``), applied by a pre-step hook on each
  optimiser, so a recipe calls ``opt.step()`` as usual; the pre-clip norm is logged as
  ``grad_norm/<name>``, and a non-finite norm stops the run *before* the step corrupts weights.
- **Divergence guard.** Any non-finite metric, or a metric whose name contains ``"loss"`` with
  ``|value| > explode_threshold``, raises :class:`TrainingDiverged` naming the step, the metric
  and the last good checkpoint; nothing is written after the bad step, and parameters are
  checked finite before every checkpoint, so the newest checkpoint on disk is always good.
- **Stopping.** With a checkpoint directory, the first SIGINT (Ctrl-C) or SIGTERM lets the current
  step finish, checkpoints it and raises :class:`TrainingInterrupted`, so a stopped run loses no
  step and resumes from exactly there; a second signal acts at once, as it would without the loop.
- **Frozen modules** (``algorithm.frozen``) are set to eval mode with gradients off once, must
  not appear in any optimiser, are not checkpointed (their weights come from the hub) and their
  sha256 is re-checked at every checkpoint, at the end and on resume.
- **Members** (``algorithm.members = S``, :class:`modhub.algos.members.Members`): S seeds trained as
  one stacked model. ``update`` returns ``(S,)`` tensors; every member has its own log windows,
  history and evaluations (each member evaluated as its own single-seed recipe), its own
  gradient-norm clipping, and its own divergence guard: a member with a non-finite or exploding
  metric (or gradient norm) stops alone, its gradients are zeroed from then on, and it appears in
  ``TrainResult.members[m].summary["diverged"]``; only when every member has stopped does the run
  raise :class:`TrainingDiverged`. Checkpoints hold the stacked tensors, the members' generator
  states and every member's records, so a resume is exact (tested bitwise).
- **Metrics** are returned by recipes as detached tensors and read in one conversion per step
  (one ``tolist`` instead of one ``.item()`` per metric).
- **Records.** Metrics are averaged over each ``log_every`` window into ``history``; evaluation
  hooks' metrics go to ``evals``; ``time/step_ms`` (sampling + update + EMA), ``time/sample_ms``
  and the peak resident memory are recorded per window. Peak memory is ``ru_maxrss`` (the
  process's high-water mark, so it includes importing torch, ~220 MB): tracemalloc cannot see
  torch's C++ tensor allocations and slows every Python allocation, so it is not used. On CUDA,
  ``torch.cuda.max_memory_allocated`` is recorded too. ``metrics.json`` is written atomically
  next to the checkpoints at every checkpoint and at the end; the caller embeds
  :attr:`TrainResult.history` in the artifact it writes.
"""

from __future__ import annotations

import contextlib
import hashlib
import math
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, cast, runtime_checkable

import torch
from pydantic import Field, field_validator
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from torch import Tensor, nn
from torch.optim import Optimizer

from modhub.config import FrozenConfig, seed_everything, set_threads
from modhub.errors import ConfigError, TrainingDiverged, TrainingInterrupted
from modhub.nn.algorithm import Algorithm
from modhub.training.checkpoint import (
    CHECKPOINTS,
    capture_rng_state,
    latest_checkpoint,
    load_checkpoint,
    restore_rng_state,
    save_checkpoint,
    write_json_atomic,
)
from modhub.training.request import Precision as Precision

METRICS_FILE = "metrics.json"
# Config fields that change the numbers: a resume must use the same values.
_RESUME_FIELDS = ("seed", "batch_size", "grad_clip")




def precision_context(precision: Precision) -> contextlib.AbstractContextManager[Any]:
    """The autocast region one update runs in: bf16 matmuls on the CPU's matrix units, fp32 state.

    Why autocast and not bf16 weights: Adam's moments and small updates (lr 3e-4 times a gradient)
    vanish in bf16's 8-bit mantissa; autocast keeps every parameter, gradient and moment fp32 and
    only casts matmul/linear inputs. The one place this is decided (the loop and ``bench speed``).
    """
    if precision == "fp32":
        return contextlib.nullcontext()
    if precision == "bf16":
        return torch.autocast("cpu", dtype=torch.bfloat16)
    raise ConfigError(f"unknown precision {precision!r}; choose fp32 or bf16")


class LoopConfig(FrozenConfig):
    """Settings of the loop itself (the recipe's hyperparameters live in the recipe's config)."""

    steps: int = Field(ge=1, description="total gradient updates (a resume continues up to this)")
    batch_size: int = Field(256, ge=1)
    seed: int = Field(0, ge=0)
    ckpt_every: int | None = Field(None, ge=1, description="checkpoint period in steps; None: only at the end")
    ckpt_seconds: float | None = Field(
        600.0, gt=0, description="also checkpoint at the first log-window boundary this long after the last "
                                 "checkpoint (a run killed at a session's end loses at most this much work)")
    eval_every: int | None = Field(None, ge=1, description="evaluation-hook period; None: only at the end")
    log_every: int = Field(100, ge=1, description="metrics are averaged over windows of this many steps")
    grad_clip: float | dict[str, float] | None = Field(
        None, description="max global gradient norm: one value for every optimiser, or per optimiser name"
    )
    explode_threshold: float | None = Field(1e8, gt=0, description="|loss| above this stops the run")
    threads: int | None = Field(None, ge=1, description="torch intra-op threads; None: MODHUB_THREADS (default 1)")
    keep_checkpoints: int = Field(2, ge=1)
    precision: Precision = Field("fp32", description="bf16: each update under CPU bf16 autocast (fp32 master "
                                                     "weights, gradients and optimiser state)")

    @field_validator("grad_clip")
    @classmethod
    def _positive_clip(cls, v: float | dict[str, float] | None) -> float | dict[str, float] | None:
        values = v.values() if isinstance(v, dict) else [] if v is None else [v]
        if any(not (x > 0 and math.isfinite(x)) for x in values):
            raise ValueError(f"grad_clip values must be positive and finite, got {v}")
        return v


@runtime_checkable
class BatchSampler(Protocol):
    """Where batches come from; ``modhub.data.sampler.BatchSampler`` implements it.

    The sampler owns its batch size and its seeded generator (so the batch stream depends on
    ``(data, seed, batch_size)`` alone); the loop checks ``sampler.batch_size`` against
    ``LoopConfig.batch_size`` when the sampler exposes it. ``state_dict`` may hold tensors and
    must continue the stream bit for bit after ``load_state_dict``.
    """

    def sample(self) -> Mapping[str, Tensor]: ...

    def state_dict(self) -> Mapping[str, Any]: ...

    def load_state_dict(self, state: Mapping[str, Any]) -> None: ...


EvalHook = Callable[[int, Algorithm], Mapping[str, float]]
"""Called with the number of completed steps and the algorithm; returns metrics (e.g. returns)."""


@dataclass
class TrainResult:
    """What a run produced; ``history``/``evals`` are JSON-ready and identical across resumes (timings aside)."""

    steps: int
    history: list[dict[str, float]]
    evals: list[dict[str, float]]
    summary: dict[str, Any]
    checkpoint: Path | None = None
    metrics_path: Path | None = None
    members: list[TrainResult] | None = None

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"steps": self.steps, "history": self.history, "evals": self.evals,
                               "summary": self.summary}
        if self.members is not None:
            out["members"] = [m.to_json() for m in self.members]
        return cast(dict[str, Any], _json_safe(out))


# --------------------------------------------------------------------------- helpers


def module_digest(module: nn.Module) -> str:
    """sha256 over a module's state (names, dtypes, shapes, bytes): equal digests mean equal weights."""
    h = hashlib.sha256()
    for name, t in module.state_dict().items():
        t = t.detach().to("cpu").contiguous()
        h.update(f"{name}|{t.dtype}|{tuple(t.shape)}|".encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def peak_rss_mb() -> float:
    """Process peak resident set size in MiB (``ru_maxrss``: KiB on Linux, bytes on macOS)."""
    try:
        import resource
    except ImportError:  # Windows
        return float("nan")
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / (1024 * 1024) if sys.platform == "darwin" else peak / 1024


def _json_safe(obj: Any) -> Any:
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    return obj


@contextlib.contextmanager
def _isolated(modules: Mapping[str, nn.Module]) -> Iterator[None]:
    """Run side work (evaluation, checkpointing) without disturbing training.

    RNG states and train/eval flags are put back afterwards. Not only for hooks that sample:
    libraries imported lazily may draw from the global RNGs (importing ``rich`` advances
    Python's ``random``), which would make a run depend on when its side work happened.
    """
    rng = capture_rng_state()
    flags = [(sub, sub.training) for m in modules.values() for sub in m.modules()]
    try:
        yield
    finally:
        restore_rng_state(rng)
        for sub, flag in flags:
            sub.training = flag


class _Window:
    """Running sums of one log window (saved in checkpoints so windows survive a resume)."""

    def __init__(self) -> None:
        self.sums: dict[str, float] = {}
        self.count = 0
        self.step_s = 0.0
        self.sample_s = 0.0

    def add(self, metrics: Mapping[str, float], step_s: float, sample_s: float) -> None:
        sums = self.sums
        for k, v in metrics.items():
            sums[k] = sums.get(k, 0.0) + v
        self.count += 1
        self.step_s += step_s
        self.sample_s += sample_s

    def flush(self, step: int) -> dict[str, float]:
        n = max(self.count, 1)
        rec: dict[str, float] = {"step": step}
        rec.update({k: v / n for k, v in self.sums.items()})
        rec["time/step_ms"] = 1e3 * self.step_s / n
        rec["time/sample_ms"] = 1e3 * self.sample_s / n
        rec["mem/peak_rss_mb"] = peak_rss_mb()
        if torch.cuda.is_available() and torch.cuda.is_initialized():  # type: ignore[no-untyped-call]  # unannotated in torch
            rec["mem/cuda_peak_mb"] = torch.cuda.max_memory_allocated() / 2**20
        self.__init__()  # type: ignore[misc]
        return rec

    def state(self) -> dict[str, Any]:
        return {"sums": dict(self.sums), "count": self.count, "step_s": self.step_s, "sample_s": self.sample_s}

    def load(self, state: Mapping[str, Any]) -> None:
        self.sums = {str(k): float(v) for k, v in state["sums"].items()}
        self.count = int(state["count"])
        self.step_s = float(state["step_s"])
        self.sample_s = float(state["sample_s"])


class _Clipper:
    """Per-optimiser gradient clipping installed as ``Optimizer`` pre-step hooks.

    Members (``members=S``): every parameter has a leading member axis, each member's norm is its
    own and is clipped on its own; a member with a non-finite norm (or one already stopped, in
    ``stopped``) has its gradients zeroed and is reported in ``bad`` instead of stopping the run.
    """

    def __init__(self, optimizers: Mapping[str, Optimizer], clip: float | dict[str, float] | None,
                 members: int | None = None) -> None:
        self.norms: dict[str, Any] = {}
        self.members = members
        self.stopped: set[int] = set()
        self.bad: dict[int, tuple[str, float]] = {}
        self._handles: list[Any] = []
        if clip is None:
            return
        limits = dict.fromkeys(optimizers, float(clip)) if not isinstance(clip, dict) else dict(clip)
        unknown = set(limits) - set(optimizers)
        if unknown:
            raise ConfigError(f"grad_clip names {sorted(unknown)} are not optimisers of this algorithm "
                              f"(it has {sorted(optimizers)})")
        for name, limit in limits.items():
            self._handles.append(optimizers[name].register_step_pre_hook(self._hook(name, limit)))

    def _hook(self, name: str, limit: float) -> Callable[..., None]:
        def hook(opt: Optimizer, args: Any, kwargs: Any) -> None:
            params = [p for g in opt.param_groups for p in g["params"] if p.grad is not None]
            if not params:
                return
            if self.members is not None:
                self._clip_members(name, params, limit)
                return
            norm = float(torch.nn.utils.clip_grad_norm_(params, limit, foreach=True))
            if not math.isfinite(norm):
                raise _NonFiniteGrad(name, norm)
            self.norms[f"grad_norm/{name}"] = norm
        return hook

    def _clip_members(self, name: str, params: list[nn.Parameter], limit: float) -> None:
        """``clip_grad_norm_`` per member: the same coefficient rule, ``limit/(norm + 1e-6)`` capped at 1."""
        # the hook passes only parameters that have a gradient
        grads = [cast(Tensor, p.grad) for p in params]
        assert self.members is not None
        per_tensor = torch.stack([torch.linalg.vector_norm(g.reshape(self.members, -1), dim=1)
                                  for g in grads])
        norms = torch.linalg.vector_norm(per_tensor, dim=0)
        coef = (limit / (norms + 1e-6)).clamp(max=1.0)
        finite = torch.isfinite(norms)
        values = norms.tolist()
        for m, ok in enumerate(finite.tolist()):
            if not ok and m not in self.stopped:
                self.bad[m] = (name, values[m])
        if self.stopped or not bool(finite.all()):
            keep = finite.clone()
            for m in self.stopped:
                keep[m] = False
            coef = torch.where(keep, coef, torch.zeros_like(coef))
        for g in grads:
            g.mul_(coef.view(-1, *([1] * (g.dim() - 1))))
        self.norms[f"grad_norm/{name}"] = norms

    def remove(self) -> None:
        for h in self._handles:
            h.remove()
        self._handles.clear()


class _NonFiniteGrad(Exception):
    def __init__(self, name: str, norm: float) -> None:
        super().__init__(name, norm)
        self.name, self.norm = name, norm


def _validate(algorithm: Algorithm) -> tuple[dict[str, nn.Module], dict[str, nn.Module]]:
    for attr in ("modules", "optimizers", "schedulers", "emas", "frozen", "update"):
        if not hasattr(algorithm, attr):
            raise ConfigError(f"{type(algorithm).__name__} is not an Algorithm: it has no {attr!r} "
                              "(see modhub.nn.algorithm.Algorithm)")
    modules = dict(algorithm.modules)
    frozen_names = set(algorithm.frozen)
    missing = frozen_names - set(modules)
    if missing:
        raise ConfigError(f"frozen names {sorted(missing)} are not modules of {type(algorithm).__name__} "
                          f"(modules: {sorted(modules)})")
    frozen = {n: modules[n] for n in sorted(frozen_names)}
    trainable = {n: m for n, m in modules.items() if n not in frozen_names}
    frozen_ids = {id(p): n for n, m in frozen.items() for p in m.parameters()}
    for opt_name, opt in algorithm.optimizers.items():
        for group in opt.param_groups:
            for p in group["params"]:
                if id(p) in frozen_ids:
                    raise ConfigError(f"optimiser {opt_name!r} holds parameters of frozen module "
                                      f"{frozen_ids[id(p)]!r}; a frozen guidance must have no optimiser state")
    return trainable, frozen


def _check_frozen(frozen: Mapping[str, nn.Module], digests: Mapping[str, str], step: int) -> None:
    for name, module in frozen.items():
        if module_digest(module) != digests[name]:
            raise ConfigError(f"frozen module {name!r} changed during training (detected at step {step}); "
                              "the algorithm must not write to a frozen guidance")


def _check_finite_params(modules: Mapping[str, nn.Module], step: int) -> None:
    for name, module in modules.items():
        for pname, p in module.named_parameters():
            if not bool(torch.isfinite(p).all()):
                raise TrainingDiverged(f"parameter {name}.{pname} is not finite after step {step}; "
                                       "checkpoint not written, the previous one is kept")


# --------------------------------------------------------------------------- the loop


def train(
    algorithm: Algorithm,
    sampler: BatchSampler,
    config: LoopConfig,
    *,
    checkpoint_dir: str | Path | None = None,
    hooks: Sequence[EvalHook] = (),
    resume: bool = True,
    progress: bool | None = None,
    description: str = "train",
) -> TrainResult:
    """Run ``algorithm`` for ``config.steps`` updates on batches from ``sampler``.

    With a ``checkpoint_dir`` that already holds checkpoints, ``resume=True`` continues from the
    newest one (it must come from the same seed, batch size and clipping); ``resume=False``
    refuses rather than mixing two runs in one directory. ``progress=None`` shows a rich progress
    bar only on a terminal. Raises :class:`TrainingDiverged` on a NaN/inf/exploding loss.
    """
    set_threads(config.threads)
    trainable, frozen = _validate(algorithm)
    sampler_bs = getattr(sampler, "batch_size", None)
    if sampler_bs is not None and sampler_bs != config.batch_size:
        raise ConfigError(f"the sampler draws batches of {sampler_bs}, the loop config says batch_size="
                          f"{config.batch_size}; build the sampler with the config's batch size")
    optimizers = dict(algorithm.optimizers)
    schedulers = dict(algorithm.schedulers)
    emas = dict(sorted(algorithm.emas.items()))
    for module in frozen.values():
        module.requires_grad_(False)
        module.eval()
    for module in trainable.values():
        module.train()
    frozen_digests = {n: module_digest(m) for n, m in frozen.items()}
    stateful = hasattr(algorithm, "extra_state") and hasattr(algorithm, "load_extra_state")
    members: int | None = getattr(algorithm, "members", None)
    if members is not None and hooks and not hasattr(algorithm, "member"):
        raise ConfigError("evaluation hooks in a members run need algorithm.member(index) (modhub.algos.members)")
    rows_n = members or 1

    ckpt_dir = Path(checkpoint_dir) if checkpoint_dir is not None else None
    histories: list[list[dict[str, float]]] = [[] for _ in range(rows_n)]
    history = histories[0]
    evals: list[dict[str, float]] = []
    member_evals: list[list[dict[str, float]]] = [[] for _ in range(rows_n)]
    windows = [_Window() for _ in range(rows_n)]
    window = windows[0]
    stopped: dict[int, dict[str, Any]] = {}  # members run: member -> the step and metric that stopped it
    start = 0
    resumed_from: int | None = None
    last_ckpt = latest_checkpoint(ckpt_dir, CHECKPOINTS) if ckpt_dir is not None else None
    if last_ckpt is not None:
        if not resume:
            raise ConfigError(f"{ckpt_dir} already holds checkpoints (newest {last_ckpt.name}); pass resume=True "
                              "to continue that run or choose an empty directory")
        # Read and check first, restore after: a refused resume leaves the algorithm untouched.
        ck = load_checkpoint(last_ckpt)
        loop = ck.extra_state.get("loop")
        if not isinstance(loop, dict):
            raise ConfigError(f"{last_ckpt} was not written by the training loop (no loop state)")
        saved_cfg = loop["config"]
        now_cfg = config.model_dump(mode="json")
        diff = [f"{k}: {saved_cfg.get(k)!r} -> {now_cfg[k]!r}" for k in _RESUME_FIELDS
                if saved_cfg.get(k) != now_cfg[k]]
        if diff:
            raise ConfigError(f"cannot resume {last_ckpt}: the run's settings changed ({'; '.join(diff)})")
        if loop["frozen_digests"] != frozen_digests:
            raise ConfigError(f"cannot resume {last_ckpt}: the frozen modules differ from the ones it was trained "
                              f"with ({sorted(loop['frozen_digests'])} digests do not match)")
        if ck.step > config.steps:
            raise ConfigError(f"{last_ckpt} is at step {ck.step}, past steps={config.steps}")
        if ck.rng_state is None:
            raise ConfigError(f"{last_ckpt} has no RNG state; exact resume is impossible")
        load_checkpoint(last_ckpt, modules=trainable, optimizers=optimizers, schedulers=schedulers, emas=emas)
        sampler.load_state_dict(loop["sampler"])
        if stateful and loop.get("algorithm") is not None:
            algorithm.load_extra_state(loop["algorithm"])  # type: ignore[attr-defined]
        evals = list(loop["evals"])
        if members is None:
            history = histories[0] = list(loop["history"])
            window.load(loop["window"])
        else:
            saved = loop.get("members")
            if not isinstance(saved, dict) or len(saved.get("histories", ())) != members:
                raise ConfigError(f"cannot resume {last_ckpt}: it was not written by a run of {members} members")
            histories = [list(h) for h in saved["histories"]]
            member_evals = [list(e) for e in saved.get("evals", [[] for _ in range(members)])]
            history = histories[0]
            for w, st in zip(windows, saved["windows"], strict=True):
                w.load(st)
            stopped = {int(k): dict(v) for k, v in saved["stopped"].items()}
        restore_rng_state(ck.rng_state)
        start = resumed_from = ck.step
    else:
        seed_everything(config.seed)

    def save(done: int) -> Path:
        assert ckpt_dir is not None
        if members is None:
            _check_finite_params(trainable, done)
        else:
            for m in _nonfinite_members(trainable, members):
                stopped.setdefault(m, {"step": done - 1, "metric": "parameters", "value": None})
        _check_frozen(frozen, frozen_digests, done)
        loop_state = {
            "config": config.model_dump(mode="json"),
            "history": history,
            "evals": evals,
            "window": window.state(),
            "frozen_digests": frozen_digests,
            "sampler": dict(sampler.state_dict()),
            "algorithm": algorithm.extra_state() if stateful else None,  # type: ignore[attr-defined]
        }
        if members is not None:
            loop_state["members"] = {"histories": histories, "evals": member_evals,
                                     "windows": [w.state() for w in windows],
                                     "stopped": {str(k): v for k, v in stopped.items()}}
        path = save_checkpoint(ckpt_dir, done, modules=trainable, optimizers=optimizers, schedulers=schedulers,
                               emas=emas, extra_state={"loop": loop_state}, keep=config.keep_checkpoints)
        write_metrics(done)
        return path

    def summary(done: int, wall: float, work: float, aside: float) -> dict[str, Any]:
        ran = done - start
        return {
            "steps_run": ran,
            "wall_s": wall,
            "steps_per_s": ran / wall if wall > 0 and ran else None,
            "mean_step_ms": 1e3 * work / ran if ran else None,
            "loop_overhead_us": 1e6 * max(wall - work - aside, 0.0) / ran if ran else None,
            "peak_rss_mb": peak_rss_mb(),
            "resumed_from": resumed_from,
            "grad_clip": config.grad_clip,
            "frozen": sorted(frozen),
            "config": config.model_dump(mode="json"),
        }

    metrics_path = ckpt_dir / METRICS_FILE if ckpt_dir is not None else None
    t_start = time.perf_counter()
    work_s = 0.0  # sampling + update + EMA
    aside_s = 0.0  # evaluation hooks and checkpoints: not loop overhead

    def write_metrics(done: int, diverged: dict[str, Any] | None = None) -> None:
        if metrics_path is None:
            return
        payload = {"steps": done, "history": history, "evals": evals,
                   "summary": summary(done, time.perf_counter() - t_start, work_s, aside_s)}
        if members is not None:
            payload["members"] = [{"history": h, "evals": member_evals[m], "diverged": stopped.get(m)}
                                  for m, h in enumerate(histories)]
        if diverged is not None:
            payload["diverged"] = diverged
        write_json_atomic(metrics_path, _json_safe(payload))

    clipper = _Clipper(optimizers, config.grad_clip, members)
    clipper.stopped = set(stopped)
    threshold = config.explode_threshold
    log_every, steps = config.log_every, config.steps
    ckpt_every = config.ckpt_every if ckpt_dir is not None else None
    # time-based checkpoints fall on log-window boundaries, so a resumed run's windows are whole
    ckpt_seconds = config.ckpt_seconds if ckpt_dir is not None else None
    eval_every = config.eval_every
    perf = time.perf_counter
    last_ckpt_at = perf()
    done = start
    bar = _Bar(progress, description, steps, start)
    stop = _StopOnSignal(ckpt_dir is not None)
    try:
        for step in range(start, steps):
            t0 = perf()
            batch = sampler.sample()
            t1 = perf()
            try:
                with precision_context(config.precision):
                    raw = algorithm.update(batch, step)
            except _NonFiniteGrad as exc:
                record = {"step": step, "metric": f"grad_norm/{exc.name}", "value": exc.norm}
                write_metrics(done, _json_safe(record))
                raise TrainingDiverged(
                    f"training diverged at step {step}: gradient norm of optimiser {exc.name!r} is {exc.norm} "
                    f"(stopped before its step); {_last_good(ckpt_dir)}") from None
            for ema in emas.values():
                ema.update(step)
            t2 = perf()
            rows = _rows(raw, rows_n)
            if clipper.norms:
                norm_rows = _rows(clipper.norms, rows_n)
                clipper.norms = {}
            else:
                norm_rows = None
            if members is None:
                metrics = rows[0]
                for k, v in metrics.items():
                    if not math.isfinite(v) or (threshold is not None and "loss" in k and abs(v) > threshold):
                        why = "is not finite" if not math.isfinite(v) else f"exceeds explode_threshold={threshold:g}"
                        write_metrics(done, _json_safe({"step": step, "metric": k, "value": v}))
                        raise TrainingDiverged(f"training diverged at step {step}: {k} = {v:.6g} {why}; "
                                               f"{_last_good(ckpt_dir)}")
                if norm_rows is not None:
                    metrics.update(norm_rows[0])
                window.add(metrics, t2 - t0, t1 - t0)
            else:
                for m, (opt_name, norm) in clipper.bad.items():
                    stopped.setdefault(m, {"step": step, "metric": f"grad_norm/{opt_name}", "value": norm})
                clipper.bad = {}
                for m, metrics in enumerate(rows):
                    if m in stopped:
                        continue
                    bad = _bad_metric(metrics, threshold)
                    if bad is not None:
                        stopped[m] = {"step": step, "metric": bad[0], "value": bad[1]}
                        continue
                    if norm_rows is not None:
                        metrics.update(norm_rows[m])
                    windows[m].add(metrics, t2 - t0, t1 - t0)
                clipper.stopped = set(stopped)
                if len(stopped) == members:
                    write_metrics(done, _json_safe({"members": stopped}))
                    first = min(stopped.values(), key=lambda r: r["step"])
                    raise TrainingDiverged(f"training diverged: every member stopped (first at step {first['step']}: "
                                           f"{first['metric']} = {first['value']}); {_last_good(ckpt_dir)}")
            work_s += t2 - t0
            done = step + 1
            last = done == steps
            if done % log_every == 0 or last:
                for m, (hist, win) in enumerate(zip(histories, windows, strict=True)):
                    if m not in stopped:
                        hist.append(win.flush(done))
                bar.log(done, history[-1] if history else {})
            else:
                bar.advance(done)
            if hooks and ((eval_every is not None and done % eval_every == 0) or last):
                ta = perf()
                if members is None:
                    rec: dict[str, float] = {"step": done}
                    with _isolated(algorithm.modules):
                        for hook in hooks:
                            rec.update({k: float(v) for k, v in hook(done, algorithm).items()})
                    evals.append(rec)
                else:  # each running member evaluated as its own single-seed recipe
                    for m in range(members):
                        if m in stopped:
                            continue
                        rec = {"step": done}
                        with _isolated(algorithm.modules):
                            one = algorithm.member(m)  # type: ignore[attr-defined]
                            for hook in hooks:
                                rec.update({k: float(v) for k, v in hook(done, one).items()})
                        member_evals[m].append(rec)
                aside_s += perf() - ta
            due_by_time = (ckpt_seconds is not None and done % log_every == 0
                           and perf() - last_ckpt_at >= ckpt_seconds)
            if ckpt_dir is not None and ((ckpt_every is not None and done % ckpt_every == 0) or last or due_by_time):
                ta = perf()
                with _isolated(algorithm.modules):
                    last_ckpt = save(done)
                last_ckpt_at = perf()
                aside_s += last_ckpt_at - ta
            if stop.signum is not None and not last:
                if last_ckpt is None or CHECKPOINTS.step_of(last_ckpt.name) != done:
                    with _isolated(algorithm.modules):
                        last_ckpt = save(done)
                raise TrainingInterrupted(
                    f"stopped by {signal.Signals(stop.signum).name} after step {done} of {steps}; checkpoint "
                    f"{last_ckpt} saved: run the same command again to resume from it", stop.signum)
    finally:
        stop.restore()
        clipper.remove()
        bar.close()
    _check_frozen(frozen, frozen_digests, done)
    wall = time.perf_counter() - t_start
    if metrics_path is not None and start == steps:
        write_metrics(done)  # already finished: refresh the file, nothing ran
    overall = summary(done, wall, work_s, aside_s)
    member_results = None
    if members is not None:
        member_results = [
            TrainResult(steps=done if m not in stopped else int(stopped[m]["step"]), history=h, evals=member_evals[m],
                        summary={**overall, "member": m, "diverged": stopped.get(m)}, checkpoint=last_ckpt,
                        metrics_path=metrics_path)
            for m, h in enumerate(histories)]
    return TrainResult(steps=done, history=history, evals=evals, summary=overall,
                       checkpoint=last_ckpt, metrics_path=metrics_path, members=member_results)


class _StopOnSignal:
    """Notes the first SIGINT/SIGTERM of a checkpointed run so the loop can stop after a saved step.

    Why: a long run stopped by Ctrl-C or a scheduler's SIGTERM would otherwise lose every step since
    its last checkpoint (up to ``ckpt_seconds``, ten minutes by default). The first signal only sets
    ``signum`` and gives both signals back their previous handlers, so a second one acts at once
    (Ctrl-C twice still stops mid-step). Handlers can be set from the main thread only; elsewhere
    (a thread pool running the loop) nothing is installed and signals keep their meaning.
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self, active: bool) -> None:
        self.signum: int | None = None
        self._previous: dict[int, Any] = {}
        if active and threading.current_thread() is threading.main_thread():
            for sig in self.SIGNALS:
                self._previous[sig] = signal.signal(sig, self._note)

    def _note(self, signum: int, _frame: Any) -> None:
        self.signum = signum
        self.restore()  # the handlers are gone: this runs once

    def restore(self) -> None:
        """Put the handlers found at the start back (idempotent)."""
        previous, self._previous = self._previous, {}
        for sig, handler in previous.items():
            signal.signal(sig, handler if handler is not None else signal.SIG_DFL)


def _rows(raw: Mapping[str, Any], n: int) -> list[dict[str, float]]:
    """An update's metrics as ``n`` rows of floats (one per member), read in one conversion.

    Tensors (0-dim for one run, ``(S,)`` for members) are stacked and read with a single
    ``tolist`` instead of one ``.item()`` each; plain floats are shared by every row.
    """
    tensor_keys = [k for k, v in raw.items() if isinstance(v, Tensor)]
    values: dict[str, list[float]] = {}
    if tensor_keys:
        parts = []
        for k in tensor_keys:
            v = raw[k].detach().reshape(-1).to(torch.float32)
            if v.numel() == 1 and n > 1:
                v = v.expand(n)
            if v.numel() != n:
                raise ConfigError(f"metric {k!r} has {raw[k].numel()} values for {n} member(s)")
            parts.append(v)
        values = dict(zip(tensor_keys, torch.stack(parts).tolist(), strict=True))
    return [{k: values[k][m] if k in values else float(v) for k, v in raw.items()} for m in range(n)]


def _bad_metric(metrics: Mapping[str, float], threshold: float | None) -> tuple[str, float] | None:
    """The first metric that stops a run: non-finite, or a loss above ``threshold``."""
    for k, v in metrics.items():
        if not math.isfinite(v) or (threshold is not None and "loss" in k and abs(v) > threshold):
            return k, v
    return None


def _nonfinite_members(modules: Mapping[str, nn.Module], members: int) -> list[int]:
    """Members with a non-finite parameter (every stacked tensor has the member axis first)."""
    ok = torch.ones(members, dtype=torch.bool)
    for module in modules.values():
        for p in module.parameters():
            ok &= torch.isfinite(p.detach().reshape(members, -1)).all(dim=1)
    return [m for m, good in enumerate(ok.tolist()) if not good]


def _last_good(ckpt_dir: Path | None) -> str:
    if ckpt_dir is None:
        return "no checkpoint_dir was given, so there is no checkpoint to resume from"
    last = latest_checkpoint(ckpt_dir, CHECKPOINTS)
    if last is None:
        return f"no checkpoint had been written yet in {ckpt_dir}"
    return (f"the last good checkpoint is kept at {last}; lower the learning rate, set grad_clip or "
            "explode_threshold, then resume or restart")


class _Bar:
    """A rich progress bar with the latest window's losses; redraw throttled to ~10 Hz."""

    def __init__(self, enabled: bool | None, description: str, total: int, start: int) -> None:
        console = Console(stderr=True)
        self.enabled = console.is_terminal if enabled is None else enabled
        self._next = 0.0
        if not self.enabled:
            return
        self.progress = Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                                 TimeRemainingColumn(), TextColumn("{task.fields[metrics]}"), console=console)
        self.progress.start()
        self.task = self.progress.add_task(description, total=total, completed=start, metrics="")

    def advance(self, done: int) -> None:
        if self.enabled:
            now = time.monotonic()
            if now >= self._next:
                self._next = now + 0.1
                self.progress.update(self.task, completed=done)

    def log(self, done: int, record: Mapping[str, float]) -> None:
        if self.enabled:
            shown = "  ".join(f"{k}={v:.4g}" for k, v in record.items()
                              if "loss" in k or k in ("time/step_ms",))
            self.progress.update(self.task, completed=done, metrics=shown)

    def close(self) -> None:
        if self.enabled:
            self.progress.stop()
