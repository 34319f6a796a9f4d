"""Keeping a hub sound: ``verify`` re-hashes what the rows point at, ``gc`` removes what nothing needs.

Why a module of its own: neither runs on a push's or a read's path, and both reason about the
blob store as a whole against the rows (what is missing, damaged, orphaned or stale), not about
one version. They read the rows in one short transaction and then work on files alone, so a
long verify or gc never holds a database lock.

gc's rule: a blob is removed only if no table pins it (:func:`pinned_blobs`) *and* it is older
than the grace period, because the write protocol stores a blob before its row (a push in flight
owns an unpinned blob for as long as it runs).
"""

from __future__ import annotations

import contextlib
from collections.abc import Sequence
from pathlib import Path

from sqlalchemy import select

from modhub.errors import ConfigError, ModhubError
from modhub.registry.blobs import BlobStore, age_seconds
from modhub.registry.db import Database
from modhub.registry.entities import ArtifactVersion, GcReport, VerifyProblem, VerifyReport
from modhub.registry.files import header_checked
from modhub.registry.models import STATUS_READY, LineageEdge, Version, pinning_columns


def check_blob(blobs: BlobStore, v: ArtifactVersion) -> str | None:
    """The problem with one version's blob (hash, header, header vs row), or None."""
    path = blobs.path_for(v.sha256)
    try:
        header_checked(v, path, str(path))
    except ModhubError as exc:
        return str(exc)
    return None


def verify_one(blobs: BlobStore, v: ArtifactVersion) -> VerifyReport:
    """Re-hash one version's blob and cross-check its header with the row."""
    if not blobs.exists(v.sha256):
        return VerifyReport(checked=1, dangling=(v.ref,))
    problem = check_blob(blobs, v)
    if problem is None:
        return VerifyReport(checked=1)
    return VerifyReport(checked=1, problems=(VerifyProblem(ref=v.ref, path=str(blobs.path_for(v.sha256)),
                                                           problem=problem),))


def verify_all(blobs: BlobStore, versions: Sequence[ArtifactVersion]) -> VerifyReport:
    """Check every live version of ``versions`` (every row, deleted ones too) and scan the store.

    Each distinct blob is hashed once; files no row names are orphans, misnamed files are stray.
    """
    known = {v.sha256 for v in versions}
    problems: list[VerifyProblem] = []
    dangling: list[str] = []
    checked: dict[str, str | None] = {}
    for v in versions:
        if v.status != STATUS_READY:
            continue
        if not blobs.exists(v.sha256):
            dangling.append(v.ref)
            continue
        if v.sha256 not in checked:
            checked[v.sha256] = check_blob(blobs, v)
        if checked[v.sha256]:
            problems.append(VerifyProblem(ref=v.ref, path=str(blobs.path_for(v.sha256)),
                                          problem=str(checked[v.sha256])))
    orphans: list[str] = []
    stray: list[str] = []
    for sha, path in blobs.iter_blobs():
        if not sha:
            stray.append(str(path))
        elif sha not in known:
            orphans.append(str(path))
    return VerifyReport(checked=len(checked), problems=tuple(problems), dangling=tuple(dangling),
                        orphans=tuple(orphans), stray_files=tuple(stray),
                        stale_tmp=tuple(str(p) for p in blobs.iter_tmp()))


def pinned_blobs(db: Database) -> set[str]:
    """The gc mark set: every blob something still needs.

    Blobs of live versions, parents of live versions' lineage edges, and every column any table declares
    with ``info=PINS_BLOB`` (stored reports and the like).
    """
    with db.read() as s:
        marks = set(s.scalars(select(Version.sha256).where(Version.status == STATUS_READY)))
        marks |= set(s.scalars(select(LineageEdge.parent_sha256).join(Version, LineageEdge.child_id == Version.id)
                               .where(Version.status == STATUS_READY)))
        for col in pinning_columns():
            marks |= {x for x in s.scalars(select(col).distinct()) if x}
    return marks


def gc(db: Database, blobs: BlobStore, *, dry_run: bool = False, grace_s: float = 3600.0) -> GcReport:
    """Remove unpinned blobs and temp files older than ``grace_s`` seconds.

    The grace period protects a push in flight (its blob is written before its row), so it
    must exceed the longest push; the default is an hour.
    """
    if grace_s < 0:
        raise ConfigError(f"gc grace must be >= 0 seconds, got {grace_s}")
    marks = pinned_blobs(db)
    removed: list[str] = []
    young: list[str] = []
    freed = 0
    for sha, path in blobs.iter_blobs():
        if not sha or sha in marks:
            continue
        if age_seconds(path) < grace_s:
            young.append(sha)
            continue
        size = path.stat().st_size
        if not dry_run:
            blobs.remove(sha)
            _rmdir_if_empty(path.parent)
        removed.append(sha)
        freed += size
    tmp_removed: list[str] = []
    for p in blobs.iter_tmp():
        if age_seconds(p) >= grace_s:
            if not dry_run:
                p.unlink(missing_ok=True)
            tmp_removed.append(str(p))
    if not dry_run:
        db.wal_checkpoint()
    return GcReport(dry_run=dry_run, removed_blobs=tuple(removed), removed_tmp=tuple(tmp_removed),
                    bytes_freed=freed, kept_young=tuple(young), pinned=len(marks))


def _rmdir_if_empty(d: Path) -> None:
    with contextlib.suppress(OSError):
        d.rmdir()


__all__ = ["check_blob", "gc", "pinned_blobs", "verify_all", "verify_one"]
