"""The shared typer app and the conventions every command follows.

A command parses its arguments, calls one :class:`modhub.Hub` method and renders the result.
Errors: a :class:`ModhubError` becomes ``error: <message>`` on one stderr line and exits with
the error's ``exit_code``; nothing ever prints a traceback (``MODHUB_DEBUG=1`` re-raises
unexpected exceptions for developers). Commands that create an artifact print its resolved
ref as their last line, or with ``--json`` one JSON object with a ``ref`` key.

Later command groups register with one line in ``modhub/cli/__init__.py``.
"""

from __future__ import annotations

import functools
import json
import os
import re
import shlex
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, TypeVar

import typer
from rich.console import Console

from modhub.errors import ConfigError, ModhubError

F = TypeVar("F", bound=Callable[..., Any])

# Plain (non-rich) help with a fixed width: `--help` looks the same on every terminal, so
# cli/REFERENCE.md is generated deterministically from it.
CONTEXT: dict[str, Any] = {"max_content_width": 100, "terminal_width": 100, "help_option_names": ["-h", "--help"]}

app = typer.Typer(
    name="modhub",
    help="modhub: versioned guidance modules and diffusion policies for offline RL.",
    no_args_is_help=True,
    add_completion=False,
    rich_markup_mode=None,
    pretty_exceptions_enable=False,
    context_settings=CONTEXT,
)

Home = Annotated[Path | None, typer.Option("--home", help="Hub root (default: $MODHUB_HOME, else ~/.modhub).",
                                           show_default=False)]
Json = Annotated[bool, typer.Option("--json", help="Print JSON instead of text.")]

# Piped output gets a wide console so tables and refs are never cut at rich's default 80 columns.
console = Console(highlight=False, width=None if sys.stdout.isatty() else 200)


def group(name: str, help_text: str, **kwargs: Any) -> typer.Typer:
    """A sub-command group (``modhub alias ...``) with the app's conventions, registered on the app.

    ``kwargs`` go to ``typer.Typer``.
    """
    sub = typer.Typer(help=help_text, no_args_is_help=True, add_completion=False, rich_markup_mode=None,
                      pretty_exceptions_enable=False, context_settings=CONTEXT, **kwargs)
    app.add_typer(sub, name=name)
    return sub


def command(parent: typer.Typer = app, name: str | None = None, **kwargs: Any) -> Callable[[F], F]:
    """Register a command whose ModhubErrors become one ``error:`` line and an exit code."""

    def deco(fn: F) -> F:
        @functools.wraps(fn)
        def wrapper(*args: Any, **kw: Any) -> Any:
            try:
                return fn(*args, **kw)
            except ModhubError as exc:
                typer.echo(f"error: {exc}", err=True)
                raise typer.Exit(exc.exit_code) from None
            except KeyboardInterrupt:
                typer.echo("error: interrupted", err=True)
                raise typer.Exit(130) from None
            except (typer.Exit, typer.Abort):
                raise
            except BrokenPipeError:
                # the reader went away (`modhub ls --json | head`): stop quietly, as Unix tools do
                devnull = os.open(os.devnull, os.O_WRONLY)
                os.dup2(devnull, sys.stdout.fileno())
                raise typer.Exit(141) from None
            except Exception as exc:
                if os.environ.get("MODHUB_DEBUG"):
                    raise
                first = str(exc).splitlines()[0] if str(exc) else ""
                typer.echo(f"error: internal error ({type(exc).__name__}: {first}); this is a modhub bug, "
                           "please report it (MODHUB_DEBUG=1 shows the traceback)", err=True)
                raise typer.Exit(70) from None

        parent.command(name, **kwargs)(wrapper)
        return fn

    return deco


#: ``modhub --hub URL ...``: the hub server every command of this invocation talks to.
_REMOTE: dict[str, str | None] = {"url": None}


@app.callback()
def _main(
    hub_url: Annotated[str | None, typer.Option(
        "--hub", metavar="URL", show_default=False,
        help="Work against a hub server (`modhub serve`) instead of a local home (default: $MODHUB_URL). "
             "Its token comes from $MODHUB_TOKEN or `modhub login`; --home then only holds the local blob cache.",
    )] = None,
) -> None:
    """modhub: versioned guidance modules and diffusion policies for offline RL."""
    _REMOTE["url"] = hub_url


def hub_url() -> str | None:
    """The hub server this invocation works against (``--hub``, else ``$MODHUB_URL``), or None."""
    return _REMOTE["url"] or os.environ.get("MODHUB_URL") or None


def hub(home: Path | None) -> Any:
    """The Hub for ``--home``, or for the hub server of ``--hub`` / ``$MODHUB_URL``.

    The hub modules are imported lazily, so ``--help`` stays fast.
    """
    url = hub_url()
    if url:
        from modhub.server.client import remote_hub

        return remote_hub(url, home)
    from modhub.hub import Hub

    return Hub(home=home)


def local_hub(home: Path | None, what: str) -> Any:
    """The Hub of the local home ``--home``, for commands that only make sense there (serve, token)."""
    from modhub.hub import Hub

    if _REMOTE["url"]:
        raise ConfigError(f"{what} works on a local home (--home), not on a hub server (--hub)")
    return Hub(home=home)


def invocation(group: str, fallback: str) -> str:
    """The command line as typed (``modhub bench paper --preset mid``), for results files to name what made them.

    ``fallback`` when this process's arguments are not a ``modhub GROUP ...`` command line: the app
    called inside another program (tests' ``CliRunner``, an embedding script), whose ``sys.argv`` is
    that program's.
    """
    args = sys.argv[1:]
    return "modhub " + " ".join(shlex.quote(a) for a in args) if args[:1] == [group] else fallback


def emit_json(obj: Any) -> None:
    """One JSON document on stdout (plain print: no rich markup, no wrapping)."""
    print(json.dumps(obj, indent=2, sort_keys=True, default=str))


def human_size(n: int) -> str:
    size = float(n)
    for unit in ("B", "kB", "MB", "GB"):
        if size < 1000 or unit == "GB":
            return f"{size:.0f} {unit}" if unit == "B" else f"{size:.1f} {unit}"
        size /= 1000
    return f"{n} B"  # pragma: no cover


_DURATION = re.compile(r"^\s*(\d+(?:\.\d+)?)\s*([smhd]?)\s*$")


def parse_duration(text: str) -> float:
    """``90``, ``90s``, ``30m``, ``1h``, ``2d`` -> seconds."""
    m = _DURATION.match(text)
    if not m:
        raise ConfigError(f"invalid duration {text!r}: expected a number with an optional unit s, m, h or d (e.g. 1h)")
    return float(m.group(1)) * {"": 1, "s": 1, "m": 60, "h": 3600, "d": 86400}[m.group(2)]
