"""``modhub reference``: write cli/REFERENCE.md from the typer app itself.

The text is each command's own ``--help`` (plain, fixed width, see ``app.CONTEXT``), walked
through the public ``typer.Context`` API. ``tests/test_reference.py`` fails when the file
drifts from the code; ``make reference`` regenerates it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, cast

import typer
from typer.core import TyperGroup

from modhub.cli.app import CONTEXT, Home, command

HEADER = """# modhub CLI reference

Generated from the code by `modhub reference --out cli/REFERENCE.md` (`make reference`);
`tests/test_reference.py` fails when this file and the CLI disagree. Every command also takes
`--home` (hub root; default `$MODHUB_HOME`, else `~/.modhub`); errors print one `error:` line
and exit non-zero.
"""


def render(root_command: Any) -> str:
    """Markdown for a command tree: one section per command, holding its ``--help``."""
    parts = [HEADER]

    def walk(ctx: typer.Context, path: str) -> None:
        parts.append(f"\n## `{path}`\n\n```text\n{ctx.get_help().rstrip()}\n```\n")
        cmd = ctx.command
        if hasattr(cmd, "list_commands"):  # a group of commands (typer's TyperGroup)
            group = cast(TyperGroup, cmd)
            for name in group.list_commands(ctx):
                sub = group.get_command(ctx, name)
                if sub is None or getattr(sub, "hidden", False):
                    continue
                walk(typer.Context(sub, info_name=name, parent=ctx), f"{path} {name}")

    walk(typer.Context(root_command, info_name="modhub", **CONTEXT), "modhub")
    return "".join(parts)


@command()
def reference(
    ctx: typer.Context,
    out: Annotated[Path | None, typer.Option("--out", help="Write here instead of printing.")] = None,
    home: Home = None,
) -> None:
    """Print (or write) the CLI reference in Markdown, generated from the commands themselves."""
    del home  # every command takes --home; this one needs no hub
    text = render(ctx.find_root().command)
    if out is None:
        print(text, end="")
        return
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text, encoding="utf-8")
    print(out)
