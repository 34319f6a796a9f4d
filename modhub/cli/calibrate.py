"""``modhub bench calibrate``: measure the composer's distribution metrics on real dataset pairs."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from modhub.cli.app import Home, Json, command, console, emit_json, invocation
from modhub.cli.bench import bench_app


@command(bench_app, name="calibrate")
def bench_calibrate(
    names: Annotated[list[str] | None, typer.Argument(help="Datasets to pair (default: the five hopper levels).",
                                                      show_default=False)] = None,
    size: Annotated[int, typer.Option("--size", min=100, help="Transitions per dataset.")] = 20_000,
    out: Annotated[Path, typer.Option("--out", help="Markdown table (a .json twin is written beside it).")] = Path(
        "bench/results/calibration.md"),
    as_json: Json = False,
    home: Home = None,
) -> None:
    """Coverage, MMD and Fréchet distance of every ordered pair of D4RL-style datasets, with the verdicts.

    Makes the datasets by rollout of the shipped behaviour policies (skipping levels not shipped yet);
    reads and writes no hub (--home is accepted like on every command).
    """
    del home
    from modhub.behaviour.collect import LEVELS
    from modhub.bench.calibrate import calibrate, write_calibration

    chosen = names or [f"hopper-{level}" for level in LEVELS]
    cal = calibrate(chosen, size=size, progress=lambda msg: console.print(f"[dim]{msg}[/dim]"))
    path = write_calibration(cal, out, invocation("bench", "modhub bench calibrate"))
    if as_json:
        emit_json(cal.model_dump(mode="json"))
        return
    for p in cal.pairs:
        console.print(f"{p.guidance_data:>28} -> {p.diffusion_data:<28} coverage {p.coverage:.3f}  "
                      f"mmd {p.mmd:.4f}  fd/dim {p.frechet_per_dim:.3f}  {p.verdict}")
    print(path)
