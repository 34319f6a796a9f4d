"""Engines, write transactions and schema versioning: one code path for SQLite and PostgreSQL.

SQLite: WAL (persistent in the file), ``busy_timeout``, and ``BEGIN IMMEDIATE`` for every write
transaction. A deferred transaction that reads then writes cannot be upgraded under
contention (SQLITE_BUSY, which the busy handler does not retry), so writers take the lock
before their first read. pysqlite's own transaction handling is switched off so that we emit
the BEGIN ourselves (SQLAlchemy's documented recipe).

PostgreSQL: the same SQL; version allocation takes a row lock on the component
(``SELECT ... FOR UPDATE``, which SQLite ignores), migrations take an advisory lock.

Both: short transactions, and any failed attempt is rolled back before it is retried.
"""

from __future__ import annotations

import functools
import os
import random
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar

from sqlalchemy import create_engine, event, inspect, text
from sqlalchemy.engine import Connection, Engine, make_url
from sqlalchemy.exc import DBAPIError, IntegrityError, OperationalError
from sqlalchemy.orm import Session

from modhub.errors import RegistryUnavailable, SchemaOutdated

T = TypeVar("T")

VERSION_TABLE = "modhub_alembic_version"
#: The newest migration's revision, so that opening an up-to-date hub (every command) reads one
#: row and imports no Alembic; ``tests/test_registry.py`` checks it equals Alembic's head.
SCHEMA_HEAD = "0004"
MIGRATIONS_DIR = Path(__file__).resolve().parent / "migrations"
_PG_MIGRATION_LOCK = 0x6D6F646875620001  # "modhub" + 1: advisory lock key for schema upgrades
_RETRIES = 12


#: filesystems on which SQLite's locking (and WAL's shared memory) is unreliable or absent:
#: SQLite's own FAQ and "How To Corrupt An SQLite Database File", section 2.1
NETWORK_FILESYSTEMS = frozenset({
    "nfs", "nfs4", "cifs", "smb3", "smbfs", "fuse.sshfs", "9p", "ceph", "fuse.ceph", "glusterfs",
    "fuse.glusterfs", "lustre", "gpfs", "beegfs", "afs", "fuse.s3fs", "fuse.gcsfuse", "fuse.rclone", "davfs",
})
ALLOW_NETWORK_SQLITE_ENV = "MODHUB_ALLOW_NETWORK_SQLITE"


def filesystem_type(path: str | Path, mounts: str | None = None) -> str | None:
    """The type of the filesystem holding ``path`` (longest mount-point prefix in ``/proc/mounts``).

    None where that cannot be known (no ``/proc/mounts``: macOS, Windows). ``mounts`` is the
    file's text, for tests.
    """
    if mounts is None:
        try:
            mounts = Path("/proc/mounts").read_text(encoding="utf-8", errors="replace")
        except OSError:
            return None
    target = Path(os.path.realpath(path))  # symlinks resolved; a database not made yet is fine
    best, kind = -1, None
    for line in mounts.splitlines():
        fields = line.split()
        if len(fields) < 3:
            continue
        point = fields[1].replace("\\040", " ")  # /proc/mounts escapes spaces
        if (target == Path(point) or Path(point) in target.parents) and len(point) > best:
            best, kind = len(point), fields[2]
    return kind


def _refuse_network_sqlite(database: str) -> None:
    kind = filesystem_type(database)
    if kind in NETWORK_FILESYSTEMS and os.environ.get(ALLOW_NETWORK_SQLITE_ENV) != "1":
        raise RegistryUnavailable(
            f"the SQLite registry {database} is on a {kind} filesystem, where SQLite's file locks do not "
            "hold and WAL needs shared memory the machines do not share: concurrent writers would corrupt "
            "it. Put MODHUB_HOME on a local disk, or use PostgreSQL (MODHUB_DB_URL=postgresql://...) "
            f"with the blob store on the shared filesystem; {ALLOW_NETWORK_SQLITE_ENV}=1 overrides this "
            "for a single writer")


def make_engine(url: str) -> Engine:
    """An engine with modhub's connection policy (see the module docstring)."""
    u = make_url(url)
    if u.get_backend_name() == "sqlite":
        if u.database and u.database != ":memory:":
            Path(u.database).parent.mkdir(parents=True, exist_ok=True)
            _refuse_network_sqlite(u.database)
        engine = create_engine(url, connect_args={"timeout": 30})

        @event.listens_for(engine, "connect")
        def _on_connect(dbapi_conn: Any, _rec: Any) -> None:
            dbapi_conn.isolation_level = None  # we emit BEGIN ourselves
            cur = dbapi_conn.cursor()
            cur.execute("PRAGMA busy_timeout=30000")
            cur.execute("PRAGMA foreign_keys=ON")
            cur.execute("PRAGMA journal_mode=WAL")
            cur.execute("PRAGMA synchronous=NORMAL")
            cur.close()

        @event.listens_for(engine, "begin")
        def _on_begin(conn: Connection) -> None:
            write = conn.get_execution_options().get("modhub_write", False)
            conn.exec_driver_sql("BEGIN IMMEDIATE" if write else "BEGIN")

        return engine
    if u.get_backend_name() == "postgresql":
        return create_engine(url, pool_pre_ping=True)
    raise RegistryUnavailable(f"unsupported database URL {u.render_as_string(hide_password=True)!r}: "
                              "modhub supports sqlite:/// and postgresql:// URLs")


