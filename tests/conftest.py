"""Shared test set-up: one torch thread, and a fresh MODHUB_HOME per test."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest

os.environ.setdefault("MODHUB_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
# the suite's pinned values were computed with ATen's Mish; tests/test_fused_mish.py switches the
# fused kernel on, built into a kernel cache of this session's own (never the user's)
os.environ.setdefault("MODHUB_FUSED_MISH", "off")
os.environ.setdefault("MODHUB_KERNEL_CACHE", tempfile.mkdtemp(prefix="modhub-test-kernels-"))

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


_WATCHED_SIGNALS = ("SIGINT", "SIGTERM")


@pytest.fixture(autouse=True)
def _signal_handlers_restored(request: pytest.FixtureRequest) -> Iterator[None]:
    """A test leaves the process's SIGINT/SIGTERM handlers as it found them (else a later test's stop logic breaks).

    Why: the thirteenth session's second-signal test failed only in the full suite: some earlier test left
    another handler installed, and the training loop's second signal went to it. This names the test that
    leaks, restores the handler so the rest of the suite is unaffected, and fails it.
    """
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    before = {name: signal.getsignal(getattr(signal, name)) for name in _WATCHED_SIGNALS}
    yield
    leaked = []
    for name, handler in before.items():
        now = signal.getsignal(getattr(signal, name))
        if now is not handler:
            leaked.append(f"{name}: {handler!r} -> {now!r}")
            signal.signal(getattr(signal, name), handler)
    if leaked:
        pytest.fail(f"{request.node.nodeid} left signal handlers changed: {'; '.join(leaked)}", pytrace=False)
