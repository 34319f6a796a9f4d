"""Alembic environment for the modhub registry.

modhub always hands alembic an open connection inside a write transaction (see
``modhub.registry.db.upgrade``), so migrations run under the same lock as any other write:
``BEGIN IMMEDIATE`` on SQLite, an advisory lock on PostgreSQL. Concurrent first starts
therefore never migrate twice.
"""

from __future__ import annotations

from alembic import context

from modhub.registry.db import VERSION_TABLE
from modhub.registry.models import Base

connection = context.config.attributes.get("connection")
if connection is None:
    raise RuntimeError("modhub migrations run through `modhub db upgrade`, which supplies the connection")

context.configure(
    connection=connection,
    target_metadata=Base.metadata,
    render_as_batch=True,  # SQLite's ALTER TABLE is limited: batch mode copies tables instead
    version_table=VERSION_TABLE,
)
with context.begin_transaction():
    context.run_migrations()
