"""Training entry points: a typed request and a dataset in, versionable safetensors artifacts out (no database).

:func:`run_request` trains what a :class:`~modhub.training.request.TrainRequest` asks for with the
recipe it names (:mod:`modhub.algos.recipes`): a guidance recipe (``iql``, ``td``) writes one
``guidance`` artifact; a diffusion recipe (``dql``, ``edp``, ``idql``) trains in one of the modes of
:mod:`modhub.algos.common` and writes the ``diffusion`` artifact, plus, when the run trained a
critic (``joint``, ``unfreeze``), that critic as its own ``guidance`` artifact, so the joint critic
can be swapped or reused later. Nothing here names a recipe: what a recipe writes, which modes
it trains and what a given guidance must offer in each are its registry entry's.
:func:`train_guidance` and :func:`train_diffusion` are the same with the request's fields as keywords.

Why this layer exists: the recipes (:mod:`modhub.algos`) know the maths, the loop
(:mod:`modhub.training.loop`) knows seeding, resume and divergence; someone must turn a dataset
into batches in the right frame, pick the weights that leave the run, and write a manifest that
rebuilds and explains them. Publishing is the caller's (the hub): every artifact comes back as a
:class:`TrainedArtifact` with a description of its lineage (:class:`Parent`) that the hub turns
into registry edges.

Decisions (recorded in every manifest's ``training``/``details``):

- **Frame.** Batches are normalised by a :class:`NormStats` computed on the training data under
  the recipe's data conventions (raw for DQL, EDP on locomotion, IQL and TD; rewards ×
  1000/(max − min episode return) for IDQL; the domain's reward rule on AntMaze and Adroit,
  :mod:`modhub.algos.domains`; ``zscore`` + ``return_range`` for ``conventions="cleandiffuser"``).
  Modes that start from a given guidance (``gfdt``, ``unfreeze``, ``gai``) train in the
  *guidance's own* normalisation instead (its stored numbers, and the recipe's ``data`` is set to
  its conventions), because the frozen critic only understands states in its frame; on the
  guidance's own dataset the two are the same statistics (same digest).
- **Capabilities.** A given guidance must offer what the recipe's mode needs (its registry
  entry: Q differentiable in the action for a Q-loss through it, V for IQL training to continue);
  anything less is refused before training, naming what is missing.
- **Weights that leave.** A guidance artifact holds the *online* critic (``q/``, plus ``v/`` for
  IQL), the network the gradient trained and the one GFDT freezes. The critic a joint/unfreeze
  run trained also holds its *target* network (``q_target/``, ``details.target_network``). A
  diffusion artifact holds the denoiser the recipe's inference rule samples from
  (``InferenceConfig.actor_network``: online for DQL/EDP, EMA for IDQL), its schedule and sampler,
  its inference rule translated to :mod:`modhub.guidance.inference` (the composer's vocabulary),
  and (``details.selection_critic``) which network of its own critic artifact its ``act()`` ranked
  candidates with: ``q_target`` for DQL, EDP and IDQL with ``InferenceConfig.q_network="target"``
  (the references' ``critic_target``), ``q`` otherwise. The composer uses exactly that network
  for that critic artifact, so a policy rebuilt from artifacts acts as the recipe's ``act()`` does.
- **Q statistics** (``details.q_stats``) are the min-over-heads Q on the guidance's own data
  sketch, mapped into its frame: the same estimator the composer applies to the other side's
  sketch (:func:`modhub.guidance.critic.q_on_sketch`), so the two are comparable. Their format is
  :class:`modhub.compose.checks.QStats`; both sides use :func:`modhub.guidance.critic.q_statistics`.
- **Alignment before GFDT.** The check needs :mod:`modhub.compose` (the same layer as this one,
  so not importable here); the caller runs it and passes the report as ``alignment=``. A FAIL
  verdict raises :class:`IncompatibleComposition` unless ``force=True``; a missing report is
  refused too unless forced. Either way the verdict and ``forced`` are recorded.
- **Published settings per task and domain.** The dataset's D4RL task name (``metadata["name"]`` or
  the imported file's name, :func:`modhub.algos.tasks.task_name`) and its environment's domain
  pick the recipe's published rows (gradient clipping, η, learning rate, max-Q backup, reward
  rule, expectile), recorded in ``training.recipe`` and ``training.domain``; the batch is the
  recipe's (``batch_size``: IDQL 512) unless the request gives one.
- **Resume.** ``out_dir/checkpoints`` holds the loop's checkpoints; calling again with the same
  ``out_dir`` and the same request resumes exactly (``out_dir/run.json`` pins the run's full
  configuration, so a different run never continues another's checkpoints).
"""

from __future__ import annotations

import copy
import json
import math
import os
import shutil
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal, Protocol

import numpy as np
import torch
from pydantic import Field
from torch import Tensor

from modhub.algos.common import CRITIC_TRAINING_MODES, GUIDED_TRAINING_MODES, DataConventions
from modhub.algos.domains import domain_settings
from modhub.algos.members import Members
from modhub.algos.policy import InferenceConfig
from modhub.algos.recipes import DEFAULT_BATCH, GivenCritic, Recipe, RunFacts, apply_overrides, get_recipe
from modhub.algos.tasks import task_name
from modhub.artifacts.codecs import (
    SELECTION_CRITIC_KEY,
    TARGET_MODULE,
    dataset_from_artifact,
    decode_modules,
    diffusion_artifact_parts,
    guidance_artifact_parts,
    normstats_from_artifact,
    sketch_from_artifact,
)
from modhub.artifacts.io import Artifact, write_artifact
from modhub.artifacts.manifest import Manifest
from modhub.config import FrozenConfig, canonical_digest, code_version, resolve_device, seed_everything
from modhub.data.dataset import OfflineDataset
from modhub.data.normstats import NormStats
from modhub.data.sampler import BatchSampler, MemberBatchSampler
from modhub.data.sketch import DatasetSketch
from modhub.diffusion.samplers import run_sampler
from modhub.diffusion.schedules import make_schedule
from modhub.errors import ConfigError, IncompatibleComposition, ManifestError, ShapeMismatch
from modhub.guidance.capabilities import Q_GRAD, Q, V
from modhub.guidance.critic import Critic, q_on_sketch, q_statistics
from modhub.nn.critics import TwinQ, VNetwork
from modhub.training.checkpoint import CHECKPOINTS, latest_checkpoint
from modhub.training.device import place
from modhub.training.loop import EvalHook, LoopConfig, TrainResult, module_digest, train
from modhub.training.request import DEFAULT_CKPT_EVERY, RunOptions, TrainRequest

RUN_FILE = "run.json"
CURVE_POINTS = 50  # training-curve records kept in an artifact's details (evenly spaced windows)
#: what each critic capability means, for the error that names a missing one
_MEANING = {Q: "Q(s, a) values", Q_GRAD: "Q differentiable in the action",
            V: "a value network V(s), which IQL-style critics have"}
#: how a run is handed its inputs besides the request (everything else is the request's)
_CALL_KEYS = ("out_dir", "guidance", "policy", "alignment", "progress", "resume", "continue_from")


