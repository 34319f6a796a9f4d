"""How each kind of object becomes an artifact (tensors + manifest) and back.

One place for the tensor-name layout of every kind, so the hub, training and the composer all
read the same files the same way:

- ``dataset``: the six transition arrays under ``data/``, the state-action sketch under
  ``sketch/``; return statistics and the sketch's metadata in ``details``.
- ``normstats``: the statistics under ``normstats/`` (a few hundred bytes); its digest is the
  identity that "same normalisation" compares.
- ``guidance`` / ``diffusion``: network weights under ``<module>/`` (``q/``, ``v/``,
  ``denoiser/``), each module's config in ``architecture.config["modules"]`` so it is rebuilt
  from the artifact alone; plus a copy of the training data's normstats (``normstats/``) and
  sketch (``sketch/``), so that one artifact is enough to run it and to check its alignment,
  even after export to a machine that never saw its dataset.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Final

import numpy as np
import torch
from torch import nn

from modhub.artifacts.details import DETAILS_VERSION, VERSION_KEY
from modhub.artifacts.io import Artifact, as_numpy
from modhub.artifacts.manifest import Architecture, Manifest
from modhub.data.dataset import OfflineDataset
from modhub.data.normstats import NormStats
from modhub.data.sketch import DatasetSketch
from modhub.diffusion.configs import AnySamplerConfig, AnyScheduleConfig, parse_sampler_config, parse_schedule_config
from modhub.errors import ArtifactCorrupt, ManifestError, ShapeMismatch
from modhub.guidance.capabilities import QStats
from modhub.guidance.configs import AnyInferenceConfig, parse_inference_config
from modhub.nn.base import Network
from modhub.nn.build import build_network, network_config

DATA_PREFIX = "data/"
SKETCH_PREFIX = "sketch/"
NORMSTATS_PREFIX = "normstats/"
#: architecture name of a module bundle (guidance, diffusion): configs keyed by module name
MODULES_ARCHITECTURE = "modhub.modules/1"


def prefixed(prefix: str, tensors: Mapping[str, Any]) -> dict[str, Any]:
    return {f"{prefix}{k}": v for k, v in tensors.items()}


def unprefixed(prefix: str, tensors: Mapping[str, Any]) -> dict[str, Any]:
    return {k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix)}


def _details(manifest: Manifest, key: str, source: str) -> dict[str, Any]:
    value = manifest.details.get(key)
    if not isinstance(value, dict):
        raise ManifestError(f"{source}: manifest.details.{key} is missing; this artifact was not written by modhub's "
                            f"{manifest.kind} codec")
    return value


# ---------------------------------------------------------------------------------------------- datasets
def dataset_to_artifact(dataset: OfflineDataset, sketch: DatasetSketch | None = None, *,
                        action_low: Any = None, action_high: Any = None) -> tuple[dict[str, np.ndarray], Manifest]:
    """Tensors and manifest of a ``dataset`` artifact (the sketch is computed if not given).

    Action bounds default to the environment's box when the dataset metadata records one
    (``action_low``/``action_high``), else to the data's per-dimension range.
    """
    sketch = sketch or DatasetSketch.from_dataset(dataset)
    arrays, meta = dataset.to_tensors()
    s_arrays, s_meta = sketch.to_tensors()
    md = dataset.metadata
    low = action_low if action_low is not None else md.get("action_low", dataset.actions.min(axis=0))
    high = action_high if action_high is not None else md.get("action_high", dataset.actions.max(axis=0))
    manifest = Manifest(
        kind="dataset", env_id=dataset.env_id, obs_dim=dataset.obs_dim, act_dim=dataset.act_dim,
        action_low=tuple(float(x) for x in np.broadcast_to(low, (dataset.act_dim,))),
        action_high=tuple(float(x) for x in np.broadcast_to(high, (dataset.act_dim,))),
        dataset_digest=dataset.digest(), seed=md.get("seed") if isinstance(md.get("seed"), int) else None,
        details={"dataset": meta, "sketch": s_meta, "size": len(dataset), "episodes": dataset.num_episodes},
    )
    return {**prefixed(DATA_PREFIX, arrays), **prefixed(SKETCH_PREFIX, s_arrays)}, manifest


def dataset_from_artifact(artifact: Artifact) -> OfflineDataset:
    """The dataset stored in a verified ``dataset`` artifact (digest re-checked).

    The dataset adopts the artifact's decoded arrays as read-only views instead of copying them
    (a 1M-transition dataset is 106 MB; a training run's peak memory held it twice): the
    artifact's tensors are the dataset from here on and must not be modified in place.
    """
    source = f"dataset artifact {artifact.sha256[:12]}"
    meta = _details(artifact.manifest, "dataset", source)
    arrays = as_numpy(unprefixed(DATA_PREFIX, artifact.tensors))
    for arr in arrays.values():
        if isinstance(arr, np.ndarray) and arr.flags.c_contiguous:
            arr.setflags(write=False)
    ds = OfflineDataset.from_tensors(arrays, meta)
    if artifact.manifest.dataset_digest not in (None, ds.digest()):
        raise ArtifactCorrupt(f"{source}: manifest dataset_digest {artifact.manifest.dataset_digest} does not match "
                              f"the stored arrays ({ds.digest()})")
    return ds


def sketch_from_artifact(artifact: Artifact) -> DatasetSketch:
    """The state-action sketch carried by a dataset, guidance or diffusion artifact.

    Its arrays are copied: they are small, and as views they would keep the whole decoded file
    alive (all of an artifact's tensors view one buffer), so a run that lets go of a dataset's
    106 MB of arrays once its sampler has copied them would free nothing while it keeps the sketch.
    """
    meta = _details(artifact.manifest, "sketch", f"{artifact.manifest.kind} artifact {artifact.sha256[:12]}")
    arrays = {k: np.array(v, copy=True) for k, v in as_numpy(unprefixed(SKETCH_PREFIX, artifact.tensors)).items()}
    return DatasetSketch.from_tensors(arrays, meta)


# ---------------------------------------------------------------------------------------------- normstats
def normstats_to_artifact(stats: NormStats, *, env_id: str | None = None,
                          dataset_digest: str | None = None) -> tuple[dict[str, np.ndarray], Manifest]:
    arrays, meta = stats.to_tensors()
    manifest = Manifest(kind="normstats", env_id=env_id, obs_dim=stats.obs_dim, act_dim=stats.act_dim,
                        action_low=tuple(float(x) for x in stats.act_low),
                        action_high=tuple(float(x) for x in stats.act_high),
                        dataset_digest=dataset_digest, normstats_digest=stats.digest(), details={"normstats": meta})
    return prefixed(NORMSTATS_PREFIX, arrays), manifest


def normstats_from_artifact(artifact: Artifact) -> NormStats:
    """The normalisation stored in a normstats, guidance or diffusion artifact (digest re-checked)."""
    source = f"{artifact.manifest.kind} artifact {artifact.sha256[:12]}"
    meta = _details(artifact.manifest, "normstats", source)
    stats = NormStats.from_tensors(as_numpy(unprefixed(NORMSTATS_PREFIX, artifact.tensors)), meta)
    if artifact.manifest.normstats_digest not in (None, stats.digest()):
        raise ArtifactCorrupt(f"{source}: manifest normstats_digest does not match the stored statistics")
    return stats


# ---------------------------------------------------------------------------------------------- networks
def encode_modules(modules: Mapping[str, nn.Module]) -> tuple[dict[str, torch.Tensor], Architecture]:
    """Weights of named modhub networks under ``<name>/`` plus an architecture that rebuilds them."""
    tensors: dict[str, torch.Tensor] = {}
    configs: dict[str, Any] = {}
    for name, module in modules.items():
        if "/" in name or not name:
            raise ShapeMismatch(f"module name {name!r} must be a non-empty name without '/'")
        configs[name] = network_config(module).model_dump(mode="json")
        for key, value in module.state_dict().items():
            tensors[f"{name}/{key}"] = value.detach().to("cpu").contiguous()
    return tensors, Architecture(name=MODULES_ARCHITECTURE, config={"modules": configs})


def decode_modules(artifact: Artifact, names: tuple[str, ...] | None = None) -> dict[str, Network]:
    """Rebuild the networks of a guidance/diffusion artifact from its manifest alone, weights loaded."""
    arch = artifact.manifest.architecture
    source = f"{artifact.manifest.kind} artifact {artifact.sha256[:12]}"
    if arch is None or arch.name != MODULES_ARCHITECTURE or not isinstance(arch.config.get("modules"), dict):
        raise ManifestError(f"{source}: architecture is not a {MODULES_ARCHITECTURE} module bundle")
    configs: dict[str, Any] = arch.config["modules"]
    wanted = names or tuple(configs)
    out: dict[str, Network] = {}
    for name in wanted:
        if name not in configs:
            raise ManifestError(f"{source}: has no module {name!r} (it has {sorted(configs)})")
        net = build_network(configs[name])
        state = {k: torch.as_tensor(v) for k, v in unprefixed(f"{name}/", artifact.tensors).items()}
        expected = net.state_dict()
        missing = sorted(set(expected) - set(state))
        unexpected = sorted(set(state) - set(expected))
        if missing or unexpected:
            raise ShapeMismatch(f"{source}: module {name!r} weights do not match its config "
                                f"(missing {missing[:4]}, unexpected {unexpected[:4]})")
        for key, ref in expected.items():
            if tuple(state[key].shape) != tuple(ref.shape):
                raise ShapeMismatch(f"{source}: {name}/{key} has shape {tuple(state[key].shape)}, "
                                    f"config expects {tuple(ref.shape)}")
        net.load_state_dict(state, strict=True)
        net.eval()
        out[name] = net
    return out


def component_tensors(modules: Mapping[str, nn.Module], *, normstats: NormStats | None = None,
                      sketch: DatasetSketch | None = None) -> tuple[dict[str, Any], Architecture, dict[str, Any]]:
    """Tensors, architecture and ``details`` entries of a guidance or diffusion artifact."""
    tensors, arch = encode_modules(modules)
    details: dict[str, Any] = {}
    if normstats is not None:
        n_arrays, n_meta = normstats.to_tensors()
        tensors.update(prefixed(NORMSTATS_PREFIX, n_arrays))
        details["normstats"] = n_meta
    if sketch is not None:
        s_arrays, s_meta = sketch.to_tensors()
        tensors.update(prefixed(SKETCH_PREFIX, s_arrays))
        details["sketch"] = s_meta
    return tensors, arch, details


# ---------------------------------------------------------------------------------------------- components
#: ``details`` keys of component artifacts, written by training; readers use the typed layout
#: (:mod:`modhub.artifacts.details`, :meth:`Manifest.diffusion_details`) rather than these keys.
SCHEDULE_KEY = "schedule"  # diffusion: the noise-schedule config (a checkpoint means nothing without it)
SAMPLER_KEY = "sampler"  # diffusion: the default sampler config (DDPM, DDIM, DPM-Solver)
INFERENCE_KEY = "inference"  # diffusion: the algorithm's own inference-guidance config
CAPABILITIES_KEY = "capabilities"  # guidance: what the critic offers (q, q_grad, v)
Q_STATS_KEY = "q_stats"  # guidance: Q statistics on its own training data
#: diffusion: ``{"sha256": <its own critic artifact>, "network": "q" | "q_target"}``, the critic weights its
#: recipe's act() ranked candidates with (so a rebuilt policy uses the same ones)
SELECTION_CRITIC_KEY = "selection_critic"
TARGET_MODULE: Final = "q_target"  # guidance: the target network of a critic trained by TD (joint/unfreeze runs)


def diffusion_artifact_parts(denoiser: nn.Module, *, schedule: AnyScheduleConfig | Mapping[str, Any],
                             sampler: AnySamplerConfig | Mapping[str, Any],
                             inference: AnyInferenceConfig | Mapping[str, Any] | None, normstats: NormStats,
                             sketch: DatasetSketch | None) -> tuple[dict[str, Any], Architecture, dict[str, Any]]:
    """Tensors, architecture and details of a ``diffusion`` artifact (the denoiser under ``denoiser/``).

    The configs are validated here (a dict is parsed), so a run never writes a record its readers refuse;
    the details carry :data:`~modhub.artifacts.details.DETAILS_VERSION`.
    """
    tensors, arch, details = component_tensors({"denoiser": denoiser}, normstats=normstats, sketch=sketch)
    details.update({VERSION_KEY: DETAILS_VERSION,
                    SCHEDULE_KEY: parse_schedule_config(schedule).model_dump(mode="json"),
                    SAMPLER_KEY: parse_sampler_config(sampler).model_dump(mode="json"),
                    INFERENCE_KEY: parse_inference_config(inference).model_dump(mode="json") if inference else None})
    return tensors, arch, details


def guidance_artifact_parts(q: nn.Module, v: nn.Module | None = None, *, normstats: NormStats,
                            sketch: DatasetSketch | None, q_stats: QStats | Mapping[str, Any] | None,
                            differentiable: bool = True,
                            target: nn.Module | None = None) -> tuple[dict[str, Any], Architecture, dict[str, Any]]:
    """Tensors, architecture and details of a ``guidance`` artifact (``q/``, optionally ``v/`` and ``q_target/``)."""
    modules: dict[str, nn.Module] = {"q": q} if v is None else {"q": q, "v": v}
    if target is not None:
        modules[TARGET_MODULE] = target
    tensors, arch, details = component_tensors(modules, normstats=normstats, sketch=sketch)
    caps = ["q", *(["q_grad"] if differentiable else []), *(["v"] if v is not None else [])]
    stats = QStats.model_validate(q_stats).model_dump(mode="json") if q_stats is not None else None
    details.update({VERSION_KEY: DETAILS_VERSION, CAPABILITIES_KEY: sorted(caps), Q_STATS_KEY: stats})
    return tensors, arch, details
