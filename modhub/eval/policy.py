"""What the rollout engine calls: a policy maps a batch of raw observations to a batch of actions.

The protocol is a plain callable, ``policy(obs) -> actions`` with ``obs`` a float32 array of shape
``(B, obs_dim)`` in the environment's own (un-normalised) units and ``actions`` of shape
``(B, act_dim)``. Raw units on purpose: a composed policy maps observations into each module's own
normalisation itself (issue 5), so the engine must not guess one. Batching is the point: the engine
calls the policy once per vector step for all environments, never once per environment.

Optional hook: a policy may define ``on_episode_start(slots, seeds)``. The engine calls it whenever
the environments at positions ``slots`` start new episodes with the given seeds. A stochastic
policy that draws its noise from per-episode generators seeded there (as :class:`RandomPolicy`
does) produces the same episodes whatever the number of vector environments.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Protocol, cast, runtime_checkable

import numpy as np

from modhub.errors import ConfigError


@runtime_checkable
class Policy(Protocol):
    """``(B, obs_dim)`` float32 raw observations -> ``(B, act_dim)`` actions."""

    def __call__(self, obs: np.ndarray) -> np.ndarray: ...


@runtime_checkable
class EpisodeAwarePolicy(Policy, Protocol):
    """A policy that wants to know when (and with which seed) each batch slot starts an episode."""

    def on_episode_start(self, slots: np.ndarray, seeds: np.ndarray) -> None: ...


class TorchPolicy:
    """Adapter: a ``torch.nn.Module`` (or any tensor -> tensor callable) as a numpy :class:`Policy`.

    Runs under ``torch.inference_mode`` on CPU float32 by default; the module is put in eval mode so
    dropout or batch-norm layers act as at test time.
    """

    def __init__(self, module: Any, *, device: str = "cpu") -> None:
        import torch

        self._torch = torch
        self.module = module
        self.device = torch.device(device)
        if isinstance(module, torch.nn.Module):
            module.eval()

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        torch = self._torch
        with torch.inference_mode():
            x = torch.from_numpy(np.ascontiguousarray(obs, dtype=np.float32)).to(self.device)
            out = self.module(x)
        return cast(np.ndarray, out.detach().to("cpu", torch.float32).numpy())  # out: the module's tensor


#: Second SeedSequence word for action noise: gymnasium seeds the environment's reset noise with
#: ``default_rng(seed)`` itself, so the policy must not draw from that very same stream.
_ACTION_STREAM = 0xAC7


class RandomPolicy:
    """Uniform random actions in the action bounds, drawn from one generator per episode.

    This is D4RL's ``random`` behaviour policy. Each episode's actions come from
    ``numpy.random.default_rng((episode_seed, 0xAC7))``, so a random-policy dataset is the same whatever the
    number of vector environments. Actions are pre-drawn ``chunk`` steps at a time per slot so a step
    costs one fancy-indexing operation, not one generator call per environment.
    """

    def __init__(self, action_low: Sequence[float], action_high: Sequence[float], *, chunk: int = 256) -> None:
        self.low = np.asarray(action_low, dtype=np.float64)
        self.high = np.asarray(action_high, dtype=np.float64)
        if self.low.shape != self.high.shape or self.low.ndim != 1:
            raise ConfigError(f"action bounds must be equal-length vectors, got {self.low.shape}, {self.high.shape}")
        if not (np.all(np.isfinite(self.low)) and np.all(np.isfinite(self.high)) and np.all(self.low <= self.high)):
            raise ConfigError("a uniform random policy needs finite action bounds with low <= high")
        if chunk < 1:
            raise ConfigError(f"chunk must be positive, got {chunk}")
        self.chunk = chunk
        self._rngs: list[np.random.Generator] = []
        self._buf = np.zeros((0, chunk, self.low.size), dtype=np.float32)
        self._cursor = np.zeros(0, dtype=np.int64)

    def _ensure(self, n: int) -> None:
        if len(self._rngs) >= n:
            return
        grow = n - len(self._rngs)
        self._rngs += [np.random.default_rng() for _ in range(grow)]
        self._buf = np.concatenate([self._buf, np.zeros((grow, self.chunk, self.low.size), np.float32)])
        self._cursor = np.concatenate([self._cursor, np.full(grow, self.chunk, np.int64)])

    def _refill(self, slot: int) -> None:
        u = self._rngs[slot].random((self.chunk, self.low.size))
        self._buf[slot] = self.low + u * (self.high - self.low)
        self._cursor[slot] = 0

    def on_episode_start(self, slots: np.ndarray, seeds: np.ndarray) -> None:
        self._ensure(int(np.max(slots)) + 1 if len(slots) else 0)
        for slot, seed in zip(slots.tolist(), seeds.tolist(), strict=True):
            self._rngs[slot] = np.random.default_rng((seed, _ACTION_STREAM))
            self._refill(slot)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        n = obs.shape[0]
        self._ensure(n)
        for slot in np.flatnonzero(self._cursor[:n] >= self.chunk).tolist():
            self._refill(slot)
        idx = np.arange(n)
        actions = self._buf[idx, self._cursor[:n]]
        self._cursor[:n] += 1
        return actions
