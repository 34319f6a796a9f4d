"""The in-memory offline dataset: flat transition arrays, episode structure and a content digest.

Layout follows D4RL's ``qlearning_dataset`` output plus an explicit ``timeouts`` column, because
the two ways an episode ends mean different things to a critic: a *terminal* (the hopper fell)
stops bootstrapping (``not_done = 0``), a *timeout* (the 1000-step limit, or data collection
stopped) does not: the state after it still has value. Keeping them apart is what lets TD targets
be right and episodes be split correctly at the same time.

Episode rule: transition ``i`` ends an episode iff ``terminals[i] or timeouts[i]``. Transitions
after the last end form an *incomplete tail* (e.g. a replay buffer cut mid-episode, or
``head(n)``); it is kept as data but not counted as an episode, as D4RL's ``sequence_dataset``
does.

The object is immutable: arrays are copied in (unless already read-only, C-contiguous and of the
right dtype) and made read-only, so the cached digest and episode index can never go stale.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any, cast

import numpy as np

from modhub.config import canonical_json
from modhub.data.canonical import hash_arrays
from modhub.errors import ConfigError, DatasetFormatError

#: Array fields in canonical (digest and storage) order.
ARRAY_FIELDS: tuple[str, ...] = (
    "observations", "actions", "rewards", "next_observations", "terminals", "timeouts",
)
_FLOAT_FIELDS = ("observations", "actions", "rewards", "next_observations")
_BOOL_FIELDS = ("terminals", "timeouts")
DATASET_FORMAT = "modhub.dataset/1"


def _frozen_array(name: str, value: Any, dtype: type[np.generic]) -> np.ndarray:
    """A read-only C-contiguous array of exactly ``dtype``; rejects silent lossy conversions."""
    arr = np.asarray(value)
    if dtype is np.bool_:
        if arr.dtype != np.bool_:
            raise DatasetFormatError(f"{name}: expected dtype bool, got {arr.dtype}")
    elif arr.dtype != np.float32:
        raise DatasetFormatError(f"{name}: expected dtype float32, got {arr.dtype} (importers convert; "
                                 "the dataset itself never casts silently)")
    if arr.flags.writeable or not arr.flags.c_contiguous:
        arr = np.array(arr, order="C", copy=True)
    arr.setflags(write=False)
    return arr


def check_finite(name: str, arr: np.ndarray) -> None:
    """Raise :class:`DatasetFormatError` naming ``name`` and the first non-finite row."""
    if arr.dtype.kind != "f":
        return
    finite = np.isfinite(arr)
    if not finite.all():
        bad = np.argwhere(~finite)
        row = int(bad[0][0]) if bad.ndim == 2 and bad.shape[1] else 0
        n_bad = int((~finite).sum())
        kind = "NaN" if np.isnan(arr).any() else "inf"
        raise DatasetFormatError(f"{name}: {n_bad} non-finite value(s) ({kind}), first at row {row}")


@dataclass(frozen=True, eq=False)
class OfflineDataset:
    """Transitions ``(s, a, r, s', terminal, timeout)`` of one environment, plus free metadata.

    ``metadata`` must be JSON-serialisable (it travels in an artifact header); it is *not* part of
    :meth:`digest`, which identifies the transitions and the environment only, so the same data
    produced twice (other path, other date) is recognised as the same dataset.
    """

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_observations: np.ndarray
    terminals: np.ndarray
    timeouts: np.ndarray
    env_id: str
    metadata: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in _FLOAT_FIELDS:
            object.__setattr__(self, name, _frozen_array(name, getattr(self, name), np.float32))
        for name in _BOOL_FIELDS:
            object.__setattr__(self, name, _frozen_array(name, getattr(self, name), np.bool_))
        obs, act = self.observations, self.actions
        if obs.ndim != 2:
            raise DatasetFormatError(f"observations: expected rank 2 (N, obs_dim), got shape {obs.shape}")
        if act.ndim != 2:
            raise DatasetFormatError(f"actions: expected rank 2 (N, act_dim), got shape {act.shape}")
        n = obs.shape[0]
        if n == 0:
            raise DatasetFormatError("observations: dataset has no transitions")
        if obs.shape[1] == 0 or act.shape[1] == 0:
            raise DatasetFormatError(f"observations/actions: zero-width feature dimension "
                                     f"(obs {obs.shape}, actions {act.shape})")
        expected = {
            "actions": (n, act.shape[1]), "rewards": (n,), "next_observations": obs.shape,
            "terminals": (n,), "timeouts": (n,),
        }
        for name, shape in expected.items():
            got = getattr(self, name).shape
            if got != shape:
                raise DatasetFormatError(f"{name}: expected shape {shape} to match observations {obs.shape}, "
                                         f"got {got}")
        for name in _FLOAT_FIELDS:
            check_finite(name, getattr(self, name))
        if not isinstance(self.env_id, str) or not self.env_id:
            raise DatasetFormatError(f"env_id: expected a non-empty string, got {self.env_id!r}")
        try:
            meta = dict(self.metadata)
            canonical_json(meta)
        except (TypeError, ValueError) as exc:
            raise DatasetFormatError(f"metadata: must be a JSON-serialisable mapping of finite values ({exc})") from exc
        object.__setattr__(self, "metadata", meta)

    # ------------------------------------------------------------------ shapes
    def __len__(self) -> int:
        return int(self.observations.shape[0])

    @property
    def obs_dim(self) -> int:
        return int(self.observations.shape[1])

    @property
    def act_dim(self) -> int:
        return int(self.actions.shape[1])

    def __repr__(self) -> str:
        return (f"OfflineDataset(env_id={self.env_id!r}, n={len(self)}, obs_dim={self.obs_dim}, "
                f"act_dim={self.act_dim}, episodes={self.num_episodes}, digest={self.digest()[:12]})")

    # ------------------------------------------------------------------ episodes
    @cached_property
    def episode_ends(self) -> np.ndarray:
        """Indices ``i`` with ``terminals[i] or timeouts[i]``, ascending (int64, read-only)."""
        ends = np.flatnonzero(self.terminals | self.timeouts).astype(np.int64)
        ends.setflags(write=False)
        return ends

    @cached_property
    def episode_starts(self) -> np.ndarray:
        """First transition index of each complete episode, aligned with :attr:`episode_ends`."""
        starts = np.concatenate([[0], self.episode_ends[:-1] + 1]).astype(np.int64) if len(self.episode_ends) \
            else np.zeros(0, dtype=np.int64)
        starts.setflags(write=False)
        return starts

    @property
    def num_episodes(self) -> int:
        """Complete episodes (ending in a terminal or a timeout); the incomplete tail is not counted."""
        return len(self.episode_ends)

    @property
    def tail_length(self) -> int:
        """Transitions after the last episode end (0 when the data ends on an episode boundary)."""
        return len(self) - (int(self.episode_ends[-1]) + 1 if self.num_episodes else 0)

    @cached_property
    def episode_lengths(self) -> np.ndarray:
        """Transitions per complete episode (int64, read-only)."""
        lengths: np.ndarray = (self.episode_ends - self.episode_starts + 1).astype(np.int64)
        lengths.setflags(write=False)
        return lengths

    @cached_property
    def episode_returns(self) -> np.ndarray:
        """Undiscounted return per complete episode, summed in float64 (read-only)."""
        if not self.num_episodes:
            out = np.zeros(0, dtype=np.float64)
        else:
            csum = np.concatenate([[0.0], np.cumsum(self.rewards, dtype=np.float64)])
            out = csum[self.episode_ends + 1] - csum[self.episode_starts]
        out.setflags(write=False)
        return out

    def return_stats(self) -> dict[str, Any]:
        """Size, episode count and return statistics: a JSON-able summary for ``data show``.

        ``normalized_mean`` is the D4RL-normalised mean return when the env family has reference
        scores (hopper, halfcheetah, walker2d, ant), else ``None``.
        """
        from modhub.data.scores import normalized_score

        rets = self.episode_returns
        stats: dict[str, Any] = {
            "size": len(self), "episodes": self.num_episodes, "tail_length": self.tail_length,
            "terminals": int(self.terminals.sum()), "timeouts": int(self.timeouts.sum()),
        }
        if len(rets):
            stats |= {
                "return_mean": float(rets.mean()), "return_std": float(rets.std()),
                "return_min": float(rets.min()), "return_max": float(rets.max()),
                "length_mean": float(self.episode_lengths.mean()),
            }
            try:
                stats["normalized_mean"] = float(normalized_score(self.env_id, float(rets.mean())))
            except ConfigError:
                stats["normalized_mean"] = None
        else:
            stats |= dict.fromkeys(("return_mean", "return_std", "return_min", "return_max", "length_mean",
                                    "normalized_mean"))
        return stats

    # ------------------------------------------------------------------ identity
    def digest(self) -> str:
        """sha256 over ``modhub.dataset/1``, ``{"env_id": ...}`` and the six arrays in :data:`ARRAY_FIELDS` order.

        Each array is framed by name, explicit little-endian dtype and shape, then its contiguous
        little-endian bytes (see :mod:`modhub.data.canonical`): stable across runs and machines,
        different after any change to a value, dtype, shape or the env id. Metadata is excluded.
        """
        return self._digest

    @cached_property
    def _digest(self) -> str:
        return hash_arrays(DATASET_FORMAT, {"env_id": self.env_id},
                           ((name, getattr(self, name)) for name in ARRAY_FIELDS))

    def arrays(self) -> dict[str, np.ndarray]:
        """The six arrays by name (read-only views, no copy)."""
        return {name: getattr(self, name) for name in ARRAY_FIELDS}

    # ------------------------------------------------------------------ derived datasets
    def replace(self, **changes: Any) -> OfflineDataset:
        """A new dataset with some fields replaced (validated like any other)."""
        return dataclasses.replace(self, **changes)

    def subset(self, indices: Sequence[int] | np.ndarray, *,
               metadata: Mapping[str, Any] | None = None) -> OfflineDataset:
        """Rows ``indices`` (integer indices or a boolean mask of length N), in the given order.

        Flags travel with their rows, so a subset that cuts episodes just has a different episode
        structure; use :meth:`head` or :meth:`complete_episodes` to keep episodes whole.
        """
        idx = np.asarray(indices)
        if idx.dtype == np.bool_:
            if idx.shape != (len(self),):
                raise DatasetFormatError(f"subset: boolean mask must have shape ({len(self)},), got {idx.shape}")
            idx = np.flatnonzero(idx)
        elif idx.dtype.kind not in "iu" and idx.size:
            raise DatasetFormatError(f"subset: indices must be integers or a boolean mask, got dtype {idx.dtype}")
        idx = idx.astype(np.int64).reshape(-1)
        if idx.size == 0:
            raise DatasetFormatError("subset: no rows selected (a dataset cannot be empty)")
        if idx.min() < -len(self) or idx.max() >= len(self):
            raise DatasetFormatError(f"subset: index out of range for a dataset of {len(self)} transitions")
        arrays = {name: arr[idx] for name, arr in self.arrays().items()}
        return OfflineDataset(**arrays, env_id=self.env_id,
                              metadata=dict(self.metadata) if metadata is None else metadata)

    def head(self, n: int) -> OfflineDataset:
        """The first ``n`` transitions (the trailing episode may become an incomplete tail)."""
        if not isinstance(n, int | np.integer) or n < 1:
            raise ConfigError(f"head: n must be a positive integer, got {n!r}")
        n = min(int(n), len(self))
        meta = dict(self.metadata) | {"head_of": self.digest(), "head_n": n} if n < len(self) else dict(self.metadata)
        return self.subset(np.arange(n), metadata=meta)

    def complete_episodes(self) -> OfflineDataset:
        """The dataset without its incomplete tail: D4RL's "truncate at the last complete episode"."""
        if not self.num_episodes:
            raise DatasetFormatError(f"complete_episodes: dataset for {self.env_id!r} has no complete episode "
                                     "(no terminal or timeout at all)")
        if self.tail_length == 0:
            return self
        return self.subset(np.arange(int(self.episode_ends[-1]) + 1))

    # ------------------------------------------------------------------ storage
    def to_tensors(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """``(arrays, meta)`` for a safetensors artifact: the six arrays plus a small JSON-able dict.

        ``meta`` holds the format tag, env id, free metadata, the digest (checked again on load)
        and the return summary, so the hub can show a dataset without reading its arrays.
        """
        meta = {
            "format": DATASET_FORMAT, "env_id": self.env_id, "metadata": dict(self.metadata),
            "digest": self.digest(), "obs_dim": self.obs_dim, "act_dim": self.act_dim,
            "summary": _json_safe(self.return_stats()),
        }
        return self.arrays(), meta

    @classmethod
    def from_tensors(cls, tensors: Mapping[str, Any], meta: Mapping[str, Any]) -> OfflineDataset:
        """Rebuild from :meth:`to_tensors` output (numpy arrays or torch tensors); verifies the digest."""
        if meta.get("format") != DATASET_FORMAT:
            raise DatasetFormatError(f"meta.format: expected {DATASET_FORMAT!r}, got {meta.get('format')!r}")
        missing = [name for name in ARRAY_FIELDS if name not in tensors]
        if missing:
            raise DatasetFormatError(f"dataset tensors: missing key(s) {', '.join(missing)}")
        extra = sorted(set(tensors) - set(ARRAY_FIELDS))
        if extra:
            raise DatasetFormatError(f"dataset tensors: unexpected key(s) {', '.join(extra)}")
        arrays = {name: _to_numpy(tensors[name]) for name in ARRAY_FIELDS}
        ds = cls(**arrays, env_id=str(meta.get("env_id", "")), metadata=dict(meta.get("metadata") or {}))
        want = meta.get("digest")
        if want is not None and want != ds.digest():
            raise DatasetFormatError(f"dataset digest mismatch: stored {want}, content hashes to {ds.digest()}")
        return ds


def _to_numpy(value: Any) -> np.ndarray:
    """Numpy view of a numpy array or a CPU torch tensor (safetensors may hand back either)."""
    if hasattr(value, "detach") and hasattr(value, "numpy"):
        return cast(np.ndarray, value.detach().cpu().numpy())
    return np.asarray(value)


def _json_safe(obj: Any) -> Any:
    """Replace non-finite floats by ``None`` so the summary always serialises."""
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def concat(datasets: Sequence[OfflineDataset], *, truncate_incomplete: bool = False,
           metadata: Mapping[str, Any] | None = None) -> OfflineDataset:
    """Concatenate datasets of one environment (e.g. D4RL's medium-expert = medium + expert).

    Every part but the last must end on an episode boundary, or its incomplete tail would run
    into the next part's first episode. ``truncate_incomplete=True`` drops such tails first (the
    D4RL recipe: "medium truncated at its last complete episode"); otherwise it is an error.
    The result's metadata records the parts' digests and sizes under ``concat_of``.
    """
    parts = list(datasets)
    if not parts:
        raise ConfigError("concat: need at least one dataset")
    first = parts[0]
    for i, ds in enumerate(parts[1:], start=1):
        if ds.env_id != first.env_id:
            raise ConfigError(f"concat: part {i} is from env {ds.env_id!r}, part 0 from {first.env_id!r}")
        if (ds.obs_dim, ds.act_dim) != (first.obs_dim, first.act_dim):
            raise DatasetFormatError(f"concat: part {i} has obs/act dims ({ds.obs_dim}, {ds.act_dim}), "
                                     f"part 0 has ({first.obs_dim}, {first.act_dim})")
    used: list[OfflineDataset] = []
    for i, ds in enumerate(parts):
        if i < len(parts) - 1 and ds.tail_length:
            if not truncate_incomplete:
                raise DatasetFormatError(f"concat: part {i} ends with an incomplete episode of {ds.tail_length} "
                                         "transitions; pass truncate_incomplete=True to drop it")
            ds = ds.complete_episodes()
        used.append(ds)
    arrays = {name: np.concatenate([getattr(ds, name) for ds in used]) for name in ARRAY_FIELDS}
    meta = {"concat_of": [{"digest": ds.digest(), "size": len(ds)} for ds in used]}
    if metadata is not None:
        meta = dict(metadata) | meta
    return OfflineDataset(**arrays, env_id=first.env_id, metadata=meta)
