"""Uniform minibatch sampling for offline RL on CPU, with exactly resumable state.

Why not a ``DataLoader``: offline RL draws millions of tiny batches from a dataset that fits in
memory; per-sample ``__getitem__`` calls and worker processes cost more than the sampling itself
(the reference notes a 4-worker DataLoader pipeline at 17 steps/s against 21.5 for the same step
without it). Here the dataset is materialised once as contiguous float32 tensors (normalised
once, if a :class:`~modhub.data.normstats.NormStats` is given), so every batch is one
``torch.randint`` and three ``index_select`` gathers: no Python loop per sample.

Observations are stored once (issue 12, memory): inside an episode ``next_obs[i]`` is
``obs[i + 1]``, as D4RL and Minari store them, so the sampler keeps one observation table and, per
transition, the row of its next observation; only the rows where that does not hold (episode
ends, or data stored in another order) get a row of their own after the ``N`` observations. For a
1M-transition Hopper dataset that is 68 MB instead of the 108 MB of one packed
``(N, 2 obs_dim + act_dim + 2)`` table, with bit-identical batches (the same values, normalised by
the same float32 operations); data with no such order costs what the packed table did.

Randomness comes only from a private ``torch.Generator`` seeded at construction, so the stream
of batches depends on ``(dataset, seed, batch_size)`` alone, and :meth:`BatchSampler.state_dict`
/ :meth:`BatchSampler.load_state_dict` continue it bit-for-bit after a checkpoint.
"""

from __future__ import annotations

import copy
from collections.abc import Iterator, Mapping
from typing import Any

import numpy as np
import torch

from modhub.data.dataset import OfflineDataset
from modhub.data.normstats import NormStats
from modhub.errors import ConfigError, ShapeMismatch

#: Keys of every batch: obs (B, obs_dim), act (B, act_dim), rew (B, 1), next_obs (B, obs_dim), not_done (B, 1).
BATCH_KEYS: tuple[str, ...] = ("obs", "act", "rew", "next_obs", "not_done")


