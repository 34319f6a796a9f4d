"""BatchSampler: shapes and semantics, determinism, exact resume, normalisation, throughput (slow)."""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch

from modhub.data import BatchSampler, NormStats, OfflineDataset
from modhub.data.sampler import BATCH_KEYS, next_observation_rows
from modhub.data.synthetic import toy_dataset
from modhub.errors import ConfigError, ShapeMismatch


def test_batch_shapes_and_row_consistency() -> None:
    ds = toy_dataset(10, seed=1)
    batch = BatchSampler(ds, 64, seed=0).sample()
    assert tuple(batch) == BATCH_KEYS
    assert batch["obs"].shape == (64, ds.obs_dim) and batch["act"].shape == (64, ds.act_dim)
    assert batch["rew"].shape == (64, 1) and batch["not_done"].shape == (64, 1)
    assert all(t.dtype == torch.float32 for t in batch.values())
    # every row is a real transition: look it up by its observation
    obs_rows = {r.tobytes(): i for i, r in enumerate(ds.observations)}
    for k in range(64):
        i = obs_rows[batch["obs"][k].numpy().tobytes()]
        assert np.array_equal(batch["next_obs"][k].numpy(), ds.next_observations[i])
        assert batch["rew"][k, 0].item() == ds.rewards[i]
        assert batch["not_done"][k, 0].item() == float(not ds.terminals[i])


def test_timeouts_bootstrap_terminals_do_not() -> None:
    ds = toy_dataset(20, seed=0)
    s = BatchSampler(ds, 4096, seed=3)
    nd = s.column("not_done")[:, 0].numpy()
    assert np.array_equal(nd == 0, ds.terminals)
    assert (nd[ds.timeouts] == 1).all() and ds.timeouts.any()


def test_same_seed_same_stream_other_seed_other() -> None:
    ds = toy_dataset(10, seed=1)
    a, b, c = BatchSampler(ds, 32, seed=7), BatchSampler(ds, 32, seed=7), BatchSampler(ds, 32, seed=8)
    for _ in range(5):
        x, y, z = a.sample(), b.sample(), c.sample()
        assert all(torch.equal(x[k], y[k]) for k in BATCH_KEYS)
    assert not torch.equal(x["obs"], z["obs"])
    torch.manual_seed(123)  # global RNG is irrelevant to the stream
    assert torch.equal(BatchSampler(ds, 32, seed=7).sample()["obs"], BatchSampler(ds, 32, seed=7).sample()["obs"])


def test_state_dict_resumes_exactly() -> None:
    ds = toy_dataset(10, seed=1)
    ref = BatchSampler(ds, 16, seed=2)
    stream = [ref.sample() for _ in range(6)]
    s = BatchSampler(ds, 16, seed=2)
    for _ in range(3):
        s.sample()
    state = s.state_dict()
    resumed = BatchSampler(ds, 16, seed=99)  # the seed is overridden by the state
    resumed.load_state_dict(state)
    assert resumed.batches_drawn == 3
    for k in range(3, 6):
        got = resumed.sample()
        assert all(torch.equal(got[key], stream[k][key]) for key in BATCH_KEYS)
    with pytest.raises(ConfigError, match="batch_size"):
        BatchSampler(ds, 8, seed=2).load_state_dict(state)
    with pytest.raises(ConfigError, match="dataset_digest"):
        BatchSampler(ds.head(100), 16, seed=2).load_state_dict({**state, "size": 100})


def test_normstats_applied_once() -> None:
    ds = toy_dataset(10, seed=1)
    st = NormStats.compute(ds, reward="minmax")
    raw = BatchSampler(ds, 32, seed=4).sample()
    norm = BatchSampler(ds, 32, seed=4, normstats=st).sample()
    assert torch.allclose(norm["obs"], st.normalize_obs(raw["obs"]), atol=1e-6)
    assert torch.allclose(norm["next_obs"], st.normalize_obs(raw["next_obs"]), atol=1e-6)
    assert torch.allclose(norm["rew"], st.normalize_reward(raw["rew"]), atol=1e-6)
    assert torch.equal(norm["act"], raw["act"])
    with pytest.raises(ShapeMismatch):
        BatchSampler(toy_dataset(3, obs_dim=5), 8, seed=0, normstats=st)
    with pytest.raises(ConfigError, match="batch_size"):
        BatchSampler(ds, 0, seed=0)