def _retryable(exc: BaseException) -> bool:
    """Lock contention and the version-allocation UNIQUE backstop are retried; nothing else is."""
    if isinstance(exc, IntegrityError):
        msg = str(exc.orig).lower()
        return "unique" in msg or "duplicate key" in msg
    if isinstance(exc, OperationalError):
        msg = str(exc.orig).lower()
        if "locked" in msg or "busy" in msg:
            return True
    if isinstance(exc, DBAPIError):
        code = getattr(exc.orig, "sqlstate", None)
        return code in ("40001", "40P01")  # serialization failure, deadlock detected
    return False


def _unavailable(exc: DBAPIError, url: str) -> RegistryUnavailable:
    shown = make_url(url).render_as_string(hide_password=True)
    first = str(exc.orig).strip().splitlines()[0] if exc.orig is not None else str(exc)
    return RegistryUnavailable(f"registry database {shown} is unavailable: {first}")


class Database:
    """An engine plus the two transaction kinds modhub uses: reads and retried writes."""

    def __init__(self, url: str) -> None:
        self.url = url
        self.engine = make_engine(url)
        self._writer = self.engine.execution_options(modhub_write=True)
        self.is_sqlite = self.engine.dialect.name == "sqlite"

    def dispose(self) -> None:
        self.engine.dispose()

    @contextmanager
    def read(self) -> Iterator[Session]:
        """A short read-only session (its transaction ends when the block does)."""
        try:
            with Session(self.engine, expire_on_commit=False) as s, s.begin():
                yield s
        except OperationalError as exc:
            raise _unavailable(exc, self.url) from None

    def write(self, fn: Callable[[Session], T]) -> T:
        """Run ``fn`` in a write transaction, retried with jittered backoff on contention.

        ``fn`` must be safe to re-run: each attempt gets a fresh session, and a failed attempt is
        rolled back (by leaving the ``begin()`` block) before the next one starts.
        """
        delay = 0.02
        for attempt in range(_RETRIES):
            try:
                with Session(self._writer, expire_on_commit=False) as s, s.begin():
                    return fn(s)
            except DBAPIError as exc:
                if attempt == _RETRIES - 1 or not _retryable(exc):
                    if isinstance(exc, OperationalError):
                        raise _unavailable(exc, self.url) from None
                    raise
                time.sleep(delay * (1 + random.random()))
                delay = min(delay * 2, 1.0)
        raise AssertionError("unreachable")  # pragma: no cover

    # ------------------------------------------------------------------ schema

    def current_revision(self) -> str | None:
        """The schema revision recorded in the version table (``None``: no modhub schema yet).

        Read with one query, as Alembic's ``MigrationContext.get_current_revision`` reads it, so
        opening a hub does not import Alembic (a tenth of a registry command's start-up).
        """
        try:
            with self.engine.connect() as conn:
                if not inspect(conn).has_table(VERSION_TABLE):
                    return None
                rows = list(conn.execute(text(f"SELECT version_num FROM {VERSION_TABLE}")).scalars())
        except OperationalError as exc:
            raise _unavailable(exc, self.url) from None
        if len(rows) > 1:
            raise SchemaOutdated(f"database {self._shown()} records several schema heads {sorted(rows)}; modhub's "
                                 "migrations are linear, so it was not migrated by modhub")
        return str(rows[0]) if rows else None

    def check_schema(self) -> None:
        """Refuse an out-of-date or unknown schema; create the schema in a brand-new database."""
        current = self.current_revision()
        if current == SCHEMA_HEAD:
            return
        head = head_revision()
        if current == head:
            return
        if current is None:
            if self._has_foreign_tables():
                raise SchemaOutdated(f"database {self._shown()} has registry tables but no modhub schema revision; "
                                     "it was not made by modhub (or its version table was lost)")
            self.upgrade()
            return
        if current in known_revisions():
            raise SchemaOutdated(f"database {self._shown()} has schema revision {current}, this modhub needs {head}: "
                                 "run `modhub db upgrade` (back the database up first)")
        raise SchemaOutdated(f"database {self._shown()} has schema revision {current!r}, unknown to this modhub "
                             f"(whose newest is {head}); it was probably upgraded by a newer modhub: upgrade modhub")

    def _has_foreign_tables(self) -> bool:
        with self.engine.connect() as conn:
            names = set(inspect(conn).get_table_names())
        return bool(names & {"components", "versions", "aliases", "lineage_edges"})

    def _shown(self) -> str:
        return make_url(self.url).render_as_string(hide_password=True)

    def upgrade(self, target: str = "head") -> tuple[str | None, str | None]:
        """Migrate to ``target`` in one transaction under the write lock: (from, to) revisions."""
        from alembic import command
        from alembic.config import Config
        from alembic.runtime.migration import MigrationContext

        try:
            with self._writer.begin() as conn:
                if not self.is_sqlite:
                    conn.execute(text("SELECT pg_advisory_xact_lock(:k)"), {"k": _PG_MIGRATION_LOCK})
                ctx = MigrationContext.configure(conn, opts={"version_table": VERSION_TABLE})
                before = ctx.get_current_revision()
                cfg = Config()
                cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
                cfg.attributes["connection"] = conn
                command.upgrade(cfg, target)
                after = MigrationContext.configure(conn, opts={"version_table": VERSION_TABLE}).get_current_revision()
        except OperationalError as exc:
            raise _unavailable(exc, self.url) from None
        return before, after

    def wal_checkpoint(self) -> None:
        if self.is_sqlite:
            with self.engine.connect() as conn:
                conn.exec_driver_sql("PRAGMA wal_checkpoint(TRUNCATE)")


@functools.cache
def _script() -> Any:
    from alembic.script import ScriptDirectory

    return ScriptDirectory(str(MIGRATIONS_DIR))


def head_revision() -> str:
    head = _script().get_current_head()
    assert head is not None
    return str(head)


def known_revisions() -> set[str]:
    return {rev.revision for rev in _script().walk_revisions()}
