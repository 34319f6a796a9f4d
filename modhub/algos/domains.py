"""The algorithms' published settings per *domain* (locomotion, AntMaze, Adroit), as data in one table.

Why a table: each reference implementation switches a few settings on the task's domain, not on
the task: IQL and IDQL train AntMaze on ``r − 1`` (so that every step before the goal costs −1 and
the expectile is 0.9), DQL backs up AntMaze's Q from the best of 10 sampled next actions and
shifts its rewards to ``(r − 0.5)·4`` (its ``reward_tune='cql_antmaze'``), Adroit data are
reward-normalised. The per-*task* values (DQL's and EDP's gradient-norm limit, η, learning rate and
whether max-Q backup is on) live in the per-task table of the ``settings`` work
(``modhub/algos/tasks.py`` on its branch, ``DQL_TASKS``: its AntMaze rows are umaze gn 2 η 0.5,
umaze-diverse 3 / 2.0, medium-play 2 / 2.0 lr 1e-3, medium-diverse 1 / 3.0, large-play 10 / 4.5,
large-diverse 7 / 3.5, max-Q backup on all but umaze; pen-human 7 / 0.15, pen-cloned 8 / 0.1,
lr 3e-5). This module adds what is per domain and is not yet wired into the recipes: when the
per-task table lands on main, the recipes read both (wiring left for that merge).

Sources (each entry names its own): IQL ``train_offline.py`` and ``configs/{antmaze,kitchen}_config.py``
(ikostrikov/implicit_q_learning); IDQL's launcher (philippe-eecs/IDQL, AntMaze following IQL);
DQL ``main.py``, its ``reward_tuner`` and ``agents/ql_diffusion.py``
(Zhendong-Wang/Diffusion-Policies-for-Offline-RL: ``max_q_backup`` repeats each next state 10
times); EDP ``trainer.py`` (sail-sg/edp), whose rewards are min-max scaled to [−1, 1] on Adroit
and Kitchen. The η sweep of the paper's Table 8 (DQL on expert Adroit): 0 (BC), 0.05, 0.1, 1.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any

from modhub.data.domains import Domain, domain_of
from modhub.errors import ConfigError


@dataclass(frozen=True)
class RewardTransform:
    """``r' = scale · r + shift`` (applied before the recipe's own normalisation convention), or a
    data-dependent one named by ``kind`` (``zscore``: (r − mean) / std; ``minmax``: to [−1, 1])."""

    kind: str = "affine"
    scale: float = 1.0
    shift: float = 0.0

    def apply(self, rewards: Any) -> Any:
        import numpy as np

        r = np.asarray(rewards, dtype=np.float64)
        if self.kind == "affine":
            return self.scale * r + self.shift
        if self.kind == "zscore":
            return (r - r.mean()) / max(float(r.std()), 1e-8)
        if self.kind == "minmax":
            lo, hi = float(r.min()), float(r.max())
            return 2.0 * (r - lo) / max(hi - lo, 1e-8) - 1.0
        raise ConfigError(f"unknown reward transform {self.kind!r}")


IDENTITY = RewardTransform()


@dataclass(frozen=True)
class DomainSettings:
    """What one algorithm does differently in one domain (None: the recipe's default)."""

    reward: RewardTransform = IDENTITY
    expectile: float | None = None  # IQL-style value expectile τ
    temperature: float | None = None  # IQL's advantage temperature β
    max_q_backup_samples: int | None = None  # DQL: TD target = max over this many sampled next actions
    eta_sweep: tuple[float, ...] | None = None  # guidance strengths to report (paper Table 8)
    source: str = ""

    def as_config(self) -> dict[str, Any]:
        """A JSON-able record for a run's config (what was applied and where it comes from)."""
        out = asdict(self)
        out["reward"] = asdict(self.reward)
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in out.items() if v is not None}


#: (algorithm, domain) -> settings; a missing pair means the recipe's defaults.
DOMAIN_SETTINGS: Mapping[tuple[str, Domain], DomainSettings] = {
    ("iql", "antmaze"): DomainSettings(
        reward=RewardTransform(shift=-1.0), expectile=0.9, temperature=10.0,
        source="IQL train_offline.py (antmaze: rewards -= 1) + configs/antmaze_config.py "
               "(expectile 0.9, temperature 10)"),
    ("iql", "adroit"): DomainSettings(
        expectile=0.7, temperature=0.5,
        source="IQL configs/kitchen_config.py, used for Kitchen and Adroit (expectile 0.7, temperature 0.5, "
               "dropout 0.1)"),
    ("idql", "antmaze"): DomainSettings(
        reward=RewardTransform(shift=-1.0), expectile=0.9,
        source="IDQL: AntMaze rewards shifted by -1 as in IQL, expectile 0.9"),
    ("dql", "antmaze"): DomainSettings(
        reward=RewardTransform(scale=4.0, shift=-2.0), max_q_backup_samples=10,
        source="DQL main.py reward_tune='cql_antmaze' ((r - 0.5) * 4) and agents/ql_diffusion.py max_q_backup "
               "(next state repeated 10 times, max over the sampled actions); per-task gn/eta/lr/max_q_backup in the "
               "per-task table"),
    ("dql", "adroit"): DomainSettings(
        reward=RewardTransform(kind="zscore"), eta_sweep=(0.0, 0.05, 0.1, 1.0),
        source="DQL main.py reward_tune='normalize' for pen-*; the paper's Table 8 eta sweep on expert Adroit"),
    ("edp", "antmaze"): DomainSettings(
        reward=RewardTransform(scale=4.0, shift=-2.0),
        source="EDP trainer.py: AntMaze's own reward shift, (r - 0.5) * 4 as DQL's cql_antmaze; per-task gn from "
               "hps.py (= DQL's table)"),
    ("edp", "adroit"): DomainSettings(
        reward=RewardTransform(kind="minmax"),
        source="EDP trainer.py: rewards min-max scaled to [-1, 1] on Adroit and Kitchen"),
}


def domain_settings(algo: str, env_id: str) -> tuple[Domain, DomainSettings]:
    """The domain of ``env_id`` and ``algo``'s settings there (defaults when the table has no entry)."""
    domain = domain_of(env_id)
    return domain, DOMAIN_SETTINGS.get((algo.lower(), domain), DomainSettings(source="recipe defaults"))
