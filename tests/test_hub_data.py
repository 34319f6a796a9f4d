"""Datasets through the hub: add/load round trip, shared normstats, imports, D4RL recipes with lineage."""
# ruff: noqa: F811  (pytest fixtures imported from hubfixtures are redefined as arguments)

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hubfixtures import db_url, hub, pg_db_url  # noqa: F401  (fixtures)

from modhub.artifacts.codecs import normstats_from_artifact
from modhub.data import NormStats
from modhub.data.scores import normalized_score
from modhub.data.synthetic import toy_dataset
from modhub.errors import DatasetFormatError, InvalidRef, NotFound
from modhub.hub import Hub
from modhub.hub.data import default_import_name, made_dataset_name
from modhub.registry import store


def _flat(n: int = 10) -> dict[str, np.ndarray]:
    """D4RL-layout rows: an episode ending in a terminal (rows 0-3), two ending in timeouts (4-6, 7-9).

    D4RL's qlearning_dataset drops each timeout row (its next observation is another episode's),
    so 8 transitions and 3 episodes remain, with returns 0+1+2+3=6, 4+5=9 and 7+8=15.
    """
    obs = np.stack([np.arange(n, dtype=np.float32), -np.arange(n, dtype=np.float32)], axis=1)
    terminals = np.zeros(n, bool)
    terminals[3] = True
    timeouts = np.zeros(n, bool)
    timeouts[[6, 9]] = True
    return {"observations": obs, "actions": np.linspace(-1, 1, n, dtype=np.float32)[:, None],
            "rewards": np.arange(n, dtype=np.float32), "terminals": terminals, "timeouts": timeouts}


def _expect_imported(hub: Hub, ref: str) -> None:
    info = hub.dataset_info(ref)
    assert (info.size, info.episodes, info.terminals, info.timeouts) == (8, 3, 1, 2)
    assert (info.return_mean, info.return_min, info.return_max) == (10.0, 6.0, 15.0)
    ds = hub.load_dataset(ref)
    assert ds.episode_returns.tolist() == [6.0, 9.0, 15.0]
    np.testing.assert_array_equal(ds.next_observations[:, 0], [1, 2, 3, 4, 5, 6, 8, 9])
    assert info.digest == ds.digest() and info.env_id == "hopper-medium-v2"
    score = normalized_score("hopper", 10.0)
    assert info.normalized_score is not None and info.normalized_score["mean"] == pytest.approx(float(score))
    assert info.normstats == (f"normstats/{ref.split('/')[-1].split(':')[0]}-zscore:v1",)


def test_add_load_round_trip_exact_digest(hub: Hub) -> None:
    ds = toy_dataset(6, seed=3)
    v = hub.add_dataset(ds, "toy", alias="main")
    assert v.ref == "dataset/toy:v1" and v.manifest.dataset_digest == ds.digest()
    back = hub.load_dataset("toy@main")
    assert back.digest() == ds.digest() and dict(back.metadata) == dict(ds.metadata)
    for name, arr in ds.arrays().items():
        np.testing.assert_array_equal(getattr(back, name), arr)
    assert hub.load_sketch("toy").digest() == hub.load_sketch("dataset/toy:v1").digest()
    ns = hub.normstats_of("toy")
    assert ns.ref == "normstats/toy-zscore:v1" and ns.manifest.dataset_digest == ds.digest()
    stats = normstats_from_artifact(hub.load(ns.ref))
    want = NormStats.compute(ds, action_low=v.manifest.action_low, action_high=v.manifest.action_high)
    assert stats.digest() == want.digest() == ns.manifest.normstats_digest
    assert [(e.relation, e.parent_ref) for e in hub.lineage(ns.ref)] == [("computed_from", "dataset/toy:v1")]
    again = hub.add_dataset(ds, "toy")
    assert again.existed and again.version == 1
    with pytest.raises(InvalidRef, match="expected a dataset ref"):
        hub.load_dataset("normstats/toy-zscore")


