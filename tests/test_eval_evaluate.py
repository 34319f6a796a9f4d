"""evaluate(): D4RL-normalised scores, bootstrap intervals, JSON round trip, seeds and env record."""

from __future__ import annotations

import json

import numpy as np
import pytest

from modhub.errors import ConfigError
from modhub.eval import EvalResult, bootstrap_ci, evaluate

pytest.importorskip("gymnasium")
pytest.importorskip("mujoco")

HOPPER_MIN, HOPPER_MAX = -20.272305, 3234.3  # d4rl/infos.py REF_MIN_SCORE / REF_MAX_SCORE for hopper


def _gait(obs: np.ndarray) -> np.ndarray:
    """A fixed, deterministic feedback policy: actions depend on the observation only."""
    w = np.linspace(-1.0, 1.0, obs.shape[1] * 3, dtype=np.float32).reshape(obs.shape[1], 3)
    return np.tanh(obs @ w)


def test_normalised_score_follows_the_d4rl_formula() -> None:
    res = evaluate(_gait, "Hopper-v5", episodes=4, seed=7, num_envs=2)
    returns = np.asarray(res.returns)
    expected = 100.0 * (returns - HOPPER_MIN) / (HOPPER_MAX - HOPPER_MIN)
    assert res.normalized_scores is not None and res.normalized_score is not None
    np.testing.assert_allclose(res.normalized_scores, expected, rtol=1e-12)
    assert res.normalized_score == pytest.approx(expected.mean())
    assert res.normalized_std == pytest.approx(expected.std())
    assert res.return_mean == pytest.approx(returns.mean()) and res.return_std == pytest.approx(returns.std())
    lo, hi = res.normalized_ci95 or (np.nan, np.nan)
    assert lo <= res.normalized_score <= hi
    assert res.seeds == [7, 8, 9, 10] and res.env.env_id == "Hopper-v5" and res.env_version == "v5"
    assert res.lengths == [int(x) for x in res.lengths] and sum(res.lengths) <= res.env_steps
    # vectorisation does not change the result
    solo = evaluate(_gait, "Hopper-v5", episodes=4, seed=7, num_envs=1)
    np.testing.assert_allclose(solo.returns, res.returns, rtol=1e-6)


def test_result_is_json_serialisable_and_round_trips() -> None:
    res = evaluate(_gait, "Hopper-v5", episodes=2, seed=0, num_envs=2, progress=True)
    text = res.model_dump_json()
    data = json.loads(text)
    assert data["normalized_score"] == res.normalized_score and data["env"]["mujoco_version"]
    assert EvalResult.model_validate_json(text) == res
    assert "Hopper-v5" in res.summary() and "score" in res.summary()


def test_env_without_reference_scores_reports_raw_returns_only() -> None:
    res = evaluate(lambda obs: np.zeros((obs.shape[0], 1), np.float32), "Pendulum-v1", episodes=2, seed=0, num_envs=2)
    assert res.normalized_score is None and res.normalized_scores is None and res.normalized_ci95 is None
    assert res.env.mujoco_version is None and res.lengths == [200, 200]
    assert "score" not in res.summary()


def test_bootstrap_ci_is_reproducible_and_sensible() -> None:
    rng = np.random.default_rng(1)
    x = rng.normal(10.0, 2.0, size=50)
    lo, hi = bootstrap_ci(x)
    assert (lo, hi) == bootstrap_ci(x)
    assert lo < x.mean() < hi
    half = 1.96 * x.std() / np.sqrt(x.size)  # normal-theory half width; bootstrap should be close
    assert (hi - lo) / 2 == pytest.approx(half, rel=0.15)
    assert bootstrap_ci([3.0]) == (3.0, 3.0)
    assert bootstrap_ci(x, 0.5)[1] - bootstrap_ci(x, 0.5)[0] < hi - lo
    with pytest.raises(ConfigError):
        bootstrap_ci([])
    with pytest.raises(ConfigError):
        bootstrap_ci(x, 1.5)
