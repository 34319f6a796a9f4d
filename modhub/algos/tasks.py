"""Per-task published settings: which D4RL task a dataset is, and what the reference code sets for it.

Why a table here: DQL's ``main.py`` (Zhendong-Wang/Diffusion-Policies-for-Offline-RL @d871f5c,
``hyperparameters``) and EDP's ``diffusion/hps.py`` (sail-sg/edp @b019648, the same table copied)
set the gradient-norm limit per task, and DQL also η, the actor's learning rate and the max-Q
backup; EDP's ``trainer.py`` picks the reward transform by the task's *domain* (min-max to
[−1, 1] for Kitchen and Adroit, AntMaze its own shift, locomotion raw). A recipe that ignores
these trains differently from the published runs, so the recipes (:mod:`modhub.algos.dql`,
:mod:`modhub.algos.edp`) read them from here by the dataset's task name, and record what they
applied in their config (``task``, ``actor.optim.grad_clip``, ``critic_training.optim.grad_clip``,
``eta``, ``data.reward``); every value can still be overridden (``--set``). What is per *domain*
rather than per task (AntMaze's reward shifts, IQL's expectile there) is
:mod:`modhub.algos.domains`' table, and the domain itself :func:`modhub.data.domains.domain_of`.

The task name is the D4RL name without its version suffix (``hopper-medium``,
``walker2d-medium-replay``, ``kitchen-mixed``): :func:`task_name` reads it from a made dataset's
``metadata["name"]`` or an imported file's name (``hopper-medium-v2.hdf5``).

Entries (DQL ``main.py`` = EDP ``hps.py`` for ``gn``; checked entry by entry against both files):

======================  ====  =====  =======  ==========
task                    gn    η      lr       max-Q
======================  ====  =====  =======  ==========
halfcheetah-medium      9     1.0    3e-4     no
hopper-medium           9     1.0    3e-4     no
walker2d-medium         1     1.0    3e-4     no
halfcheetah-m-replay    2     1.0    3e-4     no
hopper-medium-replay    4     1.0    3e-4     no
walker2d-medium-replay  4     1.0    3e-4     no
halfcheetah-m-expert    7     1.0    3e-4     no
hopper-medium-expert    5     1.0    3e-4     no
walker2d-medium-expert  5     1.0    3e-4     no
antmaze-*               1-10  0.5-4.5 3e-4/1e-3 yes (umaze: no)
pen-human / pen-cloned  7 / 8 0.15 / 0.1  3e-5   no
kitchen-*               9-10  0.005  3e-4     no
======================  ====  =====  =======  ==========

Neither file has an ``expert`` or ``random`` row (the papers report neither): those tasks get no
clipping and the recipes' defaults, and the config says ``task=None`` for a dataset the table does
not know. DQL's ``reward_tune`` (AntMaze ``cql_antmaze``, Adroit ``normalize``) is per domain, so it
is applied from :mod:`modhub.algos.domains`. Deviation: EDP clips each critic head's gradient
separately (one optax chain per head), modhub clips the twin critic's global norm.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from modhub.data.domains import domain_of


@dataclass(frozen=True)
class TaskSettings:
    """One row of DQL's ``hyperparameters`` table (``main.py``), which EDP's ``hps.py`` copies."""

    grad_clip: float
    eta: float = 1.0
    lr: float = 3e-4
    max_q_backup: bool = False


#: DQL main.py ``hyperparameters`` (== sail-sg/edp diffusion/hps.py), keyed without the ``-v2``/``-v0``/``-v1``.
DQL_TASKS: Mapping[str, TaskSettings] = {
    "halfcheetah-medium": TaskSettings(9.0),
    "hopper-medium": TaskSettings(9.0),
    "walker2d-medium": TaskSettings(1.0),
    "halfcheetah-medium-replay": TaskSettings(2.0),
    "hopper-medium-replay": TaskSettings(4.0),
    "walker2d-medium-replay": TaskSettings(4.0),
    "halfcheetah-medium-expert": TaskSettings(7.0),
    "hopper-medium-expert": TaskSettings(5.0),
    "walker2d-medium-expert": TaskSettings(5.0),
    "antmaze-umaze": TaskSettings(2.0, eta=0.5),
    "antmaze-umaze-diverse": TaskSettings(3.0, eta=2.0, max_q_backup=True),
    "antmaze-medium-play": TaskSettings(2.0, eta=2.0, lr=1e-3, max_q_backup=True),
    "antmaze-medium-diverse": TaskSettings(1.0, eta=3.0, max_q_backup=True),
    "antmaze-large-play": TaskSettings(10.0, eta=4.5, max_q_backup=True),
    "antmaze-large-diverse": TaskSettings(7.0, eta=3.5, max_q_backup=True),
    "pen-human": TaskSettings(7.0, eta=0.15, lr=3e-5),
    "pen-cloned": TaskSettings(8.0, eta=0.1, lr=3e-5),
    "kitchen-complete": TaskSettings(9.0, eta=0.005),
    "kitchen-partial": TaskSettings(10.0, eta=0.005),
    "kitchen-mixed": TaskSettings(10.0, eta=0.005),
}

_VERSION = re.compile(r"-v\d+$")


def task_name(metadata: Mapping[str, Any]) -> str | None:
    """The D4RL task a dataset is, without its version suffix; None when nothing names one.

    ``metadata["name"]`` (``modhub data make``), else the imported file's stem
    (``hopper-medium-v2.hdf5`` -> ``hopper-medium``).
    """
    name = metadata.get("name")
    if not isinstance(name, str) or not name:
        source = metadata.get("source")
        file = source.get("file") if isinstance(source, Mapping) else None
        if not isinstance(file, str) or not file:
            return None
        name = file.rsplit(".", 1)[0] if "." in file else file
    name = _VERSION.sub("", name.strip().lower().replace("_", "-"))
    return name or None


def reward_domain(task: str | None, env_id: str = "") -> str:
    """The domain whose published settings a run gets (:mod:`modhub.algos.domains`).

    :func:`modhub.data.domains.domain_of` of the environment or the task name (locomotion, antmaze,
    adroit), plus ``kitchen``, which EDP and DQL know and modhub does not make.
    """
    if "kitchen" in (task or "") or "kitchen" in env_id.lower():
        return "kitchen"
    for key in (env_id, task or ""):
        if key and domain_of(key) != "locomotion":
            return domain_of(key)
    return "locomotion"


def dql_task(task: str | None) -> TaskSettings | None:
    """DQL's (and EDP's) row for ``task``, or None when the table has none (expert, random, unknown)."""
    return DQL_TASKS.get(task) if task else None

