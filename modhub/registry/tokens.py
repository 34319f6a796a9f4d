"""Access tokens of a hub server (table ``api_tokens``, revision 0004).

A token is ``mh_`` plus 43 url-safe characters (256 random bits). It is shown once, when made;
the database keeps only its sha256, so reading the database does not give anyone a token.
Scopes are ordered ``read < write < admin``: a write token can read, an admin token can do
everything (manage tokens through the API too). Revoking is permanent and immediate: the next
request with that token is refused. The token's ``name`` is what the registry records as the
author of every version and alias move made with it.
"""

from __future__ import annotations

import hashlib
import re
import secrets
from datetime import datetime

from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from modhub.errors import ConfigError, NotFound
from modhub.registry.entities import _Frozen
from modhub.registry.models import ApiToken, aware, utcnow
from modhub.registry.store import Registry

SCOPES: tuple[str, ...] = ("read", "write", "admin")
TOKEN_PREFIX = "mh_"
TOKEN_NAME_RE = re.compile(r"[a-z0-9][a-z0-9._-]{0,63}")
_TOKEN_RE = re.compile(r"mh_[A-Za-z0-9_-]{43}")


class TokenInfo(_Frozen):
    """What is known about a token (never its secret)."""

    name: str
    scope: str
    created_at: datetime
    revoked_at: datetime | None = None

    @property
    def active(self) -> bool:
        return self.revoked_at is None

    def allows(self, scope: str) -> bool:
        """Whether this token's scope covers ``scope`` (read < write < admin)."""
        return SCOPES.index(self.scope) >= SCOPES.index(scope)


def check_scope(scope: str) -> str:
    if scope not in SCOPES:
        raise ConfigError(f"unknown token scope {scope!r}; expected one of {', '.join(SCOPES)}")
    return scope


def secret_digest(secret: str) -> str:
    return hashlib.sha256(secret.encode("utf-8")).hexdigest()


def _info(row: ApiToken) -> TokenInfo:
    return TokenInfo(name=row.name, scope=row.scope, created_at=aware(row.created_at), revoked_at=aware(row.revoked_at))


class TokenStore:
    """Create, list, revoke and check the tokens of one registry."""

    def __init__(self, registry: Registry) -> None:
        self.registry = registry

    def create(self, name: str, scope: str) -> tuple[TokenInfo, str]:
        """A new token: (its info, the secret, which is not stored and cannot be shown again)."""
        if not TOKEN_NAME_RE.fullmatch(name):
            raise ConfigError(f"invalid token name {name!r}: expected 1-64 characters of lowercase letters, digits, "
                              "'.', '_' or '-', starting with a letter or digit")
        check_scope(scope)
        secret = TOKEN_PREFIX + secrets.token_urlsafe(32)

        def txn(s: Session) -> TokenInfo:
            if s.scalar(select(ApiToken).where(ApiToken.name == name)) is not None:
                raise ConfigError(f"a token named {name!r} exists already (revoked tokens keep their name); "
                                  "choose another name")
            row = ApiToken(name=name, scope=scope, secret_sha256=secret_digest(secret), created_at=utcnow())
            s.add(row)
            s.flush()
            return _info(row)

        try:
            return self.registry.db.write(txn), secret
        except IntegrityError:
            raise ConfigError(f"a token named {name!r} exists already; choose another name") from None

    def list(self) -> list[TokenInfo]:
        with self.registry.db.read() as s:
            return [_info(r) for r in s.scalars(select(ApiToken).order_by(ApiToken.id))]

    def revoke(self, name: str) -> TokenInfo:
        def txn(s: Session) -> TokenInfo:
            row = s.scalar(select(ApiToken).where(ApiToken.name == name).with_for_update())
            if row is None:
                raise NotFound(f"no token named {name!r} (`modhub token ls` lists them)")
            if row.revoked_at is None:
                row.revoked_at = utcnow()
            s.flush()
            return _info(row)

        return self.registry.db.write(txn)

    def authenticate(self, secret: str) -> TokenInfo | None:
        """The active token with this secret, or None (unknown, malformed or revoked)."""
        if not _TOKEN_RE.fullmatch(secret):
            return None
        with self.registry.db.read() as s:
            row = s.scalar(select(ApiToken).where(ApiToken.secret_sha256 == secret_digest(secret)))
            if row is None or row.revoked_at is not None:
                return None
            return _info(row)


__all__ = ["SCOPES", "TokenInfo", "TokenStore", "check_scope", "secret_digest"]
