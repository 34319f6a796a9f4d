"""``modhub db``: the registry database's schema."""

from __future__ import annotations

from modhub.cli.app import Home, Json, command, emit_json, group, hub

db_app = group("db", "Registry database schema: check and upgrade.")


@command(db_app, name="upgrade")
def db_upgrade(as_json: Json = False, home: Home = None) -> None:
    """Migrate the registry database to this modhub's schema (back it up first)."""
    with hub(home) as h:
        before, after = h.db_upgrade()
    if as_json:
        emit_json({"from": before, "to": after})
        return
    print(f"schema already at {after}" if before == after else f"schema upgraded {before or 'empty'} -> {after}")


@command(db_app, name="status")
def db_status(as_json: Json = False, home: Home = None) -> None:
    """Show the database's schema revision and the one this modhub needs."""
    with hub(home) as h:
        current, head = h.db_revision()
    if as_json:
        emit_json({"current": current, "head": head, "up_to_date": current == head})
        return
    state = "up to date" if current == head else "run `modhub db upgrade`"
    print(f"database schema {current or 'none'}, this modhub needs {head}: {state}")
