"""Moving names: alias compare-and-swap, and soft deletion (which takes a version's aliases away).

Why a module of its own: an alias is the one mutable pointer in a hub, and two writers may move
it at once (a CI job promoting ``@best`` while a person does). Every move happens under a lock
on the alias row inside the caller's transaction, is checked against ``--expect`` there (the
compare of compare-and-swap: a stale expectation refuses with :class:`AliasConflict` and changes
nothing), and leaves an :class:`~modhub.registry.models.AliasEvent` with its author; pushing
with an alias, ``alias set``, ``alias rm`` and ``rm`` all move aliases through
:func:`move_alias`, so the history is complete whichever way an alias moved.
"""

from __future__ import annotations

from sqlalchemy import select
from sqlalchemy.orm import Session

from modhub.errors import AliasConflict, ConfigError, NotFound
from modhub.registry.db import Database
from modhub.registry.entities import ArtifactVersion
from modhub.registry.models import STATUS_DELETED, Alias, AliasEvent, Component, Version, utcnow
from modhub.registry.refs import Ref, validate_alias
from modhub.registry.rows import as_ref, entity, find_component, resolve_row


def move_alias(s: Session, comp: Component, alias: str, target: Version | None, actor: str | None = None) -> None:
    """Point ``alias`` of ``comp`` at ``target`` (None: remove it) and record the move; a no-op records nothing."""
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


def parse_expect(expect: str | int | None) -> tuple[bool, int | None]:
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


def check_expect(s: Session, comp: Component, alias: str, expect: str | int | None) -> None:
    """Refuse (AliasConflict) unless ``alias`` points where ``expect`` says; the row stays locked."""
    check, want = parse_expect(expect)
    if not check:
        return
    current = s.get(Alias, (comp.id, alias), with_for_update=True)
    have = s.get(Version, current.version_id).version if current else None  # type: ignore[union-attr]
    if have != want:
        where = f"{comp.kind}/{comp.name}@{alias}"
        now = f"points to v{have}" if have is not None else "is not set"
        said = f"v{want}" if want is not None else "unset"
        raise AliasConflict(f"{where} {now}, but --expect said {said}; nothing was changed")


def alias_set(db: Database, ref: str | Ref, alias: str, *, expect: str | int | None = None,
              actor: str | None = None) -> ArtifactVersion:
    """Point ``alias`` at the version ``ref`` resolves to; with ``expect``, only if it still points there."""
    validate_alias(alias)
    r = as_ref(ref)

    def txn(s: Session) -> ArtifactVersion:
        v, comp = resolve_row(s, r, lock=True)
        check_expect(s, comp, alias, expect)
        move_alias(s, comp, alias, v, actor)
        s.flush()
        return entity(s, v, comp)

    return db.write(txn)


def alias_rm(db: Database, ref: str | Ref, alias: str, *, expect: str | int | None = None,
             actor: str | None = None) -> ArtifactVersion:
    """Remove ``alias`` from the artifact ``ref`` names; returns the version it pointed to."""
    r = as_ref(ref)
    if r.has_selector:
        raise ConfigError(f"alias rm takes an artifact name ([kind/]name), not a version: got {ref}")

    def txn(s: Session) -> ArtifactVersion:
        comp = find_component(s, r, lock=True)
        current = s.get(Alias, (comp.id, alias))
        if current is None:
            raise NotFound(f"{comp.kind}/{comp.name} has no alias {alias!r}")
        check_expect(s, comp, alias, expect)
        v = s.get(Version, current.version_id)
        assert v is not None
        move_alias(s, comp, alias, None, actor)
        s.flush()
        return entity(s, v, comp)

    return db.write(txn)


def rm(db: Database, ref: str | Ref, *, actor: str | None = None) -> ArtifactVersion:
    """Soft-delete one version: it stops resolving, its aliases go, its number is never reused."""
    r = as_ref(ref)
    if not r.has_selector:
        raise ConfigError(f"rm needs an explicit version (e.g. {r.base}:v3 or {r.base}@best), got {ref}")

    def txn(s: Session) -> ArtifactVersion:
        v, comp = resolve_row(s, r, lock=True)
        for a in list(s.scalars(select(Alias).where(Alias.version_id == v.id))):
            move_alias(s, comp, a.alias, None, actor)
        v.status = STATUS_DELETED
        v.deleted_at = utcnow()
        s.flush()
        return entity(s, v, comp)

    return db.write(txn)


__all__ = ["alias_rm", "alias_set", "check_expect", "move_alias", "parse_expect", "rm"]