class AlignmentReport(Protocol):
    """What ``train_diffusion`` needs from a compatibility report (``modhub.compose.checks.CompatReport``)."""

    @property
    def verdict(self) -> Any: ...  # read-only: a CompatReport is frozen

    def summary(self) -> str: ...

    def model_dump(self, *, mode: str = ...) -> dict[str, Any]: ...


@dataclass(frozen=True)
class Parent:
    """One lineage edge the caller should record for an output.

    ``source`` names which input the parent is: ``dataset`` (the training data), ``guidance``
    (the given guidance artifact), ``policy`` (the diffusion policy a TD critic evaluated) or
    ``output`` (another artifact of the same run, by ``sha256``: a joint diffusion's critic).
    """

    relation: Literal["trained_on", "guided_by", "init_from", "composed_of"]
    source: Literal["dataset", "guidance", "policy", "output"]
    sha256: str | None = None
    attrs: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class TrainedArtifact:
    """One artifact a run wrote: where, its sha256 and manifest, and the lineage to record."""

    kind: Literal["guidance", "diffusion"]
    role: Literal["guidance", "diffusion", "critic"]
    path: Path
    sha256: str
    manifest: Manifest
    lineage: tuple[Parent, ...]


@dataclass(frozen=True)
class TrainingData:
    """A dataset with the facts an artifact records about it: its sketch, the action box, identity.

    ``handed_over`` (:meth:`take`): the caller gives the run the only reference to the arrays, so
    the run lets go of them once its sampler holds its normalised copy (issue 12, memory: a
    1M-transition dataset is 106 MB that a training run otherwise holds twice to the end). What
    the run writes afterwards needs only the facts kept here (``env_id``, dims, digest).
    """

    sketch: DatasetSketch
    action_low: tuple[float, ...]
    action_high: tuple[float, ...]
    env_id: str
    obs_dim: int
    act_dim: int
    digest: str
    handed_over: bool = False
    _arrays: list[OfflineDataset | None] = field(default_factory=list, repr=False, compare=False)

    @property
    def dataset(self) -> OfflineDataset:
        """The arrays; after :meth:`release` an error that says so (a bug if anything asks then)."""
        ds = self._arrays[0] if self._arrays else None
        if ds is None:
            raise ConfigError(f"the arrays of dataset {self.digest[:12]} were released once the run's sampler had "
                              "copied them; read the facts kept on TrainingData instead (this is a modhub bug)")
        return ds

    def release(self) -> None:
        """Let go of the arrays if the caller handed them over (:meth:`take`); else keep them."""
        if self.handed_over and self._arrays:
            self._arrays[0] = None

    @classmethod
    def take(cls, artifact: Artifact) -> TrainingData:
        """:meth:`of` a dataset artifact whose caller keeps no other reference to it (the hub's runs)."""
        return replace(cls.of(artifact), handed_over=True)

    @classmethod
    def _with(cls, dataset: OfflineDataset, sketch: DatasetSketch, low: tuple[float, ...],
              high: tuple[float, ...]) -> TrainingData:
        return cls(sketch, low, high, dataset.env_id, dataset.obs_dim, dataset.act_dim, dataset.digest(),
                   False, [dataset])

    @classmethod
    def of(cls, source: OfflineDataset | Artifact | TrainingData) -> TrainingData:
        """From a verified dataset artifact (its stored sketch and bounds) or an in-memory dataset.

        An in-memory dataset's action box is its metadata's ``action_low``/``action_high`` when
        recorded, else the data's range: the rule ``dataset_to_artifact`` applies, so the same
        data gets the same bounds whether it went through the hub or not.
        """
        if isinstance(source, TrainingData):
            return source
        if isinstance(source, Artifact):
            m = source.manifest
            if m.kind != "dataset":
                raise ConfigError(f"expected a dataset artifact to train on, got a {m.kind} artifact "
                                  f"({source.sha256[:12]})")
            if m.action_low is None or m.action_high is None:
                raise ManifestError(f"dataset artifact {source.sha256[:12]} records no action bounds")
            return cls._with(dataset_from_artifact(source), sketch_from_artifact(source), tuple(m.action_low),
                             tuple(m.action_high))
        if not isinstance(source, OfflineDataset):
            raise ConfigError(f"train on an OfflineDataset or a dataset Artifact, got {type(source).__name__}")
        md, n = source.metadata, source.act_dim
        low = np.broadcast_to(md.get("action_low", source.actions.min(axis=0)), (n,))
        high = np.broadcast_to(md.get("action_high", source.actions.max(axis=0)), (n,))
        return cls._with(source, DatasetSketch.from_dataset(source), tuple(float(x) for x in low),
                         tuple(float(x) for x in high))

    def normstats(self, conventions: DataConventions) -> NormStats:
        return NormStats.compute(self.dataset, obs=conventions.obs, reward=conventions.reward,
                                 action_low=self.action_low, action_high=self.action_high)



# ---------------------------------------------------------------------------------------------- helpers
def short_budget_ema(window: int = 100) -> dict[str, Any]:
    """Overrides giving the acting (EMA) policy a ``window``-step average from step 0, for short runs.

    Why: the published schedules hold the EMA copy, which is the network that acts, at its initial
    weights for 1000 steps and then average over about 1000 more (DQL/EDP 0.995 every 5 steps from
    step 1000; IDQL 0.999 every step). Over a budget of a few thousand steps that evaluates a policy
    that is still mostly its initialisation: at 1500 steps DQL's EMA is 61 % initial weights.
    Runs of the published length keep the published schedule; this is for demos and small presets.
    """
    if window < 1:
        raise ConfigError(f"an EMA window is at least one step, got {window}")
    return {"actor.ema.decay": 1.0 - 1.0 / window, "actor.ema.every": 1, "actor.ema.start": 0,
            "actor.ema.before_start": "copy"}



def _q_on_own_sketch(critic: TwinQ, normstats: NormStats, sketch: DatasetSketch) -> dict[str, Any]:
    return q_statistics(q_on_sketch(critic, normstats, sketch))


def _finite(x: Any) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(float(x))


def _metrics(result: TrainResult) -> dict[str, float]:
    """Final losses (the last log window), throughput and memory, all finite floats."""
    s = result.summary
    out: dict[str, float] = {"steps": float(result.steps)}
    for key in ("steps_per_s", "mean_step_ms", "peak_rss_mb", "wall_s"):
        if _finite(s.get(key)):
            out[key] = float(s[key])
    if result.history:
        last = result.history[-1]
        for key, value in last.items():
            if key != "step" and _finite(value) and ("loss" in key or key in ("q", "v", "td_target", "eta")):
                out[f"final/{key}"] = float(value)
        if _finite(last.get("time/step_ms")):
            out["final/step_ms"] = float(last["time/step_ms"])
    return out


