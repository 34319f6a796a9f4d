"""Training entry points: a dataset in, versionable safetensors artifacts out (no database).

``train_guidance`` trains a critic (IQL expectile critic, or a TD critic of a BC behaviour actor or
of a given diffusion policy) and writes one ``guidance`` artifact. ``train_diffusion`` trains a
DQL, EDP or IDQL diffusion policy in one of the modes of :mod:`modhub.algos.common` and writes the
``diffusion`` artifact, plus, when the run trained a critic (``joint``, ``unfreeze``), that critic
as its own ``guidance`` artifact, so the joint critic can be swapped or reused later.

Why this layer exists: the recipes (:mod:`modhub.algos`) know the maths, the loop
(:mod:`modhub.training.loop`) knows seeding, resume and divergence; someone must turn a dataset
into batches in the right frame, pick the weights that leave the run, and write a manifest that
rebuilds and explains them. Publishing is the caller's (the hub): every artifact comes back as a
:class:`TrainedArtifact` with a description of its lineage (:class:`Parent`) that the hub turns
into registry edges.

Decisions (recorded in every manifest's ``training``/``details``):

- **Frame.** Batches are normalised by a :class:`NormStats` computed on the training data under
  the recipe's data conventions (raw for DQL, EDP on locomotion, IQL and TD; rewards ×
  1000/(max − min episode return) for IDQL; EDP min-max on Kitchen/Adroit; ``zscore`` +
  ``return_range`` for ``conventions="cleandiffuser"``). Modes that start from a given guidance
  (``gfdt``, ``unfreeze``, ``gai``) train in the *guidance's own* normalisation instead (its
  stored numbers, and the recipe's ``data`` is set to its conventions), because the frozen
  critic only understands states in its frame; on the guidance's own dataset the two are the
  same statistics (same digest).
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
- **Published settings per task.** The dataset's D4RL task name (``metadata["name"]`` or the
  imported file's name, :func:`modhub.algos.tasks.task_name`) picks DQL ``main.py``'s row for DQL
  and EDP (gradient clipping on actor and critic, recorded in ``training.loop.grad_clip`` and the
  recipe) and EDP's reward transform; the batch is the recipe's (``batch_size``: IDQL 512) unless
  the caller gives one.
- **Resume.** ``out_dir/checkpoints`` holds the loop's checkpoints; calling again with the same
  ``out_dir`` and the same arguments resumes exactly (``out_dir/run.json`` pins the run's full
  configuration, so a different run never continues another's checkpoints).
"""

from __future__ import annotations

import copy
import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Protocol, get_args

import numpy as np
import torch
from pydantic import Field
from torch import Tensor

from modhub.algos.common import MODES, PRETRAINED_CRITIC_MODES, Conventions, DataConventions, Mode, WarmupConfig
from modhub.algos.dql import DQL, DQLConfig
from modhub.algos.edp import EDP, EDPConfig
from modhub.algos.idql import IDQL, IDQLConfig
from modhub.algos.iql import IQL, IQLConfig
from modhub.algos.members import Members
from modhub.algos.policy import InferenceConfig
from modhub.algos.tasks import task_name
from modhub.algos.td import TD, Backup, TDConfig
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
from modhub.guidance.critic import q_on_sketch, q_statistics
from modhub.nn.critics import TwinQ, VNetwork
from modhub.training.device import place
from modhub.training.loop import EvalHook, LoopConfig, Precision, TrainResult, module_digest, train

GuidanceAlgo = Literal["iql", "td"]
DiffusionAlgo = Literal["dql", "edp", "idql"]
GUIDANCE_ALGOS: tuple[str, ...] = get_args(GuidanceAlgo)
DIFFUSION_ALGOS: tuple[str, ...] = get_args(DiffusionAlgo)
RUN_FILE = "run.json"
DEFAULT_CKPT_EVERY = 10_000  # an interrupted long run loses at most this many steps (a few MB per checkpoint)
CURVE_POINTS = 50  # training-curve records kept in an artifact's details (evenly spaced windows)


