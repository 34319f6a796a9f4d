"""What an artifact is on disk: safetensors files with content-intrinsic ``modhub.*`` header keys.

The public surface: :class:`Manifest` (typed description), :func:`write_artifact` /
:func:`write_artifact_stream` (deterministic bytes, streaming sha256), :func:`read_artifact`
(tensors + manifest, hash-verified), :func:`read_header` (manifest only, still hash-verified)
and :func:`read_safetensors` (any safetensors file, for import). Nothing here ever unpickles.
"""

from modhub.artifacts.io import (
    META_FORMAT,
    META_KIND,
    META_MANIFEST,
    Artifact,
    ArtifactHeader,
    as_numpy,
    header_metadata,
    manifest_from_metadata,
    read_artifact,
    read_header,
    read_header_stream,
    read_safetensors,
    write_artifact,
    write_artifact_stream,
)
from modhub.artifacts.manifest import FORMAT_VERSION, KINDS, Architecture, Kind, Manifest, load_manifest
from modhub.artifacts.safefile import TensorInfo
from modhub.config import hash_file

__all__ = [
    "FORMAT_VERSION",
    "KINDS",
    "META_FORMAT",
    "META_KIND",
    "META_MANIFEST",
    "Architecture",
    "Artifact",
    "ArtifactHeader",
    "Kind",
    "Manifest",
    "TensorInfo",
    "as_numpy",
    "hash_file",
    "header_metadata",
    "load_manifest",
    "manifest_from_metadata",
    "read_artifact",
    "read_header",
    "read_header_stream",
    "read_safetensors",
    "write_artifact",
    "write_artifact_stream",
]
