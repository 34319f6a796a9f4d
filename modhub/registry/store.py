"""The registry: stores and resolves artifact versions. Never trains, never composes.

Write protocol of a push (registry/FORMAT.md has the full story):

1. the bytes go to a unique temp file under ``<home>/tmp`` while being hashed, are fsynced,
   made read-only and renamed to ``blobs/sha256/ab/cdef...``;
2. then one short write transaction (``BEGIN IMMEDIATE`` on SQLite, a row lock on the
   component on PostgreSQL) allocates ``max(version) + 1``, inserts the version, its lineage
   edges and any alias, and commits; a UNIQUE(component, version) constraint is the backstop,
   and a failed attempt is rolled back before it is retried.

A crash between 1 and 2 leaves an unreferenced blob, which ``gc`` removes after its grace
period; there is never a row without its blob. :meth:`Registry.push_many` does the same for
several versions at once: every blob first, then every row in one transaction, so versions that
belong together (a dataset and its normstats) are stored together or not at all.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import re
import tarfile
import time
import uuid
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import IO, Any

from sqlalchemy import func, select
from sqlalchemy.dialects.postgresql import insert as pg_insert
from sqlalchemy.dialects.sqlite import insert as sqlite_insert
from sqlalchemy.orm import Session

from modhub.artifacts import (
    Artifact,
    ArtifactHeader,
    Manifest,
    read_artifact,
    read_header,
    read_header_stream,
    read_safetensors,
    write_artifact_stream,
)
from modhub.artifacts.manifest import KINDS
from modhub.config import canonical_digest, code_version
from modhub.errors import (
    AliasConflict,
    AmbiguousRef,
    ArtifactCorrupt,
    ConfigError,
    ManifestError,
    ModhubError,
    NotFound,
    UnsafeFormat,
)
from modhub.registry.blobs import BlobStore, age_seconds, copy_out, crashpoint
from modhub.registry.db import Database
from modhub.registry.entities import (
    RELATIONS,
    AliasChange,
    ArtifactDetails,
    ArtifactVersion,
    ExportReport,
    GcReport,
    LineageEntry,
    VerifyProblem,
    VerifyReport,
)
from modhub.registry.models import (
    STATUS_DELETED,
    STATUS_READY,
    Alias,
    AliasEvent,
    Component,
    LineageEdge,
    Version,
    pinning_columns,
    utcnow,
)
from modhub.registry.refs import Ref, format_ref, parse_ref, validate_alias, validate_kind, validate_name
from modhub.settings import Settings, get_settings

BUNDLE_INDEX = "modhub-bundle.json"
BUNDLE_FORMAT = "modhub-bundle"
BUNDLE_VERSION = 1
_MAX_INDEX = 64 * 1024 * 1024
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
class _Parent:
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
class _VersionRow:
    """What a new version's row and lineage need once its blob is checked; push and import share it."""

    kind: str
    name: str
    sha256: str
    size: int
    manifest: Manifest
    parents: tuple[_Parent, ...]


@dataclass(frozen=True)
class _Staged(_VersionRow):
    """A ``push_many`` item whose blob is stored, with the alias to point at it."""

    alias: str | None


def _aware(dt: datetime | None) -> datetime | None:
    if dt is None:
        return None
    return dt if dt.tzinfo is not None else dt.replace(tzinfo=UTC)


