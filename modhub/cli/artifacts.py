"""Commands on artifact versions: push, pull, ls, show, rm, lineage."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer
from rich.table import Table
from rich.tree import Tree

from modhub.cli.app import Home, Json, command, console, emit_json, hub, human_size


def _lineage_specs(**by_relation: list[str] | None) -> list[tuple[str, str]]:
    return [(rel, ref) for rel, refs in by_relation.items() for ref in (refs or [])]


# the lineage options, spelt out: mypy takes an alias only when it is written as a type
TrainedOn = Annotated[list[str] | None, typer.Option(
    "--trained-on", metavar="REF", help="Lineage: the dataset REF it was trained on (repeatable).")]
GuidedBy = Annotated[list[str] | None, typer.Option(
    "--guided-by", metavar="REF", help="Lineage: the guidance REF that steered its training (repeatable).")]
InitFrom = Annotated[list[str] | None, typer.Option(
    "--init-from", metavar="REF", help="Lineage: the REF it was initialised from.")]
ComposedOf = Annotated[list[str] | None, typer.Option(
    "--composed-of", metavar="REF", help="Lineage: a component REF of this composition (repeatable).")]
NormalizedWith = Annotated[list[str] | None, typer.Option(
    "--normalized-with", metavar="REF", help="Lineage: the normstats REF it was normalised with.")]
Kind = Annotated[str, typer.Argument(metavar="KIND", help="dataset, guidance, diffusion, policy or normstats.")]
Name = Annotated[str, typer.Argument(metavar="NAME", help="Artifact name (lowercase letters, digits, '.', '_', '-').")]


@command()
def push(
    kind: Kind,
    name: Name,
    file: Annotated[Path, typer.Argument(metavar="FILE", help="A safetensors file.", show_default=False)],
    manifest: Annotated[Path | None, typer.Option("--manifest", help="Manifest JSON (needed when FILE has none; "
                                                  "replaces the file's own otherwise).")] = None,
    alias: Annotated[str | None, typer.Option("--alias", help="Point this alias at the stored version.")] = None,
    trained_on: TrainedOn = None,
    guided_by: GuidedBy = None,
    init_from: InitFrom = None,
    composed_of: ComposedOf = None,
    normalized_with: NormalizedWith = None,
    as_json: Json = False,
    home: Home = None,
) -> None:
    """Store FILE as the next version of KIND/NAME (identical content returns the existing version)."""
    from modhub.artifacts import load_manifest

    m = load_manifest(manifest) if manifest is not None else None
    lineage = _lineage_specs(trained_on=trained_on, guided_by=guided_by, init_from=init_from,
                             composed_of=composed_of, normalized_with=normalized_with)
    with hub(home) as h:
        v = h.push(kind, name, file, manifest=m, lineage=lineage, alias=alias)
    if as_json:
        emit_json(v.to_json())
        return
    if v.existed:
        console.print(f"identical content is already stored as {v.ref}; no new version was made")
    else:
        console.print(f"stored {v.ref}  sha256 {v.sha256[:12]}  {human_size(v.size)}")
    if alias:
        console.print(f"alias {alias} -> {v.ref}")
    print(v.ref)


@command()
def pull(
    ref: Annotated[str, typer.Argument(metavar="REF", help="Artifact ref, e.g. guidance/hopper-iql@best.")],
    out: Annotated[Path | None, typer.Option("--out", help="File or folder to write (default: ./NAME-vN.safetensors).",
                                             show_default=False)] = None,
    home: Home = None,
) -> None:
    """Copy a version's safetensors file out of the hub (its sha256 is verified on the way)."""
    with hub(home) as h:
        path = h.pull(ref, out)
    print(path)


def _version_row(v: Any) -> list[str]:
    m = v.manifest
    facts = " ".join(x for x in (m.algo or "", m.env_id or "",
                                 f"obs={m.obs_dim}" if m.obs_dim else "", f"act={m.act_dim}" if m.act_dim else "") if x)
    return [v.ref, ",".join(v.aliases), v.sha256[:12], human_size(v.size), f"{v.created_at:%Y-%m-%d %H:%M}",
            facts + (" [deleted]" if v.status != "ready" else "")]


