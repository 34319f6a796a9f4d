"""Regressions in the artifact/registry layer.

Valid headers of 128 + 256k bytes taken for pickles, 0-d tensors written as shape [1], and bundle imports that
left earlier entries behind.
"""
# ruff: noqa: F811  (pytest fixtures imported from hubfixtures are redefined as arguments)

from __future__ import annotations

import io
import json
import pickle
import tarfile
from pathlib import Path

import numpy as np
import pytest
import safetensors.numpy
import safetensors.torch
import torch
from hubfixtures import db_url, hub, pg_db_url, toy  # noqa: F401  (fixtures)

from modhub.artifacts import Manifest, header_metadata, read_artifact, read_safetensors, write_artifact
from modhub.artifacts.safefile import build_header, read_header_hashed, sniff, write_stream
from modhub.errors import ArtifactCorrupt, ManifestError, UnsafeFormat
from modhub.hub import Hub


def _tensors_with_header_len(target: int) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """Tensors and metadata whose safetensors header is exactly ``target`` bytes long."""
    tensors = {"w": np.arange(3, dtype=np.float32)}
    for pad in range(target):
        meta = {"p": "x" * pad}
        head, _ = build_header(tensors, meta)
        if len(head) - 8 == target:
            return tensors, meta
    raise AssertionError(f"no padding gives a {target}-byte header")


@pytest.mark.parametrize("header_len", [128 + 256 * k for k in range(6)])  # 128, 384, ..., 1408
def test_headers_whose_length_starts_like_a_pickle_are_read(tmp_path: Path, header_len: int) -> None:
    tensors, meta = _tensors_with_header_len(header_len)
    path = tmp_path / "a.safetensors"
    with open(path, "wb") as f:
        sha, _ = write_stream(f, tensors, meta)
    raw = path.read_bytes()
    assert raw[0] == 0x80 and raw[1] <= 5 and raw[8:9] == b"{"  # the pattern that used to be refused
    got, got_meta, got_sha = read_safetensors(path, sha)  # whole-file path
    assert got_meta == meta and got_sha == sha
    np.testing.assert_array_equal(got["w"].numpy(), tensors["w"])
    header, stream_sha, _ = read_header_hashed(path)  # streaming path
    assert header.header_len == header_len and stream_sha == sha
    np.testing.assert_array_equal(safetensors.numpy.load(raw)["w"], tensors["w"])


def test_artifact_with_such_a_header_goes_through_the_hub(hub: Hub) -> None:
    """An artifact whose header is 1152 bytes (80 04 ...) is pushed and loaded like any other."""
    tensors = {"w": np.arange(3, dtype=np.float32)}
    for pad in range(1200):
        m = Manifest(kind="guidance", details={"p": "x" * pad})
        if len(build_header(tensors, header_metadata(m))[0]) - 8 == 1152:
            break
    v = hub.push("guidance", "padded", (tensors, m))
    assert hub.load(v.ref).manifest == m and hub.verify(v.ref).ok


def test_pickles_are_still_refused() -> None:
    for proto in range(2, 6):
        data = pickle.dumps({"a": [1, 2, 3]}, protocol=proto)
        with pytest.raises(UnsafeFormat, match="pickle"):
            sniff(data[:9], "x.bin")
    with pytest.raises(UnsafeFormat, match="pickle"):
        sniff(b"\x80\x04\x95\x00\x00\x00\x00\x00", "short.bin")  # only 8 bytes: no JSON brace to save it


def test_scalars_keep_shape_zero(tmp_path: Path) -> None:
    path = tmp_path / "s.safetensors"
    tensors = {"t": torch.tensor(3.5), "n": np.array(7, dtype=np.int64), "bf": torch.tensor(1.5, dtype=torch.bfloat16),
               "v": torch.arange(4.0)[::2]}  # a non-contiguous view still gets copied
    write_artifact(path, tensors, Manifest(kind="guidance"))
    art = read_artifact(path)
    assert tuple(art.tensors["t"].shape) == () and float(art.tensors["t"]) == 3.5
    assert tuple(art.tensors["n"].shape) == () and int(art.tensors["n"]) == 7
    assert tuple(art.tensors["bf"].shape) == () and art.tensors["bf"].dtype == torch.bfloat16
    assert art.tensors["v"].tolist() == [0.0, 2.0]
    assert safetensors.torch.load(path.read_bytes())["n"].shape == ()


def _rewrite_bundle(src: Path, dest: Path, *, blob: str | None = None, index_edit: object = None) -> None:
    """Copy a bundle, flipping a byte of one blob or editing its index."""
    with tarfile.open(src, "r:") as tin, tarfile.open(dest, "w:") as tout:
        for member in tin.getmembers():
            f = tin.extractfile(member)
            assert f is not None
            data = f.read()
            if blob is not None and member.name == f"blobs/{blob}":
                data = data[:-1] + bytes([data[-1] ^ 0xFF])
            if index_edit is not None and member.name == "modhub-bundle.json":
                index = json.loads(data)
                index_edit(index)  # type: ignore[operator]
                data = json.dumps(index).encode()
            info = tarfile.TarInfo(member.name)
            info.size = len(data)
            tout.addfile(info, io.BytesIO(data))


def test_damaged_later_bundle_entry_imports_nothing(hub: Hub, tmp_path: Path) -> None:
    d = hub.push("dataset", "hopper", toy("dataset"))
    g = hub.push("guidance", "iql", toy(seed=1), lineage=[("trained_on", d.ref)])
    z = hub.push("policy", "zz", toy("policy", seed=2))  # sorts last: imported after the other two
    bundle = tmp_path / "b.tar"
    hub.export([d.ref, g.ref, z.ref], bundle)
    cases = {
        "blob": dict(blob=z.sha256),
        "index": dict(index_edit=lambda ix: [e["manifest"].update(seed=99) for e in ix["artifacts"]
                                             if e["name"] == "zz"]),
        "lineage": dict(index_edit=lambda ix: [e["lineage"].append({"relation": "trained_on", "parent_ref": "x"})
                                               for e in ix["artifacts"] if e["name"] == "zz"]),
    }
    for label, edit in cases.items():
        broken = tmp_path / f"broken-{label}.tar"
        _rewrite_bundle(bundle, broken, **edit)  # type: ignore[arg-type]
        other = Hub(home=tmp_path / f"other-{label}")
        try:
            with pytest.raises((ArtifactCorrupt, ManifestError)) as info:
                other.import_bundle(broken)
            assert "nothing was imported" in str(info.value), label
            assert other.ls() == [], label
            assert list(other.registry.blobs.iter_blobs()) == [], label  # not even a staged blob
        finally:
            other.close()
    # the undamaged bundle still imports whole, parents first
    fresh = Hub(home=tmp_path / "fresh")
    try:
        assert [v.ref for v in fresh.import_bundle(bundle)] == ["dataset/hopper:v1", "guidance/iql:v1",
                                                                 "policy/zz:v1"]
    finally:
        fresh.close()
