"""The original Diffusion-QL, as the peer scripts beside this file load and configure it (one copy of that).

The original is not vendored: every peer script takes a checkout of
https://github.com/Zhendong-Wang/Diffusion-Policies-for-Offline-RL (Apache-2.0) with ``--repo``.
Its agent imports ``utils.logger`` for logging only (which needs ``tabulate`` and ``python-dateutil``,
not modhub dependencies), so an empty stand-in module is installed before the import.

A task's settings are read from the checkout's own ``main.py`` (its ``hyperparameters`` table, by
``ast.literal_eval``; ``main.py`` itself imports gym and d4rl and cannot be imported here), so the
peer runs as its authors configured it, never as modhub's reading of that table
(:mod:`modhub.algos.tasks`) says they did.
"""

from __future__ import annotations

import ast
import sys
import types
from pathlib import Path
from typing import Any

#: main.py's command-line defaults the table does not set (argparse in main.py)
DEFAULTS: dict[str, Any] = {"discount": 0.99, "tau": 0.005, "T": 5, "beta_schedule": "vp", "batch_size": 256,
                            "lr_decay": False}


def import_original(repo: Path) -> tuple[Any, Any]:
    """``(Diffusion_QL, Data_Sampler)`` from the checkout at ``repo``."""
    if str(repo) not in sys.path:
        sys.path.insert(0, str(repo))
    stand_in = types.ModuleType("utils.logger")
    stand_in.logger = None  # type: ignore[attr-defined]
    sys.modules["utils.logger"] = stand_in
    from agents.ql_diffusion import Diffusion_QL  # type: ignore[import-not-found]
    from utils.data_sampler import Data_Sampler  # type: ignore[import-not-found]

    return Diffusion_QL, Data_Sampler


def main_py_row(repo: Path, task: str) -> dict[str, Any]:
    """``main.py``'s ``hyperparameters`` row for a D4RL task (``hopper-medium``: its ``-v2`` entry), plus defaults."""
    tree = ast.parse((repo / "main.py").read_text(encoding="utf-8"))
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(getattr(t, "id", None) == "hyperparameters" for t in node.targets):
            table: dict[str, dict[str, Any]] = ast.literal_eval(node.value)
            break
    else:
        raise SystemExit(f"{repo / 'main.py'} has no hyperparameters table")
    matches = [k for k in table if k.rsplit("-v", 1)[0] == task]
    if len(matches) != 1:
        raise SystemExit(f"main.py has {len(matches)} rows for {task!r} (it knows {', '.join(sorted(table))})")
    return {**DEFAULTS, **table[matches[0]]}


def agent(repo: Path, task: str, obs_dim: int, act_dim: int) -> tuple[Any, dict[str, Any]]:
    """The original agent configured as ``main.py`` configures ``task`` (action box ±1), and that row."""
    diffusion_ql, _ = import_original(repo)
    row = main_py_row(repo, task)
    return diffusion_ql(state_dim=obs_dim, action_dim=act_dim, max_action=1.0, device="cpu",
                        discount=row["discount"], tau=row["tau"], max_q_backup=row["max_q_backup"], eta=row["eta"],
                        beta_schedule=row["beta_schedule"], n_timesteps=row["T"], lr=row["lr"],
                        lr_decay=row["lr_decay"], grad_norm=row["gn"]), row
