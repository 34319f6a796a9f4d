"""Importers on files written here in D4RL HDF5, Minari and npz layouts, quirks and bad inputs included."""

from __future__ import annotations

import json
import pickle
import zipfile
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from modhub.data import detect_format, load_d4rl_hdf5, load_dataset_file, load_minari, load_npz
from modhub.data.importers import _final_steps_without_timeouts, _from_flat
from modhub.data.synthetic import ToyEpisode, episodes_to_dataset, toy_episodes
from modhub.errors import DatasetFormatError, NotFound


# ---------------------------------------------------------------------------------------------- writers
def d4rl_layout(episodes: list[ToyEpisode], *, timeouts: bool = True) -> dict[str, np.ndarray]:
    """Flat rows as D4RL's MuJoCo generator writes them: the time-limited last step carries timeouts=True."""
    rows: dict[str, list[np.ndarray]] = {k: [] for k in ("observations", "actions", "rewards", "next_observations",
                                                         "terminals", "timeouts")}
    for ep in episodes:
        t = len(ep.actions)
        last = np.arange(t) == t - 1
        rows["observations"].append(ep.observations[:-1])
        rows["next_observations"].append(ep.observations[1:])
        rows["actions"].append(ep.actions)
        rows["rewards"].append(ep.rewards)
        rows["terminals"].append(last & ep.terminated)
        rows["timeouts"].append(last & (not ep.terminated))
    flat = {k: np.concatenate(v) for k, v in rows.items()}
    if not timeouts:
        del flat["timeouts"]
    return flat


def write_d4rl(path: Path, flat: dict[str, np.ndarray], *, extras: bool = True) -> Path:
    with h5py.File(path, "w") as f:
        for key, value in flat.items():
            f.create_dataset(key, data=value, compression="gzip")
        if extras:
            n = len(flat["observations"])
            f.create_dataset("infos/qpos", data=np.zeros((n, 6), dtype=np.float32))
            f.create_dataset("infos/action_log_probs", data=np.zeros(n, dtype=np.float32))
            f.create_dataset("metadata/algorithm", data=b"SAC")
            f.create_dataset("metadata/iteration", data=np.int32(42))
            f.create_dataset("metadata/policy/fc0/weight", data=np.zeros((256, 11), dtype=np.float32))
            f.create_dataset("metadata/policy/nonlinearity", data=b"relu")
    return path


def d4rl_qlearning_oracle(dataset: dict[str, np.ndarray], max_episode_steps: int = 1000) -> dict[str, np.ndarray]:
    """d4rl.qlearning_dataset(terminate_on_end=False), ported line by line (Farama-Foundation/D4RL)."""
    n = dataset["rewards"].shape[0]
    obs_, next_obs_, action_, reward_, done_ = [], [], [], [], []
    use_timeouts = "timeouts" in dataset
    episode_step = 0
    for i in range(n - 1):
        obs = dataset["observations"][i].astype(np.float32)
        new_obs = dataset["observations"][i + 1].astype(np.float32)
        action = dataset["actions"][i].astype(np.float32)
        reward = dataset["rewards"][i].astype(np.float32)
        done_bool = bool(dataset["terminals"][i])
        final_timestep = dataset["timeouts"][i] if use_timeouts else episode_step == max_episode_steps - 1
        if final_timestep:
            episode_step = 0
            continue
        if done_bool or final_timestep:
            episode_step = 0
        obs_.append(obs)
        next_obs_.append(new_obs)
        action_.append(action)
        reward_.append(reward)
        done_.append(done_bool)
        episode_step += 1
    return {"observations": np.array(obs_), "actions": np.array(action_), "next_observations": np.array(next_obs_),
            "rewards": np.array(reward_), "terminals": np.array(done_)}