def next_observation_rows(observations: np.ndarray, next_observations: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where each transition's next observation lives in the sampler's observation table.

    Returns ``(next_index, own_rows)``: ``next_index[i]`` is ``i + 1`` where ``next_obs[i]`` equals
    ``obs[i + 1]`` bit for bit (compared as integers: ``-0.0`` and ``0.0`` differ), else ``N + k``
    for the ``k``-th of ``own_rows``, the transitions whose next observation gets a row of its own.
    """
    n = len(observations)
    same = np.zeros(n, dtype=bool)
    if n > 1:
        bits = np.dtype(f"u{observations.dtype.itemsize}")
        obs_bits = np.ascontiguousarray(observations).view(bits)
        next_bits = np.ascontiguousarray(next_observations, dtype=observations.dtype).view(bits)
        same[:-1] = (next_bits[:-1] == obs_bits[1:]).all(axis=1)
    own_rows = np.flatnonzero(~same)
    next_index = np.arange(1, n + 1, dtype=np.int64)
    next_index[own_rows] = n + np.arange(len(own_rows), dtype=np.int64)
    return next_index, own_rows


class BatchSampler:
    """Seeded with-replacement sampler of ``(obs, act, rew, next_obs, not_done)`` batches.

    ``not_done = 1 - terminal``: a timeout still bootstraps. ``rew`` and ``not_done`` are
    ``(B, 1)`` so they broadcast against a critic's ``(B, 1)`` output without reshapes. Every
    batch tensor is fresh (safe to modify): ``obs`` and ``next_obs`` contiguous, ``act``, ``rew``
    and ``not_done`` column views of one ``(B, act_dim + 2)`` tensor.
    With ``normstats``, observations (both ``obs`` and ``next_obs``) and rewards are transformed
    once at construction, so batches are already in the networks' frame.
    """

    def __init__(self, dataset: OfflineDataset, batch_size: int, *, seed: int, normstats: NormStats | None = None,
                 device: str | torch.device = "cpu") -> None:
        if not isinstance(batch_size, int) or batch_size < 1:
            raise ConfigError(f"sampler: batch_size must be a positive integer, got {batch_size!r}")
        if not isinstance(seed, int) or seed < 0:
            raise ConfigError(f"sampler: seed must be a non-negative integer, got {seed!r}")
        self.batch_size = batch_size
        self.seed = seed
        self.size = len(dataset)
        self.dataset_digest = dataset.digest()
        self.normstats_digest = normstats.digest() if normstats is not None else None
        if normstats is not None and (normstats.obs_dim, normstats.act_dim) != (dataset.obs_dim, dataset.act_dim):
            raise ShapeMismatch(f"sampler: normstats dims ({normstats.obs_dim}, {normstats.act_dim}) differ from "
                                f"dataset ({dataset.obs_dim}, {dataset.act_dim})")
        self._device = torch.device(device)
        o, a = dataset.obs_dim, dataset.act_dim
        self._rest_widths = [a, 1, 1]
        next_index, own_rows = next_observation_rows(dataset.observations, dataset.next_observations)
        # Filled in place, normalised in place: the peak memory is the dataset plus these tables.
        obs = np.empty((self.size + len(own_rows), o), dtype=np.float32)
        rest = np.empty((self.size, a + 2), dtype=np.float32)
        rest[:, :a] = dataset.actions
        np.logical_not(dataset.terminals, out=rest[:, a + 1])
        own_next = dataset.next_observations[own_rows]
        if normstats is not None:
            normstats.normalize_obs_into(dataset.observations, obs[:self.size])
            normstats.normalize_obs_into(own_next, obs[self.size:])
            normstats.normalize_reward_into(dataset.rewards.reshape(-1), rest[:, a])
        else:
            obs[:self.size] = dataset.observations
            obs[self.size:] = own_next
            rest[:, a] = dataset.rewards.reshape(-1)
        self._obs = torch.from_numpy(obs).to(self._device)
        self._rest = torch.from_numpy(rest).to(self._device)
        self._next = torch.from_numpy(next_index).to(self._device)
        # The generator lives on the CPU: its state is portable and device-independent.
        self._generator = torch.Generator(device="cpu")
        self._generator.manual_seed(seed)
        self.batches_drawn = 0

    def sample(self) -> dict[str, torch.Tensor]:
        """One batch of ``batch_size`` rows drawn uniformly with replacement."""
        idx = torch.randint(0, self.size, (self.batch_size,), generator=self._generator, device="cpu")
        if self._device.type != "cpu":
            idx = idx.to(self._device)
        self.batches_drawn += 1
        return self._gather(idx, (self.batch_size,))

    def _gather(self, idx: torch.Tensor, lead: tuple[int, ...]) -> dict[str, torch.Tensor]:
        """The batch of rows ``idx``, shaped ``(*lead, width)`` per key."""
        obs = torch.index_select(self._obs, 0, idx).view(*lead, -1)
        next_obs = torch.index_select(self._obs, 0, torch.index_select(self._next, 0, idx)).view(*lead, -1)
        act, rew, not_done = torch.split(torch.index_select(self._rest, 0, idx).view(*lead, -1), self._rest_widths,
                                         dim=-1)
        return {"obs": obs, "act": act, "rew": rew, "next_obs": next_obs, "not_done": not_done}

    def column(self, key: str) -> torch.Tensor:
        """The whole column ``key`` in the sampler's frame, e.g. for full-data statistics.

        A view, except ``next_obs``, which is gathered into a new ``(N, obs_dim)`` tensor.
        """
        if key not in BATCH_KEYS:
            raise ConfigError(f"sampler: unknown column {key!r}; columns are {', '.join(BATCH_KEYS)}")
        if key == "obs":
            return self._obs[:self.size]
        if key == "next_obs":
            return torch.index_select(self._obs, 0, self._next)
        i = ("act", "rew", "not_done").index(key)
        start = sum(self._rest_widths[:i])
        return self._rest[:, start:start + self._rest_widths[i]]

    def __iter__(self) -> Iterator[dict[str, torch.Tensor]]:
        """Endless stream of batches (offline RL counts gradient steps, not epochs)."""
        while True:
            yield self.sample()

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue the stream exactly: generator state, count, and what it samples."""
        return {"generator": self._generator.get_state().clone(), "batches_drawn": self.batches_drawn,
                "seed": self.seed, "batch_size": self.batch_size, "size": self.size,
                "dataset_digest": self.dataset_digest, "normstats_digest": self.normstats_digest}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Resume from :meth:`state_dict`; refuses a state taken on other data or another batch size."""
        for key in ("batch_size", "size", "dataset_digest", "normstats_digest"):
            if key not in state:
                raise ConfigError(f"sampler state: missing key {key!r}")
            if state[key] != getattr(self, key):
                raise ConfigError(f"sampler state: {key} is {state[key]!r} in the checkpoint but "
                                  f"{getattr(self, key)!r} here; resuming would not reproduce the batch stream")
        gen = state.get("generator")
        if not isinstance(gen, torch.Tensor) or gen.dtype != torch.uint8:
            raise ConfigError("sampler state: 'generator' must be a uint8 tensor from torch.Generator.get_state()")
        self._generator.set_state(gen.clone())
        self.batches_drawn = int(state.get("batches_drawn", 0))


class MemberBatchSampler:
    """One batch stream per member, each exactly the single-seed :class:`BatchSampler` of its seed, stacked.

    A members run (``modhub.algos.members``) trains S seeds at once: member ``m`` must see the
    batches the single run with seed ``seeds[m]`` sees. The dataset is packed once and shared;
    each member has its own seeded generator. Batches are ``(S, B, ·)`` views of one gather.
    """

    def __init__(self, dataset: OfflineDataset, batch_size: int, *, seeds: list[int] | tuple[int, ...],
                 normstats: NormStats | None = None, device: str | torch.device = "cpu") -> None:
        if not seeds:
            raise ConfigError("member sampler: at least one seed is needed")
        first = BatchSampler(dataset, batch_size, seed=seeds[0], normstats=normstats, device=device)
        self.samplers = [first]
        for seed in seeds[1:]:
            if not isinstance(seed, int) or seed < 0:
                raise ConfigError(f"sampler: seed must be a non-negative integer, got {seed!r}")
            other = copy.copy(first)  # shares the tables
            other.seed = seed
            other._generator = torch.Generator(device="cpu")
            other._generator.manual_seed(seed)
            other.batches_drawn = 0
            self.samplers.append(other)
        self.batch_size = batch_size
        self.seeds = tuple(seeds)

    def sample(self) -> dict[str, torch.Tensor]:
        """``(S, B, ·)`` batches: member ``m``'s rows are its own sampler's draw."""
        first = self.samplers[0]
        idx = torch.cat([torch.randint(0, s.size, (s.batch_size,), generator=s._generator) for s in self.samplers])
        for s in self.samplers:
            s.batches_drawn += 1
        if first._device.type != "cpu":
            idx = idx.to(first._device)
        return first._gather(idx, (len(self.samplers), self.batch_size))

    def state_dict(self) -> dict[str, Any]:
        return {"seeds": list(self.seeds), "members": [s.state_dict() for s in self.samplers]}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        if list(state.get("seeds", ())) != list(self.seeds):
            raise ConfigError(f"member sampler state: seeds {state.get('seeds')!r} in the checkpoint but "
                              f"{list(self.seeds)} here")
        for s, st in zip(self.samplers, state["members"], strict=True):
            s.load_state_dict(st)