class Registry:
    """Versions, aliases and lineage in SQL; bytes in the blob store. Opened lazily."""

    def __init__(self, settings: Settings | None = None) -> None:
        self.settings = settings or get_settings()
        self.blobs = BlobStore(self.settings.blob_root, self.settings.tmp_root)
        self._db: Database | None = None
        self._checked = False

    # ------------------------------------------------------------------ plumbing

    @property
    def db(self) -> Database:
        """The database, schema-checked on first use (a brand-new database is created)."""
        if self._db is None:
            self._db = Database(self.settings.db_url)
        if not self._checked:
            self._db.check_schema()
            self._checked = True
        return self._db

    def close(self) -> None:
        if self._db is not None:
            self._db.dispose()
            self._db = None
            self._checked = False

    def db_upgrade(self) -> tuple[str | None, str | None]:
        """Migrate the schema to this code's head: (revision before, revision after)."""
        if self._db is None:
            self._db = Database(self.settings.db_url)
        result = self._db.upgrade()
        self._checked = True
        return result

    def db_revision(self) -> tuple[str | None, str]:
        """(current revision of the database, revision this code needs)."""
        from modhub.registry.db import head_revision

        if self._db is None:
            self._db = Database(self.settings.db_url)
        return self._db.current_revision(), head_revision()

    # ------------------------------------------------------------------ entities

    def _entity(self, s: Session, v: Version, comp: Component, *, existed: bool = False) -> ArtifactVersion:
        aliases = tuple(sorted(s.scalars(select(Alias.alias).where(Alias.version_id == v.id))))
        return self._entity_with(v, comp, aliases, existed=existed)

    @staticmethod
    def _entity_with(v: Version, comp: Component, aliases: tuple[str, ...], *, existed: bool = False
                     ) -> ArtifactVersion:
        created = _aware(v.created_at)
        assert created is not None
        return ArtifactVersion(
            kind=comp.kind, name=comp.name, version=v.version, sha256=v.sha256, size=v.size, created_at=created,
            status=v.status, manifest=Manifest.parse(v.manifest_json, source=f"registry row {comp.kind}/{comp.name}"),
            aliases=aliases, deleted_at=_aware(v.deleted_at), existed=existed, created_by=v.created_by,
        )

    # ------------------------------------------------------------------ resolution

    def _component(self, s: Session, ref: Ref, *, lock: bool = False) -> Component:
        q = select(Component).where(Component.name == ref.name)
        if ref.kind:
            q = q.where(Component.kind == ref.kind)
        comps = list(s.scalars(q.with_for_update() if lock else q))
        if not comps:
            where = f"{ref.kind}/{ref.name}" if ref.kind else ref.name
            raise NotFound(f"no artifact named {where!r} in this hub (`modhub ls` lists what exists)")
        if len(comps) > 1:
            kinds = ", ".join(f"{c.kind}/{c.name}" for c in sorted(comps, key=lambda c: c.kind))
            raise AmbiguousRef(f"name {ref.name!r} exists under several kinds ({kinds}); say which, e.g. "
                               f"{sorted(comps, key=lambda c: c.kind)[0].kind}/{ref.name}")
        return comps[0]

    def _resolve(self, s: Session, ref: Ref, *, include_deleted: bool = False, lock: bool = False
                 ) -> tuple[Version, Component]:
        comp = self._component(s, ref, lock=lock)
        base = f"{comp.kind}/{comp.name}"
        live = (Version.component_id == comp.id, Version.status == STATUS_READY)
        v: Version | None
        if ref.version is not None:
            v = s.scalar(select(Version).where(Version.component_id == comp.id, Version.version == ref.version))
            if v is None:
                top = s.scalar(select(func.max(Version.version)).where(Version.component_id == comp.id))
                raise NotFound(f"{base} has no v{ref.version} (its versions go up to v{top})")
        elif ref.alias is not None:
            a = s.get(Alias, (comp.id, ref.alias))
            if a is None:
                names = sorted(s.scalars(select(Alias.alias).where(Alias.component_id == comp.id)))
                raise NotFound(f"{base} has no alias {ref.alias!r} (aliases: {', '.join(names) or 'none'})")
            v = s.get(Version, a.version_id)
            assert v is not None
        elif ref.digest is not None and not ref.latest:
            rows = list(s.scalars(select(Version).where(*live, Version.sha256.startswith(ref.digest))
                                  .order_by(Version.version)))
            if not rows:
                raise NotFound(f"{base} has no live version with sha256 starting {ref.digest}")
            if len({r.sha256 for r in rows}) > 1:
                raise AmbiguousRef(f"sha256 prefix {ref.digest} matches several versions of {base}: "
                                   + ", ".join(f"v{r.version}" for r in rows) + "; give more hex digits")
            v = rows[-1]
        else:
            v = s.scalar(select(Version).where(*live).order_by(Version.version.desc()).limit(1))
            if v is None:
                raise NotFound(f"{base} has no live versions (all were deleted)")
        if v.status != STATUS_READY and not include_deleted:
            when = f" on {_aware(v.deleted_at):%Y-%m-%d %H:%M} UTC" if v.deleted_at else ""
            raise NotFound(f"{format_ref(comp.kind, comp.name, v.version)} was deleted{when} "
                           "(`modhub ls --all` shows deleted versions)")
        if ref.digest is not None and not v.sha256.startswith(ref.digest):
            raise NotFound(f"{format_ref(comp.kind, comp.name, v.version)} has sha256 {v.sha256}, "
                           f"which does not start with the pinned {ref.digest}")
        return v, comp

    def resolve(self, ref: str | Ref, *, include_deleted: bool = False) -> ArtifactVersion:
        r = parse_ref(ref) if isinstance(ref, str) else ref
        with self.db.read() as s:
            v, comp = self._resolve(s, r, include_deleted=include_deleted)
            return self._entity(s, v, comp)

    # ------------------------------------------------------------------ push

    def push(self, kind: str, name: str, *, file: str | os.PathLike[str] | None = None,
             tensors: Mapping[str, Any] | None = None, manifest: Manifest | None = None,
             lineage: Iterable[LineageSpec] = (), alias: str | None = None, actor: str | None = None
             ) -> ArtifactVersion:
        """Store an artifact from a file or from (tensors, manifest); return its version."""
        (version,) = self.push_many([NewVersion(kind=kind, name=name, tensors=tensors, manifest=manifest, file=file,
                                                lineage=tuple(lineage), alias=alias)], actor=actor)
        return version

    def push_many(self, items: Sequence[NewVersion], *, actor: str | None = None) -> list[ArtifactVersion]:
        """Store several versions all or nothing; return them in the order given.

        Every item is checked and its blob stored first (the write protocol's step 1, for each),
        then every row, lineage edge and alias is written in ONE transaction with the same version
        allocation, dedup of identical content and UNIQUE backstop as :meth:`push`. A lineage
        target :class:`Earlier` names an earlier item of this call, so edges between the new
        versions are written in that transaction too. A failure anywhere before the commit
        leaves no row of any item (only unreferenced blobs, which gc removes). ``actor`` (a hub
        server's token name) is recorded as each new version's ``created_by`` and on alias moves.
        """
        items = list(items)
        if not items:
            raise ConfigError("push_many needs at least one version to write")
        checked = [self._check_item(i, item) for i, item in enumerate(items)]
        staged = [self._stage(item, parents) for item, parents in zip(items, checked, strict=True)]
        crashpoint("before-row")
        return self.db.write(lambda s: self._insert_many(s, staged, actor))

    def _check_item(self, index: int, item: NewVersion) -> tuple[_Parent, ...]:
        """Validate one item before any blob is written; its lineage parents."""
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
            self._check_kind(item.manifest, item.kind, f"{item.kind}/{item.name}")
        parents = tuple(self._parent_spec(spec) for spec in item.lineage)
        for p in parents:
            if p.batch is not None and not 0 <= p.batch < index:
                raise ConfigError(f"lineage of {item.kind}/{item.name} names item {p.batch} of the same push; "
                                  f"it must be an earlier one (0..{index - 1})")
        return parents

    def _stage(self, item: NewVersion, parents: tuple[_Parent, ...]) -> _Staged:
        """Store one item's blob (write protocol step 1)."""
        if item.tensors is not None:
            assert item.manifest is not None
            manifest, tensors = item.manifest, item.tensors
            blob = self.blobs.put(lambda f: write_artifact_stream(f, tensors, manifest))
            sha, size, final = blob.sha256, blob.size, manifest
        elif item.blob is not None:
            final, sha, size = self._ingest_blob(item.blob, item.kind, item.name)
        else:
            assert item.file is not None
            final, sha, size = self._ingest_file(Path(item.file), item.kind, item.name, item.manifest)
        return _Staged(kind=item.kind, name=item.name, sha256=sha, size=size, manifest=final, parents=parents,
                       alias=item.alias)

    def _insert_many(self, s: Session, staged: Sequence[_Staged], actor: str | None = None
                     ) -> list[ArtifactVersion]:
        """Write step 2 for every staged item inside one transaction (``s``)."""
        rows: list[tuple[Version, Component]] = []
        out: list[ArtifactVersion] = []
        for item in staged:
            parents = [self._earlier(p, rows) for p in item.parents]
            v, comp, existed = self._insert_row(s, item.kind, item.name, item.sha256, item.size, item.manifest,
                                                parents, item.alias, actor)
            rows.append((v, comp))
            crashpoint("after-row")
            out.append(self._entity(s, v, comp, existed=existed))
        return out

    @staticmethod
    def _earlier(p: _Parent, rows: Sequence[tuple[Version, Component]]) -> _Parent:
        """An :class:`Earlier` parent in resolved form, once its item's row exists in this transaction."""
        if p.batch is None:
            return p
        v, comp = rows[p.batch]
        return _Parent(relation=p.relation, attrs=p.attrs, kind=comp.kind, name=comp.name, version=v.version,
                       sha256=v.sha256, version_id=v.id)

    @staticmethod
    def _check_kind(manifest: Manifest, kind: str, where: str) -> None:
        if manifest.kind != kind:
            raise ManifestError(f"{where}: the manifest says kind {manifest.kind!r}, "
                                f"but it is being pushed as {kind!r}")

    def _ingest_blob(self, sha: str, kind: str, name: str) -> tuple[Manifest, str, int]:
        """A blob already in the store (received by a hub server): re-hashed, header re-parsed."""
        if not _HEX64.fullmatch(sha):
            raise ConfigError(f"{kind}/{name}: blob must be a full sha256 (64 lowercase hex), got {sha[:80]!r}")
        path = self.blobs.path_for(sha)
        if not path.is_file():
            raise NotFound(f"{kind}/{name}: no uploaded blob {sha} in this hub (upload it first, then write the "
                           "version; an unreferenced upload is removed by gc after its grace period)")
        head = read_header(path, expected_sha256=sha, source=f"uploaded blob {sha}")
        self._check_kind(head.manifest, kind, f"{kind}/{name}")
        return head.manifest, sha, head.size

    def _ingest_file(self, path: Path, kind: str, name: str, manifest: Manifest | None) -> tuple[Manifest, str, int]:
        final, tensors, sha = file_source(path, kind, name, manifest)
        if tensors is None:
            stored = self.blobs.put_file(path, expected_sha256=sha)
            return final, stored.sha256, stored.size
        stored = self.blobs.put(lambda f: write_artifact_stream(f, tensors, final))
        return final, stored.sha256, stored.size

    @staticmethod
    def _parent_spec(spec: Any) -> _Parent:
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
            return _Parent(relation=relation, attrs=attrs, batch=target.index)
        if isinstance(target, ArtifactVersion):
            target = target.pinned_ref
        if not isinstance(target, str):
            raise ConfigError(f"lineage target must be a ref string or an ArtifactVersion, got {target!r}")
        return _Parent(relation=relation, attrs=attrs, ref=parse_ref(target))

    def _get_component(self, s: Session, kind: str, name: str) -> Component:
        ins = (sqlite_insert if self.db.is_sqlite else pg_insert)(Component)
        s.execute(ins.values(kind=kind, name=name, created_at=utcnow()).on_conflict_do_nothing(
            index_elements=["kind", "name"]))
        # The row lock serialises version allocation per component on PostgreSQL (SQLite's
        # BEGIN IMMEDIATE already serialises all writers; FOR UPDATE renders as nothing there).
        return s.scalars(select(Component).where(Component.kind == kind, Component.name == name)
                         .with_for_update()).one()

    def _insert(self, s: Session, kind: str, name: str, sha: str, size: int, manifest: Manifest,
                parents: Sequence[_Parent], alias: str | None) -> ArtifactVersion:
        v, comp, existed = self._insert_row(s, kind, name, sha, size, manifest, parents, alias)
        return self._entity(s, v, comp, existed=existed)

    def _insert_row(self, s: Session, kind: str, name: str, sha: str, size: int, manifest: Manifest,
                    parents: Sequence[_Parent], alias: str | None, actor: str | None = None
                    ) -> tuple[Version, Component, bool]:
        """Step 2 of one push inside ``s``: dedup or allocate ``max(version) + 1``, edges, alias."""
        comp = self._get_component(s, kind, name)
        existing = s.scalar(select(Version).where(Version.component_id == comp.id, Version.sha256 == sha,
                                                  Version.status == STATUS_READY).order_by(Version.version).limit(1))
        existed = existing is not None
        if existing is None:
            top = s.scalar(select(func.coalesce(func.max(Version.version), 0)).where(Version.component_id == comp.id))
            text = manifest.to_json()
            existing = Version(
                component_id=comp.id, version=int(top or 0) + 1, sha256=sha, size=size, status=STATUS_READY,
                created_at=utcnow(), algo=manifest.algo, env_id=manifest.env_id, obs_dim=manifest.obs_dim,
                act_dim=manifest.act_dim,
                action_low=list(manifest.action_low) if manifest.action_low is not None else None,
                action_high=list(manifest.action_high) if manifest.action_high is not None else None,
                dataset_digest=manifest.dataset_digest, normstats_digest=manifest.normstats_digest,
                manifest_json=text, manifest_digest=canonical_digest(json.loads(text)), created_by=actor,
            )
            s.add(existing)
            s.flush()
        self._add_edges(s, existing, comp, parents)
        if alias is not None:
            self._move_alias(s, comp, alias, existing, actor)
        return existing, comp, existed

    def _add_edges(self, s: Session, child: Version, comp: Component, parents: Sequence[_Parent]) -> None:
        have = {(e.relation, e.parent_kind, e.parent_name, e.parent_sha256)
                for e in s.scalars(select(LineageEdge).where(LineageEdge.child_id == child.id))}
        for p in parents:
            if p.ref is not None:
                pv, pc = self._resolve(s, p.ref)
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

    # ------------------------------------------------------------------ reading

    def blob_path(self, v: ArtifactVersion) -> Path:
        """The stored file of version ``v`` (found by its row's sha256; ArtifactCorrupt if missing)."""
        return self._blob_source(v)[0]

    def _blob_source(self, v: ArtifactVersion) -> tuple[Path, str]:
        path = self.blobs.path_for(v.sha256)
        if not path.is_file():
            raise ArtifactCorrupt(f"the blob of {v.ref} is missing ({path}); the store is damaged: "
                                  "run `modhub verify --all`")
        return path, f"blob of {v.ref} ({path})"

    @staticmethod
    def _cross_check(v: ArtifactVersion, manifest: Manifest, source: str) -> None:
        cross_check(v, manifest, source)

    def load(self, ref: str | Ref, *, verify: bool = True, framework: str = "pt") -> Artifact:
        """Tensors and manifest of a version, re-hashed (unless ``verify=False``) and cross-checked."""
        v = self.resolve(ref)
        path, src = self._blob_source(v)
        return load_checked(v, path, src, verify=verify, framework=framework)

    def header(self, ref: str | Ref) -> ArtifactHeader:
        """Manifest and tensor table of a version without loading tensors (still re-hashed)."""
        v = self.resolve(ref)
        path, src = self._blob_source(v)
        return header_checked(v, path, src)

    def pull(self, ref: str | Ref, out: str | os.PathLike[str] | None = None) -> Path:
        """Copy a version's file out (hash-verified), to ``out`` (a file, or a folder for ``name-vN.safetensors``)."""
        v = self.resolve(ref)
        path, _ = self._blob_source(v)
        filename = f"{v.name}-v{v.version}.safetensors"
        dest = Path(out) if out is not None else Path.cwd() / filename
        if dest.is_dir():
            dest = dest / filename
        copy_out(path, dest, v.sha256)
        return dest

    def ls(self, kind: str | None = None, *, name: str | None = None, algo: str | None = None,
           env_id: str | None = None, obs_dim: int | None = None, act_dim: int | None = None,
           dataset_digest: str | None = None, normstats_digest: str | None = None,
           include_deleted: bool = False, latest_only: bool = False) -> list[ArtifactVersion]:
        """Versions matching every given filter (digests match by prefix), ordered kind, name, version."""
        if kind is not None:
            validate_kind(kind)
        q = select(Version, Component).join(Component, Version.component_id == Component.id)
        if kind:
            q = q.where(Component.kind == kind)
        if name:
            q = q.where(Component.name == name)
        for col, val in ((Version.algo, algo), (Version.env_id, env_id), (Version.obs_dim, obs_dim),
                         (Version.act_dim, act_dim)):
            if val is not None:
                q = q.where(col == val)
        for col, val in ((Version.dataset_digest, dataset_digest), (Version.normstats_digest, normstats_digest)):
            if val is not None:
                q = q.where(col.startswith(val.lower()))
        if not include_deleted:
            q = q.where(Version.status == STATUS_READY)
        q = q.order_by(Component.kind, Component.name, Version.version)
        with self.db.read() as s:
            rows = list(s.execute(q).tuples())
            aliases: dict[int, list[str]] = {}
            ids = [v.id for v, _ in rows]
            for i in range(0, len(ids), 500):
                chunk = ids[i : i + 500]
                for vid, a in s.execute(select(Alias.version_id, Alias.alias).where(Alias.version_id.in_(chunk))):
                    aliases.setdefault(vid, []).append(a)
            out = [self._entity_with(v, c, tuple(sorted(aliases.get(v.id, ())))) for v, c in rows]
        if latest_only:
            last: dict[tuple[str, str], ArtifactVersion] = {}
            for e in out:
                last[(e.kind, e.name)] = e
            out = list(last.values())
        return out

    def show(self, ref: str | Ref) -> ArtifactDetails:
        """A version (deleted ones too), its direct parents and children, and its alias history."""
        r = parse_ref(ref) if isinstance(ref, str) else ref
        with self.db.read() as s:
            v, comp = self._resolve(s, r, include_deleted=True)
            ent = self._entity(s, v, comp)
            parents = tuple(self._edge_entry(s, e, 1) for e in
                            s.scalars(select(LineageEdge).where(LineageEdge.child_id == v.id).order_by(LineageEdge.id)))
            children = tuple(self._edge_entry(s, e, 1) for e in
                             s.scalars(select(LineageEdge).where(LineageEdge.parent_id == v.id)
                                       .order_by(LineageEdge.id)))
            history = tuple(
                AliasChange(alias=ev.alias, old_version=ev.old_version, new_version=ev.new_version,
                            at=_aware(ev.at) or utcnow(), actor=ev.actor)
                for ev in s.scalars(select(AliasEvent).where(AliasEvent.component_id == comp.id)
                                    .order_by(AliasEvent.id)))
        return ArtifactDetails(version=ent, parents=parents, children=children, alias_history=history)

    def _edge_entry(self, s: Session, e: LineageEdge, depth: int) -> LineageEntry:
        child = s.get(Version, e.child_id)
        assert child is not None
        ccomp = s.get(Component, child.component_id)
        assert ccomp is not None
        parent = s.get(Version, e.parent_id) if e.parent_id is not None else None
        return LineageEntry(
            depth=depth, relation=e.relation, child_ref=format_ref(ccomp.kind, ccomp.name, child.version),
            child_sha256=child.sha256,
            parent_ref=format_ref(e.parent_kind, e.parent_name, parent.version if parent else e.parent_version),
            parent_sha256=e.parent_sha256, parent_in_hub=parent is not None,
            parent_status=parent.status if parent else None, attrs=dict(e.attrs or {}),
        )

    def lineage(self, ref: str | Ref, *, direction: str = "up", max_depth: int | None = None) -> list[LineageEntry]:
        """The lineage closure: ancestors (``up``), descendants (``down``) or both, breadth first."""
        if direction not in ("up", "down", "both"):
            raise ConfigError(f"lineage direction must be up, down or both, got {direction!r}")
        r = parse_ref(ref) if isinstance(ref, str) else ref
        out: list[LineageEntry] = []
        with self.db.read() as s:
            start, _ = self._resolve(s, r, include_deleted=True)
            for d in (("up", "down") if direction == "both" else (direction,)):
                seen = {start.id}
                frontier = [start.id]
                depth = 0
                while frontier and (max_depth is None or depth < max_depth):
                    depth += 1
                    col, other = ((LineageEdge.child_id, "parent_id") if d == "up" else
                                  (LineageEdge.parent_id, "child_id"))
                    edges = list(s.scalars(select(LineageEdge).where(col.in_(frontier)).order_by(LineageEdge.id)))
                    frontier = []
                    for e in edges:
                        out.append(self._edge_entry(s, e, depth if d == "up" else -depth))
                        nxt = getattr(e, other)
                        if nxt is not None and nxt not in seen:
                            seen.add(nxt)
                            frontier.append(nxt)
        return out

    # ------------------------------------------------------------------ aliases, deletion

    def _move_alias(self, s: Session, comp: Component, alias: str, target: Version | None,
                    actor: str | None = None) -> None:
        current = s.get(Alias, (comp.id, alias), with_for_update=True)
        old_version = s.get(Version, current.version_id).version if current else None  # type: ignore[union-attr]
        new_version = target.version if target is not None else None
        if old_version == new_version:
            return
        if target is None:
            assert current is not None
            s.delete(current)
        elif current is None:
            s.add(Alias(component_id=comp.id, alias=alias, version_id=target.id, updated_at=utcnow()))
        else:
            current.version_id = target.id
            current.updated_at = utcnow()
        s.add(AliasEvent(component_id=comp.id, alias=alias, old_version=old_version, new_version=new_version,
                         at=utcnow(), actor=actor))

    @staticmethod
    def _parse_expect(expect: str | int | None) -> tuple[bool, int | None]:
        """(check?, expected version or None for 'must be unset')."""
        if expect is None:
            return False, None
        if isinstance(expect, int) and not isinstance(expect, bool):
            return True, expect
        text = str(expect).strip().lower()
        if text in ("none", "-", "unset", ""):
            return True, None
        num = text[1:] if text.startswith("v") else text
        if not num.isdigit() or int(num) < 1:
            raise ConfigError(f"--expect must be a version like v5, or 'none' for an unset alias; got {expect!r}")
        return True, int(num)

    def _check_expect(self, s: Session, comp: Component, alias: str, expect: str | int | None) -> None:
        check, want = self._parse_expect(expect)
        if not check:
            return
        current = s.get(Alias, (comp.id, alias), with_for_update=True)
        have = s.get(Version, current.version_id).version if current else None  # type: ignore[union-attr]
        if have != want:
            where = f"{comp.kind}/{comp.name}@{alias}"
            now = f"points to v{have}" if have is not None else "is not set"
            said = f"v{want}" if want is not None else "unset"
            raise AliasConflict(f"{where} {now}, but --expect said {said}; nothing was changed")

    def alias_set(self, ref: str | Ref, alias: str, *, expect: str | int | None = None, actor: str | None = None
                  ) -> ArtifactVersion:
        """Point ``alias`` at the version ``ref`` resolves to; with ``expect``, only if it still points there."""
        validate_alias(alias)
        r = parse_ref(ref) if isinstance(ref, str) else ref

        def txn(s: Session) -> ArtifactVersion:
            v, comp = self._resolve(s, r, lock=True)
            self._check_expect(s, comp, alias, expect)
            self._move_alias(s, comp, alias, v, actor)
            s.flush()
            return self._entity(s, v, comp)

        return self.db.write(txn)

    def alias_rm(self, ref: str | Ref, alias: str, *, expect: str | int | None = None, actor: str | None = None
                 ) -> ArtifactVersion:
        """Remove ``alias`` from the artifact ``ref`` names; returns the version it pointed to."""
        r = parse_ref(ref) if isinstance(ref, str) else ref
        if r.has_selector:
            raise ConfigError(f"alias rm takes an artifact name ([kind/]name), not a version: got {ref}")

        def txn(s: Session) -> ArtifactVersion:
            comp = self._component(s, r, lock=True)
            current = s.get(Alias, (comp.id, alias))
            if current is None:
                raise NotFound(f"{comp.kind}/{comp.name} has no alias {alias!r}")
            self._check_expect(s, comp, alias, expect)
            v = s.get(Version, current.version_id)
            assert v is not None
            self._move_alias(s, comp, alias, None, actor)
            s.flush()
            return self._entity(s, v, comp)

        return self.db.write(txn)

    def rm(self, ref: str | Ref, *, actor: str | None = None) -> ArtifactVersion:
        """Soft-delete one version: it stops resolving, its aliases go, its number is never reused."""
        r = parse_ref(ref) if isinstance(ref, str) else ref
        if not r.has_selector:
            raise ConfigError(f"rm needs an explicit version (e.g. {r.base}:v3 or {r.base}@best), got {ref}")

        def txn(s: Session) -> ArtifactVersion:
            v, comp = self._resolve(s, r, lock=True)
            for a in list(s.scalars(select(Alias).where(Alias.version_id == v.id))):
                self._move_alias(s, comp, a.alias, None, actor)
            v.status = STATUS_DELETED
            v.deleted_at = utcnow()
            s.flush()
            return self._entity(s, v, comp)

        return self.db.write(txn)

    # ------------------------------------------------------------------ integrity

    def _check_blob(self, v: ArtifactVersion) -> str | None:
        """The problem with one version's blob, or None."""
        path = self.blobs.path_for(v.sha256)
        try:
            head = read_header(path, expected_sha256=v.sha256, source=str(path))
            self._cross_check(v, head.manifest, str(path))
        except ModhubError as exc:
            return str(exc)
        return None

    def verify(self, ref: str | Ref | None = None) -> VerifyReport:
        """Re-hash one version, or (``ref=None``) every live version plus a scan for orphans and temp files."""
        if ref is not None:
            v = self.resolve(ref)
            if not self.blobs.exists(v.sha256):
                return VerifyReport(checked=1, dangling=(v.ref,))
            problem = self._check_blob(v)
            if problem is None:
                return VerifyReport(checked=1)
            return VerifyReport(checked=1, problems=(VerifyProblem(ref=v.ref, path=str(self.blobs.path_for(v.sha256)),
                                                                   problem=problem),))
        versions = self.ls(include_deleted=True)
        known = {v.sha256 for v in versions}
        problems: list[VerifyProblem] = []
        dangling: list[str] = []
        checked: dict[str, str | None] = {}
        for v in versions:
            if v.status != STATUS_READY:
                continue
            if not self.blobs.exists(v.sha256):
                dangling.append(v.ref)
                continue
            if v.sha256 not in checked:
                checked[v.sha256] = self._check_blob(v)
            if checked[v.sha256]:
                problems.append(VerifyProblem(ref=v.ref, path=str(self.blobs.path_for(v.sha256)),
                                              problem=str(checked[v.sha256])))
        orphans: list[str] = []
        stray: list[str] = []
        for sha, path in self.blobs.iter_blobs():
            if not sha:
                stray.append(str(path))
            elif sha not in known:
                orphans.append(str(path))
        return VerifyReport(checked=len(checked), problems=tuple(problems), dangling=tuple(dangling),
                            orphans=tuple(orphans), stray_files=tuple(stray),
                            stale_tmp=tuple(str(p) for p in self.blobs.iter_tmp()))

    def pinned_blobs(self) -> set[str]:
        """The gc mark set: every blob something still needs.

        Blobs of live versions, parents of live versions' lineage edges, and every column any table declares
        with ``info=PINS_BLOB`` (stored reports and the like).
        """
        with self.db.read() as s:
            marks = set(s.scalars(select(Version.sha256).where(Version.status == STATUS_READY)))
            marks |= set(s.scalars(select(LineageEdge.parent_sha256).join(Version, LineageEdge.child_id == Version.id)
                                   .where(Version.status == STATUS_READY)))
            for col in pinning_columns():
                marks |= {x for x in s.scalars(select(col).distinct()) if x}
        return marks

    def gc(self, *, dry_run: bool = False, grace_s: float = 3600.0) -> GcReport:
        """Remove unpinned blobs and temp files older than ``grace_s`` seconds.

        The grace period protects a push in flight (its blob is written before its row), so it
        must exceed the longest push; the default is an hour.
        """
        if grace_s < 0:
            raise ConfigError(f"gc grace must be >= 0 seconds, got {grace_s}")
        marks = self.pinned_blobs()
        removed: list[str] = []
        young: list[str] = []
        freed = 0
        for sha, path in self.blobs.iter_blobs():
            if not sha or sha in marks:
                continue
            if age_seconds(path) < grace_s:
                young.append(sha)
                continue
            size = path.stat().st_size
            if not dry_run:
                self.blobs.remove(sha)
                _rmdir_if_empty(path.parent)
            removed.append(sha)
            freed += size
        tmp_removed: list[str] = []
        for p in self.blobs.iter_tmp():
            if age_seconds(p) >= grace_s:
                if not dry_run:
                    p.unlink(missing_ok=True)
                tmp_removed.append(str(p))
        if not dry_run:
            self.db.wal_checkpoint()
        return GcReport(dry_run=dry_run, removed_blobs=tuple(removed), removed_tmp=tuple(tmp_removed),
                        bytes_freed=freed, kept_young=tuple(young), pinned=len(marks))

    # ------------------------------------------------------------------ bundles

    def export(self, refs: Sequence[str | Ref], out: str | os.PathLike[str], *, with_ancestors: bool = False
               ) -> ExportReport:
        """Write a bundle (tar: an index of rows and lineage, plus the blobs), every blob re-hashed."""
        if not refs:
            raise ConfigError("export needs at least one ref")
        chosen: dict[str, ArtifactVersion] = {}
        for ref in refs:
            v = self.resolve(ref)
            chosen[v.ref] = v
            if with_ancestors:
                for e in self.lineage(v.ref, direction="up"):
                    if e.parent_in_hub and e.parent_status == STATUS_READY:
                        pv = self.resolve(e.parent_ref)
                        chosen[pv.ref] = pv
        entries = []
        for v in chosen.values():
            problem = self._check_blob(v) if self.blobs.exists(v.sha256) else f"the blob of {v.ref} is missing"
            if problem:
                raise ArtifactCorrupt(f"cannot export {v.ref}: {problem}")
            edges = [e for e in self.lineage(v.ref, direction="up", max_depth=1)]
            entries.append({
                "kind": v.kind, "name": v.name, "version": v.version, "sha256": v.sha256, "size": v.size,
                "created_at": v.created_at.isoformat(), "manifest": v.manifest.model_dump(mode="json"),
                "lineage": [{"relation": e.relation, "parent_ref": e.parent_ref, "parent_sha256": e.parent_sha256,
                             "attrs": e.attrs} for e in edges],
            })
        index = {"format": BUNDLE_FORMAT, "format_version": BUNDLE_VERSION, "code_version": code_version(),
                 "created_at": utcnow().isoformat(), "artifacts": entries}
        dest = Path(out)
        dest.parent.mkdir(parents=True, exist_ok=True)
        tmp = dest.with_name(f".{dest.name}.{uuid.uuid4().hex}.partial")
        try:
            with tarfile.open(tmp, "w", format=tarfile.PAX_FORMAT) as tar:
                data = json.dumps(index, indent=1, sort_keys=True).encode()
                tar.addfile(_tarinfo(BUNDLE_INDEX, len(data)), io.BytesIO(data))
                for sha in sorted({v.sha256 for v in chosen.values()}):
                    path = self.blobs.path_for(sha)
                    with open(path, "rb") as f:
                        tar.addfile(_tarinfo(f"blobs/{sha}", path.stat().st_size), f)
            with open(tmp, "rb") as f:
                os.fsync(f.fileno())
            os.replace(tmp, dest)
        finally:
            tmp.unlink(missing_ok=True)
        return ExportReport(path=dest, versions=tuple(chosen.values()), size=dest.stat().st_size)

    def import_bundle(self, path: str | os.PathLike[str]) -> list[ArtifactVersion]:
        """Import a bundle all or nothing: every entry is checked before anything is written.

        Phase 1 reads each blob from the tar (nothing written): its sha256 must match the index,
        its header must parse and agree with the index entry, its lineage must be in resolved form.
        Phase 2 stages the blobs (hash-checked again) and then writes every row in one transaction,
        so a damaged later entry can no longer leave the earlier ones imported.

        Version numbers are hub-local: an imported version gets the next free number for its
        name unless identical content is already there (then ``existed`` is True). Lineage edges
        keep their resolved form and link to local versions by (kind, name, sha256).
        """
        p = Path(path)
        if not p.is_file():
            raise NotFound(f"bundle {p} does not exist")
        try:
            tar = tarfile.open(p, "r:")  # noqa: SIM115 - closed by the with-block below
        except tarfile.TarError:
            raise UnsafeFormat(f"{p} is not a modhub bundle (expected an uncompressed tar from `modhub export`)") \
                from None
        with tar:
            checked = [_check_bundle_entry(tar, p, entry) for entry in _parents_first(_read_index(tar, p))]
            for c in checked:
                src = tar.extractfile(c.member)
                assert src is not None
                with src:
                    try:
                        self.blobs.put_stream(src, expected_sha256=c.sha256)
                    except ArtifactCorrupt as exc:
                        raise ArtifactCorrupt(f"{p}: blob {c.sha256} changed while importing ({exc}); nothing was "
                                              "imported") from None
        return self.db.write(lambda s: [self._insert(s, c.kind, c.name, c.sha256, c.size, c.manifest, c.parents, None)
                                        for c in checked])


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
    Registry._check_kind(manifest, kind, f"{kind}/{name}")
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