class AlignmentReport(Protocol):
    """What ``train_diffusion`` needs from a compatibility report (``modhub.compose.checks.CompatReport``)."""

    verdict: Any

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
    """A dataset with the facts an artifact records about it: its sketch and the action box."""

    dataset: OfflineDataset
    sketch: DatasetSketch
    action_low: tuple[float, ...]
    action_high: tuple[float, ...]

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
            return cls(dataset=dataset_from_artifact(source), sketch=sketch_from_artifact(source),
                       action_low=tuple(m.action_low), action_high=tuple(m.action_high))
        if not isinstance(source, OfflineDataset):
            raise ConfigError(f"train on an OfflineDataset or a dataset Artifact, got {type(source).__name__}")
        md, n = source.metadata, source.act_dim
        low = np.broadcast_to(md.get("action_low", source.actions.min(axis=0)), (n,))
        high = np.broadcast_to(md.get("action_high", source.actions.max(axis=0)), (n,))
        return cls(dataset=source, sketch=DatasetSketch.from_dataset(source),
                   action_low=tuple(float(x) for x in low), action_high=tuple(float(x) for x in high))

    def normstats(self, conventions: DataConventions) -> NormStats:
        return NormStats.compute(self.dataset, obs=conventions.obs, reward=conventions.reward,
                                 action_low=self.action_low, action_high=self.action_high)


class RunOptions(FrozenConfig):
    """Loop-level settings shared by both entry points (the recipe's own settings are its config)."""

    steps: int
    seed: int = 0
    batch_size: int = 256
    ckpt_every: int | None = None
    log_every: int = 100
    threads: int | None = None
    eval_every: int | None = None
    precision: Precision = "fp32"
    device: str = Field("cpu", description="where the networks and the batches live (resolved: cpu, cuda, cuda:N)")
    cuda_graphs: bool = Field(False, description="CUDA only: each network compiled with CUDA graphs")

    def identity(self) -> dict[str, Any]:
        """These options as they pin a run directory. Fields added later are left out at their
        defaults, so a run interrupted under an older modhub still resumes under this one."""
        out = self.model_dump(mode="json")
        for key, default in (("precision", "fp32"), ("device", "cpu"), ("cuda_graphs", False)):
            if out[key] == default:
                del out[key]
        return out

    def loop(self) -> LoopConfig:
        return LoopConfig(steps=self.steps, batch_size=self.batch_size, seed=self.seed, ckpt_every=self.ckpt_every,
                          log_every=min(self.log_every, self.steps), threads=self.threads, eval_every=self.eval_every,
                          precision=self.precision)


# ---------------------------------------------------------------------------------------------- helpers
def apply_overrides(config: FrozenConfig, overrides: Mapping[str, Any] | None) -> Any:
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


def _merge(old: Any, new: Any) -> Any:
    if isinstance(old, dict) and isinstance(new, Mapping):
        out = dict(old)
        for k, v in new.items():
            out[k] = _merge(out.get(k), v)
        return out
    return new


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


def _frame_record(stats: NormStats) -> dict[str, Any]:
    return {"obs": stats.obs_convention, "reward": stats.reward_convention, "reward_scale": stats.reward_scale,
            "reward_shift": stats.reward_shift, "normstats_digest": stats.digest()}


def _base_manifest(kind: str, algo: str, data: TrainingData, stats: NormStats, opts: RunOptions) -> dict[str, Any]:
    ds = data.dataset
    return {"kind": kind, "algo": algo, "env_id": ds.env_id, "obs_dim": ds.obs_dim, "act_dim": ds.act_dim,
            "action_low": data.action_low, "action_high": data.action_high, "dataset_digest": ds.digest(),
            "normstats_digest": stats.digest(), "code_version": code_version(), "seed": opts.seed}