@command(name="ls")
def ls_cmd(
    kind: Annotated[str | None, typer.Argument(metavar="[KIND]", help="Only this kind.", show_default=False)] = None,
    name: Annotated[str | None, typer.Option("--name", help="Only this name.")] = None,
    algo: Annotated[str | None, typer.Option("--algo", help="Only this algorithm (iql, dql, ...).")] = None,
    env: Annotated[str | None, typer.Option("--env", help="Only this environment id.")] = None,
    obs_dim: Annotated[int | None, typer.Option("--obs-dim", help="Only this observation size.")] = None,
    act_dim: Annotated[int | None, typer.Option("--act-dim", help="Only this action size.")] = None,
    dataset: Annotated[str | None, typer.Option("--dataset", help="Only this dataset digest (prefix).")] = None,
    normstats: Annotated[str | None, typer.Option("--normstats", help="Only this normstats digest (prefix).")] = None,
    include_deleted: Annotated[bool, typer.Option("--all", help="Include deleted versions.")] = False,
    latest: Annotated[bool, typer.Option("--latest", help="Only the newest version of each name.")] = False,
    as_json: Json = False,
    home: Home = None,
) -> None:
    """List versions, filtered by the typed facts the composer uses."""
    with hub(home) as h:
        versions = h.ls(kind, name=name, algo=algo, env_id=env, obs_dim=obs_dim, act_dim=act_dim,
                        dataset_digest=dataset, normstats_digest=normstats, include_deleted=include_deleted,
                        latest_only=latest)
    if as_json:
        emit_json([v.to_json() for v in versions])
        return
    if not versions:
        console.print("no artifacts match")
        return
    table = Table(box=None, pad_edge=False)
    for col in ("ref", "aliases", "sha256", "size", "created (UTC)", "facts"):
        table.add_column(col, no_wrap=col != "facts")
    for v in versions:
        table.add_row(*_version_row(v))
    console.print(table)


@command()
def show(
    ref: Annotated[str, typer.Argument(metavar="REF", help="Artifact ref (deleted versions are shown too).")],
    as_json: Json = False,
    home: Home = None,
) -> None:
    """Show one version: hashes, manifest, aliases, direct lineage and alias history."""
    with hub(home) as h:
        d = h.show(ref)
    if as_json:
        emit_json(d.to_json())
        return
    v = d.version
    console.print(f"[bold]{v.ref}[/bold]" + (f"  ({v.status})" if v.status != "ready" else ""))
    console.print(f"  sha256           {v.sha256}")
    console.print(f"  size             {human_size(v.size)}")
    console.print(f"  created          {v.created_at:%Y-%m-%d %H:%M:%S} UTC")
    console.print(f"  aliases          {', '.join(v.aliases) or '-'}")
    if v.created_by:
        console.print(f"  created by       {v.created_by}", markup=False)
    m = v.manifest.model_dump(mode="json", exclude_defaults=True)
    for key, val in m.items():
        console.print(f"  {key:<17}{val}", markup=False)
    for e in d.parents:
        console.print(f"  {e.relation} <- {e.parent_ref}" + ("" if e.parent_in_hub else "  (not in this hub)"))
    for e in d.children:
        console.print(f"  {e.relation} -> {e.child_ref}")
    for a in d.alias_history:
        old = f"v{a.old_version}" if a.old_version else "-"
        new = f"v{a.new_version}" if a.new_version else "-"
        by = f", by {a.actor}" if a.actor else ""
        console.print(f"  alias {a.alias}: {old} -> {new}  ({a.at:%Y-%m-%d %H:%M}{by})", markup=False)


@command()
def rm(
    ref: Annotated[str, typer.Argument(metavar="REF", help="Explicit version: NAME:vN, NAME@alias, NAME@sha256:HEX.")],
    as_json: Json = False,
    home: Home = None,
) -> None:
    """Soft-delete one version: it no longer resolves, its number is never reused (gc frees the blob)."""
    with hub(home) as h:
        v = h.rm(ref)
    if as_json:
        emit_json(v.to_json())
        return
    print(f"deleted {v.ref}")


@command()
def lineage(
    ref: Annotated[str, typer.Argument(metavar="REF", help="Artifact ref.")],
    down: Annotated[bool, typer.Option("--down", help="Show descendants instead of ancestors.")] = False,
    both: Annotated[bool, typer.Option("--both", help="Show ancestors and descendants.")] = False,
    depth: Annotated[int | None, typer.Option("--depth", min=1, help="Stop after this many levels.")] = None,
    as_json: Json = False,
    home: Home = None,
) -> None:
    """Show what a version was made from (trained_on, guided_by, ...) or what was made from it."""
    direction = "both" if both else ("down" if down else "up")
    with hub(home) as h:
        root = h.show(ref).version.ref
        edges = h.lineage(ref, direction=direction, max_depth=depth)
    if as_json:
        emit_json({"ref": root, "edges": [e.model_dump(mode="json") for e in edges]})
        return
    tree = Tree(f"[bold]{root}[/bold]")
    nodes: dict[tuple[int, str], Tree] = {(0, root): tree}
    for e in edges:
        if e.depth > 0:  # an ancestor edge: hang the parent under the child
            attach, key = nodes.get((e.depth - 1, e.child_ref), tree), (e.depth, e.parent_ref)
            label = f"{e.relation}: {e.parent_ref}" + ("" if e.parent_in_hub else "  (not in this hub)")
        else:  # a descendant edge: hang the child under the parent
            attach, key = nodes.get((e.depth + 1, e.parent_ref), tree), (e.depth, e.child_ref)
            label = f"{e.child_ref} ({e.relation})"
        nodes.setdefault(key, attach.add(label))
    if not edges:
        tree.add("(no lineage)")
    console.print(tree)