@pytest.mark.slow
def test_throughput_hopper_shapes() -> None:
    """Batch 256 from 1M Hopper-shaped transitions (obs 11, act 3); prints samples/s."""
    rng = np.random.default_rng(0)
    n = 1_000_000
    obs = rng.standard_normal((n, 11), dtype=np.float32)
    ds = OfflineDataset(observations=obs, actions=rng.uniform(-1, 1, (n, 3)).astype(np.float32),
                        rewards=rng.standard_normal(n, dtype=np.float32), next_observations=obs,
                        terminals=rng.random(n) < 1e-3, timeouts=np.zeros(n, bool), env_id="Hopper-v5")
    s = BatchSampler(ds, 256, seed=0)
    for _ in range(100):
        s.sample()
    steps = 5000
    t0 = time.perf_counter()
    for _ in range(steps):
        s.sample()
    dt = time.perf_counter() - t0
    rate = steps * 256 / dt
    print(f"BatchSampler: {steps / dt:.0f} batches/s, {rate:.3g} samples/s (batch 256, 1M x Hopper shapes)")
    assert rate > 1e6


def _packed_reference(ds: OfflineDataset, batch: int, seed: int, st: NormStats | None, draws: int) -> list[dict]:
    """What the sampler must return: the transitions its generator draws, gathered field by field."""
    gen = torch.Generator().manual_seed(seed)
    out = []
    for _ in range(draws):
        idx = torch.randint(0, len(ds), (batch,), generator=gen).numpy()
        obs, nxt = ds.observations[idx], ds.next_observations[idx]
        rew = ds.rewards.reshape(-1)[idx].astype(np.float32)
        if st is not None:
            obs, nxt = (x.copy() for x in (obs, nxt))
            st.normalize_obs_into(ds.observations[idx], obs)
            st.normalize_obs_into(ds.next_observations[idx], nxt)
            st.normalize_reward_into(ds.rewards.reshape(-1)[idx], rew)
        out.append({"obs": obs, "act": ds.actions[idx], "rew": rew[:, None], "next_obs": nxt,
                    "not_done": (~ds.terminals[idx]).astype(np.float32)[:, None]})
    return out


@pytest.mark.parametrize("normalised", [False, True])
def test_observations_stored_once_with_bit_identical_batches(normalised: bool) -> None:
    """next_obs[i] == obs[i+1] inside episodes: one table, own rows only at episode ends."""
    ds = toy_dataset(10, seed=1)
    st = NormStats.compute(ds, reward="minmax") if normalised else None
    s = BatchSampler(ds, 64, seed=5, normstats=st)
    ends = int((ds.terminals | ds.timeouts).sum())
    assert s._obs.shape == (len(ds) + ends, ds.obs_dim)  # one own row per episode end, nothing else
    for got, want in zip([s.sample() for _ in range(4)], _packed_reference(ds, 64, 5, st, 4), strict=True):
        for key in BATCH_KEYS:
            assert np.array_equal(got[key].numpy(), want[key]), key
    assert np.array_equal(s.column("next_obs").numpy(), ds.next_observations if st is None
                          else st.normalize_obs(ds.next_observations))


def test_data_in_no_order_gets_every_next_observation_its_own_row() -> None:
    ds = toy_dataset(10, seed=1)
    perm = np.random.default_rng(0).permutation(len(ds))
    shuffled = OfflineDataset(observations=ds.observations[perm], actions=ds.actions[perm], rewards=ds.rewards[perm],
                              next_observations=ds.next_observations[perm], terminals=ds.terminals[perm],
                              timeouts=ds.timeouts[perm], env_id=ds.env_id)
    s = BatchSampler(shuffled, 32, seed=1)
    ends = ds.terminals | ds.timeouts
    kept_in_order = int(sum(perm[k + 1] == perm[k] + 1 and not ends[perm[k]] for k in range(len(ds) - 1)))
    assert kept_in_order == 2  # pairs the permutation left adjacent share their row, as they should
    assert s._obs.shape == (2 * len(ds) - kept_in_order, ds.obs_dim)
    for got, want in zip([s.sample() for _ in range(3)], _packed_reference(shuffled, 32, 1, None, 3), strict=True):
        assert all(np.array_equal(got[k].numpy(), want[k]) for k in BATCH_KEYS)


def test_signed_zero_is_not_the_same_observation() -> None:
    """Rows are matched bit for bit: -0.0 vs 0.0 keeps its own row, so batches stay bit-identical."""
    obs = np.array([[0.0, 1.0], [0.0, 2.0], [3.0, 4.0]], dtype=np.float32)
    nxt = np.array([[-0.0, 2.0], [3.0, 4.0], [5.0, 6.0]], dtype=np.float32)
    next_index, own = next_observation_rows(obs, nxt)
    assert own.tolist() == [0, 2] and next_index.tolist() == [3, 2, 4]
