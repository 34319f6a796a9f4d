"""A real hub server on loopback for the server tests.

uvicorn on a free port, in a thread of the test process (``served``) or as a ``modhub serve``
subprocess (``serve_process``, for kill tests and client processes).
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import uvicorn

from modhub.hub import Hub
from modhub.server.api import ServeConfig, create_app

REPO = Path(__file__).resolve().parent.parent


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextmanager
def served(hub: Hub, config: ServeConfig | None = None) -> Iterator[str]:
    """Serve ``hub`` on 127.0.0.1 in a thread; yields its URL; stops it afterwards."""
    port = free_port()
    server = uvicorn.Server(uvicorn.Config(create_app(hub, config or ServeConfig()), host="127.0.0.1", port=port,
                                           log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:
        if time.monotonic() > deadline or not thread.is_alive():
            raise RuntimeError("the test server did not start")
        time.sleep(0.02)
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(timeout=30)


def cli_env(home: Path, db_url: str | None = None, **extra: str) -> dict[str, str]:
    env = dict(os.environ, MODHUB_HOME=str(home), MODHUB_THREADS="1", OMP_NUM_THREADS="1",
               PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    for key in ("MODHUB_DB_URL", "MODHUB_URL", "MODHUB_TOKEN"):
        env.pop(key, None)
    if db_url:
        env["MODHUB_DB_URL"] = db_url
    env.update(extra)
    return env


@contextmanager
def serve_process(home: Path, db_url: str | None = None, *args: str) -> Iterator[tuple[str, subprocess.Popen[str]]]:
    """``modhub serve`` in its own process (this checkout's modhub); yields (URL, process)."""
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-c", "from modhub.cli import main; main()", "serve", "--port",
                             str(port), *args], env=cli_env(home, db_url), cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 60
    while True:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=1):
                break
        except OSError:
            if proc.poll() is not None or time.monotonic() > deadline:
                _out, err = proc.communicate(timeout=10)
                raise RuntimeError(f"modhub serve did not start: {err}") from None
            time.sleep(0.05)
    try:
        yield url, proc
    finally:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        for stream in (proc.stdout, proc.stderr):
            if stream is not None:
                stream.close()
