"""Small, seeded toy datasets with real episode structure, for tests and examples across modhub.

Why not random arrays: code that splits episodes, bootstraps through timeouts or compares
distributions needs data whose ``next_observations`` continue the trajectory, whose episodes end
by both terminals and timeouts, and whose actions depend on states. The toy environment is a
stable linear system ``s' = 0.9 s + 0.5 [a, 0...] + noise`` driven by a noisy linear policy; the
reward prefers small states and small actions; an episode *terminates* when ``|s|_inf`` leaves
``terminate_at`` and is *truncated* at ``max_len`` steps. Everything is a function of the seed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from modhub.data.dataset import OfflineDataset
from modhub.errors import ConfigError


@dataclass(frozen=True)
class ToyEpisode:
    """One episode in Minari's layout: ``T + 1`` observations, ``T`` actions and rewards, how it ended."""

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminated: bool


def toy_episodes(n_episodes: int, *, obs_dim: int = 3, act_dim: int = 2, max_len: int = 50, seed: int = 0,
                 terminate_at: float = 2.5, policy_noise: float = 0.5) -> list[ToyEpisode]:
    """``n_episodes`` toy episodes (float32), reproducible from ``seed``."""
    if n_episodes < 1 or obs_dim < 1 or act_dim < 1 or max_len < 1:
        raise ConfigError(f"toy_episodes: n_episodes, obs_dim, act_dim and max_len must be >= 1, got "
                          f"{n_episodes}, {obs_dim}, {act_dim}, {max_len}")
    rng = np.random.default_rng(seed)
    gain = rng.normal(scale=0.5, size=(obs_dim, act_dim))
    episodes: list[ToyEpisode] = []
    for _ in range(n_episodes):
        s = rng.normal(scale=0.5, size=obs_dim)
        obs, acts, rews = [s], [], []
        terminated = False
        for _t in range(max_len):
            a = np.clip(-s @ gain + rng.normal(scale=policy_noise, size=act_dim), -1.0, 1.0)
            push = np.zeros(obs_dim)
            k = min(obs_dim, act_dim)
            push[:k] = a[:k]
            s = 0.9 * s + 0.5 * push + rng.normal(scale=0.4, size=obs_dim)
            acts.append(a)
            rews.append(1.0 - 0.1 * float(s @ s) - 0.05 * float(a @ a))
            obs.append(s)
            if np.abs(s).max() > terminate_at:
                terminated = True
                break
        episodes.append(ToyEpisode(observations=np.asarray(obs, dtype=np.float32),
                                   actions=np.asarray(acts, dtype=np.float32),
                                   rewards=np.asarray(rews, dtype=np.float32), terminated=terminated))
    return episodes


def episodes_to_dataset(episodes: list[ToyEpisode], env_id: str = "Toy-v0") -> OfflineDataset:
    """Flatten episodes: every step kept with its true next observation; the last step ends the episode."""
    cols: dict[str, list[np.ndarray]] = {k: [] for k in ("o", "a", "r", "no", "term", "tout")}
    for ep in episodes:
        steps = len(ep.actions)
        end = np.zeros(steps, dtype=np.bool_)
        end[-1] = True
        cols["o"].append(ep.observations[:-1])
        cols["no"].append(ep.observations[1:])
        cols["a"].append(ep.actions)
        cols["r"].append(ep.rewards)
        cols["term"].append(end if ep.terminated else np.zeros(steps, dtype=np.bool_))
        cols["tout"].append(np.zeros(steps, dtype=np.bool_) if ep.terminated else end)
    return OfflineDataset(observations=np.concatenate(cols["o"]), actions=np.concatenate(cols["a"]),
                          rewards=np.concatenate(cols["r"]), next_observations=np.concatenate(cols["no"]),
                          terminals=np.concatenate(cols["term"]), timeouts=np.concatenate(cols["tout"]),
                          env_id=env_id, metadata={"generator": "modhub.data.synthetic", "episodes": len(episodes)})


def toy_dataset(n_episodes: int = 20, *, obs_dim: int = 3, act_dim: int = 2, max_len: int = 50, seed: int = 0,
                env_id: str = "Toy-v0") -> OfflineDataset:
    """A toy :class:`OfflineDataset` with both terminal and time-limited episodes."""
    return episodes_to_dataset(toy_episodes(n_episodes, obs_dim=obs_dim, act_dim=act_dim, max_len=max_len, seed=seed),
                               env_id=env_id)
