"""The wire format shared by the server and its client.

One function per direction for every value that crosses HTTP, so the two ends cannot drift apart.

Errors travel as ``{"error": {"class": "NotFound", "message": "...", "exit_code": 3}}`` with the
HTTP status of :data:`STATUS`; the client raises the same :mod:`modhub.errors` class with the
same message, so the CLI prints exactly what it prints for a local hub.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from modhub import errors
from modhub.errors import ConfigError, ModhubError, ServerError
from modhub.registry import Earlier, LineageSpec, NewVersion

#: HTTP status of each error class (the first match along the class's MRO; default 400).
STATUS: dict[type[ModhubError], int] = {
    errors.AuthRequired: 401,
    errors.PermissionDenied: 403,
    errors.NotFound: 404,
    errors.AliasConflict: 409,
    errors.IncompatibleComposition: 409,
    errors.PayloadTooLarge: 413,
    errors.ArtifactCorrupt: 422,
    errors.UnsafeFormat: 422,
    errors.SchemaOutdated: 503,
    errors.RegistryUnavailable: 503,
    errors.MissingDependency: 500,
    errors.ServerError: 500,
}


def status_of(exc: ModhubError) -> int:
    for cls in type(exc).__mro__:
        if cls in STATUS:
            return STATUS[cls]
    return 400


def error_body(exc: ModhubError) -> dict[str, Any]:
    return {"error": {"class": type(exc).__name__, "message": str(exc), "exit_code": exc.exit_code}}


def error_from(status: int, body: Any, url: str) -> ModhubError:
    """The exception a server's error answer stands for (a ServerError when it is not one)."""
    err = body.get("error") if isinstance(body, dict) else None
    if not isinstance(err, dict) or not isinstance(err.get("message"), str):
        return ServerError(f"{url} answered HTTP {status} without a modhub error (is it a modhub server?)")
    cls = getattr(errors, str(err.get("class")), None)
    if not (isinstance(cls, type) and issubclass(cls, ModhubError)):
        cls = ModhubError
    return cls(err["message"])


def encode_lineage(specs: Sequence[LineageSpec]) -> list[dict[str, Any]]:
    """Lineage entries as JSON.

    A target is a ref string (an ArtifactVersion by its pinned ref) or ``{"earlier": i}`` for an
    earlier item of the same push.
    """
    from modhub.registry import ArtifactVersion

    out: list[dict[str, Any]] = []
    for spec in specs:
        relation, target = spec[0], spec[1]
        attrs = dict(spec[2]) if len(spec) == 3 else {}
        entry: dict[str, Any] = {"relation": relation, "attrs": attrs}
        if isinstance(target, Earlier):
            entry["earlier"] = target.index
        elif isinstance(target, ArtifactVersion):
            entry["target"] = target.pinned_ref
        else:
            entry["target"] = target
        out.append(entry)
    return out


def decode_lineage(items: Any) -> list[LineageSpec]:
    if not isinstance(items, list):
        raise ConfigError("lineage must be a JSON list of {relation, target | earlier, attrs}")
    out: list[LineageSpec] = []
    for e in items:
        if not isinstance(e, dict) or not isinstance(e.get("relation"), str):
            raise ConfigError(f"malformed lineage entry {str(e)[:200]}")
        attrs = e.get("attrs") or {}
        if not isinstance(attrs, dict):
            raise ConfigError(f"lineage attrs must be a JSON object, got {str(attrs)[:200]}")
        if "earlier" in e:
            if not isinstance(e["earlier"], int) or isinstance(e["earlier"], bool):
                raise ConfigError(f"lineage 'earlier' must be an item index, got {e['earlier']!r}")
            out.append((e["relation"], Earlier(e["earlier"]), attrs))
        elif isinstance(e.get("target"), str):
            out.append((e["relation"], e["target"], attrs))
        else:
            raise ConfigError(f"lineage entry needs a target ref or an earlier index: {str(e)[:200]}")
    return out


def encode_item(kind: str, name: str, blob: str, lineage: Sequence[LineageSpec], alias: str | None
                ) -> dict[str, Any]:
    return {"kind": kind, "name": name, "blob": blob, "lineage": encode_lineage(lineage), "alias": alias}


def decode_items(body: Any) -> list[NewVersion]:
    """``POST /api/v1/versions``' body: ``{"items": [{kind, name, blob, lineage, alias}, ...]}``."""
    items = body.get("items") if isinstance(body, dict) else None
    if not isinstance(items, list) or not items:
        raise ConfigError("a versions request needs a non-empty 'items' list")
    out = []
    for it in items:
        if not isinstance(it, Mapping) or not all(isinstance(it.get(k), str) for k in ("kind", "name", "blob")):
            raise ConfigError(f"a version item needs kind, name and blob strings: {str(it)[:200]}")
        alias = it.get("alias")
        if alias is not None and not isinstance(alias, str):
            raise ConfigError(f"alias must be a string, got {alias!r}")
        out.append(NewVersion(kind=it["kind"], name=it["name"], blob=it["blob"],
                              lineage=tuple(decode_lineage(it.get("lineage") or [])), alias=alias))
    return out
