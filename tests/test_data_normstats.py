"""NormStats: each convention's numbers, application and inversion, digest sharing, storage."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from safetensors.numpy import load_file, save_file

from modhub.data import NormStats, OfflineDataset
from modhub.data.synthetic import toy_dataset
from modhub.errors import ConfigError, DatasetFormatError, ShapeMismatch


@pytest.fixture
def ds() -> OfflineDataset:
    return toy_dataset(12, seed=7)


def test_zscore_numbers_and_floor(ds: OfflineDataset) -> None:
    obs = ds.observations.copy()
    obs[:, 1] = 3.0  # a constant dimension: std 0 must be floored, not divided by
    d = ds.replace(observations=obs)
    st = NormStats.compute(d, obs="zscore", std_floor=1e-2)
    o64 = obs.astype(np.float64)
    assert np.allclose(st.obs_mean, o64.mean(0), atol=1e-6)
    assert st.obs_std[1] == np.float32(1e-2)
    assert st.obs_std[0] == pytest.approx(o64[:, 0].std(), rel=1e-6)
    z = st.normalize_obs(obs)
    assert z.dtype == np.float32 and np.all(np.isfinite(z))
    assert np.abs(z[:, 0].mean()) < 1e-5 and z[:, 0].std() == pytest.approx(1.0, rel=1e-5)
    assert np.allclose(st.denormalize_obs(z), obs, atol=1e-5)
    assert np.array_equal(st.act_low, ds.actions.min(0)) and np.array_equal(st.act_high, ds.actions.max(0))


def test_raw_is_identity_and_torch_works(ds: OfflineDataset) -> None:
    st = NormStats.compute(ds, obs="raw", reward="raw")
    assert np.array_equal(st.normalize_obs(ds.observations), ds.observations)
    assert np.array_equal(st.normalize_reward(ds.rewards), ds.rewards)
    z = NormStats.compute(ds)
    t = torch.from_numpy(ds.observations.copy())
    assert torch.allclose(z.normalize_obs(t), torch.from_numpy(z.normalize_obs(ds.observations)))
    assert z.normalize_obs(t).dtype == torch.float32
    with pytest.raises(ShapeMismatch, match="last dimension"):
        z.normalize_obs(np.zeros((2, ds.obs_dim + 1), np.float32))


def test_reward_return_range_matches_cleandiffuser(ds: OfflineDataset) -> None:
    st = NormStats.compute(ds, reward="return_range")
    rets = ds.episode_returns
    assert st.reward_scale == pytest.approx(1000.0 / (rets.max() - rets.min()), rel=1e-6)
    assert st.reward_shift == 0.0
    scaled = ds.replace(rewards=st.normalize_reward(ds.rewards).astype(np.float32))
    assert scaled.episode_returns.max() - scaled.episode_returns.min() == pytest.approx(1000.0, rel=1e-4)


def test_reward_minmax_maps_to_minus_one_one(ds: OfflineDataset) -> None:
    st = NormStats.compute(ds, reward="minmax")
    r = st.normalize_reward(ds.rewards.astype(np.float64))
    assert r.min() == pytest.approx(-1.0, abs=1e-5) and r.max() == pytest.approx(1.0, abs=1e-5)
    assert np.allclose(st.denormalize_reward(r), ds.rewards, atol=1e-4)


def test_degenerate_reward_conventions_refused(ds: OfflineDataset) -> None:
    flat = ds.replace(rewards=np.ones(len(ds), np.float32), terminals=np.zeros(len(ds), bool),
                      timeouts=np.eye(1, len(ds), len(ds) - 1, dtype=bool)[0])
    with pytest.raises(ConfigError, match=r"minmax.*rewards that vary"):
        NormStats.compute(flat, reward="minmax")
    with pytest.raises(ConfigError, match=r"return_range.*different returns"):
        NormStats.compute(flat, reward="return_range")
    with pytest.raises(ConfigError, match="convention 'median' unknown"):
        NormStats.compute(ds, reward="median")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="std_floor"):
        NormStats.compute(ds, std_floor=0.0)


def test_same_data_same_digest_any_change_another(ds: OfflineDataset) -> None:
    a = NormStats.compute(ds, reward="return_range")
    b = NormStats.compute(toy_dataset(12, seed=7), reward="return_range")
    assert a.digest() == b.digest()
    others = {
        NormStats.compute(ds, reward="raw").digest(),
        NormStats.compute(ds, obs="raw", reward="return_range").digest(),
        NormStats.compute(ds, reward="return_range", std_floor=1e-2).digest(),
        NormStats.compute(ds.head(len(ds) - 5), reward="return_range").digest(),
        NormStats.compute(ds, reward="return_range", action_low=-2.0, action_high=2.0).digest(),
    }
    assert a.digest() not in others and len(others) == 5


def test_tensors_round_trip(tmp_path, ds: OfflineDataset) -> None:  # type: ignore[no-untyped-def]
    st = NormStats.compute(ds, reward="minmax", action_low=-1.0, action_high=1.0)
    arrays, meta = st.to_tensors()
    assert set(arrays) == {"obs_mean", "obs_std", "act_low", "act_high", "reward_affine"}
    save_file(arrays, str(tmp_path / "n.safetensors"))
    back = NormStats.from_tensors(load_file(str(tmp_path / "n.safetensors")), meta)
    assert back.digest() == st.digest() and back.reward_convention == "minmax"
    assert np.array_equal(back.act_low, -np.ones(ds.act_dim, np.float32))
    bad = dict(arrays, obs_mean=arrays["obs_mean"] + 1)
    with pytest.raises(DatasetFormatError, match="digest mismatch"):
        NormStats.from_tensors(bad, meta)
    with pytest.raises(DatasetFormatError, match="missing key"):
        NormStats.from_tensors({k: v for k, v in arrays.items() if k != "obs_std"}, meta)


def test_constructor_validation() -> None:
    with pytest.raises(ConfigError, match="obs_std: must be positive"):
        NormStats(obs_convention="zscore", reward_convention="raw", obs_mean=[0.0], obs_std=[0.0], act_low=[-1.0],
                  act_high=[1.0], reward_scale=1.0, reward_shift=0.0)
    with pytest.raises(ShapeMismatch, match="obs_std: expected shape"):
        NormStats(obs_convention="zscore", reward_convention="raw", obs_mean=[0.0, 1.0], obs_std=[1.0],
                  act_low=[-1.0], act_high=[1.0], reward_scale=1.0, reward_shift=0.0)
    with pytest.raises(ConfigError, match="act_low exceeds act_high"):
        NormStats.identity(2, act_low=[1.0], act_high=[-1.0])
    with pytest.raises(ConfigError, match="reward_scale: must be non-zero"):
        NormStats(obs_convention="raw", reward_convention="raw", obs_mean=[0.0], obs_std=[1.0], act_low=[-1.0],
                  act_high=[1.0], reward_scale=0.0, reward_shift=0.0)
    ident = NormStats.identity(3, act_low=-1.0, act_high=1.0)
    assert ident.obs_dim == 3 and ident.act_dim == 1
