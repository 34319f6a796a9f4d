"""Training commands: ``train-guidance``, ``train-diffusion``, ``train`` (joint) and ``recipes``.

Each training command builds one :class:`~modhub.training.request.TrainRequest` and calls
:meth:`modhub.Hub.train_request`, then prints what was stored; the last line holds the resolved
ref(s), space-separated (diffusion first, then a critic the run trained). A progress bar with the
latest losses goes to stderr when it is a terminal. Re-running an interrupted command resumes
from its last checkpoint.

Why the options are generated: the loop's options are declared once, as the fields of
:class:`~modhub.training.request.RunOptions`, and the recipe's as those of
:class:`~modhub.algos.recipes.RecipeSpec`; each field carries its flag and help text. A command
names the fields it offers and :func:`_train_command` turns them into typer options (through the
standard ``__signature__`` protocol that typer reads), so a new loop option is one field, not
one edit per command. Recipes are looked up by name in the registry when the command runs, so
``--algo`` accepts every registered recipe (``modhub recipes`` lists them) and the registry
commands still start without torch.
"""

from __future__ import annotations

import inspect
import json
import types
from collections.abc import Sequence
from enum import Enum, StrEnum
from pathlib import Path
from typing import Annotated, Any, Literal, Union, cast, get_args, get_origin

import annotated_types
import typer
from pydantic import BaseModel

from modhub.algos.recipes import RecipeSpec
from modhub.cli.app import Home, Json, command, console, emit_json, hub, human_size
from modhub.errors import ConfigError
from modhub.training.request import RunOptions, TrainRequest

DatasetRef = Annotated[str, typer.Option("--dataset", metavar="REF", help="The dataset to train on.",
                                         show_default=False)]
Name = Annotated[str | None, typer.Option("--name", help="Artifact name (default: derived from dataset, algo, mode).",
                                          show_default=False)]
Alias = Annotated[str | None, typer.Option("--alias", help="Point this alias at the stored version.")]
KeepRun = Annotated[bool, typer.Option("--keep-run", help="Keep the run folder (checkpoints) after pushing.")]
ContinueFrom = Annotated[Path | None, typer.Option(
    "--continue-from", metavar="RUN_DIR", show_default=False,
    help="A run folder kept (--keep-run) by this same command with other --steps: start from its newest "
         "checkpoint, which must be short of --steps (bit for bit the run trained to --steps in one go; "
         "refused when anything but the budget differs).")]
Progress = Annotated[bool | None, typer.Option("--progress/--no-progress", help="Progress bar (default: when stderr "
                                               "is a terminal).", show_default=False)]
GuidanceRef = Annotated[str | None, typer.Option("--guidance", metavar="REF[,REF...]", help="Pretrained guidance "
                                                 "(gfdt, unfreeze, gai). With --seeds, one ref per seed in seed "
                                                 "order guides each member by its own.", show_default=False)]
PolicyRef = Annotated[str | None, typer.Option("--policy", metavar="REF", help="td only: the diffusion policy whose "
                                               "critic to learn.", show_default=False)]
Force = Annotated[bool, typer.Option("--force", help="Train even when the guidance/dataset alignment check FAILs "
                                     "(recorded as forced).")]


def parse_sets(items: list[str] | None) -> dict[str, Any]:
    """``["a.b=1", "c=x"]`` -> ``{"a.b": 1, "c": "x"}``; values are JSON, else plain strings."""
    out: dict[str, Any] = {}
    for item in items or []:
        key, sep, raw = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"--set expects KEY=VALUE (e.g. --set actor.optim.lr=1e-3), got {item!r}")
        try:
            out[key.strip()] = json.loads(raw)
        except ValueError:
            out[key.strip()] = raw
    return out


# ---------------------------------------------------------------------------------------------- generated options
_ENUMS: dict[tuple[str, ...], type[Enum]] = {}


def _choices(values: tuple[str, ...]) -> type[Enum]:
    """One typer choice type per set of literal values (typer shows the values: ``[fp32|bf16]``)."""
    if values not in _ENUMS:
        # the functional API makes a class; mypy reads a call with a computed name as making a member
        _ENUMS[values] = cast(type[Enum], StrEnum("Choice_" + "_".join(v.replace("-", "_") for v in values),
                                                  {v.replace("-", "_"): v for v in values}))
    return _ENUMS[values]