def write_minari(root: Path, episodes: list[ToyEpisode], *, meta_overrides: dict[str, Any] | None = None,
                 cut_last: bool = False) -> Path:
    """``<root>/data/{metadata.json, main_data.hdf5}`` as Minari 0.5 writes it (float64 obs/rewards, T+1 obs)."""
    data = root / "data"
    data.mkdir(parents=True)
    total = 0
    with h5py.File(data / "main_data.hdf5", "w") as f:
        for i, ep in enumerate(episodes):
            g = f.create_group(f"episode_{i}")
            g.attrs["id"] = i
            g.attrs["total_steps"] = len(ep.actions)
            g.create_dataset("observations", data=ep.observations.astype(np.float64))
            g.create_dataset("actions", data=ep.actions)
            g.create_dataset("rewards", data=ep.rewards.astype(np.float64))
            t = len(ep.actions)
            last = np.arange(t) == t - 1
            trunc, term = last & (not ep.terminated), last & ep.terminated
            if cut_last and i == len(episodes) - 1:
                trunc = term = np.zeros(t, dtype=bool)
            g.create_dataset("terminations", data=term)
            g.create_dataset("truncations", data=trunc)
            g.create_dataset("infos/x", data=np.zeros(t + 1))
            total += t
    obs_dim, act_dim = episodes[0].observations.shape[1], episodes[0].actions.shape[1]
    meta = {
        "dataset_id": "mujoco/toy/medium-v0", "total_episodes": len(episodes), "total_steps": total,
        "data_format": "hdf5", "minari_version": "0.5.3", "algorithm_name": "SAC",
        "observation_space": json.dumps({"type": "Box", "dtype": "float64", "shape": [obs_dim],
                                         "low": [-1e9] * obs_dim, "high": [1e9] * obs_dim}),
        "action_space": json.dumps({"type": "Box", "dtype": "float32", "shape": [act_dim],
                                    "low": [-1.0] * act_dim, "high": [1.0] * act_dim}),
        "env_spec": json.dumps({"id": "Toy-v5", "max_episode_steps": 50}),
    }
    meta |= meta_overrides or {}
    (data / "metadata.json").write_text(json.dumps(meta))
    return root


@pytest.fixture(params=[3, 1], ids=["ends-on-timeout", "ends-on-terminal"])
def episodes(request: pytest.FixtureRequest) -> list[ToyEpisode]:
    eps = toy_episodes(8, seed=request.param, max_len=20)
    assert any(e.terminated for e in eps) and any(not e.terminated for e in eps)
    return eps


# ---------------------------------------------------------------------------------------------- D4RL
def test_d4rl_qlearning_matches_the_reference_loop(tmp_path: Path, episodes: list[ToyEpisode]) -> None:
    flat = d4rl_layout(episodes)
    ds = load_d4rl_hdf5(write_d4rl(tmp_path / "hopper-medium-v2.hdf5", flat))
    ref = d4rl_qlearning_oracle(flat)
    for key in ("observations", "actions", "next_observations", "rewards", "terminals"):
        assert np.array_equal(getattr(ds, key), ref[key]), key
    # Exact counts: every time-limited episode loses its final row; range(N-1) drops nothing more
    # here because the data ends on a timeout or terminal row that is dropped/kept accordingly.
    n_rows = sum(len(e.actions) for e in episodes)
    n_timeout = sum(not e.terminated for e in episodes)
    last_terminal = episodes[-1].terminated
    assert len(ds) == n_rows - n_timeout - (1 if last_terminal else 0)
    assert ds.env_id == "hopper-medium-v2"
    # Episodes: terminal ones keep their returns; time-limited ones lose the last reward.
    expect = [float(np.sum(e.rewards, dtype=np.float64)) if e.terminated
              else float(np.sum(e.rewards[:-1], dtype=np.float64)) for e in episodes]
    if last_terminal:
        expect = expect[:-1]  # its terminal row is the file's last row, which qlearning drops
    assert ds.episode_returns == pytest.approx(expect, rel=1e-6)
    assert not (ds.terminals & ds.timeouts).any()
    src = ds.metadata["source"]
    assert src["rows"] == n_rows and src["episodes"] == len(episodes) and src["dropped_rows"] == n_rows - len(ds)
    assert src["return_mean"] == pytest.approx(np.mean([np.sum(e.rewards, dtype=np.float64) for e in episodes]))
    assert src["metadata"]["algorithm"] == "SAC" and src["metadata"]["iteration"] == 42
    assert src["metadata"]["policy/fc0/weight"] == {"shape": [256, 11], "dtype": "float32"}
    assert src["infos"] == {"action_log_probs": [n_rows], "qpos": [n_rows, 6]}
    assert len(src["sha256"]) == 64


