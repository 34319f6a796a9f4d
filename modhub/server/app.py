"""Starting the server: one process, or ``--workers N`` processes.

One process runs the app built here; with ``--workers N`` each process builds it from the
environment (uvicorn's factory mode; PostgreSQL is the database for that).
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict
from typing import Any

from modhub.errors import MissingDependency
from modhub.hub import Hub
from modhub.server.api import ServeConfig, create_app
from modhub.settings import Settings

CONFIG_ENV = "MODHUB_SERVE_CONFIG"


def from_env() -> Any:
    """The app of one worker process, built from the environment.

    Hub and config come from ``MODHUB_HOME``/``MODHUB_DB_URL`` and ``MODHUB_SERVE_CONFIG`` (set
    by :func:`run`).
    """
    config = ServeConfig(**json.loads(os.environ[CONFIG_ENV]))
    return create_app(Hub(), config)


def run(settings: Settings, *, host: str, port: int, workers: int = 1, **config: Any) -> None:
    """Serve ``settings``' hub until interrupted."""
    try:
        import uvicorn
    except ImportError as exc:
        raise MissingDependency(f"modhub serve needs uvicorn and starlette ({exc}): pip install 'modhub[server]'") \
            from None
    cfg = ServeConfig(**config)
    mode = "no auth (loopback only)" if not cfg.auth else ("tokens; anonymous reads" if cfg.anonymous_read
                                                            else "tokens")
    print(f"modhub serve: http://{host}:{port}  hub {settings.home}  auth: {mode}  max upload {cfg.max_upload} bytes",
          flush=True)
    common: dict[str, Any] = {"host": host, "port": port, "log_level": "warning", "timeout_keep_alive": 30}
    if workers == 1:
        hub = Hub(home=settings.home, db_url=settings.db_url)
        uvicorn.run(create_app(hub, cfg), **common)
        return
    os.environ.update({"MODHUB_HOME": str(settings.home), "MODHUB_DB_URL": settings.db_url,
                       CONFIG_ENV: json.dumps(asdict(cfg))})
    uvicorn.run("modhub.server.app:from_env", factory=True, workers=workers, **common)
