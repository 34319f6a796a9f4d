"""What a hub runs on: the store protocol shared by a local registry and a hub server's client.

Both :class:`~modhub.registry.Registry` (a home on this machine) and
:class:`modhub.server.client.RemoteStore` (a hub server over HTTP) implement it.

:class:`modhub.Hub` only ever calls these methods, so every hub command (push, pull, ls, show,
lineage, alias, compat, compose, eval, training) works the same on either. Writes take an
``actor``: the server passes the token name, which the registry records; a client ignores it
(the server knows who is writing from the token).

``tests/test_store_protocol.py`` compares every method here with both implementations (names,
parameter kinds, defaults and types), so the two cannot drift apart unnoticed.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol

from modhub.artifacts import Artifact, ArtifactHeader, Manifest
from modhub.registry.entities import (
    ArtifactDetails,
    ArtifactVersion,
    ExportReport,
    GcReport,
    LineageEntry,
    VerifyReport,
)
from modhub.registry.refs import Ref
from modhub.registry.writes import LineageSpec, NewVersion


class Store(Protocol):
    """Versions, aliases, lineage and verified bytes."""

    def close(self) -> None: ...

    def resolve(self, ref: str | Ref, *, include_deleted: bool = False) -> ArtifactVersion: ...

    def push(self, kind: str, name: str, *, file: str | os.PathLike[str] | None = None,
             tensors: Mapping[str, Any] | None = None, manifest: Manifest | None = None,
             lineage: Iterable[LineageSpec] = (), alias: str | None = None, actor: str | None = None
             ) -> ArtifactVersion: ...

    def push_many(self, items: Sequence[NewVersion], *, actor: str | None = None) -> list[ArtifactVersion]: ...

    def load(self, ref: str | Ref, *, verify: bool = True, framework: str = "pt") -> Artifact: ...

    def header(self, ref: str | Ref) -> ArtifactHeader: ...

    def pull(self, ref: str | Ref, out: str | os.PathLike[str] | None = None) -> Path: ...

    def ls(self, kind: str | None = None, *, name: str | None = None, algo: str | None = None,
           env_id: str | None = None, obs_dim: int | None = None, act_dim: int | None = None,
           dataset_digest: str | None = None, normstats_digest: str | None = None,
           include_deleted: bool = False, latest_only: bool = False) -> list[ArtifactVersion]: ...

    def show(self, ref: str | Ref) -> ArtifactDetails: ...

    def lineage(self, ref: str | Ref, *, direction: str = "up", max_depth: int | None = None
                ) -> list[LineageEntry]: ...

    def alias_set(self, ref: str | Ref, alias: str, *, expect: str | int | None = None, actor: str | None = None
                  ) -> ArtifactVersion: ...

    def alias_rm(self, ref: str | Ref, alias: str, *, expect: str | int | None = None, actor: str | None = None
                 ) -> ArtifactVersion: ...

    def rm(self, ref: str | Ref, *, actor: str | None = None) -> ArtifactVersion: ...

    def verify(self, ref: str | Ref | None = None) -> VerifyReport: ...

    def gc(self, *, dry_run: bool = False, grace_s: float = 3600.0) -> GcReport: ...

    def export(self, refs: Sequence[str | Ref], out: str | os.PathLike[str], *, with_ancestors: bool = False
               ) -> ExportReport: ...

    def import_bundle(self, path: str | os.PathLike[str]) -> list[ArtifactVersion]: ...

    def db_upgrade(self) -> tuple[str | None, str | None]: ...

    def db_revision(self) -> tuple[str | None, str]: ...
