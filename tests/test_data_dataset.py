"""OfflineDataset: validation, episode structure, digest stability/sensitivity, derived datasets, storage."""

from __future__ import annotations

import hashlib
import subprocess
import sys

import numpy as np
import pytest
import torch
from safetensors.numpy import load_file, save_file

from modhub.config import canonical_json
from modhub.data import OfflineDataset, concat
from modhub.data.synthetic import toy_dataset
from modhub.errors import ConfigError, DatasetFormatError


def _arrays(n: int = 6, obs_dim: int = 2, act_dim: int = 1) -> dict[str, np.ndarray]:
    obs = np.arange(n * obs_dim, dtype=np.float32).reshape(n, obs_dim)
    return {
        "observations": obs, "actions": np.full((n, act_dim), 0.5, dtype=np.float32),
        "rewards": np.arange(n, dtype=np.float32), "next_observations": obs + 1,
        "terminals": np.zeros(n, dtype=np.bool_), "timeouts": np.zeros(n, dtype=np.bool_),
    }


def _make(**overrides: object) -> OfflineDataset:
    arrays: dict[str, object] = dict(_arrays())
    arrays.update(overrides)
    env_id = arrays.pop("env_id", "Toy-v0")
    return OfflineDataset(**arrays, env_id=env_id)  # type: ignore[arg-type]


def test_episode_boundaries_returns_and_tail() -> None:
    a = _arrays(8)
    a["terminals"][2] = True   # episode 0: rows 0-2, terminal
    a["timeouts"][5] = True    # episode 1: rows 3-5, timeout (not a terminal)
    ds = OfflineDataset(**a, env_id="Toy-v0")  # rows 6-7: incomplete tail
    assert ds.episode_ends.tolist() == [2, 5]
    assert ds.episode_starts.tolist() == [0, 3]
    assert ds.episode_lengths.tolist() == [3, 3]
    assert ds.episode_returns.tolist() == [0 + 1 + 2, 3 + 4 + 5]
    assert ds.num_episodes == 2 and ds.tail_length == 2
    stats = ds.return_stats()
    assert stats["episodes"] == 2 and stats["terminals"] == 1 and stats["timeouts"] == 1
    assert stats["return_mean"] == pytest.approx(7.5) and stats["normalized_mean"] is None


def test_normalized_mean_uses_d4rl_reference_scores() -> None:
    a = _arrays(4)
    a["timeouts"][3] = True
    ds = OfflineDataset(**a, env_id="hopper-medium-v2")
    lo, hi = -20.272305, 3234.3
    assert ds.return_stats()["normalized_mean"] == pytest.approx(100 * (6 - lo) / (hi - lo))


def test_arrays_are_copied_and_read_only() -> None:
    a = _arrays()
    ds = OfflineDataset(**a, env_id="Toy-v0")
    before = ds.digest()
    a["rewards"][0] = 99.0  # the caller's array changes; the dataset must not
    assert ds.rewards[0] == 0.0 and ds.digest() == before
    with pytest.raises(ValueError):
        ds.rewards[0] = 1.0


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ({"observations": np.zeros((6, 2), dtype=np.float64)}, "observations: expected dtype float32"),
        ({"terminals": np.zeros(6, dtype=np.float32)}, "terminals: expected dtype bool"),
        ({"rewards": np.zeros(5, dtype=np.float32)}, "rewards: expected shape (6,)"),
        ({"rewards": np.zeros((6, 1), dtype=np.float32)}, "rewards: expected shape (6,)"),
        ({"actions": np.zeros(6, dtype=np.float32)}, "actions: expected rank 2"),
        ({"next_observations": np.zeros((6, 3), dtype=np.float32)}, "next_observations: expected shape (6, 2)"),
        ({"env_id": ""}, "env_id"),
    ],
)
def test_invalid_arrays_are_named(override: dict[str, object], message: str) -> None:
    with pytest.raises(DatasetFormatError) as err:
        _make(**override)
    assert message in str(err.value)


def test_nan_and_inf_are_rejected_with_row() -> None:
    obs = _arrays()["observations"].copy()
    obs[4, 1] = np.nan
    with pytest.raises(DatasetFormatError, match=r"observations: 1 non-finite value\(s\) \(NaN\), first at row 4"):
        _make(observations=obs)
    rew = _arrays()["rewards"].copy()
    rew[2] = np.inf
    with pytest.raises(DatasetFormatError, match=r"rewards: .*inf.*row 2"):
        _make(rewards=rew)


def test_empty_dataset_and_bad_metadata_rejected() -> None:
    empty = {k: v[:0] for k, v in _arrays().items()}
    with pytest.raises(DatasetFormatError, match="no transitions"):
        OfflineDataset(**empty, env_id="Toy-v0")
    with pytest.raises(DatasetFormatError, match="metadata"):
        OfflineDataset(**_arrays(), env_id="Toy-v0", metadata={"x": object()})
    with pytest.raises(DatasetFormatError, match="metadata"):
        OfflineDataset(**_arrays(), env_id="Toy-v0", metadata={"x": float("nan")})


def test_digest_is_the_documented_canonical_layout() -> None:
    ds = _make()
    h = hashlib.sha256()
    h.update(b"modhub.dataset/1\n" + canonical_json({"env_id": "Toy-v0"}).encode() + b"\n")
    for name in ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts"):
        arr = getattr(ds, name)
        h.update(canonical_json({"name": name, "dtype": arr.dtype.newbyteorder("<").str if arr.dtype.kind == "f"
                                 else "|b1", "shape": list(arr.shape)}).encode() + b"\n")
        h.update(arr.astype(arr.dtype.newbyteorder("<")).tobytes())
    assert ds.digest() == h.hexdigest()


