"""A small, reproducible summary of a dataset's state-action distribution, stored beside the dataset.

The composer asks "was this guidance trained where this policy acts?" without loading two
datasets of a million rows each. A sketch answers from a few hundred kilobytes: a fixed-seed
uniform subsample of ``(s, a)`` pairs (for two-sample distances such as MMD and nearest-neighbour
coverage) plus full-data per-dimension quantiles, mean and covariance (for range overlap and
Gaussian/Fréchet comparisons, exact rather than estimated from the subsample).

Sketches are stored in raw coordinates; :meth:`DatasetSketch.normalized` maps one into any
:class:`~modhub.data.normstats.NormStats` frame exactly (the observation transform is a per-dimension
affine map, so quantiles, mean and covariance transform in closed form), which is how two
sketches are brought into the guidance's frame before comparing them.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np

from modhub.data.canonical import hash_arrays
from modhub.data.dataset import OfflineDataset, _to_numpy
from modhub.data.normstats import NormStats
from modhub.errors import ConfigError, DatasetFormatError, ShapeMismatch

SKETCH_FORMAT = "modhub.sketch/1"
DEFAULT_SKETCH_SIZE = 4096
DEFAULT_SKETCH_SEED = 0
#: Quantile levels: the extremes, the tails that matter for support overlap, and the quartiles.
DEFAULT_QUANTILES: tuple[float, ...] = (0.0, 0.001, 0.01, 0.05, 0.25, 0.5, 0.75, 0.95, 0.99, 0.999, 1.0)
_TENSOR_FIELDS = ("obs", "act", "quantile_levels", "quantiles", "mean", "cov")


def _ro(arr: Any, dtype: type[np.generic]) -> np.ndarray:
    out = np.array(_to_numpy(arr), dtype=dtype, order="C", copy=True)
    out.setflags(write=False)
    return out


@dataclass(frozen=True, eq=False)
class DatasetSketch:
    """Subsample ``obs``/``act`` (float32) and full-data statistics of the joint ``[s, a]`` vector (float64).

    ``quantiles`` has shape ``(len(quantile_levels), obs_dim + act_dim)``; ``mean`` and ``cov``
    are over all ``count`` transitions. ``normstats_digest`` is ``None`` for raw coordinates.
    """

    obs: np.ndarray
    act: np.ndarray
    quantile_levels: np.ndarray
    quantiles: np.ndarray
    mean: np.ndarray
    cov: np.ndarray
    count: int
    seed: int
    dataset_digest: str
    env_id: str
    normstats_digest: str | None = None

    def __post_init__(self) -> None:
        for name, dtype in (("obs", np.float32), ("act", np.float32), ("quantile_levels", np.float64),
                            ("quantiles", np.float64), ("mean", np.float64), ("cov", np.float64)):
            object.__setattr__(self, name, _ro(getattr(self, name), dtype))
        if self.obs.ndim != 2 or self.act.ndim != 2 or self.obs.shape[0] != self.act.shape[0] or not len(self.obs):
            raise ShapeMismatch(f"sketch: obs {self.obs.shape} and act {self.act.shape} must be (n, d) "
                                "with the same n > 0")
        d = self.obs_dim + self.act_dim
        q = len(self.quantile_levels)
        expected = {"quantile_levels": (q,), "quantiles": (q, d), "mean": (d,), "cov": (d, d)}
        for name, shape in expected.items():
            if getattr(self, name).shape != shape:
                raise ShapeMismatch(f"sketch.{name}: expected shape {shape}, got {getattr(self, name).shape}")
        if int(self.count) < len(self.obs):
            raise ShapeMismatch(f"sketch: count {self.count} is smaller than the subsample ({len(self.obs)})")
        object.__setattr__(self, "count", int(self.count))
        object.__setattr__(self, "seed", int(self.seed))

    @property
    def obs_dim(self) -> int:
        return int(self.obs.shape[1])

    @property
    def act_dim(self) -> int:
        return int(self.act.shape[1])

    @property
    def size(self) -> int:
        return int(self.obs.shape[0])

    def pairs(self) -> np.ndarray:
        """The subsample as one ``(n, obs_dim + act_dim)`` float64 array, the input of the two-sample distances."""
        return np.concatenate([self.obs, self.act], axis=1).astype(np.float64)

    # ------------------------------------------------------------------ building
    @classmethod
    def from_dataset(cls, dataset: OfflineDataset, *, size: int = DEFAULT_SKETCH_SIZE, seed: int = DEFAULT_SKETCH_SEED,
                     quantile_levels: tuple[float, ...] = DEFAULT_QUANTILES) -> DatasetSketch:
        """Sketch of ``dataset``: ``size`` rows drawn uniformly without replacement by ``default_rng(seed)``.

        The rows are kept in dataset order (sorted indices), so the result depends only on the
        data, ``size`` and ``seed``. A dataset smaller than ``size`` is taken whole.
        """
        if not isinstance(size, int) or size < 2:
            raise ConfigError(f"sketch: size must be an integer >= 2, got {size!r}")
        levels = np.asarray(quantile_levels, dtype=np.float64)
        if levels.ndim != 1 or not levels.size or (levels < 0).any() or (levels > 1).any() or \
                (np.diff(levels) <= 0).any():
            raise ConfigError(f"sketch: quantile levels must be increasing values in [0, 1], got {quantile_levels}")
        n = len(dataset)
        idx = np.arange(n) if n <= size else np.sort(np.random.default_rng(seed).choice(n, size=size, replace=False))
        joint = np.concatenate([dataset.observations, dataset.actions], axis=1).astype(np.float64)
        cov = np.atleast_2d(np.cov(joint, rowvar=False, bias=False)) if n > 1 else np.zeros((joint.shape[1],) * 2)
        return cls(obs=dataset.observations[idx], act=dataset.actions[idx], quantile_levels=levels,
                   quantiles=np.quantile(joint, levels, axis=0), mean=joint.mean(axis=0), cov=cov, count=n,
                   seed=seed, dataset_digest=dataset.digest(), env_id=dataset.env_id)

    def normalized(self, stats: NormStats) -> DatasetSketch:
        """The sketch in ``stats``'s observation frame (actions unchanged), computed exactly."""
        if self.normstats_digest is not None:
            raise ConfigError(f"sketch: already normalised (normstats {self.normstats_digest[:12]}); "
                              "normalise the raw sketch instead")
        if (stats.obs_dim, stats.act_dim) != (self.obs_dim, self.act_dim):
            raise ShapeMismatch(f"sketch: dims ({self.obs_dim}, {self.act_dim}) differ from normstats "
                                f"({stats.obs_dim}, {stats.act_dim})")
        shift = np.concatenate([stats.obs_mean.astype(np.float64), np.zeros(self.act_dim)])
        scale = np.concatenate([stats.obs_std.astype(np.float64), np.ones(self.act_dim)])
        return DatasetSketch(
            obs=stats.normalize_obs(self.obs), act=self.act, quantile_levels=self.quantile_levels,
            quantiles=(self.quantiles - shift) / scale, mean=(self.mean - shift) / scale,
            cov=self.cov / np.outer(scale, scale), count=self.count, seed=self.seed,
            dataset_digest=self.dataset_digest, env_id=self.env_id, normstats_digest=stats.digest())

    # ------------------------------------------------------------------ identity and storage
    def _header(self) -> dict[str, Any]:
        return {"count": self.count, "seed": self.seed, "dataset_digest": self.dataset_digest, "env_id": self.env_id,
                "normstats_digest": self.normstats_digest}

    def digest(self) -> str:
        """sha256 over ``modhub.sketch/1``, the header fields and the six arrays in fixed order."""
        return self._digest

    @cached_property
    def _digest(self) -> str:
        return hash_arrays(SKETCH_FORMAT, self._header(), ((name, getattr(self, name)) for name in _TENSOR_FIELDS))

    def to_tensors(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        return ({name: getattr(self, name) for name in _TENSOR_FIELDS},
                {"format": SKETCH_FORMAT, **self._header(), "digest": self.digest()})

    @classmethod
    def from_tensors(cls, tensors: Mapping[str, Any], meta: Mapping[str, Any]) -> DatasetSketch:
        if meta.get("format") != SKETCH_FORMAT:
            raise DatasetFormatError(f"meta.format: expected {SKETCH_FORMAT!r}, got {meta.get('format')!r}")
        missing = [k for k in _TENSOR_FIELDS if k not in tensors]
        if missing:
            raise DatasetFormatError(f"sketch tensors: missing key(s) {', '.join(missing)}")
        try:
            sketch = cls(**{k: tensors[k] for k in _TENSOR_FIELDS}, count=meta["count"], seed=meta["seed"],
                         dataset_digest=meta["dataset_digest"], env_id=meta["env_id"],
                         normstats_digest=meta.get("normstats_digest"))
        except KeyError as exc:
            raise DatasetFormatError(f"sketch meta: missing key {exc.args[0]!r}") from exc
        want = meta.get("digest")
        if want is not None and want != sketch.digest():
            raise DatasetFormatError(f"sketch digest mismatch: stored {want}, content hashes to {sketch.digest()}")
        return sketch
