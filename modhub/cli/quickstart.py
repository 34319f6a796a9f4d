"""``modhub quickstart``: the main job (``make demo``), on a throw-away hub or ``--home``.

Parses the budgets, calls :func:`modhub.hub.quickstart.run_quickstart`, prints its steps and the
score table. The last line is the ref of the swapped composition it registered.
"""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from modhub.cli.app import Home, Json, command, console


@command()
def quickstart(
    home: Home = None,
    keep: Annotated[bool, typer.Option("--keep/--no-keep", help="Keep the temporary hub (when no --home).")] = True,
    size: Annotated[int, typer.Option("--size", min=100, help="Transitions per dataset.")] = 20_000,
    guidance_steps: Annotated[int, typer.Option("--guidance-steps", min=1, help="IQL training steps.")] = 2_000,
    diffusion_steps: Annotated[int, typer.Option("--diffusion-steps", min=1, help="DQL training steps.")] = 1_500,
    episodes: Annotated[int, typer.Option("--episodes", min=1, help="Evaluation episodes per policy.")] = 5,
    hidden: Annotated[int | None, typer.Option("--hidden", min=1, help="Network width (default: published).",
                                               show_default=False)] = None,
    seed: Annotated[int, typer.Option("--seed", help="Seed of every step.")] = 0,
    ema_window: Annotated[int, typer.Option(
        "--ema-window", min=0, help="Steps the acting EMA policy averages over; 0 keeps DQL's published schedule "
                                    "(held at its initial weights for 1000 steps).")] = 100,
    json_out: Json = False,
) -> None:
    """The GFDT story end to end: data, guidance once, GFDT vs joint DQL, a swap, a refused pair, scores."""
    from modhub.hub import Hub
    from modhub.hub.quickstart import QuickstartConfig, run_quickstart

    cfg = QuickstartConfig(dataset_size=size, guidance_steps=guidance_steps, diffusion_steps=diffusion_steps,
                           episodes=episodes, hidden=hidden, seed=seed, ema_window=ema_window or None)
    root = home if home is not None else Path(tempfile.mkdtemp(prefix="modhub-quickstart-"))
    say = (lambda _m: None) if json_out else console.print
    try:
        with Hub(home=root) as hub:
            res = run_quickstart(hub, cfg, say=say)
    finally:
        if home is None and not keep:
            shutil.rmtree(root, ignore_errors=True)
    if json_out:
        print(json.dumps({"ref": res.refs["swapped"], "refs": res.refs, "seconds": res.seconds,
                          "swap_verdict": res.swap_report.verdict.value if res.swap_report else None,
                          "foreign_verdict": res.foreign_report.verdict.value if res.foreign_report else None,
                          "scores": [s.__dict__ for s in res.scores]}))
        return
    table = Table(title=f"Hopper-v5, {cfg.episodes} episodes each (D4RL-normalised)")
    for col in ("policy", "guidance", "score", "95% CI", "return"):
        table.add_column(col)
    for s in res.scores:
        ci = f"[{s.normalized_ci95[0]:.1f}, {s.normalized_ci95[1]:.1f}]" if s.normalized_ci95 else "-"
        score = f"{s.normalized_score:.1f}" if s.normalized_score is not None else "-"
        table.add_row(s.policy, s.how, score, ci, f"{s.return_mean:.1f}")
    console.print(table)
    console.print(f"done in {res.seconds:.0f} s; hub at {root} (try: modhub ls --home {root})")
    print(res.refs["swapped"])
