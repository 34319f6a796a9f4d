"""The ref grammar: how a user names an artifact version. Pure functions, no database.

::

    ref    := [kind "/"] name [":" sel] ["@" at]
    sel    := "v" INT | "latest" | alias
    at     := alias | "sha256:" HEX{8,64}
    kind   := dataset | guidance | diffusion | policy | normstats
    name   := [a-z0-9][a-z0-9._-]{0,99}
    alias  := [a-z][a-z0-9_.-]{0,63}, except "latest", "sha256" and v<INT>

``:alias`` and ``@alias`` are the same thing; at most one of version / latest / alias may be
given, and a ``@sha256:`` pin may follow any of them (``idql:v2@sha256:3f2a9c1e`` resolves v2
and fails unless its hash starts with ``3f2a9c1e``). No selector means ``latest``, which is
computed on read (highest live version) and never stored.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass

from modhub.artifacts.manifest import KINDS
from modhub.errors import InvalidRef

NAME_RE = re.compile(r"[a-z0-9][a-z0-9._-]{0,99}")
ALIAS_RE = re.compile(r"[a-z][a-z0-9_.-]{0,63}")
VERSION_RE = re.compile(r"v([1-9][0-9]{0,17})")
DIGEST_RE = re.compile(r"[0-9a-f]{8,64}")
RESERVED_ALIASES = frozenset({"latest", "sha256"})

GRAMMAR = "[kind/]name[:vN | :latest | :alias | @alias][@sha256:HEX]"


@dataclass(frozen=True)
class Ref:
    """A parsed ref. At most one of ``version``/``alias``/``latest``; ``digest`` is a hex prefix."""

    name: str
    kind: str | None = None
    version: int | None = None
    alias: str | None = None
    latest: bool = False
    digest: str | None = None

    def __post_init__(self) -> None:
        if sum((self.version is not None, self.alias is not None, self.latest)) > 1:
            raise InvalidRef(f"a ref takes at most one of version, alias and latest, got {self!r}")

    @property
    def has_selector(self) -> bool:
        """Whether the ref names a specific version (anything but an implicit latest)."""
        return self.version is not None or self.alias is not None or self.latest or self.digest is not None

    @property
    def base(self) -> str:
        """``[kind/]name`` without selector."""
        return f"{self.kind}/{self.name}" if self.kind else self.name

    def __str__(self) -> str:
        out = self.base
        if self.version is not None:
            out += f":v{self.version}"
        elif self.latest:
            out += ":latest"
        elif self.alias is not None:
            out += f"@{self.alias}"
        if self.digest is not None:
            out += f"@sha256:{self.digest}"
        return out


def validate_kind(kind: str) -> str:
    if kind not in KINDS:
        raise InvalidRef(f"unknown artifact kind {kind!r}; expected one of {', '.join(KINDS)}")
    return kind


def validate_name(name: str) -> str:
    if not NAME_RE.fullmatch(name):
        raise InvalidRef(f"invalid artifact name {name!r}: expected 1-100 characters of lowercase letters, digits, "
                         "'.', '_' or '-', starting with a letter or digit")
    return name


def validate_alias(alias: str) -> str:
    """An alias a user may set: not reserved, not version-like."""
    if alias in RESERVED_ALIASES:
        raise InvalidRef(f"alias {alias!r} is reserved ('latest' is computed from the versions: write name:latest)")
    if VERSION_RE.fullmatch(alias) or re.fullmatch(r"v[0-9]+", alias):
        raise InvalidRef(f"alias {alias!r} looks like a version number; aliases must not (use e.g. 'best', 'paper')")
    if not ALIAS_RE.fullmatch(alias):
        raise InvalidRef(f"invalid alias {alias!r}: expected 1-64 characters of lowercase letters, digits, '.', '_' "
                         "or '-', starting with a letter")
    return alias


def parse_ref(text: str) -> Ref:
    """Parse a ref string; raises :class:`InvalidRef` saying what was expected."""
    if not isinstance(text, str):
        raise InvalidRef(f"a ref must be a string, got {type(text).__name__}")
    s = text.strip()
    if not s:
        raise InvalidRef(f"empty ref; expected {GRAMMAR}")
    if any(c.isspace() for c in s):
        raise InvalidRef(f"ref {text!r} contains whitespace; expected {GRAMMAR}")

    def bad(why: str) -> InvalidRef:
        return InvalidRef(f"invalid ref {text!r}: {why}; expected {GRAMMAR}, e.g. guidance/hopper-iql:v2")

    digest: str | None = None
    if "@sha256:" in s:
        s, _, digest = s.partition("@sha256:")
        if not DIGEST_RE.fullmatch(digest):
            raise bad(f"sha256 pin {digest!r} must be 8-64 lowercase hex characters")
    alias: str | None = None
    if "@" in s:
        s, _, at = s.partition("@")
        if "@" in at or ":" in at:
            raise bad("only one '@alias' and one '@sha256:' pin are allowed, in that order")
        alias = _alias_in_ref(at, bad)
    version: int | None = None
    latest = False
    if ":" in s:
        s, _, sel = s.partition(":")
        if ":" in sel:
            raise bad("more than one ':' selector")
        if alias is not None:
            raise bad("give either ':selector' or '@alias', not both")
        m = VERSION_RE.fullmatch(sel)
        if m:
            version = int(m.group(1))
        elif sel == "latest":
            latest = True
        elif re.fullmatch(r"v[0-9]*", sel):
            raise bad(f"version {sel!r} must be v1, v2, ... (no leading zeros)")
        else:
            alias = _alias_in_ref(sel, bad)
    kind: str | None = None
    if "/" in s:
        kind, _, s = s.partition("/")
        if kind not in KINDS:
            raise bad(f"unknown kind {kind!r} (kinds: {', '.join(KINDS)})")
        if "/" in s:
            raise bad("names contain no '/'")
    if not NAME_RE.fullmatch(s):
        raise bad(f"name {s!r} must be 1-100 lowercase letters, digits, '.', '_' or '-', starting with a letter "
                  "or digit")
    return Ref(name=s, kind=kind, version=version, alias=alias, latest=latest, digest=digest)


def _alias_in_ref(text: str, bad: Callable[[str], InvalidRef]) -> str:
    try:
        return validate_alias(text)
    except InvalidRef as exc:
        raise bad(str(exc)) from None


def format_ref(kind: str, name: str, version: int, sha256: str | None = None) -> str:
    """The resolved form stored in records: ``kind/name:vN`` (plus ``@sha256:HEX`` when pinned)."""
    out = f"{kind}/{name}:v{version}"
    return f"{out}@sha256:{sha256}" if sha256 else out
