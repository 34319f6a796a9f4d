"""Normalisation statistics: how observations and rewards were transformed before a network saw them.

Every reference implementation normalises differently: DQL feeds raw
observations and rewards, CleanDiffuser z-scores observations and scales rewards by
``1000 / (max - min episode return)``, EDP min-max scales rewards to ``[-1, 1]``. A critic trained
under one convention gives meaningless values under another, so the convention *and* its numbers
are one small, content-addressed object: two components normalised the same way have the same
:meth:`NormStats.digest`, and "same normalisation" becomes a digest comparison.

Transforms are affine and stored as numbers, not recomputed: ``obs' = (obs - obs_mean) / obs_std``
and ``r' = reward_scale * r + reward_shift``. Statistics are computed in float64 and stored as
float32 (the dtype the networks use), so the stored numbers are exactly what gets applied.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from functools import cached_property
from typing import Any, Literal, TypeVar, get_args

import numpy as np
import torch

from modhub.data.canonical import hash_arrays
from modhub.data.dataset import OfflineDataset, _to_numpy, check_finite
from modhub.errors import ConfigError, DatasetFormatError, ShapeMismatch

ObsConvention = Literal["raw", "zscore"]
#: ``raw``: r' = r (DQL, IDQL); ``return_range``: r' = 1000 r / (max - min episode return)
#: (CleanDiffuser, also CORL's IQL for locomotion); ``minmax``: r' in [-1, 1] by the reward
#: min/max (EDP on Adroit and Kitchen). AntMaze's sparse 0/1 rewards: ``minus_one``: r' = r - 1
#: (IQL's and IDQL's AntMaze rule: every step before the goal costs -1); ``center_x4``:
#: r' = 4 (r - 0.5) (CQL's AntMaze rule, DQL's ``reward_tune='cql_antmaze'``, EDP's TD3 loss).
#: ``zscore``: r' = (r - mean) / std with the unbiased std (DQL's ``reward_tune='normalize'``, Adroit).
RewardConvention = Literal["raw", "return_range", "minmax", "minus_one", "center_x4", "zscore"]
NORMSTATS_FORMAT = "modhub.normstats/1"
DEFAULT_STD_FLOOR = 1e-3
_TENSOR_FIELDS = ("obs_mean", "obs_std", "act_low", "act_high", "reward_affine")

ArrayT = TypeVar("ArrayT", np.ndarray, torch.Tensor)


def _f32(name: str, value: Any, shape: tuple[int, ...] | None = None) -> np.ndarray:
    arr = np.array(_to_numpy(value), dtype=np.float32, order="C", copy=True)
    if shape is not None and arr.shape != shape:
        raise ShapeMismatch(f"normstats.{name}: expected shape {shape}, got {arr.shape}")
    check_finite(f"normstats.{name}", arr)
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class NormStats:
    """Observation z-score (or identity), action bounds and an affine reward transform."""

    obs_convention: ObsConvention
    reward_convention: RewardConvention
    obs_mean: np.ndarray
    obs_std: np.ndarray
    act_low: np.ndarray
    act_high: np.ndarray
    reward_scale: float
    reward_shift: float
    std_floor: float = DEFAULT_STD_FLOOR

    def __post_init__(self) -> None:
        if self.obs_convention not in get_args(ObsConvention):
            raise ConfigError(f"normstats: obs convention {self.obs_convention!r} unknown; "
                              f"choose one of {', '.join(get_args(ObsConvention))}")
        if self.reward_convention not in get_args(RewardConvention):
            raise ConfigError(f"normstats: reward convention {self.reward_convention!r} unknown; "
                              f"choose one of {', '.join(get_args(RewardConvention))}")
        mean = _f32("obs_mean", self.obs_mean)
        if mean.ndim != 1 or not mean.size:
            raise ShapeMismatch(f"normstats.obs_mean: expected shape (obs_dim,), got {mean.shape}")
        std = _f32("obs_std", self.obs_std, mean.shape)
        low = _f32("act_low", self.act_low)
        if low.ndim != 1 or not low.size:
            raise ShapeMismatch(f"normstats.act_low: expected shape (act_dim,), got {low.shape}")
        high = _f32("act_high", self.act_high, low.shape)
        if (std <= 0).any():
            raise ConfigError(f"normstats.obs_std: must be positive, got min {float(std.min())}")
        if (low > high).any():
            raise ConfigError("normstats: act_low exceeds act_high in some dimension")
        for name in ("reward_scale", "reward_shift", "std_floor"):
            value = float(getattr(self, name))
            if not np.isfinite(value):
                raise ConfigError(f"normstats.{name}: must be finite, got {value}")
            # the reward affine is stored as float32 tensors: keep exactly the stored numbers
            object.__setattr__(self, name, value if name == "std_floor" else float(np.float32(value)))
        if self.reward_scale == 0:
            raise ConfigError("normstats.reward_scale: must be non-zero (the transform must be invertible)")
        for name, arr in (("obs_mean", mean), ("obs_std", std), ("act_low", low), ("act_high", high)):
            object.__setattr__(self, name, arr)

    @property
    def obs_dim(self) -> int:
        return int(self.obs_mean.shape[0])

    @property
    def act_dim(self) -> int:
        return int(self.act_low.shape[0])

    # ------------------------------------------------------------------ computing
    @classmethod
    def compute(cls, dataset: OfflineDataset, *, obs: ObsConvention = "zscore", reward: RewardConvention = "raw",
                std_floor: float = DEFAULT_STD_FLOOR, action_low: Any = None,
                action_high: Any = None) -> NormStats:
        """Statistics of ``dataset`` under the given conventions.

        ``obs_std`` is the population std floored at ``std_floor`` (``max(std, floor)``), so a
        constant observation dimension cannot blow up into ``x / 0``. Action bounds default to
        the per-dimension min/max of the data; pass the environment's bounds to record those
        instead. ``return_range`` uses complete episodes only, like CORL's ``return_reward_range``.
        """
        if obs not in get_args(ObsConvention):
            raise ConfigError(f"normstats: obs convention {obs!r} unknown; choose one of "
                              f"{', '.join(get_args(ObsConvention))}")
        if not (np.isfinite(std_floor) and std_floor > 0):
            raise ConfigError(f"normstats: std_floor must be a positive number, got {std_floor}")
        if obs == "zscore":
            o = dataset.observations.astype(np.float64)  # only here: a float64 copy of 1M states is 88 MB
            mean = o.mean(axis=0)
            std = np.maximum(o.std(axis=0), std_floor)
        else:
            mean = np.zeros(dataset.obs_dim)
            std = np.ones(dataset.obs_dim)
        low = dataset.actions.min(axis=0) if action_low is None else np.broadcast_to(action_low, (dataset.act_dim,))
        high = dataset.actions.max(axis=0) if action_high is None else np.broadcast_to(action_high, (dataset.act_dim,))
        scale, shift = _reward_affine(dataset, reward)
        return cls(obs_convention=obs, reward_convention=reward, obs_mean=mean, obs_std=std, act_low=low,
                   act_high=high, reward_scale=scale, reward_shift=shift, std_floor=std_floor)

    @classmethod
    def identity(cls, obs_dim: int, act_low: Any, act_high: Any) -> NormStats:
        """Raw observations and rewards: the DQL convention, with explicit action bounds."""
        low = np.asarray(act_low, dtype=np.float64).reshape(-1)
        return cls(obs_convention="raw", reward_convention="raw", obs_mean=np.zeros(obs_dim), obs_std=np.ones(obs_dim),
                   act_low=low, act_high=np.broadcast_to(act_high, low.shape), reward_scale=1.0, reward_shift=0.0)

    # ------------------------------------------------------------------ applying
    def normalize_obs(self, obs: ArrayT) -> ArrayT:
        """``(obs - mean) / std`` on a numpy array or torch tensor of shape (..., obs_dim)."""
        mean, std = self._like(obs, self.obs_mean, "obs"), self._like(obs, self.obs_std, "obs")
        out: ArrayT = (obs - mean) / std  # numpy types arithmetic on dtype-Any arrays as Any
        return out

    def denormalize_obs(self, obs: ArrayT) -> ArrayT:
        """Inverse of :meth:`normalize_obs`."""
        mean, std = self._like(obs, self.obs_mean, "obs"), self._like(obs, self.obs_std, "obs")
        out: ArrayT = obs * std + mean  # as above
        return out

    def normalize_reward(self, reward: ArrayT) -> ArrayT:
        return reward * self.reward_scale + self.reward_shift

    def normalize_obs_into(self, obs: np.ndarray, out: np.ndarray) -> None:
        """:meth:`normalize_obs` of a NumPy array written into ``out`` (the same float32 operations, no temporary)."""
        mean, std = self._like(obs, self.obs_mean, "obs"), self._like(obs, self.obs_std, "obs")
        np.subtract(obs, mean, out=out)
        np.divide(out, std, out=out)

    def normalize_reward_into(self, reward: np.ndarray, out: np.ndarray) -> None:
        """:meth:`normalize_reward` of a NumPy array written into ``out`` (the same arithmetic, no temporary)."""
        np.multiply(reward, self.reward_scale, out=out)
        np.add(out, self.reward_shift, out=out)

    def denormalize_reward(self, reward: ArrayT) -> ArrayT:
        return (reward - self.reward_shift) / self.reward_scale

    def _like(self, x: ArrayT, stat: np.ndarray, what: str) -> ArrayT:
        if x.shape[-1:] != stat.shape:
            raise ShapeMismatch(f"normstats: {what} has last dimension {tuple(x.shape)[-1:]}, "
                                f"stats expect {stat.shape}")
        if isinstance(x, torch.Tensor):
            return torch.tensor(stat, dtype=x.dtype if x.is_floating_point() else torch.float32, device=x.device)
        return stat.astype(x.dtype if np.issubdtype(np.asarray(x).dtype, np.floating) else np.float32)

    # ------------------------------------------------------------------ identity and storage
    def digest(self) -> str:
        """sha256 over ``modhub.normstats/1``, the conventions and floor, and the float32 stats tensors."""
        return self._digest

    @cached_property
    def _digest(self) -> str:
        arrays = self._arrays()
        return hash_arrays(NORMSTATS_FORMAT, self._header(), ((name, arrays[name]) for name in _TENSOR_FIELDS))

    def _header(self) -> dict[str, Any]:
        return {"obs_convention": self.obs_convention, "reward_convention": self.reward_convention,
                "std_floor": self.std_floor}

    def _arrays(self) -> dict[str, np.ndarray]:
        return {
            "obs_mean": self.obs_mean, "obs_std": self.obs_std, "act_low": self.act_low, "act_high": self.act_high,
            "reward_affine": np.array([self.reward_scale, self.reward_shift], dtype=np.float32),
        }

    def to_tensors(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """``(arrays, meta)``: ``obs_mean, obs_std, act_low, act_high`` and ``reward_affine = [scale, shift]``.

        ``meta`` carries the conventions, the floor and the digest (verified by :meth:`from_tensors`).
        """
        return self._arrays(), {"format": NORMSTATS_FORMAT, **self._header(), "digest": self.digest()}

    @classmethod
    def from_tensors(cls, tensors: Mapping[str, Any], meta: Mapping[str, Any]) -> NormStats:
        if meta.get("format") != NORMSTATS_FORMAT:
            raise DatasetFormatError(f"meta.format: expected {NORMSTATS_FORMAT!r}, got {meta.get('format')!r}")
        missing = [k for k in _TENSOR_FIELDS if k not in tensors]
        if missing:
            raise DatasetFormatError(f"normstats tensors: missing key(s) {', '.join(missing)}")
        affine = _f32("reward_affine", tensors["reward_affine"], (2,))
        try:
            stats = cls(obs_convention=meta["obs_convention"], reward_convention=meta["reward_convention"],
                        obs_mean=tensors["obs_mean"], obs_std=tensors["obs_std"], act_low=tensors["act_low"],
                        act_high=tensors["act_high"], reward_scale=float(affine[0]), reward_shift=float(affine[1]),
                        std_floor=float(meta["std_floor"]))
        except KeyError as exc:
            raise DatasetFormatError(f"normstats meta: missing key {exc.args[0]!r}") from exc
        want = meta.get("digest")
        if want is not None and want != stats.digest():
            raise DatasetFormatError(f"normstats digest mismatch: stored {want}, content hashes to {stats.digest()}")
        return stats


def _reward_affine(dataset: OfflineDataset, convention: str) -> tuple[float, float]:
    if convention == "raw":
        return 1.0, 0.0
    if convention == "return_range":
        rets = dataset.episode_returns
        if len(rets) < 1:
            raise ConfigError(f"normstats: reward convention 'return_range' needs complete episodes; dataset for "
                              f"{dataset.env_id!r} has none")
        span = float(rets.max() - rets.min())
        if not span > 0:
            raise ConfigError(f"normstats: reward convention 'return_range' needs episodes with different returns; "
                              f"all {len(rets)} episode(s) return {float(rets[0]):.6g}")
        return 1000.0 / span, 0.0
    if convention == "minmax":
        r = dataset.rewards.astype(np.float64)
        lo, hi = float(r.min()), float(r.max())
        if not hi > lo:
            raise ConfigError(f"normstats: reward convention 'minmax' needs rewards that vary; all equal {lo:.6g}")
        scale = 2.0 / (hi - lo)
        return scale, -1.0 - lo * scale
    if convention == "minus_one":
        return 1.0, -1.0
    if convention == "center_x4":
        return 4.0, -2.0
    if convention == "zscore":
        r = dataset.rewards.astype(np.float64)
        std = float(r.std(ddof=1)) if r.size > 1 else 0.0  # torch's reward.std(), as DQL's data sampler takes it
        if not std > 0:
            raise ConfigError(f"normstats: reward convention 'zscore' needs rewards that vary; all equal "
                              f"{float(r[0]) if r.size else float('nan'):.6g}")
        return 1.0 / std, -float(r.mean()) / std
    raise ConfigError(f"normstats: reward convention {convention!r} unknown; choose one of "
                      f"{', '.join(get_args(RewardConvention))}")
