"""Shared test set-up: one torch thread, and a fresh MODHUB_HOME per test."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest

os.environ.setdefault("MODHUB_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
# the fused Mish compiles for seconds per process; tests/test_fused_mish.py switches it on
os.environ.setdefault("MODHUB_FUSED_MISH", "off")

# session fixtures shared across modules must be defined here to be built once
from zoofixtures import tiny_zoo  # noqa: F401


@pytest.fixture(autouse=True)
def _isolated_home(tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    """Every test gets its own hub home; nothing touches ~/.modhub."""
    home = tmp_path_factory.mktemp("modhub-home")
    monkeypatch.setenv("MODHUB_HOME", str(home))
    if "MODHUB_DB_URL" in os.environ and not os.environ.get("MODHUB_TEST_KEEP_DB_URL"):
        monkeypatch.delenv("MODHUB_DB_URL")
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:
        pass
    yield home
