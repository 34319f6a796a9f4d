"""What a file must be to enter the hub, and what a stored file must say when it leaves.

Why a module of its own: both stores of the store protocol (:class:`~modhub.registry.Registry`,
a home on this machine, and :class:`modhub.server.client.RemoteStore`, a hub server's client)
apply these rules, the client before it uploads a byte and on every load from its cache. Kept
here, they are one rule, not two copies that could drift apart; neither store owns them.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from modhub.artifacts import Artifact, ArtifactHeader, Manifest, read_artifact, read_header, read_safetensors
from modhub.errors import ArtifactCorrupt, ManifestError, NotFound
from modhub.registry.entities import ArtifactVersion


def check_kind(manifest: Manifest, kind: str, where: str) -> None:
    """A manifest may only be pushed as the kind it declares."""
    if manifest.kind != kind:
        raise ManifestError(f"{where}: the manifest says kind {manifest.kind!r}, "
                            f"but it is being pushed as {kind!r}")


def file_source(path: Path, kind: str, name: str, manifest: Manifest | None
                ) -> tuple[Manifest, Mapping[str, Any] | None, str | None]:
    """What pushing ``path`` as ``kind/name`` stores: (manifest, tensors to write with it, sha256).

    The tensors are None, and the sha256 given, when the file is already this artifact: its bytes are
    stored as they are.

    Every check of a file push happens here (not safetensors: pickle, zip, truncated; no manifest;
    wrong kind), so a hub server's client refuses exactly what a local push refuses, before any
    byte is uploaded (the server checks the bytes it receives again).
    """
    if not path.is_file():
        raise NotFound(f"file {path} does not exist")
    # NumPy to validate: storing a modhub file byte for byte needs no torch (`modhub push` stays light)
    _, metadata, _ = read_safetensors(path, source=str(path), framework="np")
    own: Manifest | None = None
    if "modhub.manifest" in metadata:
        own = read_header(path).manifest
    if manifest is None:
        if own is None:
            raise ManifestError(f"{path} has no modhub manifest in its header; give one with --manifest M.json")
        manifest = own
    check_kind(manifest, kind, f"{kind}/{name}")
    if own is not None and own == manifest:
        # Already a modhub artifact with this manifest: its bytes are stored as they are.
        return manifest, None, read_header(path).sha256
    # re-encoded under the new manifest: torch tensors, since only torch holds BF16 as BF16
    tensors, _, _ = read_safetensors(path, source=str(path))
    return manifest, tensors, None


def cross_check(v: ArtifactVersion, manifest: Manifest, source: str) -> None:
    """The file's ``modhub.*`` header must say what the registry row says."""
    if manifest != v.manifest:
        diffs = sorted(k for k in Manifest.model_fields if getattr(manifest, k) != getattr(v.manifest, k))
        raise ArtifactCorrupt(f"{source}: its header disagrees with the registry row on {', '.join(diffs)}")


def load_checked(v: ArtifactVersion, path: Path, source: str, *, verify: bool = True, framework: str = "pt"
                 ) -> Artifact:
    """Load the file of version ``v``, checked against its row.

    Its sha256 is re-checked (unless ``verify=False``) and its header cross-checked with the row.
    One rule for a hub's own blob store and a server client's cache.
    """
    art = read_artifact(path, expected_sha256=v.sha256 if verify else None, source=source, framework=framework)
    cross_check(v, art.manifest, source)
    return art


def header_checked(v: ArtifactVersion, path: Path, source: str) -> ArtifactHeader:
    """:func:`load_checked` without the tensors (the whole file is still re-hashed)."""
    head = read_header(path, expected_sha256=v.sha256, source=source)
    cross_check(v, head.manifest, source)
    return head


__all__ = ["check_kind", "cross_check", "file_source", "header_checked", "load_checked"]