def _loop_config(algorithm: Any, opts: RunOptions) -> LoopConfig:
    """The loop's settings: the run's options plus the recipe's per-optimiser clipping (recorded in manifests)."""
    loop = opts.loop()
    if getattr(algorithm, "grad_clip", None):
        loop = loop.model_copy(update={"grad_clip": dict(algorithm.grad_clip)})
    return loop


def _run_loop(algorithm: Any, data: TrainingData, stats: NormStats, opts: RunOptions, out_dir: Path,
              run: Mapping[str, Any], *, progress: bool | None, resume: bool, description: str,
              hooks: Sequence[EvalHook] = (), seeds: Sequence[int] | None = None) -> TrainResult:
    _check_run_dir(out_dir, run)
    sampler: BatchSampler | MemberBatchSampler
    if seeds is not None:
        sampler = MemberBatchSampler(data.dataset, opts.batch_size, seeds=list(seeds), normstats=stats,
                                     device=opts.device)
    else:
        sampler = BatchSampler(data.dataset, opts.batch_size, seed=opts.seed, normstats=stats, device=opts.device)
    loop = _loop_config(algorithm, opts)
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


# ---------------------------------------------------------------------------------------------- guidance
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


def train_guidance(dataset: OfflineDataset | Artifact | TrainingData, **kwargs: Any) -> TrainedArtifact:
    """Train an in-sample IQL critic or a TD critic; write ``out_dir/guidance.safetensors``.

    The arguments are :func:`_train_guidance`'s (``algo``, ``steps``, ``out_dir``, ``seed``, ...).
    """
    if kwargs.get("seeds") is not None:
        raise ConfigError("train_guidance trains one seed; use train_guidance_members for --seeds")
    return _train_guidance(dataset, **kwargs)[0]


def train_guidance_members(dataset: OfflineDataset | Artifact | TrainingData, *, seeds: Sequence[int],
                           **kwargs: Any) -> list[TrainedArtifact]:
    """S seeds of one guidance run trained as one stacked model (:mod:`modhub.algos.members`).

    Member ``seed`` is written to ``out_dir/members/seed-<seed>/guidance.safetensors``, an artifact
    of the same tensors, shapes and manifest schema as the single-seed run's, with ``seed`` its own
    and ``details.members`` naming the run; a member that diverged writes nothing.
    """
    return _train_guidance(dataset, seeds=check_seeds(seeds), **kwargs)


