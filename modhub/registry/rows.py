"""Refs to rows and rows to entities, inside the caller's session.

Why a module of its own: every job of the registry resolves a ref inside the transaction that
acts on it (a push resolving a lineage parent, an alias compare-and-swap, a deletion, a query),
so that the row cannot move between resolving and acting; and every job hands back the same
frozen entities. One resolver and one row mapper keep those jobs from disagreeing on what
``name@alias``, ``:latest`` or ``@sha256:...`` means, or on what a caller gets back.
"""

from __future__ import annotations

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from modhub.artifacts import Manifest
from modhub.errors import AmbiguousRef, NotFound
from modhub.registry.entities import ArtifactVersion, LineageEntry
from modhub.registry.models import STATUS_READY, Alias, Component, LineageEdge, Version, aware
from modhub.registry.refs import Ref, format_ref, parse_ref


def as_ref(ref: str | Ref) -> Ref:
    """A ref as given by a caller (text or parsed), parsed."""
    return parse_ref(ref) if isinstance(ref, str) else ref


def entity_with(v: Version, comp: Component, aliases: tuple[str, ...], *, existed: bool = False) -> ArtifactVersion:
    """The entity of a version row whose aliases are already known (a listing reads them in bulk)."""
    return ArtifactVersion(
        kind=comp.kind, name=comp.name, version=v.version, sha256=v.sha256, size=v.size, created_at=aware(v.created_at),
        status=v.status, manifest=Manifest.parse(v.manifest_json, source=f"registry row {comp.kind}/{comp.name}"),
        aliases=aliases, deleted_at=aware(v.deleted_at), existed=existed, created_by=v.created_by,
    )


def entity(s: Session, v: Version, comp: Component, *, existed: bool = False) -> ArtifactVersion:
    """The entity of a version row, with its current aliases."""
    aliases = tuple(sorted(s.scalars(select(Alias.alias).where(Alias.version_id == v.id))))
    return entity_with(v, comp, aliases, existed=existed)


def find_component(s: Session, ref: Ref, *, lock: bool = False) -> Component:
    """The one (kind, name) a ref names; a name under several kinds must say which."""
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


def resolve_row(s: Session, ref: Ref, *, include_deleted: bool = False, lock: bool = False
                ) -> tuple[Version, Component]:
    """The version row a ref names (``lock``: its component row locked for this transaction)."""
    comp = find_component(s, ref, lock=lock)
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
        when = f" on {aware(v.deleted_at):%Y-%m-%d %H:%M} UTC" if v.deleted_at else ""
        raise NotFound(f"{format_ref(comp.kind, comp.name, v.version)} was deleted{when} "
                       "(`modhub ls --all` shows deleted versions)")
    if ref.digest is not None and not v.sha256.startswith(ref.digest):
        raise NotFound(f"{format_ref(comp.kind, comp.name, v.version)} has sha256 {v.sha256}, "
                       f"which does not start with the pinned {ref.digest}")
    return v, comp


def edge_entry(s: Session, e: LineageEdge, depth: int) -> LineageEntry:
    """One lineage edge as callers see it: both ends as refs, the parent's state in this hub."""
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


__all__ = ["as_ref", "edge_entry", "entity", "entity_with", "find_component", "resolve_row"]
