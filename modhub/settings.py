"""Where modhub keeps things, resolved lazily from the environment.

Settings are read when asked for, never at import time, so tests (and users) can point
``MODHUB_HOME`` anywhere at any moment. Precedence: explicit argument (``--home``) >
environment variable > default.

- ``MODHUB_HOME``: hub root (blobs, SQLite database, caches); default ``~/.modhub``.
- ``MODHUB_DB_URL``: SQLAlchemy URL; default ``sqlite:///<home>/registry.db``. A
  ``postgresql://`` URL is used for teams (the blob store stays under ``MODHUB_HOME``, which
  must then be a filesystem every writer shares).
- ``MODHUB_THREADS``: torch intra-op threads for modhub's small networks; default 1 (on small
  CPUs two threads collapse 30-60x when anything else runs on the other core).
- ``MODHUB_KERNEL_CACHE``: where modhub's compiled CPU kernels (the fused Mish) are kept; default
  ``$XDG_CACHE_HOME/modhub/kernels`` (``~/.cache/modhub/kernels``). Per machine, not per hub: a
  kernel is built for the CPU it runs on.
"""

from __future__ import annotations

import os
from pathlib import Path

from pydantic import BaseModel, ConfigDict

from modhub.errors import ConfigError


class Settings(BaseModel):
    """Resolved settings for one hub."""

    model_config = ConfigDict(frozen=True)

    home: Path
    db_url: str
    threads: int

    @property
    def blob_root(self) -> Path:
        return self.home / "blobs"

    @property
    def tmp_root(self) -> Path:
        return self.home / "tmp"

    @property
    def is_sqlite(self) -> bool:
        return self.db_url.startswith("sqlite")


def default_home() -> Path:
    env = os.environ.get("MODHUB_HOME")
    return Path(env).expanduser() if env else Path.home() / ".modhub"


def get_settings(home: str | os.PathLike[str] | None = None, db_url: str | None = None) -> Settings:
    """Resolve settings now. ``home``/``db_url`` override the environment."""
    root = Path(home).expanduser() if home is not None else default_home()
    url = db_url or os.environ.get("MODHUB_DB_URL") or f"sqlite:///{(root / 'registry.db').as_posix()}"
    if url.startswith("postgres://"):
        url = "postgresql://" + url[len("postgres://") :]
    if url.startswith("postgresql://"):
        # psycopg 3 is the maintained driver; SQLAlchemy's bare postgresql:// means psycopg2.
        url = "postgresql+psycopg://" + url[len("postgresql://") :]
    raw_threads = os.environ.get("MODHUB_THREADS", "1")
    try:
        threads = int(raw_threads)
    except ValueError as exc:
        raise ConfigError(f"MODHUB_THREADS must be a positive integer, got {raw_threads!r}") from exc
    if threads < 1:
        raise ConfigError(f"MODHUB_THREADS must be a positive integer, got {threads}")
    return Settings(home=root, db_url=url, threads=threads)


def kernel_cache_dir() -> Path:
    """Where compiled CPU kernels live (``MODHUB_KERNEL_CACHE``, else the XDG cache): per machine."""
    env = os.environ.get("MODHUB_KERNEL_CACHE")
    if env:
        return Path(env).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg).expanduser() if xdg else Path.home() / ".cache") / "modhub" / "kernels"