def _train_guidance(
    dataset: OfflineDataset | Artifact | TrainingData,
    *,
    algo: GuidanceAlgo,
    steps: int,
    out_dir: str | Path,
    seed: int = 0,
    batch_size: int = 256,
    conventions: Conventions = "original",
    hidden: int | None = None,
    overrides: Mapping[str, Any] | None = None,
    policy: Artifact | None = None,
    backup: Backup | None = None,
    ckpt_every: int | None = DEFAULT_CKPT_EVERY,
    log_every: int = 100,
    threads: int | None = None,
    precision: Precision = "fp32",
    device: str = "cpu",
    cuda_graphs: bool = False,
    progress: bool | None = False,
    resume: bool = True,
    seeds: Sequence[int] | None = None,
) -> list[TrainedArtifact]:
    """Train an in-sample IQL critic or a TD critic; write ``out_dir/guidance.safetensors``.

    ``td`` without ``policy`` is the paper's stage 1 (a BC diffusion actor trains alongside and
    gives the next actions, with no pass through the chain); with ``policy`` (a diffusion
    artifact) it is that policy's critic. ``backup`` (td only) names the TD target: ``policy``
    (default) or ``max-q`` (the paper's Algorithm 1). ``overrides`` are config keys (dotted paths
    allowed) applied to the recipe's reference settings.
    """
    if algo not in GUIDANCE_ALGOS:
        raise ConfigError(f"unknown guidance algorithm {algo!r}; choose one of {', '.join(GUIDANCE_ALGOS)}")
    if algo == "iql" and policy is not None:
        raise ConfigError("IQL is an in-sample critic and needs no policy; a policy is for --algo td")
    if algo == "iql" and backup is not None:
        raise ConfigError(f"--backup {backup} is a TD target; IQL backs up its value network V(s'), use --algo td")
    data = TrainingData.of(dataset)
    opts = RunOptions(steps=steps, seed=seed, batch_size=batch_size, ckpt_every=ckpt_every, log_every=log_every,
                      threads=threads, precision=precision, device=resolve_device(device), cuda_graphs=cuda_graphs)
    obs_dim, act_dim = data.dataset.obs_dim, data.dataset.act_dim
    config: IQLConfig | TDConfig
    if algo == "iql":
        config = apply_overrides(IQLConfig.create(obs_dim, act_dim, conventions=conventions, hidden=hidden), overrides)
    else:
        config = apply_overrides(TDConfig.create(obs_dim, act_dim, conventions=conventions, stage1=policy is None,
                                                 hidden=hidden, backup=backup or "policy"), overrides)
    stats = data.normstats(config.data)
    next_actions = _policy_next_actions(policy, stats, act_dim) if policy is not None else None

    def build(s: int) -> IQL | TD:
        seed_everything(s)  # network initialisation is part of the seeded run
        if isinstance(config, IQLConfig):
            return IQL(config)
        return TD(config, policy=next_actions)

    out = Path(out_dir)
    run = {"entry": "train_guidance", "algo": algo, "recipe": config.model_dump(mode="json"),
           "options": opts.identity(), "dataset": data.dataset.digest(), "normstats": stats.digest(),
           "policy": policy.sha256 if policy is not None else None}
    if seeds is not None:
        run["seeds"] = list(check_seeds(seeds))
        if policy is not None:
            raise ConfigError("a members run (--seeds) trains stage-1 TD and IQL critics; a TD critic of a given "
                              "policy is trained one seed at a time")
        members = Members([build(s) for s in run["seeds"]], run["seeds"])
        result = _run_loop(members, data, stats, opts, out, run, progress=progress, resume=resume,
                           description=f"{algo} guidance x{members.members}", seeds=run["seeds"])
        return [_guidance_outputs(algo, config, one, data, stats, o, res, d, policy,
                                  {"members": _members_record(run, run["seeds"], sd)})
                for one, res, o, d, sd in _each_member(members, result, run["seeds"], opts, out)]
    algorithm = build(seed)
    result = _run_loop(algorithm, data, stats, opts, out, run, progress=progress, resume=resume,
                       description=f"{algo} guidance")
    return [_guidance_outputs(algo, config, algorithm, data, stats, opts, result, out, policy, {})]


def _guidance_outputs(algo: str, config: IQLConfig | TDConfig, algorithm: Any, data: TrainingData, stats: NormStats,
                      opts: RunOptions, result: TrainResult, out: Path, policy: Artifact | None,
                      extra: dict[str, Any]) -> TrainedArtifact:
    """The guidance artifact of one trained (single-seed or member) critic recipe."""
    source = "stage1_bc_actor" if algo == "td" and policy is None else ("policy" if policy is not None else None)
    training = {"recipe": config.model_dump(mode="json"), "loop": _loop_config(algorithm, opts).model_dump(mode="json"),
                "conventions": config.conventions, "normaliser": _frame_record(stats),
                "critic_architecture": config.critic.model_dump(mode="json")}
    if source is not None:
        training["next_actions"] = source
    lineage = [Parent("trained_on", "dataset")]
    if policy is not None:
        lineage.append(Parent("composed_of", "policy", policy.sha256, {"role": "td_next_actions"}))
    value = algorithm.value if isinstance(algorithm, IQL) else None
    out.mkdir(parents=True, exist_ok=True)
    return _guidance_artifact(role="guidance", algo=algo, critic=algorithm.critic, value=value, data=data,
                              stats=stats, opts=opts, result=result, training=training,
                              details={"role": "guidance", **extra}, out_dir=out, lineage=lineage)


