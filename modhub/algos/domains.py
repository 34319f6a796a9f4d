"""The algorithms' published settings per *domain* (locomotion, AntMaze, Adroit, Kitchen), as data in one table.

Why a table: each reference implementation switches a few settings on the task's domain, not on
the task: IQL and IDQL train AntMaze on ``r − 1`` (every step before the goal costs −1) with the
expectile 0.9, DQL and EDP shift AntMaze's rewards to ``(r − 0.5)·4`` (DQL's
``reward_tune='cql_antmaze'``, EDP's TD3 loss), DQL z-scores Adroit's rewards
(``reward_tune='normalize'``) and EDP min-max scales Adroit's and Kitchen's to [−1, 1]. The
per-*task* values (DQL's and EDP's gradient-norm limit, η, learning rate and whether the max-Q
backup is on: AntMaze umaze gn 2 η 0.5 without it, the other five mazes with it; pen-human /
pen-cloned gn 7 / 8, η 0.15 / 0.1, lr 3e-5) are :mod:`modhub.algos.tasks`' table.

Each recipe's ``create`` reads its row here by the dataset's domain (:func:`run_domain`: the
environment id, else the D4RL task name) and applies every field of it, recording the result in
its config (``domain``, ``data.reward``, ``expectile``, ``critic_training.backup_samples``), where
``--set`` can still override each value; ``domain=`` forces another domain's row.

Sources, each entry names its own: IQL ``train_offline.py`` and ``configs/antmaze_config.py``
(ikostrikov/implicit_q_learning); IDQL's launcher (philippe-eecs/IDQL @7582571
``launcher/examples/train_ddpm_iql_offline.py``: ``critic_hyperparam`` 0.9 on AntMaze, and
``examples/states/train_diffusion_offline.py``: AntMaze rewards ``-= 1``, return normalisation
only for the locomotion tasks); DQL ``main.py``'s ``hyperparameters`` and ``utils/data_sampler.py``
(Zhendong-Wang/Diffusion-Policies-for-Offline-RL; ``agents/ql_diffusion.py``: the max-Q backup
repeats each next state 10 times); EDP ``diffusion/trainer.py`` (sail-sg/edp ``_setup_d4rl``).
Not applied, because modhub's IQL is a critic only (no policy is extracted from it): IQL's AWR
temperature (AntMaze 10, Kitchen/Adroit 0.5) and its Kitchen dropout.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any

from modhub.algos.recipes import DOMAINS, Domain
from modhub.algos.tasks import reward_domain
from modhub.errors import ConfigError

if TYPE_CHECKING:
    from modhub.data.normstats import RewardConvention


@dataclass(frozen=True)
class DomainSettings:
    """What one algorithm does differently in one domain (None: the recipe's default)."""

    reward: RewardConvention | None = None  # the reward transform (a modhub.data.normstats convention)
    expectile: float | None = None  # IQL-style value expectile τ
    backup_samples: int | None = None  # DQL: sampled next actions of the max-Q backup (on per task)
    eta_sweep: tuple[float, ...] | None = None  # the guidance strengths the paper's Table 8 reports (not applied)
    source: str = ""

    def record(self, domain: str) -> dict[str, Any]:
        """A JSON-able record for a run's manifest: the domain, what was applied and where it comes from."""
        out = {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items() if v is not None}
        return {"domain": domain, **out}


DEFAULTS = DomainSettings(source="recipe defaults")

#: (algorithm, domain) -> settings; a missing pair means the recipe's defaults.
DOMAIN_SETTINGS: Mapping[tuple[str, str], DomainSettings] = {
    ("iql", "antmaze"): DomainSettings(
        reward="minus_one", expectile=0.9,
        source="IQL train_offline.py (antmaze: rewards -= 1) + configs/antmaze_config.py (expectile 0.9)"),
    ("iql", "adroit"): DomainSettings(
        expectile=0.7, source="IQL configs/kitchen_config.py, used for Kitchen and Adroit (expectile 0.7)"),
    ("iql", "kitchen"): DomainSettings(expectile=0.7, source="IQL configs/kitchen_config.py (expectile 0.7)"),
    ("idql", "antmaze"): DomainSettings(
        reward="minus_one", expectile=0.9,
        source="IDQL train_diffusion_offline.py (antmaze: rewards -= 1) + launcher critic_hyperparam 0.9"),
    ("idql", "adroit"): DomainSettings(
        reward="raw", source="IDQL train_diffusion_offline.py: returns are normalised on locomotion tasks only"),
    ("idql", "kitchen"): DomainSettings(
        reward="raw", source="IDQL train_diffusion_offline.py: returns are normalised on locomotion tasks only"),
    ("dql", "antmaze"): DomainSettings(
        reward="center_x4", backup_samples=10,
        source="DQL main.py reward_tune='cql_antmaze' ((r - 0.5) * 4, utils/data_sampler.py) and "
               "agents/ql_diffusion.py max_q_backup (next state repeated 10 times, max over the sampled actions); "
               "gn, eta, lr and max_q_backup per task (modhub.algos.tasks)"),
    ("dql", "adroit"): DomainSettings(
        reward="zscore", eta_sweep=(0.0, 0.05, 0.1, 1.0),
        source="DQL main.py reward_tune='normalize' for pen-* ((r - mean) / std, utils/data_sampler.py); the "
               "paper's Table 8 eta sweep on expert Adroit"),
    ("edp", "antmaze"): DomainSettings(
        reward="center_x4",
        source="EDP diffusion/trainer.py _setup_d4rl: AntMaze rewards (r - 0.5) * 4 for its TD3 loss; gn per task "
               "(hps.py = DQL's table)"),
    ("edp", "adroit"): DomainSettings(
        reward="minmax", source="EDP diffusion/trainer.py: rewards min-max scaled to [-1, 1] on Adroit and Kitchen"),
    ("edp", "kitchen"): DomainSettings(
        reward="minmax", source="EDP diffusion/trainer.py: rewards min-max scaled to [-1, 1] on Adroit and Kitchen"),
    ("td", "antmaze"): DomainSettings(
        reward="center_x4", backup_samples=10,
        source="the paper's AntMaze stage 1 is DQL's loop at eta = 0, with DQL's reward_tune='cql_antmaze' and "
               "max-Q backup samples"),
    ("td", "adroit"): DomainSettings(reward="zscore", source="as DQL, whose critic step the TD critic is"),
}


def run_domain(env_id: str = "", task: str | None = None, domain: str | None = None) -> Domain:
    """The domain whose settings a run on ``env_id`` / ``task`` gets; ``domain`` forces one."""
    if domain is not None:
        if domain not in DOMAINS:
            raise ConfigError(f"unknown domain {domain!r}; choose one of {', '.join(DOMAINS)}")
        return domain  # type: ignore[return-value]
    return reward_domain(task, env_id)  # type: ignore[return-value]


def domain_settings(algo: str, env_id: str = "", task: str | None = None,
                    domain: str | None = None) -> tuple[Domain, DomainSettings]:
    """The domain of a run and ``algo``'s settings there (the recipe's defaults when the table has no entry)."""
    where = run_domain(env_id, task, domain)
    return where, DOMAIN_SETTINGS.get((algo.lower(), where), DEFAULTS)
