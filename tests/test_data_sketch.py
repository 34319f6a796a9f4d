"""DatasetSketch: reproducible subsample, exact full-data statistics, exact normalisation, storage."""

from __future__ import annotations

import numpy as np
import pytest
from safetensors.numpy import load_file, save_file

from modhub.data import DatasetSketch, NormStats
from modhub.data.synthetic import toy_dataset
from modhub.errors import ConfigError, DatasetFormatError, ShapeMismatch


def test_reproducible_and_seed_dependent() -> None:
    ds = toy_dataset(40, seed=3)
    a = DatasetSketch.from_dataset(ds, size=256, seed=5)
    b = DatasetSketch.from_dataset(toy_dataset(40, seed=3), size=256, seed=5)
    c = DatasetSketch.from_dataset(ds, size=256, seed=6)
    assert a.digest() == b.digest() and np.array_equal(a.obs, b.obs)
    assert c.digest() != a.digest() and not np.array_equal(c.obs, a.obs)
    assert a.size == 256 and a.count == len(ds) and a.dataset_digest == ds.digest()


def test_subsample_rows_are_real_distinct_pairs() -> None:
    ds = toy_dataset(40, seed=3)
    sk = DatasetSketch.from_dataset(ds, size=300, seed=1)
    joint = np.concatenate([ds.observations, ds.actions], axis=1)
    rows = {r.tobytes(): i for i, r in enumerate(joint)}
    idx = [rows[r.astype(np.float32).tobytes()] for r in sk.pairs()]
    assert len(set(idx)) == 300 and idx == sorted(idx)  # without replacement, in dataset order
    small = DatasetSketch.from_dataset(ds.head(50), size=4096)
    assert small.size == 50 and np.array_equal(small.obs, ds.observations[:50])


def test_statistics_are_full_data() -> None:
    ds = toy_dataset(30, seed=8)
    sk = DatasetSketch.from_dataset(ds, size=64)
    joint = np.concatenate([ds.observations, ds.actions], axis=1).astype(np.float64)
    assert np.allclose(sk.mean, joint.mean(0))
    assert np.allclose(sk.cov, np.cov(joint, rowvar=False))
    assert np.allclose(sk.quantiles[0], joint.min(0)) and np.allclose(sk.quantiles[-1], joint.max(0))
    i = list(sk.quantile_levels).index(0.5)
    assert np.allclose(sk.quantiles[i], np.median(joint, axis=0))


def test_normalized_equals_sketch_of_normalized_data() -> None:
    ds = toy_dataset(30, seed=8)
    st = NormStats.compute(ds)
    direct = DatasetSketch.from_dataset(ds.replace(observations=st.normalize_obs(ds.observations)), size=128)
    mapped = DatasetSketch.from_dataset(ds, size=128).normalized(st)
    assert mapped.normstats_digest == st.digest()
    assert np.allclose(mapped.obs, direct.obs, atol=1e-5)
    assert np.allclose(mapped.mean, direct.mean, atol=1e-5)
    assert np.allclose(mapped.cov, direct.cov, atol=1e-4)
    assert np.allclose(mapped.quantiles, direct.quantiles, atol=1e-5)
    with pytest.raises(ConfigError, match="already normalised"):
        mapped.normalized(st)
    with pytest.raises(ShapeMismatch, match="differ from normstats"):
        DatasetSketch.from_dataset(toy_dataset(3, obs_dim=4)).normalized(st)


def test_tensors_round_trip_and_tamper(tmp_path) -> None:  # type: ignore[no-untyped-def]
    sk = DatasetSketch.from_dataset(toy_dataset(10, seed=2), size=100, seed=9)
    arrays, meta = sk.to_tensors()
    save_file(arrays, str(tmp_path / "s.safetensors"))
    back = DatasetSketch.from_tensors(load_file(str(tmp_path / "s.safetensors")), meta)
    assert back.digest() == sk.digest() and back.seed == 9
    with pytest.raises(DatasetFormatError, match="digest mismatch"):
        DatasetSketch.from_tensors(dict(arrays, mean=arrays["mean"] * 2), meta)
    with pytest.raises(DatasetFormatError, match="missing key"):
        DatasetSketch.from_tensors({k: v for k, v in arrays.items() if k != "cov"}, meta)


def test_bad_parameters() -> None:
    ds = toy_dataset(3)
    with pytest.raises(ConfigError, match="size"):
        DatasetSketch.from_dataset(ds, size=1)
    with pytest.raises(ConfigError, match="quantile levels"):
        DatasetSketch.from_dataset(ds, quantile_levels=(0.5, 0.2))
