"""SQLAlchemy models of the registry.

ORM rows never leave ``modhub.registry``: callers get the frozen entities of
:mod:`modhub.registry.entities`.

Extending: a later issue adds a table here (a compatibility report, an eval result) plus one
alembic revision under ``migrations/versions``. A column that holds the sha256 of a blob the
table needs is declared with ``info=PINS_BLOB``; garbage collection then never removes that
blob, with no change to gc itself.
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any, overload

from sqlalchemy import (
    JSON,
    BigInteger,
    CheckConstraint,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    MetaData,
    String,
    Text,
    UniqueConstraint,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

#: Column ``info`` marking a sha256 column whose blobs gc must keep.
PINS_BLOB: dict[str, Any] = {"pins_blob": True}

STATUS_READY = "ready"
STATUS_DELETED = "deleted"

# Deterministic constraint names, so alembic batch migrations on SQLite can refer to them.
_NAMING = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}


def utcnow() -> datetime:
    return datetime.now(UTC)


@overload
def aware(dt: datetime) -> datetime: ...
@overload
def aware(dt: None) -> None: ...
@overload
def aware(dt: datetime | None) -> datetime | None: ...
def aware(dt: datetime | None) -> datetime | None:
    """A timestamp read back from a row, in UTC: SQLite hands back the stored UTC time without its zone."""
    if dt is None:
        return None
    return dt if dt.tzinfo is not None else dt.replace(tzinfo=UTC)


class Base(DeclarativeBase):
    """Declarative base with named constraints, so Alembic migrations can refer to them by name."""

    metadata = MetaData(naming_convention=_NAMING)


class Component(Base):
    """A (kind, name) pair: the thing versions are numbered within."""

    __tablename__ = "components"
    __table_args__ = (UniqueConstraint("kind", "name", name="uq_components_kind_name"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    kind: Mapped[str] = mapped_column(String(16))
    name: Mapped[str] = mapped_column(String(100))
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class Version(Base):
    """One immutable version: blob hash plus the typed facts the composer queries."""

    __tablename__ = "versions"
    __table_args__ = (
        UniqueConstraint("component_id", "version", name="uq_versions_component_version"),
        CheckConstraint("status IN ('ready', 'deleted')", name="status"),
        CheckConstraint("version >= 1", name="version_positive"),
        Index("ix_versions_sha256", "sha256"),
        Index("ix_versions_dataset_digest", "dataset_digest"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    component_id: Mapped[int] = mapped_column(ForeignKey("components.id"))
    version: Mapped[int] = mapped_column(Integer)
    sha256: Mapped[str] = mapped_column(String(64))
    size: Mapped[int] = mapped_column(BigInteger)
    status: Mapped[str] = mapped_column(String(16), default=STATUS_READY)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    deleted_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    algo: Mapped[str | None] = mapped_column(String(64), nullable=True)
    env_id: Mapped[str | None] = mapped_column(String(200), nullable=True)
    obs_dim: Mapped[int | None] = mapped_column(Integer, nullable=True)
    act_dim: Mapped[int | None] = mapped_column(Integer, nullable=True)
    action_low: Mapped[list[float] | None] = mapped_column(JSON, nullable=True)
    action_high: Mapped[list[float] | None] = mapped_column(JSON, nullable=True)
    dataset_digest: Mapped[str | None] = mapped_column(String(64), nullable=True)
    normstats_digest: Mapped[str | None] = mapped_column(String(64), nullable=True)
    manifest_json: Mapped[str] = mapped_column(Text)
    manifest_digest: Mapped[str] = mapped_column(String(64))
    #: who wrote it: the hub server's token name (revision 0004); NULL for a local push
    created_by: Mapped[str | None] = mapped_column(String(100), nullable=True)


class Alias(Base):
    """A mutable pointer (``best``, ``paper``) from a component to one of its versions."""

    __tablename__ = "aliases"

    component_id: Mapped[int] = mapped_column(ForeignKey("components.id"), primary_key=True)
    alias: Mapped[str] = mapped_column(String(64), primary_key=True)
    version_id: Mapped[int] = mapped_column(ForeignKey("versions.id"))
    updated_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class LineageEdge(Base):
    """child --relation--> parent, in resolved form (kind, name, version, sha256).

    The parent's resolved form is stored on the edge itself, so an edge survives export to a hub
    that lacks the parent (``parent_id`` is then NULL) and always says exactly which bytes it meant.
    """

    __tablename__ = "lineage_edges"
    __table_args__ = (
        UniqueConstraint("child_id", "relation", "parent_kind", "parent_name", "parent_sha256",
                         name="uq_lineage_edges_child_relation_parent"),
        Index("ix_lineage_edges_parent_id", "parent_id"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    child_id: Mapped[int] = mapped_column(ForeignKey("versions.id"))
    relation: Mapped[str] = mapped_column(String(32))
    parent_id: Mapped[int | None] = mapped_column(ForeignKey("versions.id"), nullable=True)
    parent_kind: Mapped[str] = mapped_column(String(16))
    parent_name: Mapped[str] = mapped_column(String(100))
    parent_version: Mapped[int] = mapped_column(Integer)
    parent_sha256: Mapped[str] = mapped_column(String(64))
    attrs: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)


class AliasEvent(Base):
    """History of alias moves: who pointed ``best`` where, and when.

    Aliases are mutable, so their past is kept here rather than lost on every compare-and-swap.
    """

    __tablename__ = "alias_events"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    component_id: Mapped[int] = mapped_column(ForeignKey("components.id"))
    alias: Mapped[str] = mapped_column(String(64))
    old_version: Mapped[int | None] = mapped_column(Integer, nullable=True)
    new_version: Mapped[int | None] = mapped_column(Integer, nullable=True)
    at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    #: who moved it: the hub server's token name (revision 0004); NULL for a local move
    actor: Mapped[str | None] = mapped_column(String(100), nullable=True)


class CompatReportRow(Base):
    """A stored compatibility report, so the same question is never computed twice.

    The question: (guidance bytes, diffusion bytes, checker version, strategy requirements); the answer: the
    composer's report.

    ``requires`` is the only part of the inference settings a report depends on (which critic
    capabilities the strategy needs from this guidance, e.g. ``q_grad``); λ or the candidate count
    do not change the answer, so they are not part of the key.
    """

    __tablename__ = "compat_reports"
    __table_args__ = (
        UniqueConstraint("guidance_sha256", "diffusion_sha256", "checker_version", "requires",
                         name="uq_compat_reports_question"),
        Index("ix_compat_reports_verdict", "verdict"),
        Index("ix_compat_reports_diffusion_sha256", "diffusion_sha256"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    guidance_sha256: Mapped[str] = mapped_column(String(64), info=PINS_BLOB)
    diffusion_sha256: Mapped[str] = mapped_column(String(64), info=PINS_BLOB)
    checker_version: Mapped[str] = mapped_column(String(64))
    requires: Mapped[str] = mapped_column(String(200))
    verdict: Mapped[str] = mapped_column(String(8))
    guidance_ref: Mapped[str] = mapped_column(String(200))
    diffusion_ref: Mapped[str] = mapped_column(String(200))
    report_json: Mapped[str] = mapped_column(Text)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class EvalResultRow(Base):
    """A stored evaluation, keyed by ``eval_key``.

    The key is the digest of the resolved composition (the bytes of every part plus the inference config
    actually used), the environment record (id, kwargs, gymnasium and MuJoCo versions), the seeds, the episode
    count and the number of vector environments (a composed policy batches its noise, so that changes the
    episodes).
    """

    __tablename__ = "eval_results"
    __table_args__ = (
        UniqueConstraint("eval_key", name="uq_eval_results_eval_key"),
        Index("ix_eval_results_composition_key", "composition_key"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    eval_key: Mapped[str] = mapped_column(String(64))
    composition_key: Mapped[str] = mapped_column(String(64))
    policy_sha256: Mapped[str | None] = mapped_column(String(64), nullable=True, info=PINS_BLOB)
    diffusion_sha256: Mapped[str] = mapped_column(String(64), info=PINS_BLOB)
    guidance_sha256: Mapped[str | None] = mapped_column(String(64), nullable=True, info=PINS_BLOB)
    guidance2_sha256: Mapped[str | None] = mapped_column(String(64), nullable=True, info=PINS_BLOB)
    settings_digest: Mapped[str] = mapped_column(String(64))
    policy_ref: Mapped[str | None] = mapped_column(String(200), nullable=True)
    diffusion_ref: Mapped[str] = mapped_column(String(200))
    guidance_ref: Mapped[str | None] = mapped_column(String(200), nullable=True)
    guidance2_ref: Mapped[str | None] = mapped_column(String(200), nullable=True)
    composition_json: Mapped[str] = mapped_column(Text)
    env_id: Mapped[str] = mapped_column(String(200))
    env_version: Mapped[str | None] = mapped_column(String(16), nullable=True)
    env_digest: Mapped[str] = mapped_column(String(64))
    seed: Mapped[int] = mapped_column(BigInteger)
    seeds_json: Mapped[str] = mapped_column(Text)
    episodes: Mapped[int] = mapped_column(Integer)
    num_envs: Mapped[int] = mapped_column(Integer)
    normalized_mean: Mapped[float | None] = mapped_column(Float, nullable=True)
    normalized_std: Mapped[float | None] = mapped_column(Float, nullable=True)
    normalized_ci_low: Mapped[float | None] = mapped_column(Float, nullable=True)
    normalized_ci_high: Mapped[float | None] = mapped_column(Float, nullable=True)
    return_mean: Mapped[float] = mapped_column(Float)
    return_std: Mapped[float] = mapped_column(Float)
    returns_json: Mapped[str] = mapped_column(Text)
    result_json: Mapped[str] = mapped_column(Text)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class ApiToken(Base):
    """A hub server's access token (revision 0004).

    Only the sha256 of the secret is stored: a token is shown once, when it is made, and a leaked
    database does not leak working tokens.
    The secrets are 256 random bits, so a plain hash is enough (no slow KDF: nothing to guess).
    """

    __tablename__ = "api_tokens"
    __table_args__ = (
        UniqueConstraint("name", name="uq_api_tokens_name"),
        UniqueConstraint("secret_sha256", name="uq_api_tokens_secret_sha256"),
        CheckConstraint("scope IN ('read', 'write', 'admin')", name="scope"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(100))
    scope: Mapped[str] = mapped_column(String(16))
    secret_sha256: Mapped[str] = mapped_column(String(64))
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    revoked_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)


def pinning_columns() -> list[Any]:
    """Every column declared with ``info=PINS_BLOB`` in any table (the gc hook)."""
    return [col for table in Base.metadata.sorted_tables for col in table.columns if col.info.get("pins_blob")]
