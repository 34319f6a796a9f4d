"""``modhub sweep CONFIG``: run a grid of training and evaluation cells as idempotent tasks (local pool or Ray)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

from modhub.cli.app import Home, Json, app, command, console, emit_json


@command(app, name="sweep")
def sweep(
    config: Annotated[Path, typer.Argument(metavar="CONFIG", help="Sweep config: a .toml or .json file "
                                           "(see modhub.bench.sweep).", show_default=False)],
    workers: Annotated[int, typer.Option("--workers", min=1, help="Tasks at a time (each one process, one torch "
                                         "thread; 1: in this process).")] = 1,
    backend: Annotated[str, typer.Option("--backend", help="local (process pool) or ray.",
                                         metavar="<local|ray>")] = "local",
    address: Annotated[str | None, typer.Option("--address", help="Ray cluster address (default: start a local "
                                                "Ray instance); a cluster needs PostgreSQL and a shared "
                                                "MODHUB_HOME.", show_default=False)] = None,
    table: Annotated[Path | None, typer.Option("--table", metavar="PATH", help="Also write every cell's score "
                                               "(mean ± 95 % CI over seeds, per seed) and training speed as a "
                                               "Markdown table.", show_default=False)] = None,
    as_json: Json = False,
    home: Home = None,
) -> None:
    """Run every unfinished task of a sweep (dataset -> guidance -> diffusion -> eval); a rerun resumes.

    Each task is keyed by the hash of its resolved config and recorded under $MODHUB_HOME/sweeps
    when done, so finished cells are skipped and a guidance is trained once for every cell that needs
    it. Exits 1 when a task failed (the others still ran; rerun to retry).
    """
    from modhub.bench.paper import cells_table
    from modhub.bench.sweep import load_config, plan, run_sweep
    from modhub.settings import get_settings

    cfg = load_config(config)
    err = Console(stderr=True, highlight=False)
    report = run_sweep(cfg, home=home, workers=workers, backend=backend, address=address,  # type: ignore[arg-type]
                       log=None if as_json else (lambda msg: err.print(f"[dim]{msg}[/dim]")))
    if table is not None:
        table.parent.mkdir(parents=True, exist_ok=True)
        where = f" --home {home}" if home is not None else ""
        table.write_text(f"# sweep {cfg.name}\n\nMade by `modhub sweep {config}{where} --table {table}`.\n\n"
                         + cells_table(plan(cfg), get_settings(home=home).home), encoding="utf-8")
    if as_json:
        emit_json(report.to_json())
    else:
        for label, why in report.failed.items():
            console.print(f"failed: {label}: {why}")
        console.print(report.summary())
    if not report.ok:
        raise typer.Exit(1)
