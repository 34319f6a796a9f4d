"""Server-rendered web pages (filled in below)."""

from __future__ import annotations

from typing import Any


def web_routes(server: Any) -> list[Any]:
    return []
