"""Hub fixtures shared by the registry and CLI tests.

Every case runs on SQLite, and on PostgreSQL too when ``MODHUB_TEST_PG_URL`` is set (one fresh database per
test module, emptied between tests, dropped at the end).
"""

from __future__ import annotations

import os
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from sqlalchemy import create_engine, inspect, text
from sqlalchemy.engine import make_url

from modhub.artifacts import Manifest
from modhub.hub import Hub
from modhub.settings import get_settings

PG_ENV = "MODHUB_TEST_PG_URL"


@pytest.fixture(scope="module")
def pg_db_url() -> Iterator[str]:
    base = os.environ.get(PG_ENV)
    if not base:
        pytest.skip(f"{PG_ENV} is not set (make test starts a PostgreSQL server)")
    admin_url = get_settings(db_url=base).db_url
    name = f"modhub_test_{uuid.uuid4().hex[:12]}"
    admin = create_engine(admin_url, isolation_level="AUTOCOMMIT")
    with admin.connect() as c:
        c.execute(text(f'CREATE DATABASE "{name}"'))
    url = make_url(admin_url).set(database=name).render_as_string(hide_password=False)
    yield url
    with admin.connect() as c:
        c.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
    admin.dispose()


def _empty_pg(url: str) -> None:
    eng = create_engine(url)
    with eng.begin() as c:
        names = [n for n in inspect(c).get_table_names()]
        if names:
            c.execute(text("DROP TABLE " + ", ".join(f'"{n}"' for n in names) + " CASCADE"))
    eng.dispose()


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def db_url(request: pytest.FixtureRequest) -> str | None:
    """None for the default SQLite database under MODHUB_HOME, else an emptied PostgreSQL database."""
    if request.param == "sqlite":
        return None
    url: str = request.getfixturevalue("pg_db_url")
    _empty_pg(url)
    return url


@pytest.fixture
def hub(db_url: str | None, _isolated_home: Path) -> Iterator[Hub]:
    h = Hub(home=_isolated_home, db_url=db_url)
    yield h
    h.close()


def toy(kind: str = "guidance", seed: int = 0, n: int = 4, **manifest: Any) -> tuple[dict[str, np.ndarray], Manifest]:
    """Small deterministic tensors and a manifest: distinct seeds give distinct content."""
    rng = np.random.default_rng(seed)
    tensors = {"w": rng.standard_normal((n, 3)).astype(np.float32), "b": np.arange(n, dtype=np.int64)}
    fields: dict[str, Any] = {"kind": kind}
    if kind == "guidance":
        fields.update(algo="iql", env_id="Hopper-v5", obs_dim=11, act_dim=3)
    fields.update(manifest)
    return tensors, Manifest(**fields)
