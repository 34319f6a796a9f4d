"""Training commands: ``train-guidance``, ``train-diffusion`` and ``train`` (joint).

Each parses its options, calls one Hub method (``train_guidance``, ``train_diffusion``,
``train``) and prints what was stored; the last line holds the resolved ref(s), space-separated
(diffusion first, then a critic the run trained). A progress bar with the latest losses goes to
stderr when it is a terminal. Re-running an interrupted command resumes from its last checkpoint.
"""

from __future__ import annotations

import json
from enum import StrEnum
from typing import Annotated, Any

import typer

from modhub.cli.app import Home, Json, command, console, emit_json, hub, human_size
from modhub.config import resolve_device
from modhub.errors import ConfigError


class GuidanceAlgo(StrEnum):
    iql = "iql"
    td = "td"


class DiffusionAlgo(StrEnum):
    dql = "dql"
    edp = "edp"
    idql = "idql"


class TrainMode(StrEnum):
    joint = "joint"
    gfdt = "gfdt"
    unfreeze = "unfreeze"
    bc = "bc"
    gai = "gai"


class ConventionsOpt(StrEnum):
    original = "original"
    cleandiffuser = "cleandiffuser"


class BackupOpt(StrEnum):
    policy = "policy"
    max_q = "max-q"


class PrecisionOpt(StrEnum):
    fp32 = "fp32"
    bf16 = "bf16"


DatasetRef = Annotated[str, typer.Option("--dataset", metavar="REF", help="The dataset to train on.",
                                         show_default=False)]
Steps = Annotated[int, typer.Option("--steps", min=1, help="Gradient steps.", show_default=False)]
Seed = Annotated[int, typer.Option("--seed", min=0, help="Seed (network init, batches, noise).")]
Name = Annotated[str | None, typer.Option("--name", help="Artifact name (default: derived from dataset, algo, mode).",
                                          show_default=False)]
BatchSize = Annotated[int, typer.Option("--batch-size", min=1, help="Batch size.")]
DiffusionBatch = Annotated[int | None, typer.Option("--batch-size", min=1, help="Batch size (default: the "
                                                    "algorithm's published one: 256, IDQL 512).",
                                                    show_default=False)]
DiffusionSteps = Annotated[int | None, typer.Option("--diffusion-steps", min=1, help="Denoising steps T (default: "
                                                   "the algorithm's).", show_default=False)]
Warmup = Annotated[int, typer.Option("--warmup", min=0, help="Ramp the guidance weight η linearly from 0 over this "
                                     "many steps (DQL, EDP; 0 = off).")]
Hidden = Annotated[int | None, typer.Option("--hidden", min=1, help="Width of every hidden layer (default: the "
                                            "algorithm's published sizes).", show_default=False)]
Conventions = Annotated[ConventionsOpt, typer.Option("--conventions", help="original: the algorithm authors' code; "
                                                     "cleandiffuser: the paper's framework.")]
Sets = Annotated[list[str] | None, typer.Option("--set", metavar="KEY=VALUE", help="Override a recipe config key "
                                                "(dotted path, JSON value), e.g. --set expectile=0.9 (repeatable).")]
PrecisionArg = Annotated[PrecisionOpt, typer.Option("--precision", help="bf16: CPU bf16 autocast with fp32 master "
                                                    "weights (faster matmuls on CPUs with AMX/AVX512-BF16).")]
DeviceArg = Annotated[str, typer.Option("--device", help="Where the networks and batches live: auto (CUDA if "
                                         "torch sees a GPU), cpu, cuda or cuda:N.")]
CudaGraphs = Annotated[bool, typer.Option("--cuda-graphs", help="CUDA only: compile each network with CUDA graphs "
                                          "(torch.compile mode reduce-overhead).")]
Alias = Annotated[str | None, typer.Option("--alias", help="Point this alias at the stored version.")]
KeepRun = Annotated[bool, typer.Option("--keep-run", help="Keep the run folder (checkpoints) after pushing.")]
EvalEvery = Annotated[int | None, typer.Option("--eval-every", min=1, help="Learning curve: roll the policy out "
                                              "in the dataset's environment every N steps (and at the end); the "
                                              "points go to the artifact's details.evals.", show_default=False)]
