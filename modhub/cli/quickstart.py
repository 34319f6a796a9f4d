"""``modhub quickstart``: the main job (``make demo``), on a throw-away hub or ``--home``.

Parses the budgets, calls :func:`modhub.hub.quickstart.run_quickstart`, prints its steps and the
score tables: the pretrained zoo's policies first (when the package ships a zoo), then the short
run's, each beside the dataset's own score. The last line is the ref of the short run's swapped
composition.
"""

from __future__ import annotations

import functools
import json
import shutil
import tempfile
from pathlib import Path
from typing import Annotated, Any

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
    use_zoo: Annotated[bool, typer.Option("--use-zoo/--no-zoo", help="First compose and evaluate the pretrained "
                                          "zoo's artifacts (when there is a zoo).")] = True,
    zoo_dir: Annotated[Path | None, typer.Option("--zoo", metavar="DIR", help="A zoo folder (default: the one "
                                                 "shipped in the package).", show_default=False)] = None,
    zoo_make_data: Annotated[bool, typer.Option("--zoo-make-data", help="Remake the zoo's training data if this "
                                                "hub lacks them (minutes for D4RL-size data; the policies do not "
                                                "need them, and the data's score is then measured here, not the "
                                                "zoo's record).")] = False,
    short_run: Annotated[bool, typer.Option("--short-run/--no-short-run", help="Then train everything here on "
                                            "the budgets above and evaluate it.")] = True,
    json_out: Json = False,
) -> None:
    """The GFDT story end to end: data, guidance once, GFDT vs joint DQL, a swap, a refused pair, scores."""
    from modhub.hub import Hub
    from modhub.hub.quickstart import QuickstartConfig, run_quickstart

    cfg = QuickstartConfig(dataset_size=size, guidance_steps=guidance_steps, diffusion_steps=diffusion_steps,
                           episodes=episodes, hidden=hidden, seed=seed, ema_window=ema_window or None,
                           zoo=use_zoo, zoo_dir=str(zoo_dir) if zoo_dir is not None else None,
                           zoo_make_data=zoo_make_data, short_run=short_run)
    root = home if home is not None else Path(tempfile.mkdtemp(prefix="modhub-quickstart-"))
    say = (lambda _m: None) if json_out else functools.partial(console.print, markup=False, soft_wrap=True)
    try:
        with Hub(home=root) as hub:
            res = run_quickstart(hub, cfg, say=say)
    finally:
        if home is None and not keep:
            shutil.rmtree(root, ignore_errors=True)
    if json_out:
        print(json.dumps({"ref": _last_ref(res), "refs": res.refs, "seconds": res.seconds,
                          "swap_verdict": res.swap_report.verdict.value if res.swap_report else None,
                          "foreign_verdict": res.foreign_report.verdict.value if res.foreign_report else None,
                          "scores": [s.__dict__ for s in res.scores], "dataset_score": res.dataset_score,
                          "zoo": res.zoo.to_json() if res.zoo else None, "zoo_note": res.zoo_note}))
        return
    if res.zoo is not None:
        z = res.zoo
        table = Table(title=f"Pretrained zoo on {z.dataset.name}: {z.dataset.env_id}, {cfg.episodes} episodes each "
                            "now (D4RL-normalised), beside the zoo's recorded score and the data's own")
        for col in ("policy", "guidance", "score", "95% CI", "vs data", "zoo record", "return"):
            table.add_column(col)
        for r in z.rows:
            table.add_row(r.policy, r.how, _num(r.normalized_score), _ci(r.normalized_ci95),
                          _delta(r.normalized_score, z.dataset_score), r.recorded.text() if r.recorded else "-",
                          f"{r.return_mean:.1f}")
        here = "the behaviour data itself" + ("" if z.dataset_ref else " (the zoo's record, not remade here)")
        table.add_row(f"dataset {z.dataset.name}", here, _num(z.dataset_score), "-", "-",
                      _num(z.dataset.normalized_score), "-")
        console.print(table)
        for note in z.notes:
            console.print(f"note: {note}", markup=False)
    if not cfg.short_run:
        console.print(f"done in {res.seconds:.0f} s; hub at {root} (try: modhub ls --home {root})", markup=False)
        if _last_ref(res):
            print(_last_ref(res))
        return
    table = Table(title=f"Short run ({cfg.diffusion_steps} diffusion steps, not converged): Hopper-v5, "
                        f"{cfg.episodes} episodes each (D4RL-normalised)")
    for col in ("policy", "guidance", "score", "95% CI", "vs data", "return"):
        table.add_column(col)
    for s in res.scores:
        table.add_row(s.policy, s.how, _num(s.normalized_score), _ci(s.normalized_ci95),
                      _delta(s.normalized_score, res.dataset_score), f"{s.return_mean:.1f}")
    table.add_row(f"dataset {res.refs['medium'].split('/', 1)[-1]}", "the behaviour data itself",
                  _num(res.dataset_score), "-", "-", "-")
    console.print(table)
    console.print(f"done in {res.seconds:.0f} s; hub at {root} (try: modhub ls --home {root})")
    print(_last_ref(res))


def _num(x: float | None) -> str:
    return "-" if x is None else f"{x:.1f}"


def _ci(ci: Any) -> str:
    return f"[{ci[0]:.1f}, {ci[1]:.1f}]" if ci else "-"


def _delta(x: float | None, data: float | None) -> str:
    """A policy's score minus the data's own (positive: better than replaying the dataset)."""
    return "-" if x is None or data is None else f"{x - data:+.1f}"


def _last_ref(res: Any) -> str | None:
    """The ref the command prints last: the short run's swapped composition, else the zoo's."""
    return res.refs.get("swapped") or (res.zoo.refs.get("swapped") if res.zoo else None)