def test_d4rl_ignores_stored_next_observations_and_marks_timeouts(tmp_path: Path) -> None:
    # Two 3-step episodes: a timeout episode then a terminal one, plus a trailing partial row.
    obs = np.arange(7, dtype=np.float32).reshape(7, 1)
    flat = {
        "observations": obs, "actions": np.zeros((7, 1), np.float32), "rewards": np.arange(7, dtype=np.float32),
        "next_observations": np.full((7, 1), -5, np.float32),
        "terminals": np.array([0, 0, 0, 0, 0, 1, 0], bool), "timeouts": np.array([0, 0, 1, 0, 0, 0, 0], bool),
    }
    ds = load_d4rl_hdf5(write_d4rl(tmp_path / "x.hdf5", flat, extras=False), env_id="Toy-v0")
    assert ds.observations[:, 0].tolist() == [0, 1, 3, 4, 5]
    assert ds.next_observations[:, 0].tolist() == [1, 2, 4, 5, 6]  # shifted observations, never -5
    assert ds.timeouts.tolist() == [False, True, False, False, False]
    assert ds.terminals.tolist() == [False, False, False, False, True]
    assert ds.episode_returns.tolist() == [0 + 1, 3 + 4 + 5]
    assert ds.tail_length == 0


def test_d4rl_full_mode_keeps_every_row(tmp_path: Path, episodes: list[ToyEpisode]) -> None:
    flat = d4rl_layout(episodes)
    ds = load_d4rl_hdf5(write_d4rl(tmp_path / "f.hdf5", flat), mode="full", env_id="Toy-v0")
    expected = episodes_to_dataset(episodes, env_id="Toy-v0")
    assert ds.digest() == expected.digest()
    assert ds.episode_returns == pytest.approx([np.sum(e.rewards, dtype=np.float64) for e in episodes])
    no_next = {k: v for k, v in flat.items() if k != "next_observations"}
    with pytest.raises(DatasetFormatError, match=r"next_observations.*mode='full'"):
        load_d4rl_hdf5(write_d4rl(tmp_path / "g.hdf5", no_next), mode="full")


def test_d4rl_quirks_column_vectors_float_terminals_no_next_obs(tmp_path: Path, episodes: list[ToyEpisode]) -> None:
    flat = d4rl_layout(episodes)
    plain = load_d4rl_hdf5(write_d4rl(tmp_path / "a.hdf5", flat), env_id="Toy-v0")
    quirky = dict(flat)
    quirky["rewards"] = flat["rewards"].reshape(-1, 1)
    quirky["terminals"] = flat["terminals"].astype(np.float32).reshape(-1, 1)  # relabelled AntMaze style
    del quirky["next_observations"]  # AntMaze files have none
    ds = load_d4rl_hdf5(write_d4rl(tmp_path / "b.hdf5", quirky), env_id="Toy-v0")
    assert ds.digest() == plain.digest()


