from __future__ import annotations

from pathlib import Path

import pytest
import torch

from modhub.artifacts.codecs import (
    component_tensors,
    dataset_from_artifact,
    dataset_to_artifact,
    decode_modules,
    normstats_from_artifact,
    normstats_to_artifact,
    sketch_from_artifact,
)
from modhub.artifacts.io import read_artifact, write_artifact
from modhub.artifacts.manifest import Manifest
from modhub.data.normstats import NormStats
from modhub.data.sketch import DatasetSketch
from modhub.data.synthetic import toy_dataset
from modhub.errors import ManifestError, ShapeMismatch
from modhub.nn.build import build_network
from modhub.nn.critics import TwinQConfig


def test_dataset_round_trip_through_a_file(tmp_path: Path) -> None:
    data = toy_dataset(8, seed=3)
    tensors, manifest = dataset_to_artifact(data)
    sha = write_artifact(tmp_path / "d.safetensors", tensors, manifest)
    art = read_artifact(tmp_path / "d.safetensors", sha)
    back = dataset_from_artifact(art)
    assert back.digest() == data.digest() == art.manifest.dataset_digest
    assert sketch_from_artifact(art).digest() == DatasetSketch.from_dataset(data).digest()
    assert art.manifest.details["size"] == len(data)


def test_normstats_round_trip(tmp_path: Path) -> None:
    stats = NormStats.compute(toy_dataset(5, seed=1))
    tensors, manifest = normstats_to_artifact(stats, env_id="Toy-v0")
    sha = write_artifact(tmp_path / "n.safetensors", tensors, manifest)
    assert normstats_from_artifact(read_artifact(tmp_path / "n.safetensors", sha)).digest() == stats.digest()


def test_guidance_modules_rebuild_from_manifest_alone(tmp_path: Path) -> None:
    data = toy_dataset(5, seed=2)
    torch.manual_seed(0)
    q = build_network(TwinQConfig(obs_dim=3, act_dim=2, hidden=(16, 16)))
    tensors, arch, details = component_tensors({"q": q}, normstats=NormStats.compute(data),
                                               sketch=DatasetSketch.from_dataset(data))
    manifest = Manifest(kind="guidance", algo="iql", obs_dim=3, act_dim=2, architecture=arch, details=details)
    sha = write_artifact(tmp_path / "g.safetensors", tensors, manifest)
    art = read_artifact(tmp_path / "g.safetensors", sha)
    q2 = decode_modules(art)["q"]
    s, a = torch.randn(7, 3), torch.randn(7, 2)
    assert torch.equal(q(s, a), q2(s, a))
    assert normstats_from_artifact(art).digest() == NormStats.compute(data).digest()
    with pytest.raises(ManifestError, match="has no module 'v'"):
        decode_modules(art, ("v",))


def test_weights_that_do_not_match_the_config_are_refused(tmp_path: Path) -> None:
    q = build_network(TwinQConfig(obs_dim=3, act_dim=2, hidden=(16, 16)))
    tensors, arch, _ = component_tensors({"q": q})
    bad_arch = arch.model_copy(update={"config": {"modules": {"q": TwinQConfig(
        obs_dim=3, act_dim=2, hidden=(32, 16)).model_dump(mode="json")}}})
    manifest = Manifest(kind="guidance", architecture=bad_arch)
    sha = write_artifact(tmp_path / "g.safetensors", tensors, manifest)
    with pytest.raises(ShapeMismatch, match="config expects"):
        decode_modules(read_artifact(tmp_path / "g.safetensors", sha))
