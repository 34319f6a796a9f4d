"""The one way the probes hand back a table: written to ``--out`` when given, and always printed."""

from __future__ import annotations

import sys
from pathlib import Path


def emit(text: str, out: Path | None) -> int:
    """Write ``text`` to ``out`` (if any) and stdout; the script's exit status (0)."""
    if out is not None:
        out.write_text(text, encoding="utf-8")
    sys.stdout.write(text)
    return 0