# ---------------------------------------------------------------------------------------------- diffusion
def guidance_inference(inf: InferenceConfig) -> dict[str, Any]:
    """A recipe's inference rule in :mod:`modhub.guidance.inference` terms (what the composer reads).

    One translation, the recipe's own (:meth:`InferenceConfig.guidance`): what ``act`` runs is
    exactly what the artifact records.
    """
    return inf.guidance().model_dump(mode="json")


def _guidance_modules(guidance: Artifact) -> tuple[TwinQ, VNetwork | None]:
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
    return q, v if isinstance(v, VNetwork) else None


def _diffusion_config(algo: str, obs_dim: int, act_dim: int, *, mode: Mode, conventions: Conventions,
                      hidden: int | None, diffusion_steps: int | None, total_steps: int, critic: TwinQ | None,
                      value: VNetwork | None, data: DataConventions | None, warmup_steps: int,
                      task: str | None, env_id: str, batch_size: int | None,
                      overrides: Mapping[str, Any] | None) -> DQLConfig | EDPConfig | IDQLConfig:
    kw: dict[str, Any] = {"mode": mode, "conventions": conventions, "hidden": hidden, "total_steps": total_steps}
    if diffusion_steps is not None:
        kw["steps"] = diffusion_steps
    config: DQLConfig | EDPConfig | IDQLConfig
    if algo == "dql":
        config = DQLConfig.create(obs_dim, act_dim, task=task, **kw)
    elif algo == "edp":
        config = EDPConfig.create(obs_dim, act_dim, task=task, env_id=env_id, **kw)
    else:
        config = IDQLConfig.create(obs_dim, act_dim, **kw)
    update: dict[str, Any] = {}
    if batch_size is not None:  # the run's batch, recorded as the recipe's
        update["batch_size"] = batch_size
    if critic is not None:  # the recipe records the architecture of the critic it is given
        update["critic"] = critic.config.model_dump(mode="json")
    if data is not None:
        update["data"] = data.model_dump(mode="json")
    if isinstance(config, IDQLConfig) and config.iql is not None and critic is not None:
        if value is None:
            raise ConfigError("IDQL unfreeze continues IQL training, which needs the guidance's value network; "
                              "this guidance has no 'v/' module (train it with --algo iql)")
        update["iql"] = {"critic": critic.config.model_dump(mode="json"), "value": value.config.model_dump(mode="json"),
                         **({"data": data.model_dump(mode="json")} if data is not None else {})}
    if warmup_steps:
        if isinstance(config, IDQLConfig):
            raise ConfigError("IDQL's critic never enters the actor loss (guidance is selection at inference), so "
                              "there is no η to warm up")
        if mode not in ("joint", "gfdt", "unfreeze"):
            raise ConfigError(f"mode {mode!r} trains by BC alone; a guidance warm-up ramps η, which only "
                              "joint, gfdt and unfreeze use")
        update["warmup"] = WarmupConfig(steps=warmup_steps).model_dump(mode="json")
    config = apply_overrides(config, update)
    return apply_overrides(config, overrides)  # type: ignore[no-any-return]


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


def train_diffusion(dataset: OfflineDataset | Artifact | TrainingData, **kwargs: Any) -> list[TrainedArtifact]:
    """Train a DQL/EDP/IDQL diffusion policy in ``mode``; the arguments are :func:`_train_diffusion`'s."""
    if kwargs.get("seeds") is not None:
        raise ConfigError("train_diffusion trains one seed; use train_diffusion_members for --seeds")
    return _train_diffusion(dataset, **kwargs)[0]


def train_diffusion_members(dataset: OfflineDataset | Artifact | TrainingData, *, seeds: Sequence[int],
                            **kwargs: Any) -> list[list[TrainedArtifact]]:
    """S seeds of one diffusion run trained as one stacked model; per member, its outputs (diffusion first).

    Member ``seed`` writes to ``out_dir/members/seed-<seed>/`` what the single-seed run writes to
    ``out_dir`` (byte-compatible artifacts, ``seed`` its own, ``details.members`` naming the run);
    a member that diverged writes nothing. Periodic evaluation (``eval_every``) evaluates each
    member as its own single-seed recipe, with the single run's episode and noise seeds.
    """
    return _train_diffusion(dataset, seeds=check_seeds(seeds), **kwargs)