def _curve(history: Sequence[Mapping[str, float]]) -> dict[str, Any]:
    """At most :data:`CURVE_POINTS` evenly spaced log windows (first and last always kept)."""
    n = len(history)
    idx = sorted({round(i * (n - 1) / (CURVE_POINTS - 1)) for i in range(CURVE_POINTS)}) if n > CURVE_POINTS \
        else list(range(n))
    points = [{k: float(v) for k, v in history[i].items() if _finite(v)} for i in idx]
    return {"windows": n, "points": points}


def _check_run_dir(out_dir: Path, run: Mapping[str, Any]) -> None:
    """Pin ``out_dir`` to one run: resuming with other settings would mix two runs' checkpoints."""
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / RUN_FILE
    digest = canonical_digest(run)
    if path.exists():
        try:
            saved = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise ConfigError(f"{path} is unreadable ({exc}); remove {out_dir} to start over") from None
        if saved.get("digest") != digest:
            raise ConfigError(f"{out_dir} holds another training run (its {RUN_FILE} differs from these settings); "
                              "choose another out_dir, or remove it to start over")
        return
    tmp = path.with_suffix(".partial")
    tmp.write_text(json.dumps({"digest": digest, "run": run}, indent=1, sort_keys=True, default=str), encoding="utf-8")
    tmp.replace(path)


CONTINUED_FILE = "continued.json"


def _budget_free(run: Mapping[str, Any]) -> dict[str, Any]:
    """``run`` without its step budget: what must match for a longer run to continue a shorter one."""
    out: dict[str, Any] = json.loads(json.dumps(run, default=str))
    out.get("options", {}).pop("steps", None)
    return out


def _differences(a: Any, b: Any, path: str = "") -> list[str]:
    """Dotted paths where two JSON values differ, ``path: a -> b`` (for an error that names them)."""
    if isinstance(a, dict) and isinstance(b, dict):
        return [d for k in sorted(set(a) | set(b)) for d in _differences(a.get(k), b.get(k), f"{path}.{k}".strip("."))]
    return [] if a == b else [f"{path or '(top)'}: {a!r} -> {b!r}"]