@dataclass(frozen=True)
class _BundleEntry(_VersionRow):
    """One bundle entry after every check, ready to write."""

    member: tarfile.TarInfo


def _check_bundle_entry(tar: tarfile.TarFile, p: Path, entry: dict[str, Any]) -> _BundleEntry:
    """Check one entry without writing anything: blob hash, header vs index, lineage form."""
    sha = entry["sha256"]
    member = _member(tar, f"blobs/{sha}", p)
    src = tar.extractfile(member)
    assert src is not None
    where = f"{p}:blobs/{sha}"
    with src:
        head = read_header_stream(src, member.size, source=where)
    if head.sha256 != sha:
        raise ArtifactCorrupt(f"{where} is corrupt: it hashes to {head.sha256}; nothing was imported")
    declared = Manifest.parse(entry["manifest"], source=f"{p} index entry for {sha}")
    if head.manifest != declared or head.manifest.kind != entry["kind"]:
        raise ArtifactCorrupt(f"{p}: the index entry for {entry['kind']}/{entry['name']} disagrees with "
                              f"the header of blob {sha}; nothing was imported")
    parents = []
    for e in entry["lineage"]:
        if not isinstance(e, dict) or not isinstance(e.get("parent_ref"), str) or e.get("relation") not in RELATIONS \
                or not _HEX64.fullmatch(str(e.get("parent_sha256", ""))):
            raise ManifestError(f"{p}: malformed lineage of {entry['kind']}/{entry['name']}: {str(e)[:200]}; "
                                "nothing was imported")
        pref = parse_ref(e["parent_ref"])
        if pref.kind is None or pref.version is None:
            raise ManifestError(f"{p}: lineage parent {e['parent_ref']!r} is not in resolved form; "
                                "nothing was imported")
        parents.append(_Parent(relation=e["relation"], attrs=dict(e.get("attrs") or {}), kind=pref.kind,
                               name=pref.name, version=pref.version, sha256=e["parent_sha256"]))
    return _BundleEntry(kind=entry["kind"], name=entry["name"], sha256=sha, size=head.size, manifest=head.manifest,
                        parents=tuple(parents), member=member)


