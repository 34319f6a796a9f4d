"""``evaluate``: N seeded episodes -> raw returns, D4RL-normalised score, and a confidence interval.

The result is a pydantic record (JSON-serialisable) so the hub can store it keyed by the resolved
composition, the environment record and the seeds, and ``modhub eval --json`` can print it as is.

Statistics (the choices, written down so numbers from different runs mean the same thing):

* ``*_std`` is the population standard deviation over the evaluated episodes (``ddof=0``, as
  ``numpy.std`` and the usual D4RL evaluation scripts report it).
* The 95 % interval is a **percentile bootstrap of the mean**: 10 000 resamples of the episodes
  with replacement, drawn from ``numpy.random.default_rng(0)``, so the same returns always give the
  same interval. It needs no normality assumption (returns of a policy that sometimes falls are
  bimodal). With one episode the interval is the single value.
* Normalised scores use :func:`modhub.data.scores.normalized_score` (x100); for an environment
  without D4RL reference returns they are ``None`` and only raw returns are reported.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from modhub.config import FrozenConfig
from modhub.data.scores import env_family, normalized_score
from modhub.errors import ConfigError
from modhub.eval.envs import EnvSpec, resolve_env
from modhub.eval.policy import Policy
from modhub.eval.rollout import run_episodes

BOOTSTRAP_RESAMPLES = 10_000
BOOTSTRAP_SEED = 0
CI_METHOD = f"percentile bootstrap of the mean, {BOOTSTRAP_RESAMPLES} resamples, numpy default_rng({BOOTSTRAP_SEED})"


def bootstrap_ci(
    values: np.ndarray | list[float], level: float = 0.95, *, resamples: int = BOOTSTRAP_RESAMPLES,
    seed: int = BOOTSTRAP_SEED,
) -> tuple[float, float]:
    """Percentile-bootstrap interval of the mean of ``values``, reproducible for a fixed ``seed``."""
    x = np.asarray(values, dtype=np.float64)
    if x.ndim != 1 or x.size == 0:
        raise ConfigError(f"bootstrap needs a non-empty 1-D array of values, got shape {x.shape}")
    if not 0.0 < level < 1.0:
        raise ConfigError(f"confidence level must be in (0, 1), got {level}")
    if x.size == 1:
        return float(x[0]), float(x[0])
    rng = np.random.default_rng(seed)
    means = x[rng.integers(0, x.size, size=(resamples, x.size))].mean(axis=1)
    alpha = (1.0 - level) / 2.0
    lo, hi = np.quantile(means, [alpha, 1.0 - alpha])
    return float(lo), float(hi)


class EvalResult(FrozenConfig):
    """One evaluation: what was run (environment, seeds) and what came out."""

    env: EnvSpec
    episodes: int
    seed: int
    seeds: list[int]
    num_envs: int
    returns: list[float]
    lengths: list[int]
    terminated: list[bool]
    return_mean: float
    return_std: float
    return_ci95: tuple[float, float]
    normalized_scores: list[float] | None
    normalized_score: float | None
    normalized_std: float | None
    normalized_ci95: tuple[float, float] | None
    ci_method: str = CI_METHOD
    env_steps: int
    wall_s: float

    @property
    def env_version(self) -> str | None:
        return self.env.version

    def summary(self) -> str:
        """One line for humans: ``Hopper-v5  score 41.2 ± 6.3 [36.1, 46.0]  return 1321 ± 205 (10 ep)``."""
        head = f"{self.env.env_id}  "
        if self.normalized_score is not None and self.normalized_ci95 is not None:
            lo, hi = self.normalized_ci95
            head += f"score {self.normalized_score:.1f} ± {self.normalized_std:.1f} [{lo:.1f}, {hi:.1f}]  "
        return head + f"return {self.return_mean:.1f} ± {self.return_std:.1f} ({self.episodes} ep)"


def _has_reference(env_id: str) -> bool:
    try:
        env_family(env_id)
    except ConfigError:
        return False
    return True


def evaluate(
    policy: Policy,
    env_id: str | EnvSpec,
    episodes: int = 10,
    seed: int = 0,
    num_envs: int = 8,
    *,
    env_kwargs: dict[str, Any] | None = None,
    progress: bool = False,
) -> EvalResult:
    """Roll ``policy`` out for ``episodes`` episodes (episode i from seed ``seed + i``) and score it.

    ``env_id`` is a gymnasium id (with ``env_kwargs``) or an :class:`EnvSpec` from a manifest.
    """
    env_id, env_kwargs = resolve_env(env_id, env_kwargs)
    stats = run_episodes(policy, env_id, episodes, seed=seed, num_envs=num_envs, env_kwargs=env_kwargs,
                         progress=progress)
    returns = stats.returns
    norm: np.ndarray | None = normalized_score(env_id, returns) if _has_reference(env_id) else None
    return EvalResult(
        env=stats.env,
        episodes=episodes,
        seed=seed,
        seeds=stats.seeds.tolist(),
        num_envs=min(num_envs, episodes),
        returns=returns.tolist(),
        lengths=stats.lengths.tolist(),
        terminated=stats.terminated.tolist(),
        return_mean=float(returns.mean()),
        return_std=float(returns.std()),
        return_ci95=bootstrap_ci(returns),
        normalized_scores=None if norm is None else norm.tolist(),
        normalized_score=None if norm is None else float(norm.mean()),
        normalized_std=None if norm is None else float(norm.std()),
        normalized_ci95=None if norm is None else bootstrap_ci(norm),
        env_steps=stats.env_steps,
        wall_s=stats.wall_s,
    )