EvalEpisodes = Annotated[int, typer.Option("--eval-episodes", min=1, help="Episodes per learning-curve point.")]
Progress = Annotated[bool | None, typer.Option("--progress/--no-progress", help="Progress bar (default: when stderr "
                                               "is a terminal).", show_default=False)]


def parse_sets(items: list[str] | None) -> dict[str, Any]:
    """``["a.b=1", "c=x"]`` -> ``{"a.b": 1, "c": "x"}``; values are JSON, else plain strings."""
    out: dict[str, Any] = {}
    for item in items or []:
        key, sep, raw = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"--set expects KEY=VALUE (e.g. --set actor.optim.lr=1e-3), got {item!r}")
        try:
            out[key.strip()] = json.loads(raw)
        except ValueError:
            out[key.strip()] = raw
    return out


def _render(versions: list[Any], as_json: bool) -> None:
    if as_json:
        emit_json({"ref": versions[0].ref, "refs": [v.ref for v in versions],
                   "versions": [v.to_json() for v in versions]})
        return
    for v in versions:
        m = v.manifest
        speed = m.metrics.get("steps_per_s")
        losses = "  ".join(f"{k[6:]}={x:.4g}" for k, x in sorted(m.metrics.items())
                           if k.startswith("final/") and "loss" in k)
        state = "identical content already stored as" if v.existed else "stored"
        console.print(f"{state} {v.ref}  sha256 {v.sha256[:12]}  {human_size(v.size)}"
                      + (f"  {speed:.1f} steps/s" if speed else "") + (f"  {losses}" if losses else ""))
    print(" ".join(v.ref for v in versions))


def _evals(eval_every: int | None, eval_episodes: int) -> dict[str, Any]:
    """Curve options, passed only when asked for (so a run without a curve keeps its run folder)."""
    if eval_every is None:
        return {}
    return {"eval_every": eval_every, "eval_episodes": eval_episodes, "eval_envs": min(eval_episodes, 5)}


def _common(batch_size: int | None, hidden: int | None, conventions: ConventionsOpt, sets: list[str] | None,
            progress: bool | None, precision: PrecisionOpt, device: str, cuda_graphs: bool) -> dict[str, Any]:
    out = {"batch_size": batch_size, "hidden": hidden, "conventions": conventions.value,
           "overrides": parse_sets(sets) or None, "progress": progress, "precision": precision.value,
           "device": resolve_device(device)}
    if cuda_graphs:
        out["cuda_graphs"] = True
    return out


@command(name="train-guidance")
def train_guidance(
    dataset: DatasetRef,
    algo: Annotated[GuidanceAlgo, typer.Option("--algo", help="iql: in-sample expectile critic; td: TD critic of a "
                                               "BC behaviour actor (or of --policy).", show_default=False)],
    steps: Steps,
    seed: Seed = 0,
    name: Name = None,
    policy: Annotated[str | None, typer.Option("--policy", metavar="REF", help="td only: the diffusion policy whose "
                                               "critic to learn.", show_default=False)] = None,
    backup: Annotated[BackupOpt | None, typer.Option("--backup", help="td only: the TD target. policy: min of the "
                                                     "twin Q at one a' ~ π (DQL's default); max-q: max over 10 "
                                                     "sampled a' (the paper's Algorithm 1).",
                                                     show_default=False)] = None,
    batch_size: BatchSize = 256,
    hidden: Hidden = None,
    conventions: Conventions = ConventionsOpt.original,
    sets: Sets = None,
    precision: PrecisionArg = PrecisionOpt.fp32,
    device: DeviceArg = "auto",
    cuda_graphs: CudaGraphs = False,
    alias: Alias = None,
    keep_run: KeepRun = False,
    progress: Progress = None,
    as_json: Json = False,
    home: Home = None,
) -> None:
    """Train a guidance module (critic) on a hub dataset and store it as guidance/NAME."""
    with hub(home) as h:
        extra = {"backup": backup.value} if backup is not None else {}
        v = h.train_guidance(dataset, algo=algo.value, steps=steps, seed=seed, name=name, policy_ref=policy,
                             alias=alias, keep_run=keep_run, **extra,
                             **_common(batch_size, hidden, conventions, sets, progress, precision, device,
                                       cuda_graphs))
    _render([v], as_json)