@pytest.mark.parametrize("fail_after_rows", [1, 2])
def test_add_dataset_is_one_transaction(hub: Hub, monkeypatch: pytest.MonkeyPatch, fail_after_rows: int) -> None:
    """A failure after the dataset row (or after both rows, before the commit) leaves neither row."""
    rows: list[str] = []

    def fail(name: str) -> None:
        if name == "after-row":
            rows.append(name)
            if len(rows) == fail_after_rows:
                raise RuntimeError("injected failure")

    monkeypatch.setattr(store, "crashpoint", fail)
    ds = toy_dataset(5, seed=4)
    with pytest.raises(RuntimeError, match="injected failure"):
        hub.add_dataset(ds, "toy", alias="main")
    assert hub.ls() == []
    monkeypatch.undo()
    v = hub.add_dataset(ds, "toy", alias="main")
    assert v.ref == "dataset/toy:v1" and hub.normstats_of("toy").ref == "normstats/toy-zscore:v1"
    again = hub.add_dataset(ds, "toy")
    assert again.existed and again.ref == v.ref
    assert [x.ref for x in hub.ls()] == ["dataset/toy:v1", "normstats/toy-zscore:v1"]
    assert len(hub.lineage("normstats/toy-zscore")) == 1


def test_normstats_shared_across_datasets_with_the_same_data(hub: Hub) -> None:
    ds = toy_dataset(5, seed=1)
    a = hub.add_dataset(ds, "a")
    b = hub.add_dataset(ds.replace(metadata={"note": "same data, other metadata"}), "b")
    other = hub.add_dataset(toy_dataset(5, seed=2), "c")
    assert a.manifest.dataset_digest == b.manifest.dataset_digest and a.sha256 != b.sha256
    na, nb, nc = (hub.normstats_of(x.ref) for x in (a, b, other))
    assert na.ref != nb.ref and na.sha256 == nb.sha256 != nc.sha256
    assert na.manifest.normstats_digest == nb.manifest.normstats_digest
    assert len(hub.ls("normstats", normstats_digest=na.manifest.normstats_digest)) == 2


def test_import_npz_exact_counts_and_returns(hub: Hub, tmp_path: Path) -> None:
    path = tmp_path / "hopper-medium-v2.npz"
    np.savez(path, **_flat())
    v = hub.import_dataset(path)
    assert v.ref == "dataset/hopper-medium-v2:v1"
    _expect_imported(hub, v.ref)
    assert hub.dataset_info(v.ref).source["format"] == "npz"  # type: ignore[index]
    assert hub.import_dataset(path).existed


def test_import_d4rl_hdf5_exact_counts_and_returns(hub: Hub, tmp_path: Path) -> None:
    h5py = pytest.importorskip("h5py")
    path = tmp_path / "Hopper-Medium-v2.hdf5"
    with h5py.File(path, "w") as f:
        for k, arr in _flat().items():
            f[k] = arr
        f["metadata/algorithm"] = "SAC"
        f["infos/qpos"] = np.zeros((10, 6))
    v = hub.import_dataset(path, env_id="hopper-medium-v2")
    assert v.ref == "dataset/hopper-medium-v2:v1"  # name from the file, lowercased
    _expect_imported(hub, v.ref)
    assert hub.dataset_info(v.ref).source["metadata"] == {"algorithm": "SAC"}  # type: ignore[index]


@pytest.mark.parametrize("damage,match", [
    (lambda f: f.__setitem__("rewards", np.where(np.arange(10) == 4, np.nan, f["rewards"]).astype(np.float32)),
     "rewards: 1 non-finite"),
    (lambda f: f.pop("terminals"), "missing key.*terminals"),
    (lambda f: f.__setitem__("actions", f["actions"][:7]), "actions: has 7 rows"),
])
def test_bad_file_clear_error_nothing_registered(hub: Hub, tmp_path: Path, damage: object, match: str) -> None:
    flat = _flat()
    damage(flat)  # type: ignore[operator]
    path = tmp_path / "bad.npz"
    np.savez(path, **flat)
    with pytest.raises(DatasetFormatError, match=match):
        hub.import_dataset(path)
    assert hub.ls() == []
    assert not any(hub.registry.blobs.iter_blobs())


def test_names() -> None:
    assert default_import_name("/x/Hopper_Medium v2.hdf5") == "hopper_medium-v2"
    assert default_import_name("walker2d-expert") == "walker2d-expert"  # a Minari folder
    with pytest.raises(InvalidRef):
        default_import_name("___.npz")
    assert made_dataset_name("hopper-medium", None, 0) == "hopper-medium"
    assert made_dataset_name("hopper-medium", 1_000_000, 0) == "hopper-medium"
    assert made_dataset_name("hopper-medium", 2000, 3) == "hopper-medium-n2000-seed3"