def _train_diffusion(
    dataset: OfflineDataset | Artifact | TrainingData,
    *,
    algo: DiffusionAlgo,
    mode: Mode,
    steps: int,
    out_dir: str | Path,
    guidance: Artifact | None = None,
    seed: int = 0,
    batch_size: int | None = None,
    conventions: Conventions = "original",
    hidden: int | None = None,
    diffusion_steps: int | None = None,
    warmup_steps: int = 0,
    overrides: Mapping[str, Any] | None = None,
    alignment: AlignmentReport | None = None,
    force: bool = False,
    ckpt_every: int | None = DEFAULT_CKPT_EVERY,
    log_every: int = 100,
    threads: int | None = None,
    precision: Precision = "fp32",
    device: str = "cpu",
    cuda_graphs: bool = False,
    progress: bool | None = False,
    resume: bool = True,
    eval_every: int | None = None,
    eval_episodes: int = 5,
    eval_seed: int = 10_000,
    eval_envs: int = 5,
    seeds: Sequence[int] | None = None,
) -> list[list[TrainedArtifact]]:
    """Train a DQL/EDP/IDQL diffusion policy in ``mode``; per member (one list for one seed), diffusion first.

    ``joint`` and ``unfreeze`` also return the critic they trained (role ``critic``), so it can be
    swapped or reused; ``gfdt``/``unfreeze``/``gai`` need ``guidance`` (a verified guidance
    artifact) and an ``alignment`` report of it against this dataset (see the module docstring).
    ``diffusion_steps`` is T (each recipe's reference T when None); ``warmup_steps`` ramps η
    linearly from 0 (DQL and EDP in the guided modes; off by default). ``batch_size=None`` takes the
    recipe's published batch (256; IDQL 512). ``eval_every`` rolls the recipe's
    policy out periodically (:class:`EvalOptions`); the points go to ``details.evals`` of the diffusion artifact.
    """
    if algo not in DIFFUSION_ALGOS:
        raise ConfigError(f"unknown diffusion algorithm {algo!r}; choose one of {', '.join(DIFFUSION_ALGOS)}")
    if mode not in MODES:
        raise ConfigError(f"unknown mode {mode!r}; choose one of {', '.join(MODES)}")
    needs_guidance = mode in (*PRETRAINED_CRITIC_MODES, "gai")
    if needs_guidance and guidance is None:
        raise ConfigError(f"mode {mode!r} needs a pretrained guidance (--guidance REF)")
    if not needs_guidance and guidance is not None:
        raise ConfigError(f"mode {mode!r} takes no guidance ("
                          f"{'it trains its own critic' if mode == 'joint' else 'it trains by BC alone'}); "
                          "a given guidance belongs to gfdt, unfreeze or gai")
    data = TrainingData.of(dataset)
    ev = EvalOptions(every=eval_every, episodes=eval_episodes, seed=eval_seed, num_envs=eval_envs) \
        if eval_every is not None else None
    obs_dim, act_dim = data.dataset.obs_dim, data.dataset.act_dim
    critic: TwinQ | None = None
    value: VNetwork | None = None
    frame: NormStats | None = None
    checked: dict[str, Any] | None = None
    if guidance is not None:
        critic, value = _guidance_modules(guidance)
        gm = guidance.manifest
        if (gm.obs_dim, gm.act_dim) != (obs_dim, act_dim):
            raise ShapeMismatch(f"guidance {guidance.sha256[:12]} has (obs_dim, act_dim) = ({gm.obs_dim}, "
                                f"{gm.act_dim}), the dataset ({obs_dim}, {act_dim})")
        checked = _alignment_record(alignment, force, guidance)
        frame = normstats_from_artifact(guidance)
    data_conv = DataConventions(obs=frame.obs_convention, reward=frame.reward_convention) if frame else None
    config = _diffusion_config(algo, obs_dim, act_dim, mode=mode, conventions=conventions, hidden=hidden,
                               diffusion_steps=diffusion_steps, total_steps=steps, critic=critic, value=value,
                               data=data_conv, warmup_steps=warmup_steps, task=task_name(data.dataset.metadata),
                               env_id=data.dataset.env_id, batch_size=batch_size, overrides=overrides)
    opts = RunOptions(steps=steps, seed=seed, batch_size=config.batch_size, ckpt_every=ckpt_every,
                      log_every=log_every, threads=threads, eval_every=eval_every, precision=precision,
                      device=resolve_device(device), cuda_graphs=cuda_graphs)
    stats = frame if frame is not None else data.normstats(config.data)

    def build(s: int) -> DQL | EDP | IDQL:
        seed_everything(s)  # network initialisation is part of the seeded run
        # unfreeze trains the given critic: each member (and each call) continues its own copy of it
        given, given_v = (copy.deepcopy(critic), copy.deepcopy(value)) if mode == "unfreeze" and seeds is not None \
            else (critic, value)
        if isinstance(config, IDQLConfig):
            return IDQL(config, critic=given, value=given_v if mode == "unfreeze" else None)
        if isinstance(config, EDPConfig):
            return EDP(config, critic=given)
        return DQL(config, critic=given)

    frozen_digest = module_digest(critic) if critic is not None and mode in ("gfdt", "gai") else None
    out = Path(out_dir)
    run = {"entry": "train_diffusion", "algo": algo, "mode": mode, "recipe": config.model_dump(mode="json"),
           "options": opts.identity(), "dataset": data.dataset.digest(), "normstats": stats.digest(),
           "guidance": guidance.sha256 if guidance is not None else None, "force": force,
           **({"eval": ev.model_dump(mode="json")} if ev is not None else {})}
    hooks = [_eval_hook(data.dataset.env_id, stats, ev)] if ev is not None else []
    _write_outputs = _diffusion_writer(algo=algo, mode=mode, config=config, data=data, stats=stats, guidance=guidance,
                                       checked=checked, frozen_digest=frozen_digest, ev=ev, warmup_steps=warmup_steps)

    def check_frozen() -> None:
        if frozen_digest is not None and module_digest(critic) != frozen_digest:  # the loop checks too; say it here
            raise ConfigError(f"the frozen guidance changed during {algo} {mode} training; this is a modhub bug")

    if seeds is not None:
        run["seeds"] = list(check_seeds(seeds))
        members = Members([build(s) for s in run["seeds"]], run["seeds"])
        result = _run_loop(members, data, stats, opts, out, run, progress=progress, resume=resume,
                           description=f"{algo} {mode} x{members.members}", seeds=run["seeds"], hooks=hooks)
        check_frozen()
        return [_write_outputs(one, res, o, d, {"members": _members_record(run, run["seeds"], sd)})
                for one, res, o, d, sd in _each_member(members, result, run["seeds"], opts, out)]
    algorithm = build(seed)
    result = _run_loop(algorithm, data, stats, opts, out, run, progress=progress, resume=resume,
                       description=f"{algo} {mode}", hooks=hooks)
    check_frozen()
    return [_write_outputs(algorithm, result, opts, out, {})]