@command(name="train-diffusion")
def train_diffusion(
    algo: Annotated[DiffusionAlgo, typer.Option("--algo", help="Diffusion algorithm.", show_default=False)],
    mode: Annotated[TrainMode, typer.Option("--mode", help="joint: critic trained alongside; gfdt: frozen --guidance; "
                                            "unfreeze: --guidance keeps training; bc: no guidance; gai: BC, "
                                            "--guidance at inference only.", show_default=False)],
    dataset: DatasetRef,
    steps: Steps,
    guidance: Annotated[str | None, typer.Option("--guidance", metavar="REF", help="Pretrained guidance (gfdt, "
                                                 "unfreeze, gai).", show_default=False)] = None,
    seed: Seed = 0,
    force: Annotated[bool, typer.Option("--force", help="Train even when the guidance/dataset alignment check "
                                        "FAILs (recorded as forced).")] = False,
    name: Name = None,
    diffusion_steps: DiffusionSteps = None,
    warmup: Warmup = 0,
    batch_size: DiffusionBatch = None,
    hidden: Hidden = None,
    conventions: Conventions = ConventionsOpt.original,
    sets: Sets = None,
    precision: PrecisionArg = PrecisionOpt.fp32,
    eval_every: EvalEvery = None,
    eval_episodes: EvalEpisodes = 5,
    device: DeviceArg = "auto",
    cuda_graphs: CudaGraphs = False,
    alias: Alias = None,
    keep_run: KeepRun = False,
    progress: Progress = None,
    as_json: Json = False,
    home: Home = None,
) -> None:
    """Train a diffusion policy on a hub dataset in one mode; store it (and a critic it trained) with lineage."""
    with hub(home) as h:
        versions = h.train_diffusion(dataset, algo=algo.value, mode=mode.value, steps=steps, seed=seed,
                                     guidance_ref=guidance, name=name, force=force, alias=alias, keep_run=keep_run,
                                     diffusion_steps=diffusion_steps, warmup_steps=warmup,
                                     **_evals(eval_every, eval_episodes),
                                     **_common(batch_size, hidden, conventions, sets, progress, precision, device,
                                               cuda_graphs))
    _render(versions, as_json)


@command(name="train")
def train_joint(
    algo: Annotated[DiffusionAlgo, typer.Option("--algo", help="Diffusion algorithm.", show_default=False)],
    dataset: DatasetRef,
    steps: Steps,
    seed: Seed = 0,
    name: Name = None,
    diffusion_steps: DiffusionSteps = None,
    warmup: Warmup = 0,
    batch_size: DiffusionBatch = None,
    hidden: Hidden = None,
    conventions: Conventions = ConventionsOpt.original,
    sets: Sets = None,
    precision: PrecisionArg = PrecisionOpt.fp32,
    eval_every: EvalEvery = None,
    eval_episodes: EvalEpisodes = 5,
    device: DeviceArg = "auto",
    cuda_graphs: CudaGraphs = False,
    alias: Alias = None,
    keep_run: KeepRun = False,
    progress: Progress = None,
    as_json: Json = False,
    home: Home = None,
) -> None:
    """The published baseline: critic and diffusion trained together; both stored (the critic as NAME-critic)."""
    with hub(home) as h:
        versions = h.train(dataset, algo=algo.value, steps=steps, seed=seed, name=name, alias=alias,
                           keep_run=keep_run, diffusion_steps=diffusion_steps, warmup_steps=warmup,
                           **_evals(eval_every, eval_episodes),
                           **_common(batch_size, hidden, conventions, sets, progress, precision, device,
                                     cuda_graphs))
    _render(versions, as_json)