def test_d4rl_without_timeouts_uses_the_step_counter(tmp_path: Path) -> None:
    # v0-style file: no timeouts key; time limit 4. Episode A: 4 steps (time-limited), B: 2 steps terminal,
    # C: 5 steps; D4RL's counter restarts at 1 after a terminal, so C is cut after its 3rd step.
    limit = 4
    term = np.array([0, 0, 0, 0, 0, 1, 0, 0, 0, 0, 0], bool)
    n = len(term)
    flat = {"observations": np.arange(n, dtype=np.float32).reshape(n, 1), "actions": np.zeros((n, 1), np.float32),
            "rewards": np.ones(n, np.float32), "terminals": term}
    ref = d4rl_qlearning_oracle(flat, max_episode_steps=limit)
    ds = load_d4rl_hdf5(write_d4rl(tmp_path / "v0.hdf5", flat, extras=False), env_id="Toy-v0",
                        max_episode_steps=limit)
    assert np.array_equal(ds.observations, ref["observations"])
    assert np.array_equal(ds.terminals, ref["terminals"])
    assert ds.observations[:, 0].tolist() == [0, 1, 2, 4, 5, 6, 7, 9]
    assert ds.episode_ends.tolist() == [2, 4, 6]
    assert ds.tail_length == 1
    assert ds.metadata["source"]["max_episode_steps"] == limit


# ---------------------------------------------------------------------------------------------- bad inputs
def _good_flat() -> dict[str, np.ndarray]:
    return d4rl_layout(toy_episodes(3, seed=5, max_len=10))


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda f: f.pop("actions"), r"missing key\(s\) actions"),
        (lambda f: f.pop("terminals"), r"missing key\(s\) terminals"),
        (lambda f: f.__setitem__("rewards", f["rewards"][:-1]), r"rewards: has \d+ rows but observations has"),
        (lambda f: f.__setitem__("timeouts", f["timeouts"][:-2]), r"timeouts: has \d+ rows"),
        (lambda f: f.__setitem__("next_observations", f["next_observations"][:, :1]), r"next_observations: shape"),
        (lambda f: f["observations"].__setitem__((3, 1), np.nan), r"observations: 1 non-finite value\(s\) \(NaN\), "
                                                                  r"first at row 3"),
        (lambda f: f["rewards"].__setitem__(5, np.inf), r"rewards: 1 non-finite value\(s\) \(inf\), first at row 5"),
        (lambda f: f.__setitem__("observations", f["observations"].astype(np.int64)),
         r"observations: expected a floating-point array, got dtype int64"),
        (lambda f: f.__setitem__("actions", f["actions"][:, 0]), r"actions: expected rank 2"),
        (lambda f: f.__setitem__("terminals", f["terminals"].astype(np.float32) * 2),
         r"terminals: flags must be 0 or 1"),
        (lambda f: f.__setitem__("observations", np.full_like(f["observations"], 1e300, dtype=np.float64)),
         r"observations \(after conversion to float32\)"),
    ],
)
@pytest.mark.parametrize("fmt", ["hdf5", "npz"])
def test_bad_files_name_key_and_problem(tmp_path: Path, fmt: str, mutate: Any, message: str) -> None:
    flat = _good_flat()
    mutate(flat)
    if fmt == "hdf5":
        path = write_d4rl(tmp_path / "bad.hdf5", flat, extras=False)
        loader = load_d4rl_hdf5
    else:
        path = tmp_path / "bad.npz"
        np.savez(path, **flat)
        loader = load_npz
    with pytest.raises(DatasetFormatError, match=message):
        loader(path)
    with pytest.raises(DatasetFormatError, match=message):
        load_dataset_file(path)


def test_not_found_and_not_hdf5(tmp_path: Path) -> None:
    with pytest.raises(NotFound, match="not found"):
        load_d4rl_hdf5(tmp_path / "nope.hdf5")
    junk = tmp_path / "junk.hdf5"
    junk.write_bytes(b"not an hdf5 file at all")
    with pytest.raises(DatasetFormatError, match="not a readable HDF5"):
        load_d4rl_hdf5(junk)
    with pytest.raises(DatasetFormatError, match="unrecognised dataset format"):
        load_dataset_file(junk)