def test_make_random_registers_policy_and_lineage(hub: Hub) -> None:
    pytest.importorskip("gymnasium")
    v = hub.make_dataset("hopper-random", size=2000, num_envs=4)
    assert v.ref == "dataset/hopper-random-n2000:v1"
    info = hub.dataset_info(v.ref)
    assert info.size == 2000 and info.episodes >= 10 and info.recipe == "hopper-random"
    assert info.generated_by == ("policy/hopper-random-behaviour:v1",)
    assert info.action_low == (-1.0, -1.0, -1.0) and info.action_high == (1.0, 1.0, 1.0)  # the env's box
    assert info.normalized_score is not None and abs(info.normalized_score["mean"]) < 5  # random is near 0
    pol = hub.load("policy/hopper-random-behaviour")
    assert pol.manifest.algo == "uniform-random" and pol.manifest.details["role"] == "behaviour"
    assert pol.tensors["action_low"].tolist() == [-1.0, -1.0, -1.0]
    again = hub.make_dataset("hopper-random", size=2000, num_envs=4)  # made again: the same bytes
    assert again.existed and again.sha256 == v.sha256


def _fake_assets(root: Path, levels: tuple[str, ...]) -> Path:
    """A tiny untrained SAC actor shipped as hopper's medium/expert policies (recipe as collect writes it)."""
    import torch

    from modhub.behaviour import collect
    from modhub.behaviour.sac import SACActorConfig, TanhGaussianActor

    root.mkdir()
    torch.manual_seed(0)
    recipe = {"format": collect.RECIPE_FORMAT, "env_id": "Hopper-v5", "train": {"seed": 7}, "sac": {},
              "command": "test", "versions": {}, "policies": {}}
    for i, level in enumerate(levels):
        actor = TanhGaussianActor(SACActorConfig(obs_dim=11, act_dim=3, hidden=(8,), action_low=(-1.0,) * 3,
                                              action_high=(1.0,) * 3))
        path = root / f"hopper-{level}.safetensors"
        actor.save(path, {"level": level, "family": "hopper", "step": str(100 * (i + 1))})
        recipe["policies"][level] = {"file": path.name, "sha256": collect.file_sha256(path), "step": 100 * (i + 1),
                                     "returns": {"sampled": {"mean": 10.0 + i, "std": 1.0, "episodes": 2}}}
    (root / "hopper.json").write_text(json.dumps(recipe))
    return root


def test_make_medium_expert_links_both_sac_policies(hub: Hub, tmp_path: Path) -> None:
    pytest.importorskip("gymnasium")
    assets = _fake_assets(tmp_path / "assets", ("medium", "expert"))
    v = hub.make_dataset("hopper-medium-expert", size=400, num_envs=2, assets_dir=assets)
    edges = {(e.parent_ref, e.attrs.get("part")) for e in hub.show(v.ref).parents}
    assert edges == {("policy/hopper-medium-behaviour:v1", 0), ("policy/hopper-expert-behaviour:v1", 1)}
    pol = hub.load("policy/hopper-expert-behaviour")
    m = pol.manifest
    assert m.algo == "sac" and m.details["role"] == "behaviour" and m.details["level"] == "expert"
    assert m.seed == 7 and m.metrics["sampled_return_mean"] == 11.0 and m.architecture is not None
    from modhub.behaviour.sac import SACActorConfig, TanhGaussianActor, load_actor

    rebuilt = TanhGaussianActor(SACActorConfig.model_validate(m.architecture.config))
    rebuilt.load_state_dict(pol.tensors)  # the artifact alone rebuilds the actor
    shipped = load_actor(assets / "hopper-expert.safetensors")
    for k, t in shipped.state_dict().items():
        assert rebuilt.state_dict()[k].equal(t)


def test_missing_policy_is_refused_before_any_rollout(hub: Hub, tmp_path: Path) -> None:
    assets = _fake_assets(tmp_path / "assets", ("medium",))
    with pytest.raises(NotFound, match=r"hopper-expert behaviour policy.*collect ship hopper"):
        hub.make_dataset("hopper-expert", size=100, assets_dir=assets)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(NotFound, match=r"none are shipped yet.*hopper-random needs no policy"):
        hub.make_dataset("hopper-medium-replay", size=100, assets_dir=empty)
    assert hub.ls() == []
