from __future__ import annotations

import numpy as np
import pytest

from modhub.compose.distances import coverage, frechet_distance, mmd_rbf
from modhub.errors import ShapeMismatch


def _gauss(n: int, d: int, shift: float, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=(n, d)) + shift


def test_frechet_matches_closed_form_for_shifted_gaussians() -> None:
    x, y = _gauss(4000, 3, 0.0, 0), _gauss(4000, 3, 2.0, 1)
    # same covariance (identity), mean shift 2 per dimension -> |dmu|^2 = 12
    assert frechet_distance(x, y) == pytest.approx(12.0, rel=0.08)
    assert frechet_distance(x, _gauss(4000, 3, 0.0, 2)) < 0.05


def test_frechet_sees_covariance_change() -> None:
    x = _gauss(4000, 2, 0.0, 0)
    y = _gauss(4000, 2, 0.0, 1) * 3.0  # std 3: Tr(I + 9I - 2*3I) = 2*(1+9-6) = 8
    assert frechet_distance(x, y) == pytest.approx(8.0, rel=0.1)


def test_mmd_is_near_zero_for_same_distribution_and_grows_with_shift() -> None:
    same = mmd_rbf(_gauss(500, 4, 0.0, 0), _gauss(500, 4, 0.0, 1))
    small = mmd_rbf(_gauss(500, 4, 0.0, 0), _gauss(500, 4, 0.5, 1))
    large = mmd_rbf(_gauss(500, 4, 0.0, 0), _gauss(500, 4, 2.0, 1))
    assert abs(same) < 0.01
    assert same < small < large


def test_mmd_detects_bimodal_vs_gaussian_with_equal_moments() -> None:
    rng = np.random.default_rng(3)
    bimodal = np.concatenate([rng.normal(-1, 0.1, (400, 1)), rng.normal(1, 0.1, (400, 1))])
    gauss = rng.normal(0, float(bimodal.std()), (800, 1))
    assert frechet_distance(bimodal, gauss) < 0.05  # same mean and variance: FD is blind
    null = abs(mmd_rbf(gauss, rng.normal(0, float(bimodal.std()), (800, 1))))
    assert mmd_rbf(bimodal, gauss) > 10 * max(null, 1e-3)  # MMD is not


def test_coverage_same_distribution_is_near_quantile_and_drops_off_support() -> None:
    ref = _gauss(1500, 3, 0.0, 0)
    inside, radius = coverage(_gauss(1500, 3, 0.0, 1), ref, quantile=0.95)
    assert radius > 0
    assert inside > 0.85
    outside, _ = coverage(_gauss(1500, 3, 4.0, 2), ref, quantile=0.95)
    assert outside < 0.1


def test_shape_errors_are_specific() -> None:
    with pytest.raises(ShapeMismatch, match="different dimensions: 3 vs 4"):
        frechet_distance(np.zeros((5, 3)), np.zeros((5, 4)))
    with pytest.raises(ShapeMismatch, match="2-D"):
        mmd_rbf(np.zeros(5), np.zeros((5, 1)))
