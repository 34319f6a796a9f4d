"""The artifact format: deterministic bytes, safetensors interop, and refusal of unsafe or damaged files."""

from __future__ import annotations

import pickle
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from modhub.artifacts import Manifest, read_artifact, read_header, read_safetensors, write_artifact
from modhub.errors import ArtifactCorrupt, ManifestError, UnsafeFormat

MANIFEST = Manifest(kind="guidance", algo="iql", env_id="Hopper-v5", obs_dim=11, act_dim=3,
                    action_low=(-1.0, -1.0, -1.0), action_high=(1.0, 1.0, 1.0), metrics={"td": 0.5},
                    details={"q_mean": 1.5})


def _tensors() -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    return {"w": torch.randn(5, 3, generator=g), "h": torch.ones(3, dtype=torch.float16),
            "bf": torch.arange(4, dtype=torch.bfloat16), "i": torch.arange(7), "flag": torch.tensor([True, False]),
            "empty": torch.zeros(0, 2)}


def test_round_trip_all_dtypes_and_interop(tmp_path: Path) -> None:
    p = tmp_path / "a.safetensors"
    sha = write_artifact(p, _tensors(), MANIFEST)
    art = read_artifact(p, expected_sha256=sha)
    assert art.manifest == MANIFEST and art.sha256 == sha and art.size == p.stat().st_size
    for k, v in _tensors().items():
        assert art.tensors[k].dtype == v.dtype and torch.equal(art.tensors[k], v)
    # The safetensors library reads our files...
    theirs = load_file(p)
    assert all(torch.equal(theirs[k], v) for k, v in _tensors().items())
    with safe_open(p, "pt") as f:
        assert f.metadata()["modhub.kind"] == '"guidance"'
    # ...and we read its files.
    q = tmp_path / "b.safetensors"
    save_file({"x": torch.randn(4, 2)}, q, metadata={"format": "pt"})
    tensors, meta, _ = read_safetensors(q)
    assert torch.equal(tensors["x"], load_file(q)["x"]) and meta == {"format": "pt"}


def test_bytes_are_deterministic_across_processes(tmp_path: Path) -> None:
    code = ("import sys, numpy as np; from modhub.artifacts import Manifest, write_artifact; "
            "t={'z': np.arange(6, dtype=np.float32).reshape(2, 3), 'a': np.ones(3, np.int16)}; "
            "print(write_artifact(sys.argv[1], t, Manifest(kind='normstats', details={'b': 1, 'a': 2})))")
    shas = {subprocess.run([sys.executable, "-c", code, str(tmp_path / f"{i}.st")], capture_output=True, text=True,
                           check=True).stdout.strip() for i in range(2)}
    assert len(shas) == 1
    assert (tmp_path / "0.st").read_bytes() == (tmp_path / "1.st").read_bytes()


def test_numpy_input_and_output(tmp_path: Path) -> None:
    p = tmp_path / "d.safetensors"
    obs = np.random.default_rng(1).standard_normal((100, 11)).astype(np.float32)
    write_artifact(p, {"observations": obs}, Manifest(kind="dataset", obs_dim=11))
    art = read_artifact(p, framework="np")
    assert isinstance(art.tensors["observations"], np.ndarray)
    np.testing.assert_array_equal(art.tensors["observations"], obs)


def test_header_only_read_is_hash_verified(tmp_path: Path) -> None:
    p = tmp_path / "a.safetensors"
    sha = write_artifact(p, _tensors(), MANIFEST)
    head = read_header(p, expected_sha256=sha)
    assert head.manifest == MANIFEST and head.tensors["w"].shape == (5, 3) and head.sha256 == sha
    with pytest.raises(ArtifactCorrupt, match="expected"):
        read_header(p, expected_sha256="0" * 64)


class _WritesAFile:
    """A pickle whose *loading* creates a file: if it ever runs, the marker appears."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[object, tuple[str, str]]:
        return (open, (str(self.marker), "w"))


def test_pickle_is_refused_and_never_runs(tmp_path: Path) -> None:
    marker = tmp_path / "pwned"
    evil = tmp_path / "model.safetensors"
    evil.write_bytes(pickle.dumps(_WritesAFile(marker)))
    for reader in (read_artifact, read_header, read_safetensors):
        # The specific message, not just "pickle": the tmp folder is named after this test, so a
        # bare "pickle" would also match the generic header refusal with the path in it.
        with pytest.raises(UnsafeFormat, match="is a Python pickle stream, not safetensors"):
            reader(evil)
    assert not marker.exists()


def test_torch_zip_checkpoint_is_refused(tmp_path: Path) -> None:
    pt = tmp_path / "model.pt"
    torch.save({"w": torch.zeros(2)}, pt)
    assert zipfile.is_zipfile(pt)
    with pytest.raises(UnsafeFormat, match="zip archive"):
        read_artifact(pt)


def test_protocol0_pickle_and_text_are_not_safetensors(tmp_path: Path) -> None:
    p = tmp_path / "x"
    p.write_bytes(pickle.dumps({"a": 1}, protocol=0))
    with pytest.raises(UnsafeFormat, match="not a safetensors file"):
        read_artifact(p)
    p.write_text("hello world, this is not a tensor file")
    with pytest.raises(UnsafeFormat):
        read_header(p)


@pytest.mark.parametrize("cut", [3, 8, 20, -1])
def test_truncation_is_detected(tmp_path: Path, cut: int) -> None:
    p = tmp_path / "a.safetensors"
    write_artifact(p, _tensors(), MANIFEST)
    data = p.read_bytes()
    p.write_bytes(data[:cut])
    with pytest.raises(ArtifactCorrupt, match="truncated"):
        read_artifact(p)
    with pytest.raises(ArtifactCorrupt, match="truncated"):
        read_header(p)


def test_trailing_bytes_and_tampered_tensors(tmp_path: Path) -> None:
    p = tmp_path / "a.safetensors"
    sha = write_artifact(p, _tensors(), MANIFEST)
    data = bytearray(p.read_bytes())
    p.write_bytes(bytes(data) + b"junk")
    with pytest.raises(ArtifactCorrupt, match="unexpected bytes"):
        read_artifact(p)
    data[-3] ^= 0xFF  # still a well-formed file, but not the one we were told about
    p.write_bytes(bytes(data))
    with pytest.raises(ArtifactCorrupt, match=str(p)):
        read_artifact(p, expected_sha256=sha)


def test_plain_safetensors_has_no_manifest(tmp_path: Path) -> None:
    q = tmp_path / "plain.safetensors"
    save_file({"x": torch.zeros(2)}, q)
    with pytest.raises(ManifestError, match="--manifest"):
        read_artifact(q)


def test_manifest_validation() -> None:
    with pytest.raises(ValueError, match="act_dim"):
        Manifest(kind="guidance", act_dim=2, action_low=(0.0,))
    with pytest.raises(ValueError, match="action_low > action_high"):
        Manifest(kind="guidance", act_dim=1, action_low=(1.0,), action_high=(0.0,))
    with pytest.raises(ValueError, match="finite"):
        Manifest(kind="guidance", metrics={"loss": float("nan")})
    with pytest.raises(ManifestError, match="kind"):
        Manifest.parse('{"kind": "model"}', source="m.json")
    with pytest.raises(ManifestError, match="not valid JSON"):
        Manifest.parse("{", source="m.json")
    with pytest.raises(ManifestError, match="colour: Extra inputs"):
        Manifest.parse({"kind": "dataset", "colour": "red"})
