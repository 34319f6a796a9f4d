"""Integrity and housekeeping: verify, gc, export, import."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from modhub.cli.app import Home, Json, command, console, emit_json, hub, human_size, parse_duration
from modhub.errors import ArtifactCorrupt, ConfigError


@command()
def verify(
    ref: Annotated[str | None, typer.Argument(metavar="[REF]", help="One version to check.")] = None,
    check_all: Annotated[bool, typer.Option("--all", help="Check every live version and scan for orphans.")] = False,
    as_json: Json = False,
    home: Home = None,
) -> None:
    """Re-hash blobs, cross-check headers with the registry, list orphans and dangling rows."""
    if (ref is None) == (not check_all):
        raise ConfigError("verify needs either a REF or --all (not both)")
    with hub(home) as h:
        report = h.verify(ref)
    if as_json:
        emit_json(report.to_json())
    else:
        console.print(f"checked {report.checked} blob(s)")
        for p in report.problems:
            console.print(f"CORRUPT  {p.ref}: {p.problem}", markup=False)
        for r in report.dangling:
            console.print(f"DANGLING {r}: its blob is missing", markup=False)
        for o in report.orphans:
            console.print(f"orphan   {o} (no version refers to it; gc removes it)", markup=False)
        for s in report.stray_files:
            console.print(f"stray    {s} (not a blob name)", markup=False)
        for t in report.stale_tmp:
            console.print(f"tmp      {t} (left by an interrupted write; gc removes it)", markup=False)
        if report.ok:
            console.print("ok")
    if not report.ok:
        raise ArtifactCorrupt(f"{len(report.problems)} corrupt and {len(report.dangling)} dangling version(s)")


@command()
def gc(
    dry_run: Annotated[bool, typer.Option("--dry-run", help="Only report what would be removed.")] = False,
    grace: Annotated[str, typer.Option("--grace", help="Keep unreferenced files younger than this (90s, 30m, 1h).")]
    = "1h",
    as_json: Json = False,
    home: Home = None,
) -> None:
    """Remove blobs no live version, lineage edge or stored report needs, and stale temp files."""
    with hub(home) as h:
        report = h.gc(dry_run=dry_run, grace_s=parse_duration(grace))
    if as_json:
        emit_json(report.to_json())
        return
    verb = "would remove" if dry_run else "removed"
    console.print(f"{verb} {len(report.removed_blobs)} blob(s) ({human_size(report.bytes_freed)}) and "
                  f"{len(report.removed_tmp)} temp file(s); kept {report.pinned} pinned blob(s)"
                  + (f", {len(report.kept_young)} younger than the grace period" if report.kept_young else ""))
    for sha in report.removed_blobs:
        console.print(f"  {sha}")


@command()
def export(
    refs: Annotated[list[str], typer.Argument(metavar="REF...", help="Versions to export.")],
    out: Annotated[Path, typer.Option("--out", help="Bundle file to write (a tar).")],
    with_ancestors: Annotated[bool, typer.Option("--with-ancestors", help="Also export every live ancestor.")]
    = False,
    as_json: Json = False,
    home: Home = None,
) -> None:
    """Write versions (blobs, rows, lineage) to a bundle another hub can import."""
    with hub(home) as h:
        report = h.export(refs, out, with_ancestors=with_ancestors)
    if as_json:
        emit_json(report.to_json())
        return
    for v in report.versions:
        console.print(f"  {v.ref}")
    print(f"wrote {report.path} ({len(report.versions)} version(s), {human_size(report.size)})")


@command(name="import")
def import_cmd(
    bundle: Annotated[Path, typer.Argument(metavar="BUNDLE", help="A bundle written by `modhub export`.")],
    as_json: Json = False,
    home: Home = None,
) -> None:
    """Import a bundle; every blob is re-hashed and checked before its row is written."""
    with hub(home) as h:
        versions = h.import_bundle(bundle)
    if not versions:
        raise ConfigError(f"bundle {bundle} holds no artifacts")
    if as_json:
        emit_json({"ref": versions[-1].ref, "imported": [v.to_json() for v in versions]})
        return
    for v in versions[:-1]:
        console.print(f"{'exists  ' if v.existed else 'imported'} {v.ref}")
    last = versions[-1]
    console.print(f"{'exists  ' if last.existed else 'imported'} {last.ref}")
    print(last.ref)