# ---------------------------------------------------------------------------------------------- npz
def test_npz_round_trip_and_pickle_refused(tmp_path: Path, episodes: list[ToyEpisode]) -> None:
    flat = d4rl_layout(episodes)
    np.savez_compressed(tmp_path / "d.npz", **flat)
    h5 = load_d4rl_hdf5(write_d4rl(tmp_path / "d.hdf5", flat), env_id="d")
    npz = load_npz(tmp_path / "d.npz")
    assert npz.env_id == "d" and npz.digest() == h5.digest()
    full = load_npz(tmp_path / "d.npz", mode="full")
    assert full.digest() == episodes_to_dataset(episodes, env_id="d").digest()
    # Round trip of a dataset's own arrays (mode="full" keeps it exact).
    np.savez(tmp_path / "rt.npz", **full.arrays())
    assert load_npz(tmp_path / "rt.npz", env_id="d", mode="full").digest() == full.digest()

    obj = dict(flat)
    obj["observations"] = np.array([object()] * len(flat["rewards"]), dtype=object)
    np.savez(tmp_path / "obj.npz", **obj)
    with pytest.raises(DatasetFormatError, match="observations: holds pickled Python objects"):
        load_npz(tmp_path / "obj.npz")
    with zipfile.ZipFile(tmp_path / "model.pt", "w") as zf:  # torch-style archive with a pickle inside
        zf.writestr("archive/data.pkl", pickle.dumps({"a": 1}))
    with pytest.raises(DatasetFormatError, match=r"data\.pkl"):
        load_dataset_file(tmp_path / "model.pt")


# ---------------------------------------------------------------------------------------------- Minari
def test_minari_exact_counts_and_returns(tmp_path: Path, episodes: list[ToyEpisode]) -> None:
    root = write_minari(tmp_path / "toy-medium-v0", episodes)
    ds = load_minari(root)
    assert ds.env_id == "Toy-v5"
    assert len(ds) == sum(len(e.actions) for e in episodes)
    assert ds.num_episodes == len(episodes) and ds.tail_length == 0
    assert ds.episode_lengths.tolist() == [len(e.actions) for e in episodes]
    assert ds.episode_returns == pytest.approx([np.sum(e.rewards.astype(np.float64)) for e in episodes])
    assert ds.terminals.sum() == sum(e.terminated for e in episodes)
    # Same transitions as the direct flattening (obs[:-1], obs[1:], terminations, truncations).
    assert ds.digest() == episodes_to_dataset(episodes, env_id="Toy-v5").digest()
    src = ds.metadata["source"]
    assert src["format"] == "minari-hdf5" and src["metadata"]["dataset_id"] == "mujoco/toy/medium-v0"
    # Every way of pointing at it works, and detection finds it.
    for p in (root, root / "data", root / "data" / "main_data.hdf5"):
        assert detect_format(p) == "minari"
        assert load_dataset_file(p).digest() == ds.digest()


def test_minari_episode_order_is_numeric(tmp_path: Path) -> None:
    eps = toy_episodes(12, seed=2, max_len=5)
    ds = load_minari(write_minari(tmp_path / "m", eps))
    assert ds.episode_lengths.tolist() == [len(e.actions) for e in eps]  # episode_10 after episode_9
    assert np.array_equal(ds.observations[: len(eps[0].actions)], eps[0].observations[:-1])


def test_minari_unflagged_last_step_becomes_a_timeout(tmp_path: Path, episodes: list[ToyEpisode]) -> None:
    ds = load_minari(write_minari(tmp_path / "m", episodes, cut_last=True))
    assert ds.num_episodes == len(episodes) and ds.timeouts[-1]
    assert ds.metadata["source"]["episodes_cut"] == 1


