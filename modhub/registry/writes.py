"""The write protocol: what a push checks, how its bytes are staged, and the rows it writes.

A push (registry/FORMAT.md has the full story):

1. the bytes go to a unique temp file under ``<home>/tmp`` while being hashed, are fsynced,
   made read-only and renamed to ``blobs/sha256/ab/cdef...`` (:func:`stage`);
2. then one short write transaction (``BEGIN IMMEDIATE`` on SQLite, a row lock on the
   component on PostgreSQL) allocates ``max(version) + 1``, inserts the version, its lineage
   edges and any alias, and commits (:func:`insert_version`); a UNIQUE(component, version)
   constraint is the backstop, and a failed attempt is rolled back before it is retried.

A crash between 1 and 2 leaves an unreferenced blob, which ``gc`` removes after its grace
period; there is never a row without its blob.

Why a module of its own: a push (:meth:`Registry.push_many`) and a bundle import write versions
by these same two steps, and must agree exactly on dedup of identical content, version
allocation and which lineage is admissible; the steps live here once, and each caller decides
only what it stages and when its transaction runs.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.dialects.postgresql import insert as pg_insert
from sqlalchemy.dialects.sqlite import insert as sqlite_insert
from sqlalchemy.orm import Session

from modhub.artifacts import Manifest, read_header, write_artifact_stream
from modhub.config import canonical_digest
from modhub.errors import ConfigError, ManifestError, NotFound
from modhub.registry.aliases import move_alias
from modhub.registry.blobs import BlobStore
from modhub.registry.entities import RELATIONS, ArtifactVersion
from modhub.registry.files import check_kind, file_source
from modhub.registry.models import STATUS_READY, Component, LineageEdge, Version, utcnow
from modhub.registry.refs import Ref, format_ref, parse_ref, validate_alias, validate_kind, validate_name
from modhub.registry.rows import resolve_row

_HEX64 = re.compile(r"[0-9a-f]{64}")

#: Which parent kinds a relation admits (None: any kind).
_PARENT_KINDS: dict[str, tuple[str, ...] | None] = {
    "trained_on": ("dataset",),
    "guided_by": ("guidance",),
    "normalized_with": ("normstats",),
    "init_from": None,
    "composed_of": None,
    "generated_by": ("policy",),  # a dataset -> the behaviour policy whose rollouts (or replay buffer) it holds
    "computed_from": ("dataset",),  # a normstats -> the dataset its statistics were computed on
}


@dataclass(frozen=True)
class Earlier:
    """A lineage target inside :meth:`Registry.push_many`: the version item ``index`` of the same call wrote.

    It cannot be a ref: the version number (or, with dedup, the existing version) is only known
    inside the write transaction, and that is where the edge is resolved.
    """

    index: int


LineageTarget = str | ArtifactVersion | Earlier
LineageSpec = tuple[str, LineageTarget] | tuple[str, LineageTarget, Mapping[str, Any]]


@dataclass(frozen=True)
class NewVersion:
    """One version to write with :meth:`Registry.push_many`.

    Either a file, tensors with a manifest, or ``blob``, the sha256 of bytes already in this hub's
    blob store (what a hub server received with ``PUT /api/v1/blobs``; they are re-hashed and
    their header re-read before the row).
    """

    kind: str
    name: str
    tensors: Mapping[str, Any] | None = None
    manifest: Manifest | None = None
    file: str | os.PathLike[str] | None = None
    lineage: Sequence[LineageSpec] = ()
    alias: str | None = None
    blob: str | None = None


@dataclass(frozen=True)
class Parent:
    """A lineage parent before the transaction.

    A ref to resolve, an earlier item of the same ``push_many`` (``batch``), or an already-resolved form
    (``version_id`` when it is a local row).
    """

    relation: str
    attrs: dict[str, Any]
    ref: Ref | None = None
    kind: str = ""
    name: str = ""
    version: int = 0
    sha256: str = ""
    batch: int | None = None
    version_id: int | None = None


@dataclass(frozen=True)
class VersionRow:
    """What a new version's row and lineage need once its blob is stored; push and import share it."""

    kind: str
    name: str
    sha256: str
    size: int
    manifest: Manifest
    parents: tuple[Parent, ...]


@dataclass(frozen=True)
class Staged(VersionRow):
    """A ``push_many`` item whose blob is stored, with the alias to point at it."""

    alias: str | None


# ---------------------------------------------------------------------------------------------- before any byte