def _diffusion_writer(*, algo: str, mode: str, config: DQLConfig | EDPConfig | IDQLConfig, data: TrainingData,
                      stats: NormStats, guidance: Artifact | None, checked: dict[str, Any] | None,
                      frozen_digest: str | None, ev: EvalOptions | None,
                      warmup_steps: int) -> Callable[..., list[TrainedArtifact]]:
    """The function that writes one trained recipe's outputs (critic first, then diffusion); see its body."""

    def write(algorithm: DQL | EDP | IDQL, result: TrainResult, opts: RunOptions, out: Path,
              extra: dict[str, Any]) -> list[TrainedArtifact]:
        out.mkdir(parents=True, exist_ok=True)
        return _diffusion_outputs(algorithm, result, opts, out, extra, algo=algo, mode=mode, config=config, data=data,
                                  stats=stats, guidance=guidance, checked=checked, frozen_digest=frozen_digest,
                                  ev=ev, warmup_steps=warmup_steps)

    return write


def _diffusion_outputs(algorithm: DQL | EDP | IDQL, result: TrainResult, opts: RunOptions, out: Path,
                       extra: dict[str, Any], *, algo: str, mode: str, config: DQLConfig | EDPConfig | IDQLConfig,
                       data: TrainingData, stats: NormStats, guidance: Artifact | None,
                       checked: dict[str, Any] | None, frozen_digest: str | None, ev: EvalOptions | None,
                       warmup_steps: int) -> list[TrainedArtifact]:
    """A diffusion run's artifacts for one trained recipe: the critic it trained (joint, unfreeze), then the model."""

    # the critic the run trained (joint, unfreeze): its own artifact, written first
    outputs: list[TrainedArtifact] = []
    trained_critic: TwinQ | None = None
    trained_value: VNetwork | None = None
    if isinstance(algorithm, IDQL) and algorithm.iql is not None:
        trained_critic, trained_value = algorithm.iql.critic, algorithm.iql.value
    elif not isinstance(algorithm, IDQL) and algorithm.trainer is not None:
        trained_critic = algorithm.critic
    # the network act() ranks with: the target when the recipe trained one and its rule asks for it
    selecting = algorithm.inference_critic()
    own_target = algorithm._target_critic()
    selects_target = own_target is not None and selecting is own_target
    base_training = {"recipe": config.model_dump(mode="json"),
                     "loop": _loop_config(algorithm, opts).model_dump(mode="json"),
                     "algo": algo, "mode": mode, "conventions": config.conventions, "normaliser": _frame_record(stats),
                     "critic_architecture": config.critic.model_dump(mode="json") if config.critic else None}
    if checked is not None:
        base_training["alignment"] = checked
    guidance_parent: dict[str, Any] = {}
    if guidance is not None:
        guidance_parent = {"frozen": mode != "unfreeze", **({"inference_only": True} if mode == "gai" else {})}
    if trained_critic is not None:
        lineage = [Parent("trained_on", "dataset")]
        if guidance is not None:
            lineage.append(Parent("init_from", "guidance", guidance.sha256, {"mode": mode}))
        critic_art = _guidance_artifact(
            role="critic", algo="iql" if algo == "idql" else "td", critic=trained_critic, value=trained_value,
            data=data, stats=stats, opts=opts, result=result, training=base_training,
            details={"role": "critic", "trained_with": f"{algo} {mode}", **extra}, out_dir=out, lineage=lineage,
            target=own_target)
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
    if not isinstance(config, IDQLConfig):
        training["eta"] = config.eta
    manifest = Manifest(**_base_manifest("diffusion", algo, data, stats, opts), architecture=arch, training=training,
                        metrics=_metrics(result), details=details)
    lineage = [Parent("trained_on", "dataset")]
    if guidance is not None:
        lineage.append(Parent("guided_by", "guidance", guidance.sha256, guidance_parent))
    if outputs:
        lineage.append(Parent("guided_by", "output", outputs[0].sha256, {"frozen": False, "trained_jointly": True}))
    diffusion_art = _write(out, "diffusion", tensors, manifest, "diffusion", lineage)
    return [diffusion_art, *outputs]


__all__ = [
    "DIFFUSION_ALGOS",
    "GUIDANCE_ALGOS",
    "AlignmentReport",
    "EvalOptions",
    "Parent",
    "TrainedArtifact",
    "TrainingData",
    "apply_overrides",
    "check_seeds",
    "guidance_inference",
    "member_dir",
    "short_budget_ema",
    "train_diffusion",
    "train_diffusion_members",
    "train_guidance",
    "train_guidance_members",
]
