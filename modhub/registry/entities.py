"""Frozen entities the registry hands out.

ORM rows never leave the registry (MLflow's rule): callers get these immutable values, safe to keep
after the session is gone.
"""

from __future__ import annotations

from datetime import datetime
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, computed_field

from modhub.artifacts.manifest import Manifest
from modhub.registry.refs import format_ref

RELATIONS: tuple[str, ...] = ("trained_on", "guided_by", "init_from", "composed_of", "normalized_with",
                             "generated_by", "computed_from")


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, arbitrary_types_allowed=True)


class ArtifactVersion(_Frozen):
    """One version as the registry knows it.

    ``existed`` is True when a push found identical content already stored under this name and returned
    that version instead of a new one. ``created_by`` is the hub server token that wrote it (None for a
    local push).
    """

    kind: str
    name: str
    version: int
    sha256: str
    size: int
    created_at: datetime
    status: str
    manifest: Manifest
    aliases: tuple[str, ...] = ()
    deleted_at: datetime | None = None
    existed: bool = False
    created_by: str | None = None

    @computed_field  # type: ignore[prop-decorator]
    @property
    def ref(self) -> str:
        """``kind/name:vN``: the resolved form to print and to store."""
        return format_ref(self.kind, self.name, self.version)

    @property
    def pinned_ref(self) -> str:
        """``kind/name:vN@sha256:<64 hex>``: names the exact bytes; resolving it re-checks them."""
        return format_ref(self.kind, self.name, self.version, self.sha256)

    def to_json(self) -> dict[str, Any]:
        return self.model_dump(mode="json")


class LineageEntry(_Frozen):
    """One edge child --relation--> parent, both in resolved form, at ``depth`` from the query."""

    depth: int
    relation: str
    child_ref: str
    child_sha256: str
    parent_ref: str
    parent_sha256: str
    parent_in_hub: bool
    parent_status: str | None
    attrs: dict[str, Any] = {}


class AliasChange(_Frozen):
    """One move of an alias (``None``: set for the first time, or removed), and when.

    ``actor`` is the hub server token that made it (None when made locally).
    """

    alias: str
    old_version: int | None
    new_version: int | None
    at: datetime
    actor: str | None = None


class ArtifactDetails(_Frozen):
    """What ``show`` reports: the version, its direct lineage both ways, and its alias history."""

    version: ArtifactVersion
    parents: tuple[LineageEntry, ...]
    children: tuple[LineageEntry, ...]
    alias_history: tuple[AliasChange, ...] = ()

    def to_json(self) -> dict[str, Any]:
        out = self.version.to_json()
        out["parents"] = [e.model_dump(mode="json") for e in self.parents]
        out["children"] = [e.model_dump(mode="json") for e in self.children]
        out["alias_history"] = [a.model_dump(mode="json") for a in self.alias_history]
        return out


class VerifyProblem(_Frozen):
    """One thing ``verify`` found wrong: the version (or orphan file), the path, and what is wrong."""

    ref: str
    path: str
    problem: str


class VerifyReport(_Frozen):
    """``verify``: blobs re-hashed, damaged ones, rows without blobs, blobs without rows."""

    checked: int
    problems: tuple[VerifyProblem, ...] = ()
    dangling: tuple[str, ...] = ()
    orphans: tuple[str, ...] = ()
    stray_files: tuple[str, ...] = ()
    stale_tmp: tuple[str, ...] = ()

    @property
    def ok(self) -> bool:
        return not (self.problems or self.dangling)

    def to_json(self) -> dict[str, Any]:
        return {**self.model_dump(mode="json"), "ok": self.ok}


class GcReport(_Frozen):
    """``gc``: what was (or, with ``dry_run``, would be) removed, and what was kept and why."""

    dry_run: bool
    removed_blobs: tuple[str, ...] = ()
    removed_tmp: tuple[str, ...] = ()
    bytes_freed: int = 0
    kept_young: tuple[str, ...] = ()
    pinned: int = 0

    def to_json(self) -> dict[str, Any]:
        return self.model_dump(mode="json")


class ExportReport(_Frozen):
    """What ``export`` wrote: the bundle path, the versions in it and its size in bytes."""

    path: Path
    versions: tuple[ArtifactVersion, ...]
    size: int

    def to_json(self) -> dict[str, Any]:
        return {"path": str(self.path), "size": self.size, "refs": [v.ref for v in self.versions]}
