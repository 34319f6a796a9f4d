"""cli/REFERENCE.md is generated from the typer app; this fails when the two drift apart."""

from __future__ import annotations

from pathlib import Path

from typer.testing import CliRunner

from modhub.cli import app

REFERENCE = Path(__file__).resolve().parent.parent / "cli" / "REFERENCE.md"


def test_reference_matches_the_code() -> None:
    res = CliRunner().invoke(app, ["reference"], prog_name="modhub")
    assert res.exit_code == 0, res.stderr
    assert REFERENCE.read_text(encoding="utf-8") == res.stdout, (
        "cli/REFERENCE.md is out of date: run `make reference` (modhub reference --out cli/REFERENCE.md)")
    for command in ("push", "pull", "ls", "show", "rm", "lineage", "verify", "gc", "export", "import",
                    "alias set", "alias rm", "db upgrade", "quickstart"):
        assert f"## `modhub {command}`" in res.stdout


def test_every_command_takes_home() -> None:
    text = REFERENCE.read_text(encoding="utf-8")
    sections = [s for s in text.split("\n## ")[1:] if "Commands:" not in s]
    assert sections and all("--home" in s for s in sections)
