"""Reading and writing modhub artifacts: safetensors files whose header carries the manifest.

Header metadata holds only content-intrinsic keys, each a JSON-encoded string:

- ``modhub.format``: the on-disk format version (``1``);
- ``modhub.kind``: the artifact kind (duplicated from the manifest for quick sniffing);
- ``modhub.manifest``: the canonical JSON of the :class:`Manifest`.

Every read hashes the exact bytes it parses; with ``expected_sha256`` a mismatch is an
:class:`ArtifactCorrupt` error naming the file, raised before any header parsing.
"""

from __future__ import annotations

import json
import os
import uuid
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np

from modhub.artifacts.manifest import FORMAT_VERSION, KINDS, Manifest
from modhub.artifacts.safefile import (
    Header,
    TensorInfo,
    decode_numpy,
    decode_torch,
    parse_header,
    read_file_bytes,
    read_header_hashed,
    read_stream_header_hashed,
    write_stream,
)
from modhub.config import hash_file
from modhub.errors import ArtifactCorrupt, ManifestError

META_FORMAT = "modhub.format"
META_KIND = "modhub.kind"
META_MANIFEST = "modhub.manifest"
_META_KEYS = (META_FORMAT, META_KIND, META_MANIFEST)


@dataclass(frozen=True)
class Artifact:
    """A verified artifact in memory: its tensors (torch), manifest and file sha256."""

    tensors: dict[str, Any]
    manifest: Manifest
    sha256: str
    size: int


@dataclass(frozen=True)
class ArtifactHeader:
    """An artifact's manifest and tensor table, read without loading tensors (still hash-verified)."""

    manifest: Manifest
    sha256: str
    size: int
    tensors: dict[str, TensorInfo]


def header_metadata(manifest: Manifest) -> dict[str, str]:
    """The ``modhub.*`` metadata written into a file's header for this manifest."""
    return {
        META_FORMAT: json.dumps(FORMAT_VERSION),
        META_KIND: json.dumps(manifest.kind),
        META_MANIFEST: manifest.to_json(),
    }


def write_artifact_stream(f: IO[bytes], tensors: Mapping[str, Any], manifest: Manifest) -> tuple[str, int]:
    """Write an artifact into an open binary file: (sha256, size). The caller fsyncs and renames."""
    if not isinstance(manifest, Manifest):
        raise ManifestError(f"manifest must be a modhub Manifest, got {type(manifest).__name__}")
    return write_stream(f, tensors, header_metadata(manifest))


def write_artifact(path: str | os.PathLike[str], tensors: Mapping[str, Any], manifest: Manifest) -> str:
    """Write an artifact atomically (sibling temp file, fsync, rename) and return its sha256."""
    dest = Path(path)
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.with_name(f".{dest.name}.{os.getpid()}.{uuid.uuid4().hex}.partial")
    try:
        with open(tmp, "xb") as f:
            sha, _ = write_artifact_stream(f, tensors, manifest)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, dest)
    finally:
        tmp.unlink(missing_ok=True)
    return sha


def manifest_from_metadata(metadata: Mapping[str, str], source: str) -> Manifest:
    """Decode and validate the ``modhub.*`` header keys of a file."""
    missing = [k for k in _META_KEYS if k not in metadata]
    if missing:
        raise ManifestError(f"{source} is a safetensors file without modhub metadata (missing {', '.join(missing)}); "
                            "give a manifest (--manifest M.json) to push it")
    try:
        fmt = json.loads(metadata[META_FORMAT])
        kind = json.loads(metadata[META_KIND])
    except ValueError:
        raise ManifestError(f"{source}: modhub.format / modhub.kind are not JSON") from None
    if fmt != FORMAT_VERSION:
        raise ManifestError(f"{source} uses modhub format {fmt!r}; this modhub reads format {FORMAT_VERSION}")
    manifest = Manifest.parse(metadata[META_MANIFEST], source=f"{source} (modhub.manifest)")
    if kind != manifest.kind or kind not in KINDS:
        raise ArtifactCorrupt(f"{source}: header modhub.kind {kind!r} disagrees with "
                              f"its manifest kind {manifest.kind!r}")
    return manifest


