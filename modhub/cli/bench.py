"""``modhub bench``: measurements of modhub itself (``speed``); one library call per command, then rendering."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

from modhub.cli.app import Home, Json, command, console, emit_json, group, invocation
from modhub.errors import ConfigError

bench_app = group("bench", "Benchmarks: speed of every recipe, step, policy and rollout on this machine.")


@command(bench_app, name="speed")
def bench_speed(
    as_json: Json = False,
    quick: Annotated[bool, typer.Option("--quick", help="Tiny repeat counts and data, in-process: a smoke run, "
                                                        "not figures to report.")] = False,
    threads: Annotated[int, typer.Option("--threads", min=1, help="Torch intra-op threads.")] = 1,
    bf16: Annotated[bool, typer.Option("--bf16", help="Also measure every training case under CPU bf16 autocast "
                                                      "(fp32 master weights).")] = False,
    compile_nets: Annotated[bool, typer.Option("--compile", help="Also measure every training case with its "
                                               "networks torch.compile'd (inductor; needs a C++ compiler).")] = False,
    algo: Annotated[list[str] | None, typer.Option("--algo", help="Only these recipes (repeatable): dql, edp, idql, "
                                                                   "iql, td.", show_default=False)] = None,
    mode: Annotated[list[str] | None, typer.Option("--mode", help="Only these training modes (repeatable), e.g. "
                                                   "joint, gfdt, bc.", show_default=False)] = None,
    section: Annotated[list[str] | None, typer.Option("--section", help="Only these sections (repeatable): limit, "
                                                      "sampling, train, profile, members, latency, eval.",
                                                      show_default=False)] = None,
    members: Annotated[str, typer.Option("--members", metavar="S,S,...", help="Members section: stack sizes, "
                                         "1 = one single-seed run (the baseline of the ratio).")] = "1,3,8",
    member_guidance: Annotated[str, typer.Option(
        "--member-guidance", metavar="own|shared", help="Members section, GFDT: each member guided by its own frozen "
        "critic (stacked, as the paper sweep trains a cell) or all by one.")] = "own",
    isolate: Annotated[bool | None, typer.Option(
        "--isolate/--no-isolate", help="Each training case in a fresh process (default: on, off with --quick).",
        show_default=False)] = None,
    repeats: Annotated[int | None, typer.Option("--repeats", min=1, help="Timed repeats per measurement (default "
                                                "5; 2 with --quick).", show_default=False)] = None,
    target_s: Annotated[float | None, typer.Option("--target-s", min=0.0, help="Aim for each timed repeat to last "
                                                   "about this long (default 1 s).", show_default=False)] = None,
    device: Annotated[str, typer.Option("--device", help="Where networks and batches live: auto (CUDA if torch sees "
                                        "a GPU), cpu, cuda or cuda:N.")] = "cpu",
    cuda_graphs: Annotated[bool, typer.Option("--cuda-graphs", help="CUDA only: training cases with every network "
                                              "compiled with CUDA graphs.")] = False,
    latency_backend: Annotated[list[str] | None, typer.Option(
        "--latency-backend", help="Prepared-policy backends timed for the latency targets (repeatable): reference, "
        "auto, trace, eager, compile (default: reference and auto).", show_default=False)] = None,
    out: Annotated[Path | None, typer.Option("--out", help="Also write the tables as Markdown here (e.g. "
                                                          "bench/results/speed.md).", show_default=False)] = None,
    home: Home = None,
) -> None:
    """Training steps/s per algorithm and mode, memory, action latency, rollout and sampling speed, matmul limit.

    Reads and writes no hub; --home is accepted like on every command, so scripts can pass it uniformly.
    """
    del home
    from modhub.bench.speed import (
        ALGOS,
        SECTIONS,
        SpeedConfig,
        records_json,
        render_markdown,
        run_speed,
        summary_line,
        tables,
    )

    try:
        sizes = tuple(int(x) for x in members.split(",") if x.strip())
    except ValueError:
        raise ConfigError(f"--members expects comma-separated integers (e.g. --members 1,3,8), got {members!r}") \
            from None
    overrides: dict[str, object] = {"threads": threads, "bf16": bf16, "compile": compile_nets,
                                    "algos": tuple(algo or ALGOS), "sections": tuple(section or SECTIONS),
                                    "members": sizes, "member_guidance": member_guidance,
                                    "device": device, "cuda_graphs": cuda_graphs}
    if mode:
        overrides["modes"] = tuple(mode)
    if repeats is not None:
        overrides["repeats"] = repeats
    if target_s is not None:
        overrides["target_s"] = target_s
    if latency_backend:
        overrides["latency_backends"] = tuple(latency_backend)
    if isolate is not None:
        overrides["isolate"] = isolate
    cfg = SpeedConfig.quick_preset(**overrides) if quick else SpeedConfig.model_validate(overrides)
    err = Console(stderr=True, highlight=False)
    report = run_speed(cfg, log=lambda msg: err.print(f"[dim]measuring {msg}[/dim]"))
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        cmd = invocation("bench", "modhub bench speed")
        out.write_text(render_markdown(report, cmd), encoding="utf-8")
    if as_json:
        emit_json(records_json(report))
        return
    for title, header, rows in tables(report):
        table = Table(title=title, title_justify="left")
        for h in header:
            table.add_column(h, justify="left" if h in ("algo", "mode", "rule", "env", "dtype", "metric", "unit",
                                                        "shape m×k×n") else "right")
        for row in rows:
            table.add_row(*row)
        console.print(table)
    for note in report.notes:
        console.print(f"note: {note}")
    line = summary_line(report.records)
    if line:
        console.print(line)
    m = report.machine
    console.print(f"load average (1/5/15 min) {m.get('loadavg_start')} at start, {m.get('loadavg_end')} at end, "
                  f"on {m['cores']} cores")
    if out is not None:
        console.print(f"wrote {out}")
