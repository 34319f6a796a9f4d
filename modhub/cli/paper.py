"""``modhub bench paper``: the GFDT paper's tables 3-7, section 5 and figure 2 on datasets this hub makes."""

from __future__ import annotations

import shlex
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

from modhub.cli.app import Home, Json, command, console, emit_json, invocation
from modhub.cli.bench import bench_app


@command(bench_app, name="paper")
def bench_paper(
    preset: Annotated[str, typer.Option("--preset", metavar="<small|mid|antmaze|adroit|full>", help="small: "
                                        "Hopper, two datasets, fewer steps (about an hour on 2 cores); mid: Hopper "
                                        "and Walker2d at D4RL size with the published settings, 100k steps "
                                        "(measured), a campaign of days; antmaze: antmaze-umaze and "
                                        "-umaze-diverse made here, 100k steps (provisional); adroit: Table 8, DQL "
                                        "at guidance weights 0-1 on expert Adroit files you imported (`data "
                                        "import pen-expert-v1.hdf5`, ...); full: three environments at D4RL size, "
                                        "for big machines.")] = "small",
    out: Annotated[Path, typer.Option("--out", help="Results folder (files go to OUT/paper-PRESET/).")]
    = Path("bench/results"),
    workers: Annotated[int, typer.Option("--workers", min=1, help="Sweep tasks at a time (one torch thread "
                                         "each).")] = 2,
    backend: Annotated[str, typer.Option("--backend", metavar="<local|ray>", help="Sweep backend.")] = "local",
    address: Annotated[str | None, typer.Option("--address", help="Ray cluster address (needs PostgreSQL and a "
                                                "shared MODHUB_HOME).", show_default=False)] = None,
    report_only: Annotated[bool, typer.Option("--report-only", help="Train nothing: write the tables from the cells "
                                              "finished so far (a campaign under way; Table 6's timings are left "
                                              "out).")] = False,
    as_json: Json = False,
    home: Home = None,
) -> None:
    """Train, evaluate (or resume) every cell the paper's tables need, then write them as Markdown and PNG.

    Artifacts and stored evaluations go to the hub (--home); a rerun skips every finished task.
    Each file starts with the exact command that made it.
    """
    from modhub.bench.paper import run_paper

    if preset not in ("small", "mid", "antmaze", "adroit", "full", "micro"):  # micro: hidden, the test preset
        raise typer.BadParameter(f"unknown preset {preset!r}; choose small, mid, antmaze, adroit or full",
                                 param_hint="--preset")
    cmd = invocation("bench", f"modhub bench paper --preset {preset} --out {out}")
    err = Console(stderr=True, highlight=False)
    report = run_paper(preset, out=out, home=home, workers=workers, backend=backend, address=address, command=cmd,
                       log=None if as_json else (lambda msg: err.print(f"[dim]{msg}[/dim]")), train=not report_only)
    if as_json:
        emit_json(report.to_json())
    else:
        for f in report.files:
            console.print(f"wrote {f}")
        if report.missing:
            console.print(f"incomplete: {len(report.missing)} cells have no result (rerun to resume)")
    if report.missing:
        raise typer.Exit(1)


@command(bench_app, name="budget")
def bench_budget(
    sources: Annotated[list[str], typer.Argument(help="Learning curves: diffusion refs (details.evals) or run folders "
                                                 "/ their checkpoints/metrics.json (a run still training; a "
                                                 "members run: the mean of its members).",
                                                 show_default=False)],
    threshold: Annotated[float, typer.Option("--threshold", help="Flat: gains less than this many points over the "
                                             "last third.")] = 3.0,
    out: Annotated[Path | None, typer.Option("--out", help="Also write the curves and the choice as Markdown here.",
                                             show_default=False)] = None,
    as_json: Json = False,
    home: Home = None,
) -> None:
    """Where learning curves flatten (less than +3 points over their last third): a preset's measured budget.

    Exits 1 while a curve still gains at its last point (no budget yet).
    """
    from modhub.bench.budget import budget_markdown, combined_budget, probe_budget
    from modhub.config import code_version

    curves = probe_budget(sources, home=home, threshold=threshold)
    chosen = combined_budget(curves)
    if out is not None:
        cmd = invocation("bench", "modhub bench budget " + " ".join(shlex.quote(s) for s in sources))
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(budget_markdown(curves, command=cmd, code=code_version()), encoding="utf-8")
    if as_json:
        emit_json({"budget": chosen, "curves": [c.to_json() for c in curves]})
    else:
        for c in curves:
            last = c.rows[-1]
            console.print(f"{c.name}: {len(c.rows)} points to step {last.step} (last score {last.score:.1f}); "
                          + (f"flat from step {c.budget}" if c.budget is not None else "still gaining"))
        console.print(f"budget: {chosen}" if chosen is not None else "budget: none yet (run the curves longer)")
    if chosen is None:
        raise typer.Exit(1)
