"""The registry: a hub on this machine, the local implementation of the store protocol.

:class:`Registry` keeps versions, aliases and lineage in SQL (SQLite or PostgreSQL) and bytes in
the content-addressed blob store. It implements :class:`modhub.registry.Store`, the contract
:class:`modhub.server.client.RemoteStore` implements over HTTP, and does each job through the
module that owns it:

- the write protocol (checks, staging, rows): :mod:`modhub.registry.writes`; the queries
  (resolve, ls, show, lineage, load, pull) here, over :mod:`modhub.registry.rows`;
- alias compare-and-swap and soft deletion: :mod:`modhub.registry.aliases`;
- maintenance (verify, gc): :mod:`modhub.registry.maintenance`;
- bundles (export, import): :mod:`modhub.registry.bundles`.

It stores and resolves; it never trains and never composes.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from modhub.artifacts import Artifact, ArtifactHeader, Manifest
from modhub.errors import ArtifactCorrupt, ConfigError
from modhub.registry import aliases, bundles, maintenance
from modhub.registry.blobs import BlobStore, copy_out, crashpoint
from modhub.registry.db import Database
from modhub.registry.entities import (
    AliasChange,
    ArtifactDetails,
    ArtifactVersion,
    ExportReport,
    GcReport,
    LineageEntry,
    VerifyReport,
)
from modhub.registry.files import header_checked, load_checked
from modhub.registry.models import STATUS_READY, Alias, AliasEvent, Component, LineageEdge, Version, aware
from modhub.registry.refs import Ref, validate_kind
from modhub.registry.rows import as_ref, edge_entry, entity, entity_with, resolve_row
from modhub.registry.writes import Earlier, LineageSpec, NewVersion, Staged, check_item, insert_version, resolved, stage
from modhub.settings import Settings, get_settings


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

    # ------------------------------------------------------------------ writes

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
        checked = [check_item(i, item) for i, item in enumerate(items)]
        staged = [stage(self.blobs, item, parents) for item, parents in zip(items, checked, strict=True)]
        crashpoint("before-row")
        return self.db.write(lambda s: self._insert_many(s, staged, actor))

    @staticmethod
    def _insert_many(s: Session, staged: Sequence[Staged], actor: str | None) -> list[ArtifactVersion]:
        """Step 2 for every staged item inside one transaction (``s``), earlier items' rows first."""
        rows: list[tuple[Version, Component]] = []
        out: list[ArtifactVersion] = []
        for item in staged:
            row = dataclasses.replace(item, parents=tuple(resolved(p, rows) for p in item.parents))
            v, comp, existed = insert_version(s, row, item.alias, actor)
            rows.append((v, comp))
            crashpoint("after-row")
            out.append(entity(s, v, comp, existed=existed))
        return out

    # ------------------------------------------------------------------ queries

    def resolve(self, ref: str | Ref, *, include_deleted: bool = False) -> ArtifactVersion:
        with self.db.read() as s:
            v, comp = resolve_row(s, as_ref(ref), include_deleted=include_deleted)
            return entity(s, v, comp)

    def blob_path(self, v: ArtifactVersion) -> Path:
        """The stored file of version ``v`` (found by its row's sha256; ArtifactCorrupt if missing)."""
        return self._blob_source(v)[0]

    def _blob_source(self, v: ArtifactVersion) -> tuple[Path, str]:
        path = self.blobs.path_for(v.sha256)
        if not path.is_file():
            raise ArtifactCorrupt(f"the blob of {v.ref} is missing ({path}); the store is damaged: "
                                  "run `modhub verify --all`")
        return path, f"blob of {v.ref} ({path})"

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
            names: dict[int, list[str]] = {}
            ids = [v.id for v, _ in rows]
            for i in range(0, len(ids), 500):
                chunk = ids[i : i + 500]
                for vid, a in s.execute(select(Alias.version_id, Alias.alias).where(Alias.version_id.in_(chunk))):
                    names.setdefault(vid, []).append(a)
            out = [entity_with(v, c, tuple(sorted(names.get(v.id, ())))) for v, c in rows]
        if latest_only:
            last: dict[tuple[str, str], ArtifactVersion] = {}
            for e in out:
                last[(e.kind, e.name)] = e
            out = list(last.values())
        return out

    def show(self, ref: str | Ref) -> ArtifactDetails:
        """A version (deleted ones too), its direct parents and children, and its alias history."""
        with self.db.read() as s:
            v, comp = resolve_row(s, as_ref(ref), include_deleted=True)
            ent = entity(s, v, comp)
            parents = tuple(edge_entry(s, e, 1) for e in
                            s.scalars(select(LineageEdge).where(LineageEdge.child_id == v.id).order_by(LineageEdge.id)))
            children = tuple(edge_entry(s, e, 1) for e in
                             s.scalars(select(LineageEdge).where(LineageEdge.parent_id == v.id)
                                       .order_by(LineageEdge.id)))
            history = tuple(
                AliasChange(alias=ev.alias, old_version=ev.old_version, new_version=ev.new_version, at=aware(ev.at),
                            actor=ev.actor)
                for ev in s.scalars(select(AliasEvent).where(AliasEvent.component_id == comp.id)
                                    .order_by(AliasEvent.id)))
        return ArtifactDetails(version=ent, parents=parents, children=children, alias_history=history)

    def lineage(self, ref: str | Ref, *, direction: str = "up", max_depth: int | None = None) -> list[LineageEntry]:
        """The lineage closure: ancestors (``up``), descendants (``down``) or both, breadth first."""
        if direction not in ("up", "down", "both"):
            raise ConfigError(f"lineage direction must be up, down or both, got {direction!r}")
        r = as_ref(ref)
        out: list[LineageEntry] = []
        with self.db.read() as s:
            start, _ = resolve_row(s, r, include_deleted=True)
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
                        out.append(edge_entry(s, e, depth if d == "up" else -depth))
                        nxt = getattr(e, other)
                        if nxt is not None and nxt not in seen:
                            seen.add(nxt)
                            frontier.append(nxt)
        return out

    # ------------------------------------------------------------------ aliases, deletion

    def alias_set(self, ref: str | Ref, alias: str, *, expect: str | int | None = None, actor: str | None = None
                  ) -> ArtifactVersion:
        """Point ``alias`` at the version ``ref`` resolves to; with ``expect``, only if it still points there."""
        return aliases.alias_set(self.db, ref, alias, expect=expect, actor=actor)

    def alias_rm(self, ref: str | Ref, alias: str, *, expect: str | int | None = None, actor: str | None = None
                 ) -> ArtifactVersion:
        """Remove ``alias`` from the artifact ``ref`` names; returns the version it pointed to."""
        return aliases.alias_rm(self.db, ref, alias, expect=expect, actor=actor)

    def rm(self, ref: str | Ref, *, actor: str | None = None) -> ArtifactVersion:
        """Soft-delete one version: it stops resolving, its aliases go, its number is never reused."""
        return aliases.rm(self.db, ref, actor=actor)

    # ------------------------------------------------------------------ maintenance

    def verify(self, ref: str | Ref | None = None) -> VerifyReport:
        """Re-hash one version, or (``ref=None``) every live version plus a scan for orphans and temp files."""
        if ref is not None:
            return maintenance.verify_one(self.blobs, self.resolve(ref))
        return maintenance.verify_all(self.blobs, self.ls(include_deleted=True))

    def pinned_blobs(self) -> set[str]:
        """The gc mark set: every blob something still needs (:func:`maintenance.pinned_blobs`)."""
        return maintenance.pinned_blobs(self.db)

    def gc(self, *, dry_run: bool = False, grace_s: float = 3600.0) -> GcReport:
        """Remove unpinned blobs and temp files older than ``grace_s`` seconds (:func:`maintenance.gc`)."""
        return maintenance.gc(self.db, self.blobs, dry_run=dry_run, grace_s=grace_s)

    # ------------------------------------------------------------------ bundles

    def export(self, refs: Sequence[str | Ref], out: str | os.PathLike[str], *, with_ancestors: bool = False
               ) -> ExportReport:
        """Write a bundle (tar: an index of rows and lineage, plus the blobs), every blob re-hashed."""
        return bundles.export(self, self.blobs, refs, out, with_ancestors=with_ancestors)

    def import_bundle(self, path: str | os.PathLike[str], *, actor: str | None = None) -> list[ArtifactVersion]:
        """Import a bundle all or nothing (:func:`bundles.import_bundle`); ``actor`` becomes ``created_by``."""
        return bundles.import_bundle(self.db, self.blobs, path, actor=actor)


__all__ = ["Earlier", "LineageSpec", "NewVersion", "Registry"]
