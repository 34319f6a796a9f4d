"""Tiny guidance and diffusion artifacts for the composer's hub and CLI tests.

Real codecs, real (untrained, seeded) networks, real data: toy datasets for the alignment
checks, and a few hundred Hopper-v5 transitions of the uniform random policy for evaluations.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np
import torch

from modhub.artifacts.codecs import diffusion_artifact_parts, guidance_artifact_parts
from modhub.artifacts.manifest import Manifest
from modhub.compose.checks import QStats
from modhub.data.dataset import OfflineDataset
from modhub.data.normstats import NormStats
from modhub.data.sketch import DatasetSketch
from modhub.data.synthetic import toy_dataset
from modhub.diffusion.schedules import VPScheduleConfig
from modhub.nn.build import build_network
from modhub.nn.critics import TwinQConfig
from modhub.nn.denoisers import DQLDenoiserConfig

Source = tuple[dict[str, Any], Manifest]


def toy(seed: int = 0, shift: float = 0.0, obs_dim: int = 3, act_dim: int = 2) -> OfflineDataset:
    """A toy dataset; ``shift`` moves every observation (a clearly different state distribution)."""
    data = toy_dataset(30, obs_dim=obs_dim, act_dim=act_dim, seed=seed)
    if shift:
        data = replace(data, observations=data.observations + np.float32(shift),
                       next_observations=data.next_observations + np.float32(shift))
    return data


def hopper_random(transitions: int = 300, seed: int = 0) -> OfflineDataset:
    """Hopper-v5 transitions of the uniform random policy (D4RL's ``random`` behaviour)."""
    from modhub.eval import RandomPolicy, collect_transitions

    t = collect_transitions(RandomPolicy([-1.0] * 3, [1.0] * 3), "Hopper-v5", transitions, seed=seed, num_envs=2)
    return t.dataset.replace(metadata={"source": "random rollouts", "seed": seed})


def _common(data: OfflineDataset, norm: NormStats) -> dict[str, Any]:
    return dict(env_id=data.env_id, obs_dim=data.obs_dim, act_dim=data.act_dim, action_low=(-1.0,) * data.act_dim,
                action_high=(1.0,) * data.act_dim, dataset_digest=data.digest(), normstats_digest=norm.digest())


def diffusion_source(data: OfflineDataset, seed: int = 0, steps: int = 3, inference: Any = None) -> Source:
    """An untrained DQL denoiser (hidden 16x16) as a diffusion artifact, with its data's normstats and sketch.

    ``inference``: the model's own rule (``details.inference``; None: none recorded).
    """
    torch.manual_seed(seed)
    norm = NormStats.compute(data)
    sketch = DatasetSketch.from_dataset(data, size=256)
    den = build_network(DQLDenoiserConfig(obs_dim=data.obs_dim, act_dim=data.act_dim, hidden=(16, 16)))
    t, arch, det = diffusion_artifact_parts(den, schedule=VPScheduleConfig(steps=steps).model_dump(mode="json"),
                                            sampler={"name": "ddpm"}, inference=inference, normstats=norm,
                                            sketch=sketch)
    return t, Manifest(kind="diffusion", algo="dql", architecture=arch, details=det, seed=seed,
                       **_common(data, norm))


def guidance_source(data: OfflineDataset, seed: int = 0) -> Source:
    """An untrained twin-Q critic (hidden 16x16) as a guidance artifact, Q statistics on its own data."""
    torch.manual_seed(seed)
    norm = NormStats.compute(data)
    sketch = DatasetSketch.from_dataset(data, size=256)
    q = build_network(TwinQConfig(obs_dim=data.obs_dim, act_dim=data.act_dim, hidden=(16, 16)))
    with torch.no_grad():
        own = q(torch.tensor(norm.normalize_obs(sketch.obs)), torch.tensor(sketch.act)).amin(0).numpy()
    t, arch, det = guidance_artifact_parts(q, normstats=norm, sketch=sketch, q_stats=QStats.of(own).model_dump())
    return t, Manifest(kind="guidance", algo="iql", architecture=arch, details=det, seed=seed, **_common(data, norm))