@pytest.mark.parametrize(
    ("case", "message"),
    [
        ("total_steps", "metadata.json total_steps: says"),
        ("arrow", "data_format: 'arrow' is not supported"),
        ("dict_space", "observation_space: type 'Dict' is not supported"),
        ("short_obs", r"episode_1/observations: expected T\+1"),
        ("nan", r"episode_2/rewards: 1 non-finite"),
        ("missing", "episode_0/truncations: missing"),
        ("early_end", "episode_0/terminations: episode ends at step 0 before its last step"),
        ("no_meta", "not a Minari dataset"),
    ],
)
def test_minari_bad_inputs(tmp_path: Path, case: str, message: str) -> None:
    eps = toy_episodes(3, seed=4, max_len=6)
    overrides: dict[str, Any] = {}
    if case == "total_steps":
        overrides = {"total_steps": 999}
    elif case == "arrow":
        overrides = {"data_format": "arrow"}
    elif case == "dict_space":
        overrides = {"observation_space": json.dumps({"type": "Dict", "subspaces": {}})}
    root = write_minari(tmp_path / "m", eps, meta_overrides=overrides)
    h5 = root / "data" / "main_data.hdf5"
    with h5py.File(h5, "a") as f:
        if case == "short_obs":
            obs = f["episode_1/observations"][()]
            del f["episode_1/observations"]
            f.create_dataset("episode_1/observations", data=obs[:-1])
        elif case == "nan":
            f["episode_2/rewards"][0] = np.nan
        elif case == "missing":
            del f["episode_0/truncations"]
        elif case == "early_end":
            t = f["episode_0/terminations"][()]
            if len(t) < 2:
                pytest.skip("episode too short for the case")
            t[0] = True
            f["episode_0/terminations"][...] = t
    if case == "no_meta":
        (root / "data" / "metadata.json").unlink()
    with pytest.raises(DatasetFormatError, match=message):
        load_minari(root)


def test_detect_format(tmp_path: Path, episodes: list[ToyEpisode]) -> None:
    flat = d4rl_layout(episodes)
    assert detect_format(write_d4rl(tmp_path / "a.h5", flat)) == "d4rl-hdf5"
    np.savez(tmp_path / "b.data", **flat)  # numpy appends .npz
    assert detect_format(tmp_path / "b.data.npz") == "npz"
    with pytest.raises(NotFound):
        detect_format(tmp_path / "missing")


# ---------------------------------------------------------------------------------------------- property
@settings(max_examples=80, deadline=None)
@given(flags=st.lists(st.sampled_from(["-", "T", "O"]), min_size=2, max_size=40), use_timeouts=st.booleans(),
       limit=st.integers(min_value=1, max_value=6))
def test_qlearning_equals_oracle_on_any_flag_pattern(flags: list[str], use_timeouts: bool, limit: int) -> None:
    """Vectorised reconstruction == D4RL's loop for arbitrary terminal/timeout patterns and time limits."""
    n = len(flags)
    flat = {"observations": np.arange(n, dtype=np.float32).reshape(n, 1), "actions": np.zeros((n, 1), np.float32),
            "rewards": np.arange(n, dtype=np.float32) * 0.5, "terminals": np.array([f == "T" for f in flags])}
    if use_timeouts:
        flat["timeouts"] = np.array([f == "O" for f in flags])
    ref = d4rl_qlearning_oracle(flat, max_episode_steps=limit)
    if len(ref["observations"]) == 0:
        with pytest.raises(DatasetFormatError):
            _from_flat(flat, source={}, env_id="Toy-v0", mode="qlearning", max_episode_steps=limit)
        return
    ds = _from_flat(flat, source={}, env_id="Toy-v0", mode="qlearning", max_episode_steps=limit)
    for key in ("observations", "actions", "next_observations", "rewards", "terminals"):
        assert np.array_equal(getattr(ds, key), ref[key].reshape(getattr(ds, key).shape)), key
    # A kept row is marked timeout exactly when its successor row was a dropped final row.
    kept = ds.observations[:, 0].astype(int)
    final = flat["timeouts"] if use_timeouts else _final_steps_without_timeouts(flat["terminals"], limit)
    assert ds.timeouts.tolist() == [bool(final[i + 1]) and not flat["terminals"][i] for i in kept]
