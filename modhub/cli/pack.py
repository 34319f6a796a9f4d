"""``modhub bench pack`` / ``modhub bench unpack``: a sweep's state carried between machines as a folder."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from modhub.cli.app import Home, Json, command, console, emit_json, hub
from modhub.cli.bench import bench_app

if TYPE_CHECKING:
    from modhub.bench.pack import PackReport


def _run(verb: str, folder: Path, home: Path | None, as_json: bool) -> None:
    """One library call (pack or unpack) on the hub, then the report as JSON or text."""
    from modhub.bench import pack as packing

    with hub(home) as h:
        report: PackReport = (packing.pack if verb == "packed" else packing.unpack)(h, folder)
    if as_json:
        emit_json(report.to_json())
        return
    for run in report.runs:
        console.print(f"  run {run}")
    for line in report.skipped:
        console.print(f"  skipped: {line}")
    if verb == "packed":
        console.print(f"packed {report.records} task records into {report.path}: {report.bundles_written} bundle(s) "
                      f"written, {report.bundles_kept} kept, {len(report.runs)} run(s) under way")
    else:
        console.print(f"restored {report.records} task records and {report.versions} artifact versions from "
                      f"{report.path}, {len(report.runs)} run(s) under way")
        if report.datasets_to_make:
            console.print("datasets to remake (the sweep's dataset tasks make them; their content digests are "
                          f"checked at the next pack): {', '.join(report.datasets_to_make)}")


@command(bench_app, name="pack")
def bench_pack(
    dest: Annotated[Path, typer.Argument(metavar="PACK", help="The pack folder to write or bring up to date.")],
    as_json: Json = False,
    home: Home = None,
) -> None:
    """Carry a sweep's state to another machine: task records, finished tasks' artifacts, runs under way.

    Additive: what the pack already holds stays; datasets are not carried (the sweep remakes them and
    their content digests must match). Bring it back with `modhub bench unpack`.
    """
    _run("packed", dest, home, as_json)


@command(bench_app, name="unpack")
def bench_unpack(
    src: Annotated[Path, typer.Argument(metavar="PACK", help="A pack folder written by `modhub bench pack`.")],
    as_json: Json = False,
    home: Home = None,
) -> None:
    """Restore a pack into this hub before its sweep resumes: artifacts (re-hashed), runs under way, records.

    Refuses, restoring nothing, a damaged pack or a hub whose dataset has other content than the one
    the pack's artifacts were trained on.
    """
    _run("restored", src, home, as_json)