def check_item(index: int, item: NewVersion) -> tuple[Parent, ...]:
    """Validate item ``index`` of a push before any blob is written; its lineage parents."""
    validate_kind(item.kind)
    validate_name(item.name)
    if item.alias is not None:
        validate_alias(item.alias)
    if sum(x is not None for x in (item.file, item.tensors, item.blob)) != 1:
        raise ConfigError("push needs exactly one source: a file, tensors with a manifest, or a stored blob")
    if item.blob is not None and item.manifest is not None:
        raise ConfigError(f"{item.kind}/{item.name}: a stored blob carries its own manifest; none may be given")
    if item.tensors is not None:
        if item.manifest is None:
            raise ManifestError(f"pushing tensors as {item.kind}/{item.name} needs a manifest")
        check_kind(item.manifest, item.kind, f"{item.kind}/{item.name}")
    parents = tuple(parent_spec(spec) for spec in item.lineage)
    for p in parents:
        if p.batch is not None and not 0 <= p.batch < index:
            raise ConfigError(f"lineage of {item.kind}/{item.name} names item {p.batch} of the same push; "
                              f"it must be an earlier one (0..{index - 1})")
    return parents


def parent_spec(spec: Any) -> Parent:
    """A caller's lineage entry, (relation, target) or (relation, target, attrs), checked."""
    if not isinstance(spec, tuple | list) or len(spec) not in (2, 3):
        raise ConfigError(f"a lineage entry is (relation, ref) or (relation, ref, attrs), got {spec!r}")
    relation, target = spec[0], spec[1]
    attrs = dict(spec[2]) if len(spec) == 3 else {}
    if relation not in RELATIONS:
        raise ConfigError(f"unknown lineage relation {relation!r}; expected one of {', '.join(RELATIONS)}")
    try:
        canonical_digest(attrs)
    except (TypeError, ValueError):
        raise ConfigError(f"lineage attrs for {relation} must be plain JSON, got {attrs!r}") from None
    if isinstance(target, Earlier):
        if not isinstance(target.index, int) or isinstance(target.index, bool):
            raise ConfigError(f"Earlier() takes an item index, got {target.index!r}")
        return Parent(relation=relation, attrs=attrs, batch=target.index)
    if isinstance(target, ArtifactVersion):
        target = target.pinned_ref
    if not isinstance(target, str):
        raise ConfigError(f"lineage target must be a ref string or an ArtifactVersion, got {target!r}")
    return Parent(relation=relation, attrs=attrs, ref=parse_ref(target))


# ---------------------------------------------------------------------------------------------- step 1: bytes


def stage(blobs: BlobStore, item: NewVersion, parents: tuple[Parent, ...]) -> Staged:
    """Store one checked item's blob (step 1)."""
    if item.tensors is not None:
        assert item.manifest is not None
        manifest, tensors = item.manifest, item.tensors
        blob = blobs.put(lambda f: write_artifact_stream(f, tensors, manifest))
        sha, size, final = blob.sha256, blob.size, manifest
    elif item.blob is not None:
        final, sha, size = _ingest_blob(blobs, item.blob, item.kind, item.name)
    else:
        assert item.file is not None
        final, sha, size = _ingest_file(blobs, Path(item.file), item.kind, item.name, item.manifest)
    return Staged(kind=item.kind, name=item.name, sha256=sha, size=size, manifest=final, parents=parents,
                  alias=item.alias)


def _ingest_blob(blobs: BlobStore, sha: str, kind: str, name: str) -> tuple[Manifest, str, int]:
    """A blob already in the store (received by a hub server): re-hashed, header re-parsed."""
    if not _HEX64.fullmatch(sha):
        raise ConfigError(f"{kind}/{name}: blob must be a full sha256 (64 lowercase hex), got {sha[:80]!r}")
    path = blobs.path_for(sha)
    if not path.is_file():
        raise NotFound(f"{kind}/{name}: no uploaded blob {sha} in this hub (upload it first, then write the "
                       "version; an unreferenced upload is removed by gc after its grace period)")
    head = read_header(path, expected_sha256=sha, source=f"uploaded blob {sha}")
    check_kind(head.manifest, kind, f"{kind}/{name}")
    return head.manifest, sha, head.size


def _ingest_file(blobs: BlobStore, path: Path, kind: str, name: str, manifest: Manifest | None
                 ) -> tuple[Manifest, str, int]:
    final, tensors, sha = file_source(path, kind, name, manifest)
    if tensors is None:
        stored = blobs.put_file(path, expected_sha256=sha)
        return final, stored.sha256, stored.size
    stored = blobs.put(lambda f: write_artifact_stream(f, tensors, final))
    return final, stored.sha256, stored.size


# ---------------------------------------------------------------------------------------------- step 2: rows


