"""Two-sample distances between state-action samples, for the composer's alignment checks.

The paper's section 5 shows that guidance trained on another data distribution usually hurts
(28 of 36 cross-dataset pairs degraded). These functions measure "another distribution" from
the small sketches stored with each dataset, never from whole datasets:

- :func:`frechet_distance`: the Fréchet distance between Gaussian fits (as in FID). Cheap,
  closed form, sensitive to shifts of mean and covariance, blind to multi-modality.
- :func:`mmd_rbf`: the unbiased squared maximum mean discrepancy with a Gaussian kernel and
  the median-heuristic bandwidth: a consistent test of *any* difference, on a few thousand points.
- :func:`coverage`: the share of query points that lie inside the reference sample's support,
  where "inside" means within the reference's own typical nearest-neighbour radius. This is the
  quantity closest to the paper's argument: a critic is only trustworthy on its data's support.

All inputs are ``(n, d)`` float arrays already in one common coordinate frame (the composer
z-scores both samples with the *guidance's* normalisation, so distances are in units of the
guidance data's standard deviations). Pure NumPy, deterministic, chunked to bound memory.
"""

from __future__ import annotations

import numpy as np

from modhub.errors import ShapeMismatch

_CHUNK = 1024


def _check_pair(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if x.ndim != 2 or y.ndim != 2:
        raise ShapeMismatch(f"samples must be 2-D (n, d); got shapes {x.shape} and {y.shape}")
    if x.shape[1] != y.shape[1]:
        raise ShapeMismatch(f"samples have different dimensions: {x.shape[1]} vs {y.shape[1]}")
    if len(x) < 2 or len(y) < 2:
        raise ShapeMismatch(f"need at least 2 points per sample; got {len(x)} and {len(y)}")
    return x, y


def _sqdist(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Squared Euclidean distances, clipped at 0 against cancellation."""
    d = (a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2.0 * (a @ b.T)
    out: np.ndarray = np.maximum(d, 0.0)
    return out


def frechet_from_moments(mu1: np.ndarray, cov1: np.ndarray, mu2: np.ndarray, cov2: np.ndarray) -> float:
    """``|mu1 - mu2|^2 + Tr(C1 + C2 - 2 (C1^1/2 C2 C1^1/2)^1/2)``: the Fréchet distance of two Gaussians."""
    # Tr sqrt(C1 C2) through the symmetric form, which eigvalsh handles stably.
    w, v = np.linalg.eigh(cov1)
    root = (v * np.sqrt(np.clip(w, 0.0, None))) @ v.T
    cross = np.sqrt(np.clip(np.linalg.eigvalsh(root @ cov2 @ root), 0.0, None)).sum()
    value = float(((mu1 - mu2) ** 2).sum() + np.trace(cov1) + np.trace(cov2) - 2.0 * cross)
    return max(value, 0.0)


def frechet_distance(x: np.ndarray, y: np.ndarray) -> float:
    """Fréchet distance between Gaussian fits of two samples (as in FID)."""
    x, y = _check_pair(x, y)
    return frechet_from_moments(x.mean(0), np.atleast_2d(np.cov(x, rowvar=False)),
                                y.mean(0), np.atleast_2d(np.cov(y, rowvar=False)))


def median_bandwidth(x: np.ndarray, y: np.ndarray, max_points: int = 2000) -> float:
    """Median pairwise distance of the pooled sample (the usual MMD kernel bandwidth)."""
    pooled = np.concatenate([x, y])[:max_points]
    d = np.sqrt(_sqdist(pooled, pooled))
    off = d[np.triu_indices(len(pooled), k=1)]
    med = float(np.median(off)) if off.size else 1.0
    return med if med > 0 else 1.0


def mmd_rbf(x: np.ndarray, y: np.ndarray, bandwidth: float | None = None) -> float:
    """Unbiased squared MMD with ``k(a, b) = exp(-|a-b|^2 / (2 h^2))``; ``h`` by median heuristic."""
    x, y = _check_pair(x, y)
    h = median_bandwidth(x, y) if bandwidth is None else float(bandwidth)
    gamma = 1.0 / (2.0 * h * h)

    def mean_kernel(a: np.ndarray, b: np.ndarray, same: bool) -> float:
        total = 0.0
        for i in range(0, len(a), _CHUNK):
            k = np.exp(-gamma * _sqdist(a[i : i + _CHUNK], b))
            if same:
                # drop the diagonal terms k(a_i, a_i) = 1 for the unbiased estimator
                idx = np.arange(i, min(i + _CHUNK, len(a)))
                k[idx - i, idx] = 0.0
            total += float(k.sum())
        n_pairs = len(a) * (len(b) - 1) if same else len(a) * len(b)
        return total / n_pairs

    return float(mean_kernel(x, x, True) + mean_kernel(y, y, True) - 2.0 * mean_kernel(x, y, False))


def nearest_distances(query: np.ndarray, reference: np.ndarray, *, exclude_self: bool = False) -> np.ndarray:
    """Distance from each query point to its nearest reference point (chunked brute force)."""
    out = np.empty(len(query))
    for i in range(0, len(query), _CHUNK):
        d = _sqdist(query[i : i + _CHUNK], reference)
        if exclude_self:
            idx = np.arange(i, min(i + _CHUNK, len(query)))
            d[idx - i, idx] = np.inf
        out[i : i + _CHUNK] = np.sqrt(d.min(1))
    return out


def coverage(query: np.ndarray, reference: np.ndarray, quantile: float = 0.95) -> tuple[float, float]:
    """Share of ``query`` inside ``reference``'s support, and the radius used.

    The radius is the ``quantile`` of the reference's own leave-one-out nearest-neighbour
    distances: by construction about ``quantile`` of a fresh sample from the *same*
    distribution falls inside, so coverage well below it means the query lies elsewhere.
    """
    query, reference = _check_pair(query, reference)
    if not 0.0 < quantile < 1.0:
        raise ValueError(f"quantile must be in (0, 1), got {quantile}")
    radius = float(np.quantile(nearest_distances(reference, reference, exclude_self=True), quantile))
    inside = nearest_distances(query, reference) <= radius
    return float(inside.mean()), radius