def _tarinfo(name: str, size: int) -> tarfile.TarInfo:
    info = tarfile.TarInfo(name)
    info.size = size
    info.mode = 0o444
    info.mtime = int(time.time())
    return info


def _member(tar: tarfile.TarFile, name: str, p: Path) -> tarfile.TarInfo:
    try:
        member = tar.getmember(name)
    except KeyError:
        raise ArtifactCorrupt(f"{p} is incomplete: it has no {name}") from None
    if not member.isfile():
        raise UnsafeFormat(f"{p}: member {name} is not a regular file")
    return member


def _read_index(tar: tarfile.TarFile, p: Path) -> list[dict[str, Any]]:
    member = _member(tar, BUNDLE_INDEX, p)
    if member.size > _MAX_INDEX:
        raise UnsafeFormat(f"{p}: {BUNDLE_INDEX} is implausibly large ({member.size} bytes)")
    f: IO[bytes] | None = tar.extractfile(member)
    assert f is not None
    try:
        index = json.loads(f.read().decode("utf-8"))
    except (UnicodeDecodeError, ValueError):
        raise ManifestError(f"{p}: {BUNDLE_INDEX} is not valid JSON") from None
    if not isinstance(index, dict) or index.get("format") != BUNDLE_FORMAT:
        raise ManifestError(f"{p} is not a modhub bundle (its index has no format {BUNDLE_FORMAT!r})")
    if index.get("format_version") != BUNDLE_VERSION:
        raise ManifestError(f"{p} is bundle format {index.get('format_version')!r}; this modhub reads {BUNDLE_VERSION}")
    entries = index.get("artifacts")
    if not isinstance(entries, list):
        raise ManifestError(f"{p}: bundle index has no artifact list")
    for e in entries:
        ok = (isinstance(e, dict) and e.get("kind") in KINDS and isinstance(e.get("name"), str)
              and isinstance(e.get("sha256"), str) and isinstance(e.get("manifest"), dict)
              and isinstance(e.get("lineage"), list))
        if not ok:
            raise ManifestError(f"{p}: malformed bundle index entry {str(e)[:200]}")
        validate_name(e["name"])
        if not _HEX64.fullmatch(e["sha256"]):
            raise ManifestError(f"{p}: index entry {e['name']!r} has an invalid sha256")
    return entries


def _parents_first(entries: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Order entries so that a parent present in the bundle is imported before its children."""
    by_key = {(e["kind"], e["name"], e["sha256"]): e for e in entries}
    done: set[tuple[str, str, str]] = set()
    out: list[dict[str, Any]] = []

    def visit(key: tuple[str, str, str], stack: frozenset[tuple[str, str, str]]) -> None:
        if key in done or key in stack:
            return
        e = by_key[key]
        for edge in e["lineage"]:
            try:
                pref = parse_ref(edge["parent_ref"])
            except (ModhubError, KeyError, TypeError):
                continue
            pkey = (pref.kind or "", pref.name, edge.get("parent_sha256", ""))
            if pkey in by_key:
                visit(pkey, stack | {key})
        done.add(key)
        out.append(e)

    for e in sorted(entries, key=lambda e: (e["kind"], e["name"], e.get("version", 0))):
        visit((e["kind"], e["name"], e["sha256"]), frozenset())
    return out


def _rmdir_if_empty(d: Path) -> None:
    with contextlib.suppress(OSError):
        d.rmdir()