def resolved(p: Parent, rows: Sequence[tuple[Version, Component]]) -> Parent:
    """An :class:`Earlier` parent in resolved form, once its item's row exists in this transaction."""
    if p.batch is None:
        return p
    v, comp = rows[p.batch]
    return Parent(relation=p.relation, attrs=p.attrs, kind=comp.kind, name=comp.name, version=v.version,
                  sha256=v.sha256, version_id=v.id)


def _get_component(s: Session, kind: str, name: str) -> Component:
    ins = (sqlite_insert if s.get_bind().dialect.name == "sqlite" else pg_insert)(Component)
    s.execute(ins.values(kind=kind, name=name, created_at=utcnow()).on_conflict_do_nothing(
        index_elements=["kind", "name"]))
    # The row lock serialises version allocation per component on PostgreSQL (SQLite's
    # BEGIN IMMEDIATE already serialises all writers; FOR UPDATE renders as nothing there).
    return s.scalars(select(Component).where(Component.kind == kind, Component.name == name)
                     .with_for_update()).one()


def insert_version(s: Session, row: VersionRow, alias: str | None, actor: str | None = None
                   ) -> tuple[Version, Component, bool]:
    """Step 2 of one version inside ``s``: dedup or allocate ``max(version) + 1``, edges, alias.

    Returns the row, its component and whether identical live content was already there (then no
    new version is made; the edges and alias still apply to the existing one).
    """
    comp = _get_component(s, row.kind, row.name)
    existing = s.scalar(select(Version).where(Version.component_id == comp.id, Version.sha256 == row.sha256,
                                              Version.status == STATUS_READY).order_by(Version.version).limit(1))
    existed = existing is not None
    if existing is None:
        top = s.scalar(select(func.coalesce(func.max(Version.version), 0)).where(Version.component_id == comp.id))
        m = row.manifest
        text = m.to_json()
        existing = Version(
            component_id=comp.id, version=int(top or 0) + 1, sha256=row.sha256, size=row.size, status=STATUS_READY,
            created_at=utcnow(), algo=m.algo, env_id=m.env_id, obs_dim=m.obs_dim, act_dim=m.act_dim,
            action_low=list(m.action_low) if m.action_low is not None else None,
            action_high=list(m.action_high) if m.action_high is not None else None,
            dataset_digest=m.dataset_digest, normstats_digest=m.normstats_digest,
            manifest_json=text, manifest_digest=canonical_digest(json.loads(text)), created_by=actor,
        )
        s.add(existing)
        s.flush()
    _add_edges(s, existing, comp, row.parents)
    if alias is not None:
        move_alias(s, comp, alias, existing, actor)
    return existing, comp, existed


def _add_edges(s: Session, child: Version, comp: Component, parents: Sequence[Parent]) -> None:
    have = {(e.relation, e.parent_kind, e.parent_name, e.parent_sha256)
            for e in s.scalars(select(LineageEdge).where(LineageEdge.child_id == child.id))}
    for p in parents:
        if p.ref is not None:
            pv, pc = resolve_row(s, p.ref)
            pid: int | None = pv.id
            pkind, pname, pver, psha = pc.kind, pc.name, pv.version, pv.sha256
        elif p.version_id is not None:
            pid, pkind, pname, pver, psha = p.version_id, p.kind, p.name, p.version, p.sha256
        else:
            local = s.execute(select(Version, Component).join(Component, Version.component_id == Component.id)
                              .where(Component.kind == p.kind, Component.name == p.name,
                                     Version.sha256 == p.sha256).order_by(Version.version.desc())).first()
            pid = local[0].id if local else None
            pkind, pname, psha = p.kind, p.name, p.sha256
            pver = local[0].version if local else p.version
        allowed = _PARENT_KINDS[p.relation]
        if allowed is not None and pkind not in allowed:
            raise ConfigError(f"lineage {p.relation} must point at a {' or '.join(allowed)}, "
                              f"not {format_ref(pkind, pname, pver)}")
        if pid == child.id:
            raise ConfigError(f"{format_ref(comp.kind, comp.name, child.version)} cannot be its own {p.relation}")
        key = (p.relation, pkind, pname, psha)
        if key in have:
            continue
        have.add(key)
        s.add(LineageEdge(child_id=child.id, relation=p.relation, parent_id=pid, parent_kind=pkind,
                          parent_name=pname, parent_version=pver, parent_sha256=psha, attrs=p.attrs))


__all__ = ["Earlier", "LineageSpec", "LineageTarget", "NewVersion", "Parent", "Staged", "VersionRow", "check_item",
           "insert_version", "parent_spec", "resolved", "stage"]
