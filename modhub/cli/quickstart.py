"""``modhub quickstart``: a guided walk-through on a throw-away (or given) hub; ``make demo`` runs it.

For now it tours the registry: a dataset, two versions of a guidance module trained on it,
an alias moved by compare-and-swap, lineage, show and verify. Later issues replace the body
of :func:`walkthrough` with the ML story (train a critic once, compose it with diffusion
models); the command stays the same.
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Annotated

import numpy as np
import typer

from modhub.cli.app import Home, command, console


def walkthrough(home: Path) -> str:
    """Run the tour on ``home``; returns the ref of the last artifact it made."""
    from modhub.artifacts import Architecture, Manifest
    from modhub.hub import Hub

    rng = np.random.default_rng(0)
    with Hub(home=home) as hub:
        console.print(f"[bold]1. a hub at {home}[/bold]")
        data = {"observations": rng.standard_normal((64, 11)).astype(np.float32),
                "actions": rng.uniform(-1, 1, (64, 3)).astype(np.float32),
                "rewards": rng.standard_normal(64).astype(np.float32)}
        dm = Manifest(kind="dataset", env_id="Hopper-v5", obs_dim=11, act_dim=3, action_low=(-1.0,) * 3,
                      action_high=(1.0,) * 3, details={"transitions": 64, "note": "quickstart toy data"})
        ds = hub.push("dataset", "quickstart-hopper", (data, dm))
        console.print(f"   pushed {ds.ref}  (sha256 {ds.sha256[:12]})")
        again = hub.push("dataset", "quickstart-hopper", (data, dm))
        console.print(f"   pushed the same bytes again -> {again.ref}, existed={again.existed}")

        console.print("[bold]2. two versions of a guidance module, trained on that dataset[/bold]")
        made = []
        for step in (1, 2):
            weights = {"q.0.weight": rng.standard_normal((32, 14)).astype(np.float32),
                       "q.0.bias": np.zeros(32, np.float32)}
            gm = Manifest(kind="guidance", algo="iql", env_id="Hopper-v5", obs_dim=11, act_dim=3,
                          action_low=(-1.0,) * 3, action_high=(1.0,) * 3, dataset_digest=ds.sha256,
                          architecture=Architecture(name="mlp", config={"hidden": [32]}), seed=step,
                          metrics={"td_loss": 1.0 / step})
            v = hub.push("guidance", "quickstart-iql", (weights, gm), lineage=[("trained_on", ds.ref)])
            made.append(v)
            console.print(f"   pushed {v.ref}  td_loss={gm.metrics['td_loss']:.2f}")

        console.print("[bold]3. aliases: 'best' -> v1, then moved to v2 by compare-and-swap[/bold]")
        hub.alias_set(made[0].ref, "best")
        moved = hub.alias_set(made[1].ref, "best", expect="v1")
        console.print(f"   quickstart-iql@best -> {moved.ref} (latest is {hub.resolve('quickstart-iql:latest').ref})")

        console.print("[bold]4. lineage and show[/bold]")
        for e in hub.lineage("quickstart-iql@best"):
            console.print(f"   {e.child_ref} --{e.relation}--> {e.parent_ref}")
        details = hub.show("quickstart-iql@best")
        console.print(f"   {details.version.ref}: aliases {list(details.version.aliases)}, "
                      f"{len(details.alias_history)} alias move(s) recorded")

        console.print("[bold]5. verify: every blob re-hashed and cross-checked[/bold]")
        report = hub.verify()
        console.print(f"   checked {report.checked} blob(s): {'ok' if report.ok else 'PROBLEMS'}")
        loaded = hub.load("quickstart-iql@best")
        console.print(f"   loaded {sorted(loaded.tensors)} from {moved.ref}, sha256 verified")
    return moved.ref


@command()
def quickstart(
    home: Home = None,
    keep: Annotated[bool, typer.Option("--keep/--no-keep", help="Keep the temporary hub (when no --home).")] = True,
) -> None:
    """A guided tour of the hub on a temporary home (or --home): push, alias, lineage, show, verify."""
    if home is None:
        root = Path(tempfile.mkdtemp(prefix="modhub-quickstart-"))
        ref = walkthrough(root)
        if keep:
            console.print(f"the tour's hub is kept at {root} (try: modhub ls --home {root})")
        else:
            import shutil

            shutil.rmtree(root, ignore_errors=True)
    else:
        ref = walkthrough(home)
    print(ref)
