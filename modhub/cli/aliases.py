"""``modhub alias set|rm``: mutable names for versions, moved by compare-and-swap."""

from __future__ import annotations

from typing import Annotated

import typer

from modhub.cli.app import Home, Json, command, emit_json, group, hub

alias_app = group("alias", "Point aliases (best, paper, ...) at versions; 'latest' is computed, never set.")

Expect = Annotated[str | None, typer.Option(
    "--expect", help="Compare-and-swap: only if the alias now points at this version (vN), or 'none' if unset.")]


@command(alias_app, name="set")
def alias_set(
    ref: Annotated[str, typer.Argument(metavar="REF", help="The version to point at, e.g. guidance/hopper-iql:v7.")],
    alias: Annotated[str, typer.Argument(metavar="ALIAS", help="Alias name (lowercase; not 'latest', not vN).")],
    expect: Expect = None,
    as_json: Json = False,
    home: Home = None,
) -> None:
    """Point ALIAS at the version REF resolves to."""
    with hub(home) as h:
        v = h.alias_set(ref, alias, expect=expect)
    if as_json:
        emit_json({**v.to_json(), "alias": alias})
        return
    print(f"{v.kind}/{v.name}@{alias} -> {v.ref}")


@command(alias_app, name="rm")
def alias_rm(
    name: Annotated[str, typer.Argument(metavar="NAME", help="The artifact, [kind/]name.")],
    alias: Annotated[str, typer.Argument(metavar="ALIAS", help="The alias to remove.")],
    expect: Expect = None,
    as_json: Json = False,
    home: Home = None,
) -> None:
    """Remove ALIAS from artifact NAME."""
    with hub(home) as h:
        v = h.alias_rm(name, alias, expect=expect)
    if as_json:
        emit_json({**v.to_json(), "alias": alias, "removed": True})
        return
    print(f"removed {v.kind}/{v.name}@{alias} (it pointed at {v.ref})")