def _check_hash(sha: str, expected: str | None, source: str) -> None:
    if expected is not None and sha != expected:
        raise ArtifactCorrupt(f"{source} is corrupt or was modified: its sha256 is {sha}, expected {expected}")


def read_header(path: str | os.PathLike[str], expected_sha256: str | None = None,
                *, source: str | None = None) -> ArtifactHeader:
    """Manifest and tensor table without loading tensors; the whole file is still hashed."""
    p = Path(path)
    src = source or str(p)
    header, sha, size = _hashed_header(p, expected_sha256, src)
    return ArtifactHeader(manifest=manifest_from_metadata(header.metadata, src), sha256=sha, size=size,
                          tensors=header.tensors)


def read_header_stream(f: IO[bytes], size: int, *, source: str) -> ArtifactHeader:
    """:func:`read_header` for an open stream of ``size`` bytes, read once to the end.

    For checking an artifact that is not a file yet (a bundle member) before anything is written.
    The hash is only known at the end, so the caller compares it with the one it expects; the
    header is parsed from the first bytes, which are never interpreted beyond JSON.
    """
    header, sha, n = read_stream_header_hashed(f, size, source)
    return ArtifactHeader(manifest=manifest_from_metadata(header.metadata, source), sha256=sha, size=n,
                          tensors=header.tensors)


def _hashed_header(p: Path, expected: str | None, src: str) -> tuple[Header, str, int]:
    if expected is None:
        return read_header_hashed(p, src)
    # Verify the hash before interpreting a single byte of a file we were told the hash of.
    try:
        sha, _ = hash_file(p)
    except FileNotFoundError:
        raise ArtifactCorrupt(f"{src} does not exist") from None
    _check_hash(sha, expected, src)
    header, sha2, size2 = read_header_hashed(p, src)
    _check_hash(sha2, expected, src)  # the file changed between the two reads
    return header, sha2, size2


def read_safetensors(path: str | os.PathLike[str], expected_sha256: str | None = None, *,
                     source: str | None = None, framework: str = "pt") -> tuple[dict[str, Any], dict[str, str], str]:
    """Any safetensors file, modhub or not: (tensors, raw metadata, sha256). Refuses non-safetensors."""
    p = Path(path)
    src = source or str(p)
    data, sha = read_file_bytes(p, src)
    _check_hash(sha, expected_sha256, src)
    header = parse_header(data[: 8 + _declared_len(data)], len(data), src)
    tensors = decode_torch(data, header) if framework == "pt" else decode_numpy(data, header)
    return tensors, header.metadata, sha


def read_artifact(path: str | os.PathLike[str], expected_sha256: str | None = None, *,
                  source: str | None = None, framework: str = "pt") -> Artifact:
    """Load a verified artifact. ``framework="np"`` gives NumPy arrays instead of torch tensors."""
    p = Path(path)
    src = source or str(p)
    data, sha = read_file_bytes(p, src)
    _check_hash(sha, expected_sha256, src)
    header = parse_header(data[: 8 + _declared_len(data)], len(data), src)
    manifest = manifest_from_metadata(header.metadata, src)
    tensors: dict[str, Any] = decode_torch(data, header) if framework == "pt" else decode_numpy(data, header)
    return Artifact(tensors=tensors, manifest=manifest, sha256=sha, size=len(data))


def _declared_len(data: bytes | bytearray) -> int:
    if len(data) < 8:
        return 0
    n = int.from_bytes(data[:8], "little")
    return n if n <= len(data) else 0


def as_numpy(tensors: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """NumPy views of an artifact's tensors (for data code that does not want torch)."""
    out: dict[str, np.ndarray] = {}
    for k, v in tensors.items():
        out[k] = v if isinstance(v, np.ndarray) else v.detach().cpu().numpy()
    return out
