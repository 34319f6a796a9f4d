"""``modhub serve``, ``modhub token create|ls|revoke`` and ``modhub login``: a hub for teams."""

from __future__ import annotations

import ipaddress
import sys
from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from modhub.cli.app import Home, Json, command, console, emit_json, group, local_hub
from modhub.errors import ConfigError

_SIZE_UNITS = {"": 1, "k": 1024, "m": 1024**2, "g": 1024**3, "t": 1024**4}
LOOPBACK_NAMES = ("localhost",)


def parse_size(text: str) -> int:
    """``500M``, ``4G``, ``1048576`` -> bytes (binary units)."""
    t = text.strip().lower().removesuffix("b").removesuffix("i")
    unit = t[-1:] if t[-1:] in _SIZE_UNITS and not t[-1:].isdigit() else ""
    num = t[: len(t) - len(unit)]
    try:
        value = float(num)
    except ValueError:
        raise ConfigError(f"invalid size {text!r}: expected a number with an optional unit K, M, G or T") from None
    if value <= 0:
        raise ConfigError(f"size must be positive, got {text!r}")
    return int(value * _SIZE_UNITS[unit])


def is_loopback(host: str) -> bool:
    if host in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


@command()
def serve(
    host: Annotated[str, typer.Option("--host", help="Address to listen on.")] = "127.0.0.1",
    port: Annotated[int, typer.Option("--port", min=0, max=65535, help="Port to listen on.")] = 8765,
    workers: Annotated[int, typer.Option("--workers", min=1, help="Server processes (use PostgreSQL for more "
                                         "than a few).")] = 1,
    no_auth: Annotated[bool, typer.Option("--no-auth", help="No tokens at all: anyone who can connect may read and "
                                          "write. Only allowed on a loopback address.")] = False,
    anonymous_read: Annotated[bool, typer.Option("--anonymous-read", help="Reads need no token (writes still "
                                                 "do).")] = False,
    max_upload: Annotated[str, typer.Option("--max-upload", help="Largest accepted upload (K, M, G, T).")] = "4G",
    request_timeout: Annotated[float, typer.Option("--request-timeout", min=1.0, help="Seconds a request may "
                                                   "take.")] = 600.0,
    home: Home = None,
) -> None:
    """Serve this hub over HTTP: the JSON API under /api/v1 and the web pages at /."""
    from modhub.server.app import run

    if no_auth and not is_loopback(host):
        raise ConfigError(f"--no-auth is only allowed on a loopback address (127.0.0.1, ::1), not {host!r}: "
                          "anyone who can reach it could write to the hub")
    h = local_hub(home, "modhub serve")
    cap = parse_size(max_upload)
    if no_auth:
        typer.echo("modhub serve: WARNING: --no-auth: anyone who can connect to this machine may read, push, "
                   "move aliases and delete", err=True)
    run(h.settings, host=host, port=port, workers=workers, auth=not no_auth, anonymous_read=anonymous_read,
        max_upload=cap, request_timeout=request_timeout)


token_app = group("token", "Access tokens of a hub server (scopes read < write < admin), on the server's home.")


@command(token_app, name="create")
def token_create(
    name: Annotated[str, typer.Option("--name", help="Who or what uses it (recorded on every write it makes).")],
    scope: Annotated[str, typer.Option("--scope", help="read, write or admin.")] = "read",
    as_json: Json = False,
    home: Home = None,
) -> None:
    """Make a token; it is printed this once and stored only as its sha256."""
    with local_hub(home, "modhub token") as h:
        info, secret = h.token_create(name, scope)
    if as_json:
        emit_json({**info.model_dump(mode="json"), "token": secret})
        return
    typer.echo(f"token {info.name} (scope {info.scope}); shown once, keep it now:", err=True)
    print(secret)


@command(token_app, name="ls")
def token_ls(as_json: Json = False, home: Home = None) -> None:
    """List tokens (never their secrets)."""
    with local_hub(home, "modhub token") as h:
        tokens = h.token_ls()
    if as_json:
        emit_json([t.model_dump(mode="json") for t in tokens])
        return
    if not tokens:
        console.print("no tokens (make one with `modhub token create --name NAME --scope read|write|admin`)")
        return
    table = Table(box=None, pad_edge=False)
    for col in ("name", "scope", "created (UTC)", "revoked (UTC)"):
        table.add_column(col)
    for t in tokens:
        table.add_row(t.name, t.scope, f"{t.created_at:%Y-%m-%d %H:%M}",
                      f"{t.revoked_at:%Y-%m-%d %H:%M}" if t.revoked_at else "-")
    console.print(table)


@command(token_app, name="revoke")
def token_revoke(
    name: Annotated[str, typer.Argument(metavar="NAME", help="The token's name.")],
    as_json: Json = False,
    home: Home = None,
) -> None:
    """Revoke a token: the server refuses it from its next request on."""
    with local_hub(home, "modhub token") as h:
        info = h.token_revoke(name)
    if as_json:
        emit_json(info.model_dump(mode="json"))
        return
    print(f"revoked token {info.name}")


@command()
def login(
    url: Annotated[str, typer.Argument(metavar="URL", help="The hub server, e.g. http://hub.lab:8765.")],
    token: Annotated[str | None, typer.Option("--token", help="The token (default: read from stdin, or asked "
                                              "for without echo).", show_default=False)] = None,
    home: Home = None,
) -> None:
    """Check a token against a hub server and remember it for that URL (in MODHUB_HOME, mode 0600)."""
    from modhub.server.client import check_url, probe, save_token
    from modhub.settings import get_settings

    url = check_url(url)
    if token is None:
        token = (typer.prompt("token", hide_input=True) if sys.stdin.isatty() else sys.stdin.readline()).strip()
    who = probe(url, token)
    path = save_token(get_settings(home=home).home if home is None else Path(home), url, token)
    print(f"logged in to {url} as {who['name']} (scope {who['scope']}); token saved in {path}")