def test_digest_is_pinned() -> None:
    """Stored artifacts are identified by this digest: a layout change must be deliberate (bump the tag)."""
    assert _make().digest() == "fcf50000ef1d1d5b37e93c4b5491f54f840826aad69e4febbba74fa7d362fda8"


def test_digest_stable_across_processes_and_metadata() -> None:
    code = "from modhub.data.synthetic import toy_dataset; print(toy_dataset(5, seed=3).digest())"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    ds = toy_dataset(5, seed=3)
    assert out == ds.digest()
    assert ds.replace(metadata={"anything": "else"}).digest() == ds.digest()


def test_digest_changes_on_any_change() -> None:
    base = _make()
    seen = {base.digest()}
    variants = []
    for name in ("observations", "actions", "rewards", "next_observations"):
        arr = getattr(base, name).copy()
        arr.reshape(-1)[-1] = np.nextafter(arr.reshape(-1)[-1], np.float32(np.inf))  # one ulp
        variants.append(base.replace(**{name: arr}))
    for name in ("terminals", "timeouts"):
        arr = getattr(base, name).copy()
        arr[3] = True
        variants.append(base.replace(**{name: arr}))
    variants.append(base.replace(env_id="Other-v0"))
    # Same bytes, other shape: obs (6, 2) -> (4, 3) would need 12 floats too; use obs_dim 1 vs 2 layouts.
    a = _arrays(n=6, obs_dim=2)
    b = _arrays(n=12, obs_dim=1)
    b["observations"] = a["observations"].reshape(12, 1)
    assert a["observations"].tobytes() == b["observations"].tobytes()
    variants.append(OfflineDataset(**b, env_id="Toy-v0"))
    variants.append(base.head(5))
    for v in variants:
        assert v.digest() not in seen
        seen.add(v.digest())


def test_subset_head_and_complete_episodes() -> None:
    ds = toy_dataset(6, seed=1)
    h = ds.head(10)
    assert len(h) == 10 and np.array_equal(h.observations, ds.observations[:10])
    assert h.metadata["head_of"] == ds.digest()
    assert ds.head(10**6) is not ds and ds.head(10**6).digest() == ds.digest()
    mask = np.zeros(len(ds), dtype=bool)
    mask[[1, 4, 7]] = True
    assert np.array_equal(ds.subset(mask).rewards, ds.rewards[[1, 4, 7]])
    assert np.array_equal(ds.subset([7, 1]).actions, ds.actions[[7, 1]])
    cut = ds.head(int(ds.episode_ends[2]) + 3)
    assert cut.tail_length == 2 and cut.num_episodes == 3
    whole = cut.complete_episodes()
    assert whole.tail_length == 0 and len(whole) == int(ds.episode_ends[2]) + 1
    with pytest.raises(DatasetFormatError, match="out of range"):
        ds.subset([len(ds)])
    with pytest.raises(DatasetFormatError, match="no rows"):
        ds.subset([])
    with pytest.raises(ConfigError, match="positive integer"):
        ds.head(0)


def test_concat_medium_expert_rule() -> None:
    medium = toy_dataset(4, seed=1, env_id="Toy-v0")
    expert = toy_dataset(3, seed=2, env_id="Toy-v0")
    me = concat([medium, expert])
    assert len(me) == len(medium) + len(expert)
    assert me.num_episodes == medium.num_episodes + expert.num_episodes
    assert np.array_equal(me.episode_returns, np.concatenate([medium.episode_returns, expert.episode_returns]))
    assert [p["digest"] for p in me.metadata["concat_of"]] == [medium.digest(), expert.digest()]
    cut = medium.head(len(medium) - 1)  # ends mid-episode
    with pytest.raises(DatasetFormatError, match="part 0 ends with an incomplete episode"):
        concat([cut, expert])
    me2 = concat([cut, expert], truncate_incomplete=True)
    assert len(me2) == len(cut.complete_episodes()) + len(expert)
    assert me2.num_episodes == cut.num_episodes + expert.num_episodes
    with pytest.raises(ConfigError, match="env"):
        concat([medium, toy_dataset(2, env_id="Other-v0")])
    with pytest.raises(DatasetFormatError, match="obs/act dims"):
        concat([medium, toy_dataset(2, obs_dim=4)])


def test_tensors_round_trip_through_safetensors(tmp_path) -> None:  # type: ignore[no-untyped-def]
    ds = toy_dataset(5, seed=4).replace(metadata={"level": "medium", "seeds": [1, 2]})
    arrays, meta = ds.to_tensors()
    canonical_json(meta)  # JSON-able
    assert meta["digest"] == ds.digest() and meta["summary"]["episodes"] == 5
    path = tmp_path / "ds.safetensors"
    save_file(arrays, str(path))
    back = OfflineDataset.from_tensors(load_file(str(path)), meta)
    assert back.digest() == ds.digest() and back.metadata == ds.metadata and back.env_id == ds.env_id
    torch_back = OfflineDataset.from_tensors({k: torch.from_numpy(v.copy()) for k, v in arrays.items()}, meta)
    assert torch_back.digest() == ds.digest()
    tampered = dict(arrays)
    tampered["rewards"] = arrays["rewards"] + np.float32(1.0)
    with pytest.raises(DatasetFormatError, match="digest mismatch"):
        OfflineDataset.from_tensors(tampered, meta)
    with pytest.raises(DatasetFormatError, match="missing key"):
        OfflineDataset.from_tensors({k: v for k, v in arrays.items() if k != "timeouts"}, meta)
    with pytest.raises(DatasetFormatError, match="format"):
        OfflineDataset.from_tensors(arrays, {**meta, "format": "x"})