def _strip_none(annotation: Any) -> tuple[Any, bool]:
    if get_origin(annotation) in (Union, types.UnionType):
        args = [a for a in get_args(annotation) if a is not type(None)]
        return (args[0] if len(args) == 1 else annotation), len(args) < len(get_args(annotation))
    return annotation, False


def _option(model: type[BaseModel], name: str, *, help: str | None = None, required: bool = False) -> inspect.Parameter:
    """The typer option of one model field, from the field's ``cli`` entry (flag, help, default, bounds).

    ``required``: the command needs the field though the model does not (``--mode`` of ``train-diffusion``).
    """
    info = model.model_fields[name]
    # modhub.algos.recipes.cli's dict (never pydantic's callable form of json_schema_extra)
    extra = cast(dict[str, Any], info.json_schema_extra or {})
    meta = dict(extra.get("cli") or {})
    if not meta:
        raise ConfigError(f"{model.__name__}.{name} declares no command-line option; this is a modhub bug")
    base, optional = _strip_none(info.annotation)
    kind = meta.get("cli_type")
    choice: type[Enum] | None = None
    if kind == "str":
        typ: Any = str
    elif kind == "sets":
        typ = list[str]
        optional = True
    elif get_origin(base) is Literal:
        choice = _choices(tuple(str(v) for v in get_args(base)))
        typ = choice
    else:
        typ = base
    if optional:
        typ = typ | None
    opts: dict[str, Any] = {"help": help or meta["help"], "show_default": meta["show_default"]}
    if "metavar" in meta:
        opts["metavar"] = meta["metavar"]
    for bound in info.metadata:
        if isinstance(bound, annotated_types.Ge) and typ in (int, int | None):
            opts["min"] = bound.ge
    if info.is_required() or required:
        default: Any = inspect.Parameter.empty
        typ = _strip_none(typ)[0]
    else:
        default = meta.get("cli_default", info.get_default(call_default_factory=True))
        if kind == "sets" or default == {}:
            default = None
        elif choice is not None and default is not None:
            default = choice(default)
    return inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, default=default,
                             annotation=Annotated[typ, typer.Option(meta["flag"], **opts)])


def _plain(name: str, annotation: Any, default: Any = inspect.Parameter.empty) -> inspect.Parameter:
    return inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, default=default, annotation=annotation)


def _value(model: type[BaseModel], name: str, value: Any) -> Any:
    """A command-line value as the model field takes it (choices by value, ``--set`` items as a dict)."""
    meta = (model.model_fields[name].json_schema_extra or {}).get("cli") or {}  # type: ignore[union-attr]
    if meta.get("cli_type") == "sets":  # type: ignore[union-attr]
        return parse_sets(value)
    return value.value if isinstance(value, Enum) else value


def _train_command(name: str, doc: str, *, recipe: Sequence[str], options: Sequence[str],
                   inputs: Sequence[inspect.Parameter], helps: dict[str, str] | None = None,
                   fixed: dict[str, Any] | None = None, default_name: str | None = None,
                   required: Sequence[str] = ()) -> None:
    """Register command ``name``: ``inputs`` first, then the named RecipeSpec and RunOptions fields as options.

    The command collects those fields into one :class:`TrainRequest` (plus ``fixed`` fields, e.g. the
    joint mode) and hands it to :meth:`modhub.Hub.train_request`.
    """
    helps = helps or {}
    owned = [(RecipeSpec, n) for n in recipe] + [(RunOptions, n) for n in options]
    params = [*inputs[:1], *(_option(m, n, help=helps.get(n), required=n in required) for m, n in owned), *inputs[1:],
              _plain("name", Name, None), _plain("alias", Alias, None), _plain("keep_run", KeepRun, False),
              _plain("continue_from", ContinueFrom, None), _plain("progress", Progress, None),
              _plain("as_json", Json, False), _plain("home", Home, None)]

    def run(**kw: Any) -> None:
        fields = {n: _value(m, n, kw.pop(n)) for m, n in owned}
        fields = {k: v for k, v in fields.items() if v is not None}
        refs = {k: kw.pop(k) for k in ("dataset", "guidance", "policy", "force") if k in kw}
        request = TrainRequest.of(**refs, **fields, **(fixed or {}))
        with hub(kw["home"]) as h:
            versions = h.train_request(request, name=kw["name"], alias=kw["alias"], keep_run=kw["keep_run"],
                                       progress=kw["progress"], default_name=default_name,
                                       continue_from=kw["continue_from"])
            kept = h.run_folder(request, name=kw["name"], default_name=default_name) if kw["keep_run"] else None
        _render(versions, kw["as_json"], kept)

    run.__signature__ = inspect.Signature(params)  # type: ignore[attr-defined]
    run.__doc__ = doc
    run.__name__ = run.__qualname__ = name.replace("-", "_")
    command(name=name)(run)