def continue_run(out_dir: Path, run: Mapping[str, Any], source: Path) -> dict[str, Any] | None:
    """Start ``out_dir`` from the newest checkpoint of ``source``: the same run, checkpointed short of this budget.

    Why: the loop resumes bit for bit, and with a schedule that does not depend on the budget (the
    references' constant learning rate, step-counted EMA) a run's state at step N *is* the state of
    the run trained to N. So a budget that turns out too short costs only the extra steps, and a
    longer run stopped early (a probe stopped once its curve had flattened) gives the run of any
    budget past its newest checkpoint: what counts is that checkpoint's step, not the budget
    ``source`` asked for. Refused, naming the fields, when anything but the budget differs: a recipe
    whose settings depend on the budget (a cosine schedule anneals over it) would make a different
    run. Returns what is recorded in the artifacts' details, or None when ``out_dir`` already holds
    its own checkpoints (an interrupted continuation resumes from those).
    """
    if latest_checkpoint(out_dir / "checkpoints", CHECKPOINTS) is not None:
        return _read_continued(out_dir)
    try:
        saved = json.loads((source / RUN_FILE).read_text(encoding="utf-8"))["run"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ConfigError(f"cannot continue from {source}: it holds no readable {RUN_FILE} ({exc})") from None
    diff = _differences(_budget_free(saved), _budget_free(run))
    if diff:
        raise ConfigError(f"cannot continue from {source}: it is another run, not this one at another budget "
                          f"({'; '.join(diff[:4])}{' ...' if len(diff) > 4 else ''})")
    last = latest_checkpoint(source / "checkpoints", CHECKPOINTS)
    if last is None:
        raise ConfigError(f"cannot continue from {source}: it has no checkpoint (was it kept with --keep-run?)")
    old, new = CHECKPOINTS.step_of(last.name), int(run["options"]["steps"])
    assert old is not None  # latest_checkpoint returns only folders of the layout
    if old >= new:
        raise ConfigError(f"cannot continue from {source}: its newest checkpoint is at step {old}, and this run "
                          f"asks for {new}; a continuation must ask for more")
    dest = out_dir / "checkpoints"
    dest.mkdir(parents=True, exist_ok=True)
    tmp = dest / f".{last.name}.partial"
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(last, tmp)
    tmp.replace(dest / last.name)  # complete or absent: a copy cut short is never taken for a checkpoint
    record = {"run": source.name, "steps": old, "checkpoint": last.name}
    (out_dir / CONTINUED_FILE).write_text(json.dumps(record, indent=1), encoding="utf-8")
    return record


def _read_continued(out_dir: Path) -> dict[str, Any] | None:
    try:
        found = json.loads((out_dir / CONTINUED_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return found if isinstance(found, dict) else None


def _frame_record(stats: NormStats) -> dict[str, Any]:
    return {"obs": stats.obs_convention, "reward": stats.reward_convention, "reward_scale": stats.reward_scale,
            "reward_shift": stats.reward_shift, "normstats_digest": stats.digest()}


def _base_manifest(kind: str, algo: str, data: TrainingData, stats: NormStats, opts: RunOptions) -> dict[str, Any]:
    return {"kind": kind, "algo": algo, "env_id": data.env_id, "obs_dim": data.obs_dim, "act_dim": data.act_dim,
            "action_low": data.action_low, "action_high": data.action_high, "dataset_digest": data.digest,
            "normstats_digest": stats.digest(), "code_version": code_version(), "seed": opts.seed}

def loop_config(algorithm: Any, opts: RunOptions) -> LoopConfig:
    """The loop's settings: the run's options plus the recipe's per-optimiser clipping (recorded in manifests)."""
    assert opts.batch_size is not None  # resolved to the recipe's before the loop
    loop = LoopConfig(steps=opts.steps, batch_size=opts.batch_size, seed=opts.seed, ckpt_every=opts.ckpt_every,
                      log_every=min(opts.log_every, opts.steps), threads=opts.threads, eval_every=opts.eval_every,
                      precision=opts.precision)
    if getattr(algorithm, "grad_clip", None):
        loop = loop.model_copy(update={"grad_clip": dict(algorithm.grad_clip)})
    return loop


def _sampler(data: TrainingData, stats: NormStats, opts: RunOptions,
             seeds: Sequence[int] | None) -> BatchSampler | MemberBatchSampler:
    """The run's batches, made before its networks; then a handed-over dataset's arrays are let go.

    Why first: the networks' optimisers import ``torch._dynamo`` (about 74 MB, ``torch.optim``'s
    constructors do), so a sampler built after them would hold its copy beside the dataset's
    arrays and that import at once; built first, the arrays are gone before the networks exist.
    The sampler draws from its own generators, so the order changes no number.
    """
    assert opts.batch_size is not None
    sampler: BatchSampler | MemberBatchSampler
    if seeds is not None:
        sampler = MemberBatchSampler(data.dataset, opts.batch_size, seeds=list(seeds), normstats=stats,
                                     device=opts.device)
    else:
        sampler = BatchSampler(data.dataset, opts.batch_size, seed=opts.seed, normstats=stats, device=opts.device)
    data.release()  # the sampler holds the run's copy now
    return sampler


def _run_loop(algorithm: Any, sampler: BatchSampler | MemberBatchSampler, opts: RunOptions, out_dir: Path, *,
              progress: bool | None, resume: bool, description: str, hooks: Sequence[EvalHook] = ()) -> TrainResult:
    loop = loop_config(algorithm, opts)
    place(algorithm, opts.device, graphs=opts.cuda_graphs)
    try:
        return train(algorithm, sampler, loop, checkpoint_dir=out_dir / "checkpoints", resume=resume,
                     progress=progress, description=description, hooks=hooks)
    finally:
        if opts.device != "cpu":  # artifacts, Q statistics and sketches are computed and written on the CPU
            place(algorithm, "cpu")


def check_seeds(seeds: Sequence[int]) -> tuple[int, ...]:
    """A members run's seeds: at least one, non-negative, all different."""
    out = tuple(int(s) for s in seeds)
    if not out:
        raise ConfigError("--seeds needs at least one seed")
    if any(s < 0 for s in out):
        raise ConfigError(f"seeds must be non-negative, got {list(out)}")
    if len(set(out)) != len(out):
        raise ConfigError(f"seeds must differ, got {list(out)}")
    return out


def member_dir(out_dir: Path, seed: int) -> Path:
    """Where member ``seed`` of a members run writes its artifacts."""
    return out_dir / "members" / f"seed-{seed}"


def _members_record(run: Mapping[str, Any], seeds: Sequence[int], seed: int) -> dict[str, Any]:
    """What a member's manifest says about the run it came from (``details.members``)."""
    return {"run": canonical_digest(dict(run))[:16], "seeds": list(seeds), "seed": seed, "stacked": True}


def _each_member(members: Members, result: TrainResult, seeds: Sequence[int], opts: RunOptions,
                 out: Path) -> list[tuple[Any, TrainResult, RunOptions, Path, int]]:
    """The members that finished, each as (single-seed recipe, its result, its options, its folder, seed).

    A member that diverged writes nothing (as its single-seed run would not); the run's
    ``metrics.json`` says where it stopped. Every member diverging was already an error in the loop.
    """
    assert result.members is not None
    out_list = []
    for m, seed in enumerate(seeds):
        res = result.members[m]
        if res.summary.get("diverged") is not None:
            continue
        out_list.append((members.member(m), res, opts.model_copy(update={"seed": seed}), member_dir(out, seed), seed))
    return out_list


class EvalOptions(FrozenConfig):
    """Periodic evaluation during a diffusion run (the learning curve; the paper's Table 5 and Figure 2).

    Every ``every`` steps (and at the end) the recipe's own inference rule (``algorithm.act``: the
    target critic for selection, as the authors' code does) is rolled out for ``episodes`` episodes
    in the dataset's environment, episode i from seed ``seed + i``, its noise seeded with ``seed``.
    The loop runs hooks with the RNG states saved and restored, so evaluating never changes the
    trained weights. Seeds default far from the final evaluation's (0, 1, ...), so a curve is never
    the same rollouts as the reported score.
    """

    every: int = Field(ge=1)
    episodes: int = Field(5, ge=1)
    seed: int = Field(10_000, ge=0)
    num_envs: int = Field(5, ge=1)


def _eval_hook(env_id: str, stats: NormStats, ev: EvalOptions) -> EvalHook:
    """``eval/score`` (D4RL-normalised, when the environment has reference returns) and ``eval/return``."""

    def hook(step: int, algorithm: Any) -> dict[str, float]:
        from modhub.eval import evaluate

        generator = torch.Generator().manual_seed(ev.seed)

        def policy(obs: np.ndarray) -> np.ndarray:
            s = stats.normalize_obs(torch.from_numpy(np.ascontiguousarray(obs, dtype=np.float32)))
            return algorithm.act(s, generator).cpu().numpy()  # type: ignore[no-any-return]

        result = evaluate(policy, env_id, ev.episodes, ev.seed, ev.num_envs)
        out = {"eval/return": result.return_mean}
        if result.normalized_score is not None:
            out["eval/score"] = result.normalized_score
            if result.normalized_ci95 is not None:  # the curve's panel draws the score with its interval
                out["eval/score_ci95_low"], out["eval/score_ci95_high"] = result.normalized_ci95
        return out

    return hook


def _write(out_dir: Path, role: str, tensors: Mapping[str, Any], manifest: Manifest, kind: str,
           lineage: Sequence[Parent]) -> TrainedArtifact:
    path = out_dir / f"{role}.safetensors"
    sha = write_artifact(path, tensors, manifest)
    return TrainedArtifact(kind=kind, role=role, path=path, sha256=sha, manifest=manifest,  # type: ignore[arg-type]
                           lineage=tuple(lineage))


def _guidance_artifact(*, role: str, algo: str, critic: TwinQ, value: VNetwork | None, data: TrainingData,
                       stats: NormStats, opts: RunOptions, result: TrainResult, training: dict[str, Any],
                       details: dict[str, Any], out_dir: Path, lineage: Sequence[Parent],
                       target: TwinQ | None = None) -> TrainedArtifact:
    q_stats = _q_on_own_sketch(critic, stats, data.sketch)
    tensors, arch, parts = guidance_artifact_parts(critic, value, normstats=stats, sketch=data.sketch, q_stats=q_stats,
                                                   target=target)
    manifest = Manifest(**_base_manifest("guidance", algo, data, stats, opts), architecture=arch,
                        training=training, metrics=_metrics(result),
                        details={**parts, **details, "q_network": "online",
                                 **({"target_network": TARGET_MODULE} if target is not None else {}),
                                 "curve": _curve(result.history)})
    return _write(out_dir, role, tensors, manifest, "guidance", lineage)



# ---------------------------------------------------------------------------------------------- policies of TD critics
def _policy_next_actions(policy: Artifact, critic_stats: NormStats, act_dim: int) -> Callable[[Tensor], Tensor]:
    """``a' ~ π(·|s')`` from a diffusion artifact, states mapped from the critic's frame into the policy's."""
    m = policy.manifest
    if m.kind != "diffusion":
        raise ConfigError(f"a TD critic's policy must be a diffusion artifact, got a {m.kind} artifact")
    if m.act_dim != act_dim:
        raise ShapeMismatch(f"policy artifact {policy.sha256[:12]} has act_dim {m.act_dim}, the data {act_dim}")
    denoiser = decode_modules(policy, ("denoiser",))["denoiser"]
    denoiser.requires_grad_(False)
    source = f"diffusion artifact {policy.sha256[:12]}"
    schedule_config, sampler = m.diffusion_details(source).sampling(source)
    schedule = make_schedule(schedule_config)
    own = normstats_from_artifact(policy)
    same = own.digest() == critic_stats.digest()

    def next_actions(obs: Tensor) -> Tensor:
        s = obs if same else own.normalize_obs(critic_stats.denormalize_obs(obs))
        if next(denoiser.parameters()).device != s.device:  # the run was placed on another device
            denoiser.to(s.device)
        return run_sampler(sampler, denoiser, s, schedule, act_dim=act_dim, generator=None, grad=False)

    return next_actions




# ---------------------------------------------------------------------------------------------- the entry points
def run_request(request: TrainRequest, dataset: OfflineDataset | Artifact | TrainingData, *, out_dir: str | Path,
                guidance: Artifact | Sequence[Artifact] | None = None, policy: Artifact | None = None,
                alignment: AlignmentReport | Sequence[AlignmentReport | None] | None = None,
                progress: bool | None = False, resume: bool = True,
                continue_from: str | os.PathLike[str] | None = None) -> list[list[TrainedArtifact]]:
    """Train what ``request`` asks for on ``dataset``; per member (one list for one seed), its artifacts.

    ``continue_from``: a kept run folder of this same request at another budget, whose newest checkpoint is
    short of this one's; that checkpoint starts this one (:func:`continue_run`), and the artifacts'
    ``details.continued_from`` says so.

    ``guidance`` (gfdt, unfreeze, gai) is the verified guidance artifact the request names, with
    ``alignment``, its compatibility report against this dataset (see the module docstring), or, for a
    members run, a list of them, one per member seed in seed order (each member guided by its own);
    ``policy`` (td) the diffusion artifact whose critic to learn. A diffusion run returns the
    diffusion artifact first, then the critic it trained (joint, unfreeze).
    """
    recipe = get_recipe(request.recipe.algo)
    recipe.check_mode(request.recipe.mode)
    if request.options.seeds is not None:
        check_seeds(request.options.seeds)
    source = Path(continue_from) if continue_from is not None else None
    if recipe.writes == "guidance":
        if guidance is not None or request.guidance is not None:
            raise ConfigError(f"{recipe.name} trains a guidance and takes no --guidance")
        return _train_guidance(recipe, request, dataset, policy=policy, out_dir=Path(out_dir), progress=progress,
                               resume=resume, continue_from=source)
    if policy is not None or request.policy is not None:
        raise ConfigError(f"{recipe.name} samples its own actions; a policy is for the td guidance recipe")
    return _train_diffusion(recipe, request, dataset, guidance=guidance, alignment=alignment,
                            out_dir=Path(out_dir), progress=progress, resume=resume, continue_from=source)


def _keywords(kwargs: dict[str, Any], **fixed: Any) -> tuple[TrainRequest, dict[str, Any]]:
    """Split the keyword API's arguments into the request and the call's inputs (artifacts, folder, switches)."""
    call = {k: kwargs.pop(k) for k in _CALL_KEYS if k in kwargs}
    for key in ("guidance", "policy"):
        art = call.get(key)
        if isinstance(art, Sequence):  # one guidance per member seed
            kwargs[key] = tuple(a.sha256 for a in art)
        elif art is not None:
            kwargs[key] = art.sha256  # the request names what the run was handed
    if "out_dir" not in call:
        raise ConfigError("a training run needs out_dir (its checkpoints and artifacts go there)")
    return TrainRequest.of(**kwargs, **fixed), call


def train_guidance(dataset: OfflineDataset | Artifact | TrainingData, **kwargs: Any) -> TrainedArtifact:
    """Train a guidance recipe (IQL, TD); write ``out_dir/guidance.safetensors``.

    Keywords: the request's fields (:meth:`TrainRequest.of`: ``algo``, ``steps``, ``seed``, ``hidden``,
    ``backup``, ``overrides``, ...) and the call's inputs (``out_dir``, ``policy``: a diffusion artifact
    for a TD critic of that policy, ``progress``, ``resume``).
    """
    request, call = _keywords(kwargs)
    if request.options.seeds is not None:
        raise ConfigError("train_guidance trains one seed; use train_guidance_members for --seeds")
    if get_recipe(request.recipe.algo).writes != "guidance":
        get_recipe(request.recipe.algo, "guidance")  # names the guidance recipes
    return run_request(request, dataset, **call)[0][0]


def train_guidance_members(dataset: OfflineDataset | Artifact | TrainingData, *, seeds: Sequence[int],
                           **kwargs: Any) -> list[TrainedArtifact]:
    """S seeds of one guidance run trained as one stacked model (:mod:`modhub.algos.members`).

    Member ``seed`` is written to ``out_dir/members/seed-<seed>/guidance.safetensors``, an artifact
    of the same tensors, shapes and manifest schema as the single-seed run's, with ``seed`` its own
    and ``details.members`` naming the run; a member that diverged writes nothing.
    """
    kwargs.pop("seed", None)
    request, call = _keywords(kwargs, seeds=check_seeds(seeds))
    get_recipe(request.recipe.algo, "guidance")
    return [member[0] for member in run_request(request, dataset, **call)]


def train_diffusion(dataset: OfflineDataset | Artifact | TrainingData, **kwargs: Any) -> list[TrainedArtifact]:
    """Train a diffusion recipe in ``mode``; the diffusion artifact first, then a critic the run trained.

    Keywords: the request's fields (:meth:`TrainRequest.of`: ``algo``, ``mode``, ``steps``, ``seed``,
    ``hidden``, ``diffusion_steps``, ``eta``, ``warmup_steps``, ``eval_every``, ``overrides``, ``force``,
    ...) and the call's inputs (``out_dir``, ``guidance``: a verified guidance artifact for gfdt/unfreeze/gai,
    ``alignment``: its report against this dataset, ``progress``, ``resume``).
    """
    request, call = _keywords(kwargs)
    if request.options.seeds is not None:
        raise ConfigError("train_diffusion trains one seed; use train_diffusion_members for --seeds")
    get_recipe(request.recipe.algo, "diffusion")
    return run_request(request, dataset, **call)[0]


def train_diffusion_members(dataset: OfflineDataset | Artifact | TrainingData, *, seeds: Sequence[int],
                            **kwargs: Any) -> list[list[TrainedArtifact]]:
    """S seeds of one diffusion run trained as one stacked model; per member, its outputs (diffusion first).

    Member ``seed`` writes to ``out_dir/members/seed-<seed>/`` what the single-seed run writes to
    ``out_dir`` (byte-compatible artifacts, ``seed`` its own, ``details.members`` naming the run);
    a member that diverged writes nothing. Periodic evaluation (``eval_every``) evaluates each
    member as its own single-seed recipe, with the single run's episode and noise seeds.
    """
    kwargs.pop("seed", None)
    request, call = _keywords(kwargs, seeds=check_seeds(seeds))
    get_recipe(request.recipe.algo, "diffusion")
    return run_request(request, dataset, **call)


def _resolved(opts: RunOptions, batch_size: int) -> RunOptions:
    """The run's options with its batch (the request's, else the recipe's) and device resolved, seed first member's."""
    return opts.model_copy(update={"batch_size": opts.batch_size or batch_size, "device": resolve_device(opts.device),
                                   "seed": opts.seeds[0] if opts.seeds is not None else opts.seed})


def _domain_record(recipe: Recipe, config: Any) -> dict[str, Any]:
    """``training.domain``: the domain whose published settings the recipe applied, what they are and their source."""
    where, settings = domain_settings(recipe.name, domain=config.domain)
    return {**settings.record(where), "applied": config.conventions == "original"}


def _eval_options(opts: RunOptions) -> EvalOptions | None:
    if opts.eval_every is None:
        return None
    return EvalOptions(every=opts.eval_every, episodes=opts.eval_episodes, seed=opts.eval_seed,
                       num_envs=opts.eval_envs or min(opts.eval_episodes, 5))


# ---------------------------------------------------------------------------------------------- guidance
def _train_guidance(recipe: Recipe, request: TrainRequest, dataset: OfflineDataset | Artifact | TrainingData, *,
                    policy: Artifact | None, out_dir: Path, progress: bool | None,
                    resume: bool, continue_from: Path | None = None) -> list[list[TrainedArtifact]]:
    """Train a guidance recipe; ``policy`` (a diffusion artifact) makes a TD critic of that policy."""
    if request.options.eval_every is not None:
        raise ConfigError(f"{recipe.name} trains a critic: there is no policy to roll out for --eval-every")
    seeds = request.options.seeds
    if seeds is not None and policy is not None:
        raise ConfigError("a members run (--seeds) trains stage-1 TD and IQL critics; a TD critic of a given "
                          "policy is trained one seed at a time")
    data = TrainingData.of(dataset)
    obs_dim, act_dim = data.obs_dim, data.act_dim
    facts = RunFacts(obs_dim, act_dim, total_steps=request.options.steps, env_id=data.env_id,
                     task=task_name(data.dataset.metadata), policy=policy is not None)
    config = recipe.configure(request.recipe, facts)
    opts = _resolved(request.options, DEFAULT_BATCH)
    stats = data.normstats(config.data)
    next_actions = _policy_next_actions(policy, stats, act_dim) if policy is not None else None

    def build(s: int) -> Any:
        seed_everything(s)  # network initialisation is part of the seeded run
        return recipe.build(config, policy=next_actions)

    run = {"entry": "train_guidance", "algo": recipe.name, "recipe": config.model_dump(mode="json"),
           "options": opts.identity(), "dataset": data.digest, "normstats": stats.digest(),
           "policy": policy.sha256 if policy is not None else None}

    def write(algorithm: Any, res: TrainResult, o: RunOptions, d: Path, extra: dict[str, Any]) -> list[TrainedArtifact]:
        return [_guidance_outputs(recipe, config, algorithm, data, stats, o, res, d, policy, extra)]

    return _train(run, build, seeds, data, stats, opts, out_dir, write, progress=progress, resume=resume,
                  description=f"{recipe.name} guidance", continue_from=continue_from)


def _train(run: dict[str, Any], build: Callable[[int], Any], seeds: Sequence[int] | None, data: TrainingData,
           stats: NormStats, opts: RunOptions, out: Path,
           write: Callable[[Any, TrainResult, RunOptions, Path, dict[str, Any]], list[TrainedArtifact]], *,
           progress: bool | None, resume: bool, description: str, hooks: Sequence[EvalHook] = (),
           after: Callable[[], None] | None = None,
           continue_from: Path | None = None) -> list[list[TrainedArtifact]]:
    """The loop for one seed, or for S seeds stacked (:class:`Members`); then every member's artifacts.

    ``continue_from``: a kept run folder of this same run with a smaller budget (:func:`continue_run`).
    """
    if seeds is not None:
        run["seeds"] = list(check_seeds(seeds))
    continued = continue_run(out, run, continue_from) if continue_from is not None else None
    _check_run_dir(out, run)
    note = {"continued_from": continued} if continued else {}
    sampler = _sampler(data, stats, opts, run.get("seeds"))
    if seeds is not None:
        members = Members([build(s) for s in run["seeds"]], run["seeds"])
        result = _run_loop(members, sampler, opts, out, progress=progress, resume=resume,
                           description=f"{description} x{members.members}", hooks=hooks)
        if after is not None:
            after()
        return [write(one, res, o, d, {"members": _members_record(run, run["seeds"], sd), **note})
                for one, res, o, d, sd in _each_member(members, result, run["seeds"], opts, out)]
    algorithm = build(opts.seed)
    result = _run_loop(algorithm, sampler, opts, out, progress=progress, resume=resume, description=description,
                       hooks=hooks)
    if after is not None:
        after()
    return [write(algorithm, result, opts, out, note)]


def _guidance_outputs(recipe: Recipe, config: Any, algorithm: Any, data: TrainingData, stats: NormStats,
                      opts: RunOptions, result: TrainResult, out: Path, policy: Artifact | None,
                      extra: dict[str, Any]) -> TrainedArtifact:
    """The guidance artifact of one trained (single-seed or member) critic recipe."""
    training = {"recipe": config.model_dump(mode="json"), "loop": loop_config(algorithm, opts).model_dump(mode="json"),
                "conventions": config.conventions, "normaliser": _frame_record(stats),
                "critic_architecture": config.critic.model_dump(mode="json"),
                "domain": _domain_record(recipe, config)}
    source = algorithm.next_actions_source
    if source is not None:
        training["next_actions"] = source
    lineage = [Parent("trained_on", "dataset")]
    if policy is not None:
        lineage.append(Parent("composed_of", "policy", policy.sha256, {"role": "td_next_actions"}))
    modules: GivenCritic = algorithm.guidance_modules()
    out.mkdir(parents=True, exist_ok=True)
    return _guidance_artifact(role="guidance", algo=recipe.name, critic=modules.q, value=modules.v, data=data,
                              stats=stats, opts=opts, result=result, training=training,
                              details={"role": "guidance", **extra}, out_dir=out, lineage=lineage)


# ---------------------------------------------------------------------------------------------- diffusion
def guidance_inference(inf: InferenceConfig) -> dict[str, Any]:
    """A recipe's inference rule in :mod:`modhub.guidance.inference` terms (what the composer reads).

    One translation, the recipe's own (:meth:`InferenceConfig.guidance`): what ``act`` runs is
    exactly what the artifact records.
    """
    return inf.guidance().model_dump(mode="json")



def _guidance_modules(guidance: Artifact) -> GivenCritic:
    m = guidance.manifest
    if m.kind != "guidance":
        raise ConfigError(f"--guidance must name a guidance artifact, got a {m.kind} artifact "
                          f"({guidance.sha256[:12]})")
    arch = m.architecture
    names = tuple((arch.config.get("modules") or {}) if arch is not None else ())
    modules = decode_modules(guidance, tuple(n for n in ("q", "v") if n in names))
    q, v = modules.get("q"), modules.get("v")
    if not isinstance(q, TwinQ):
        raise ManifestError(f"guidance artifact {guidance.sha256[:12]} holds no twin-Q critic under 'q/'")
    return GivenCritic(q, v if isinstance(v, VNetwork) else None)


def _check_capabilities(recipe: Recipe, mode: str, given: GivenCritic, guidance: Artifact) -> None:
    """The given guidance offers every capability the recipe's mode needs (its registry entry), or a clear refusal."""
    needs = recipe.needs(mode) or frozenset()
    have = Critic(given.q, given.v).capabilities
    missing = sorted(needs - have)
    if missing:
        raise ConfigError(f"{recipe.name} {mode} needs a guidance critic offering {sorted(needs)}; guidance "
                          f"{guidance.sha256[:12]} offers {sorted(have)}, missing "
                          + "; ".join(f"{c} ({_MEANING.get(c, c)})" for c in missing))


def _alignment_record(alignment: AlignmentReport | None, force: bool, guidance: Artifact) -> dict[str, Any]:
    """Refuse a FAIL (or an unchecked pairing) unless forced; return what the manifest records."""
    if alignment is None:
        if not force:
            raise IncompatibleComposition(
                f"guidance {guidance.sha256[:12]} was given without an alignment report; the pairing must be "
                "checked before training (Hub.train_diffusion does this), or pass force=True / --force")
        return {"verdict": "UNCHECKED", "forced": True, "summary": "no alignment check was run"}
    verdict = str(getattr(alignment.verdict, "value", alignment.verdict))
    summary = alignment.summary()
    forced = IncompatibleComposition.refuse_fail(verdict, force, f"refusing to train with this guidance: {summary}. It "
                                                 "was trained on another data distribution; pass --force (force=True) "
                                                 "to train anyway")
    return {"verdict": verdict, "forced": forced, "summary": summary}




def _member_guidance(guidance: Artifact | Sequence[Artifact] | None,
                     alignment: AlignmentReport | Sequence[AlignmentReport | None] | None,
                     seeds: Sequence[int] | None) -> tuple[list[Artifact], list[AlignmentReport | None]]:
    """The given guidance as a list (none, one for every member, or one per member seed) with its reports.

    Why one per member: the paper's cells pair each seed's diffusion with that seed's pretrained
    guidance, so a cell's seeds can train as one members run only if each member has its own.
    """
    if guidance is None:
        return [], []
    if not isinstance(guidance, Sequence):
        if isinstance(alignment, Sequence):
            raise ConfigError("one guidance was given with several alignment reports")
        return [guidance], [alignment]
    guides = list(guidance)
    if seeds is None or len(guides) != len(seeds):
        raise ConfigError(f"{len(guides)} guidance artifacts name one per member seed; this run trains "
                          + (f"seeds {list(seeds)}" if seeds is not None else "one seed (give --seeds)"))
    reports: list[AlignmentReport | None] = (list(alignment) if isinstance(alignment, Sequence)
                                             else [alignment] * len(guides))
    if len(reports) != len(guides):
        raise ConfigError(f"{len(reports)} alignment reports for {len(guides)} member guidance artifacts")
    return guides, reports


def _check_member_frames(guides: Sequence[Artifact], givens: Sequence[GivenCritic],
                         frames: Sequence[NormStats]) -> None:
    """Member guidance must agree on what the members share: the data frame and the critic's architecture.

    The members draw one batch stream in one normalisation (the guidance's own), and a stacked
    frozen critic needs one architecture; a pairing that differs in either trains apart.
    """
    first = frames[0].digest()
    for g, frame, given in zip(guides[1:], frames[1:], givens[1:], strict=True):
        if frame.digest() != first:
            raise ConfigError(f"member guidance {g.sha256[:12]} normalises the data with statistics "
                              f"{frame.digest()[:12]}, member 0's guidance {guides[0].sha256[:12]} with {first[:12]}: "
                              "members share one data frame; train these seeds apart")
        if given.q.config != givens[0].q.config or (given.v is None) != (givens[0].v is None) or (
                given.v is not None and givens[0].v is not None and given.v.config != givens[0].v.config):
            raise ConfigError(f"member guidance {g.sha256[:12]} has another critic architecture than member 0's "
                              f"{guides[0].sha256[:12]}; a stacked frozen critic needs one architecture")


def _train_diffusion(recipe: Recipe, request: TrainRequest, dataset: OfflineDataset | Artifact | TrainingData, *,
                     guidance: Artifact | Sequence[Artifact] | None,
                     alignment: AlignmentReport | Sequence[AlignmentReport | None] | None, out_dir: Path,
                     progress: bool | None, resume: bool,
                     continue_from: Path | None = None) -> list[list[TrainedArtifact]]:
    """Train a diffusion recipe in the request's mode; per member (one list for one seed), diffusion first.

    ``joint`` and ``unfreeze`` also return the critic they trained (role ``critic``), so it can be
    swapped or reused; ``gfdt``/``unfreeze``/``gai`` need ``guidance`` (a verified guidance
    artifact) and an ``alignment`` report of it against this dataset (see the module docstring).
    A members run may be given one guidance per member seed (a list, in seed order, with a report
    each): member ``m`` is then guided by, lineage-linked to and checked against its own.
    """
    spec, mode = request.recipe, str(request.recipe.mode)
    seeds = request.options.seeds
    guides, reports = _member_guidance(guidance, alignment, seeds)
    per_member = isinstance(guidance, Sequence)
    needs = recipe.needs(mode)
    if needs is not None and guidance is None:
        raise ConfigError(f"mode {mode!r} needs a pretrained guidance (--guidance REF)")
    if needs is None and guidance is not None:
        raise ConfigError(f"mode {mode!r} takes no guidance ("
                          f"{'it trains its own critic' if mode in CRITIC_TRAINING_MODES else 'it trains by BC alone'}"
                          "); a given guidance belongs to "
                          + ", ".join(m for m, caps in recipe.modes.items() if caps is not None))
    data = TrainingData.of(dataset)
    ev = _eval_options(request.options)
    obs_dim, act_dim = data.obs_dim, data.act_dim
    givens: list[GivenCritic] = []
    checks: list[dict[str, Any]] = []
    frames: list[NormStats] = []
    for g, report in zip(guides, reports, strict=True):
        one = _guidance_modules(g)
        gm = g.manifest
        if (gm.obs_dim, gm.act_dim) != (obs_dim, act_dim):
            raise ShapeMismatch(f"guidance {g.sha256[:12]} has (obs_dim, act_dim) = ({gm.obs_dim}, "
                                f"{gm.act_dim}), the dataset ({obs_dim}, {act_dim})")
        _check_capabilities(recipe, mode, one, g)
        givens.append(one)
        checks.append(_alignment_record(report, request.force, g))
        frames.append(normstats_from_artifact(g))
    if per_member:
        _check_member_frames(guides, givens, frames)
    given = givens[0] if givens else None
    frame = frames[0] if frames else None
    facts = RunFacts(obs_dim, act_dim, total_steps=request.options.steps, batch_size=request.options.batch_size,
                     env_id=data.env_id, task=task_name(data.dataset.metadata),
                     critic=given.q.config if given is not None else None,
                     value=given.v.config if given is not None and given.v is not None else None,
                     frame=DataConventions(obs=frame.obs_convention, reward=frame.reward_convention) if frame else None)
    config = recipe.configure(spec, facts)
    opts = _resolved(request.options, config.batch_size)
    stats = frame if frame is not None else data.normstats(config.data)

    def index(seed: int) -> int:
        """Which given guidance guides the member of ``seed`` (0: the one every member shares)."""
        return list(seeds).index(seed) if per_member and seeds is not None else 0

    def build(s: int) -> Any:
        seed_everything(s)  # network initialisation is part of the seeded run
        mine = givens[index(s)] if givens else None
        # a mode that trains the given critic: each member (and each call) continues its own copy of it;
        # per-member guidance: a copy too, since Members stacks member 0's in place and the originals stay as given
        own = copy.deepcopy(mine) if mine is not None and seeds is not None and (
            mode in CRITIC_TRAINING_MODES or per_member) else mine
        return recipe.build(config, own)

    frozen = mode not in CRITIC_TRAINING_MODES
    digests = [module_digest(one.q) if frozen else None for one in givens] or [None]
    run = {"entry": "train_diffusion", "algo": recipe.name, "mode": mode, "recipe": config.model_dump(mode="json"),
           "options": opts.identity(), "dataset": data.digest, "normstats": stats.digest(),
           "guidance": ([g.sha256 for g in guides] if per_member else guides[0].sha256 if guides else None),
           "force": request.force, **({"eval": ev.model_dump(mode="json")} if ev is not None else {})}
    hooks = [_eval_hook(data.env_id, stats, ev)] if ev is not None else []

    def write(algorithm: Any, res: TrainResult, o: RunOptions, d: Path, extra: dict[str, Any]) -> list[TrainedArtifact]:
        d.mkdir(parents=True, exist_ok=True)
        i = index(o.seed)
        return _diffusion_outputs(algorithm, res, o, d, extra, recipe=recipe, mode=mode, config=config, data=data,
                                  stats=stats, guidance=guides[i] if guides else None,
                                  checked=checks[i] if checks else None, frozen_digest=digests[i],
                                  ev=ev, warmup_steps=spec.warmup_steps)

    def check_frozen() -> None:
        # a shared frozen guidance is the given object itself; per-member guidance is checked slice by slice
        # against each member's own copy when the members are split (Members.member)
        if frozen and given is not None and not per_member and module_digest(given.q) != digests[0]:
            raise ConfigError(f"the frozen guidance changed during {recipe.name} {mode} training; this is a modhub bug")

    return _train(run, build, seeds, data, stats, opts, out_dir, write, progress=progress, resume=resume,
                  description=f"{recipe.name} {mode}", hooks=hooks, after=check_frozen, continue_from=continue_from)


def _diffusion_outputs(algorithm: Any, result: TrainResult, opts: RunOptions, out: Path, extra: dict[str, Any], *,
                       recipe: Recipe, mode: str, config: Any, data: TrainingData, stats: NormStats,
                       guidance: Artifact | None, checked: dict[str, Any] | None, frozen_digest: str | None,
                       ev: EvalOptions | None, warmup_steps: int) -> list[TrainedArtifact]:
    """A diffusion run's artifacts for one trained recipe: the critic it trained (joint, unfreeze), then the model."""
    # the critic the run trained (joint, unfreeze): its own artifact, written first
    outputs: list[TrainedArtifact] = []
    trained = algorithm.trained_critic()
    # the network act() ranks with: the target when the recipe trained one and its rule asks for it
    selecting = algorithm.inference_critic()
    own_target = algorithm.target_critic()
    selects_target = own_target is not None and selecting is own_target
    base_training = {"recipe": config.model_dump(mode="json"),
                     "loop": loop_config(algorithm, opts).model_dump(mode="json"),
                     "algo": recipe.name, "mode": mode, "conventions": config.conventions,
                     "normaliser": _frame_record(stats),
                     "critic_architecture": config.critic.model_dump(mode="json") if config.critic else None,
                     "domain": _domain_record(recipe, config)}
    if checked is not None:
        base_training["alignment"] = checked
    guidance_parent: dict[str, Any] = {}
    if guidance is not None:
        guidance_parent = {"frozen": mode not in CRITIC_TRAINING_MODES,
                           **({"inference_only": True} if mode not in GUIDED_TRAINING_MODES else {})}
    if trained is not None:
        lineage = [Parent("trained_on", "dataset")]
        if guidance is not None:
            lineage.append(Parent("init_from", "guidance", guidance.sha256, {"mode": mode}))
        if recipe.critic is None:
            raise ConfigError(f"recipe {recipe.name} trained a critic but names no recipe for it (critic=)")
        critic_art = _guidance_artifact(
            role="critic", algo=recipe.critic, critic=trained.q, value=trained.v,
            data=data, stats=stats, opts=opts, result=result, training=base_training,
            details={"role": "critic", "trained_with": f"{recipe.name} {mode}", **extra}, out_dir=out,
            lineage=lineage, target=own_target)
        outputs.append(critic_art)

    # the diffusion model
    inf = config.inference
    denoiser = algorithm.actor.ema.module if inf.actor_network == "ema" else algorithm.actor.model
    sampler = inf.sampler if inf.sampler is not None else config.actor.sampler
    tensors, arch, parts = diffusion_artifact_parts(
        denoiser, schedule=config.actor.schedule.model_dump(mode="json"), sampler=sampler.model_dump(mode="json"),
        inference=guidance_inference(inf), normstats=stats, sketch=data.sketch)
    details: dict[str, Any] = {**parts, "role": "diffusion", "denoiser_weights": inf.actor_network,
                               "curve": _curve(result.history), **extra}
    if outputs and inf.needs_critic:  # which weights of its own critic artifact act() used (compose reads it)
        details[SELECTION_CRITIC_KEY] = {"sha256": outputs[0].sha256,
                                         "network": TARGET_MODULE if selects_target else "q"}
    if ev is not None:
        details["evals"] = {**ev.model_dump(mode="json"), "policy": "recipe act()", "points": result.evals}
    if guidance is not None:
        details["guidance"] = {"sha256": guidance.sha256, **guidance_parent,
                               **({"module_digest": frozen_digest} if frozen_digest else {})}
    training = {**base_training, "schedule": config.actor.schedule.model_dump(mode="json"),
                "warmup_steps": warmup_steps}
    if config.guidance_weight is not None:
        training["eta"] = config.guidance_weight
    manifest = Manifest(**_base_manifest("diffusion", recipe.name, data, stats, opts), architecture=arch,
                        training=training, metrics=_metrics(result), details=details)
    lineage = [Parent("trained_on", "dataset")]
    if guidance is not None:
        lineage.append(Parent("guided_by", "guidance", guidance.sha256, guidance_parent))
    if outputs:
        lineage.append(Parent("guided_by", "output", outputs[0].sha256, {"frozen": False, "trained_jointly": True}))
    diffusion_art = _write(out, "diffusion", tensors, manifest, "diffusion", lineage)
    return [diffusion_art, *outputs]


__all__ = [
    "DEFAULT_CKPT_EVERY",
    "AlignmentReport",
    "EvalOptions",
    "Parent",
    "RunOptions",
    "TrainRequest",
    "TrainedArtifact",
    "TrainingData",
    "apply_overrides",
    "check_seeds",
    "guidance_inference",
    "loop_config",
    "member_dir",
    "run_request",
    "short_budget_ema",
    "train_diffusion",
    "train_diffusion_members",
    "train_guidance",
    "train_guidance_members",
]
