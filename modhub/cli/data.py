"""``modhub data``: make D4RL-style datasets, import D4RL/Minari/npz files, list and show datasets."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.table import Table

from modhub.cli.app import Home, Json, command, console, emit_json, group, hub

data_app = group("data", "Offline datasets: make them the D4RL way, import files, list and show them.")

_LEVELS = "random, medium, medium-replay, expert or medium-expert"


def _fmt(x: float | None, spec: str = ".1f") -> str:
    return "-" if x is None else format(x, spec)


def _score(info: Any) -> str:
    s = info.normalized_score
    return "-" if not s else f"{s['mean']:.1f}"


def _print_created(info: Any, existed: bool, as_json: bool) -> None:
    """The created-command convention: a short summary, the resolved ref as the last line (or one JSON object)."""
    if as_json:
        emit_json(info.to_json() | {"existed": existed})
        return
    if existed:
        console.print(f"identical data is already stored as {info.ref}; no new version was made")
    console.print(f"{info.ref}  {info.env_id}  {info.size} transitions, {info.episodes} episodes, "
                  f"return {_fmt(info.return_mean)} ± {_fmt(info.return_std)}, normalised score {_score(info)}",
                  markup=False)
    console.print(f"  digest {info.digest}", markup=False)
    print(info.ref)


@command(data_app, name="make")
def make(
    name: Annotated[str, typer.Argument(metavar="NAME", help=f"hopper, halfcheetah or walker2d, then -{_LEVELS} "
                                        "(e.g. hopper-medium); or antmaze-umaze, antmaze-umaze-diverse, "
                                        "antmaze-{medium,large}-{play,diverse}.")],
    size: Annotated[int | None, typer.Option("--size", min=1, help="Transitions (default 1M like D4RL; "
                                             "medium-replay: the whole buffer). A non-default size is "
                                             "stored as NAME-nSIZE.", show_default=False)] = None,
    seed: Annotated[int, typer.Option("--seed", min=0, help="Rollout seed (a non-zero seed is stored as "
                                      "NAME-seedS).")] = 0,
    alias: Annotated[str | None, typer.Option("--alias", help="Point this alias at the stored dataset.")] = None,
    as_json: Json = False,
    home: Home = None,
) -> None:
    """Roll out the shipped behaviour policy of NAME and register the dataset (with its policy and normstats).

    AntMaze data are the shipped goal-reaching ant driven by a maze planner; Adroit data cannot be
    made here (they come from human demonstrations): import D4RL's or Minari's files instead.
    """
    from modhub.hub.data import dataset_summary

    with hub(home) as h:
        v = h.make_dataset(name, size, seed, progress=sys.stdout.isatty() and not as_json, alias=alias)
    _print_created(dataset_summary(v), v.existed, as_json)


@command(data_app, name="import")
def import_cmd(
    path: Annotated[Path, typer.Argument(metavar="PATH", help="A D4RL .hdf5 file, a Minari dataset folder or an "
                                         ".npz with D4RL's keys.", show_default=False)],
    name: Annotated[str | None, typer.Option("--name", help="Artifact name (default: the file name without "
                                             "its extension).", show_default=False)] = None,
    env_id: Annotated[str | None, typer.Option("--env-id", help="Environment id (default: the file's stem, or "
                                               "Minari's env_spec id).", show_default=False)] = None,
    alias: Annotated[str | None, typer.Option("--alias", help="Point this alias at the stored dataset.")] = None,
    as_json: Json = False,
    home: Home = None,
) -> None:
    """Import a dataset file, validated completely first: a bad file registers nothing."""
    from modhub.hub.data import dataset_summary

    with hub(home) as h:
        v = h.import_dataset(path, name, env_id, alias=alias)
    _print_created(dataset_summary(v), v.existed, as_json)


@command(data_app, name="ls")
def ls_cmd(
    env: Annotated[str | None, typer.Option("--env", help="Only this environment id.")] = None,
    latest: Annotated[bool, typer.Option("--latest", help="Only the newest version of each name.")] = False,
    as_json: Json = False,
    home: Home = None,
) -> None:
    """List datasets with their size, episodes, mean return and D4RL-normalised score."""
    with hub(home) as h:
        infos = h.list_datasets(env_id=env, latest_only=latest)
    if as_json:
        emit_json([i.to_json() for i in infos])
        return
    if not infos:
        console.print("no datasets")
        return
    table = Table(box=None, pad_edge=False)
    for col in ("ref", "env", "size", "episodes", "return", "score", "digest"):
        table.add_column(col, no_wrap=True, justify="right" if col in ("size", "episodes", "return", "score")
                         else "left")
    for i in infos:
        table.add_row(i.ref, i.env_id, str(i.size), str(i.episodes), _fmt(i.return_mean), _score(i), i.digest[:12])
    console.print(table)


@command(data_app, name="show")
def show(
    ref: Annotated[str, typer.Argument(metavar="REF", help="Dataset ref (a bare name means dataset/NAME).")],
    as_json: Json = False,
    home: Home = None,
) -> None:
    """Show a dataset: size, episodes, return statistics, normalised score, digest, behaviour policy, lineage."""
    with hub(home) as h:
        info = h.dataset_info(ref)
    if as_json:
        emit_json(info.to_json())
        return
    s = info.normalized_score
    rows = [
        ("env", f"{info.env_id}  (obs {info.obs_dim}, act {info.act_dim})"),
        ("size", f"{info.size} transitions"),
        ("episodes", f"{info.episodes} (terminals {info.terminals}, timeouts {info.timeouts}"
                     + (f", incomplete tail {info.tail_length}" if info.tail_length else "") + ")"),
        ("return", f"mean {_fmt(info.return_mean)} ± {_fmt(info.return_std)}, min {_fmt(info.return_min)}, "
                   f"max {_fmt(info.return_max)}; mean length {_fmt(info.length_mean)}"),
        ("normalised score", "- (no D4RL reference scores for this env)" if not s else
         f"mean {s['mean']:.1f} (min {_fmt(s.get('min'))}, max {_fmt(s.get('max'))})"),
        ("digest", info.digest),
        ("sha256", info.sha256),
    ]
    if info.recipe:
        rows.append(("recipe", f"{info.recipe} (seed {info.seed})"))
    if info.behaviour_policy:
        bp = info.behaviour_policy
        rows.append(("behaviour", f"{bp.get('kind')} {bp.get('name', '')}".strip()))
    if info.source:
        rows.append(("source", " ".join(f"{k}={info.source[k]}" for k in ("format", "path") if k in info.source)))
    rows += [("generated_by", r) for r in info.generated_by] + [("normstats", r) for r in info.normstats]
    console.print(f"[bold]{info.ref}[/bold]")
    for key, val in rows:
        console.print(f"  {key:<17}{val}", markup=False)