def _render(versions: list[Any], as_json: bool, kept: Path | None = None) -> None:
    """The stored versions, and the kept run folder (what a longer run's --continue-from takes)."""
    if as_json:
        emit_json({"ref": versions[0].ref, "refs": [v.ref for v in versions],
                   "versions": [v.to_json() for v in versions], "run_folder": str(kept) if kept else None})
        return
    if kept is not None:
        console.print(f"run folder kept: {kept}", markup=False)
    for v in versions:
        m = v.manifest
        speed = m.metrics.get("steps_per_s")
        losses = "  ".join(f"{k[6:]}={x:.4g}" for k, x in sorted(m.metrics.items())
                           if k.startswith("final/") and "loss" in k)
        state = "identical content already stored as" if v.existed else "stored"
        console.print(f"{state} {v.ref}  sha256 {v.sha256[:12]}  {human_size(v.size)}"
                      + (f"  {speed:.1f} steps/s" if speed else "") + (f"  {losses}" if losses else ""))
    print(" ".join(v.ref for v in versions))


_LOOP = ("steps", "seed", "seeds", "batch_size")
_DEVICE = ("precision", "device", "cuda_graphs")
_CURVE = ("eval_every", "eval_episodes")
_DIFFUSION = ("diffusion_steps", "eta", "warmup_steps", "hidden", "conventions", "domain", "overrides")

_train_command(
    "train-guidance", "Train a guidance module (critic) on a hub dataset and store it as guidance/NAME.",
    recipe=("algo", "backup", "hidden", "conventions", "domain", "overrides"), options=(*_LOOP, *_DEVICE),
    inputs=[_plain("dataset", DatasetRef), _plain("policy", PolicyRef, None)],
    helps={"algo": "A registered guidance recipe, e.g. an in-sample expectile critic or a TD critic of a BC "
                   "behaviour actor (or of --policy); `modhub recipes` lists them.",
           "batch_size": "Batch size (default: the recipe's published one, 256)."})
_train_command(
    "train-diffusion", "Train a diffusion policy on a hub dataset in one mode; store it (and a critic it trained) "
    "with lineage.",
    recipe=("algo", "mode", *_DIFFUSION), options=(*_LOOP, *_CURVE, *_DEVICE),
    inputs=[_plain("dataset", DatasetRef), _plain("guidance", GuidanceRef, None), _plain("force", Force, False)],
    helps={"algo": "A registered diffusion recipe (`modhub recipes` lists them)."}, required=("mode",))
_train_command(
    "train", "The published baseline: critic and diffusion trained together; both stored (the critic as "
    "NAME-critic).",
    recipe=("algo", *_DIFFUSION), options=(*_LOOP, *_CURVE, *_DEVICE), inputs=[_plain("dataset", DatasetRef)],
    helps={"algo": "A registered diffusion recipe (`modhub recipes` lists them)."}, fixed={"mode": "joint"},
    default_name="{dataset}-{algo}")


@command(name="recipes")
def list_recipes(as_json: Json = False, home: Home = None) -> None:
    """List the registered training recipes: what each writes, its modes and what a given guidance must offer."""
    from modhub.algos.recipes import recipes

    del home  # every command takes --home; this one needs no hub
    rows: list[dict[str, Any]] = [
        {"name": r.name, "writes": r.writes, "summary": r.summary,
         "modes": {m: sorted(c) if c is not None else None for m, c in r.modes.items()},
         "critic": r.critic, "guidance": r.guidance}
        for r in recipes().values()]
    if as_json:
        emit_json({"recipes": rows})
        return
    for row in rows:
        modes = ", ".join(f"{m}{'(' + '+'.join(c) + ')' if c else ''}" for m, c in row["modes"].items())
        console.print(f"{row['name']:<6} {row['writes']:<9} {row['summary']}" + (f"\n       modes: {modes}"
                                                                                 if modes else ""))


__all__ = ["parse_sets"]
