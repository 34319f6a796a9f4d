"""`data make antmaze-*` (modhub.behaviour.antmaze) through the hub, and the domains that cannot be made."""

from __future__ import annotations

import importlib.util
import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from modhub import Hub
from modhub.errors import NotFound


@pytest.fixture
def hub(tmp_path: Path) -> Iterator[Hub]:
    """A SQLite hub (the registry backends are covered by tests/test_hub_data.py)."""
    h = Hub(home=tmp_path / "home")
    yield h
    h.close()


needs_robotics = pytest.mark.skipif(importlib.util.find_spec("gymnasium_robotics") is None,
                                    reason="needs gymnasium-robotics (pip install 'modhub[gym]')")


def test_antmaze_without_the_shipped_policy_names_the_training_command_and_import(hub: Hub, tmp_path: Path) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(NotFound) as err:
        hub.make_dataset("antmaze-medium-play", assets_dir=empty)
    msg = str(err.value)
    assert "python -m modhub.behaviour.trainer train --env ModhubAntGoal-v1 --seed 0 --steps 5000000 " \
           "--preset antgoal" in msg
    assert "modhub data import" in msg and "antmaze-medium-play-v2.hdf5" in msg and "\n" not in msg
    assert hub.ls() == []


@pytest.mark.parametrize("name", ["pen-human", "door-cloned", "relocate-expert", "hammer-human"])
def test_adroit_make_is_one_line_naming_import_and_the_file(hub: Hub, name: str) -> None:
    family, level = name.split("-")
    with pytest.raises(NotFound, match=rf"cannot be made here.*{family}-{level}-v1\.hdf5.*modhub data import") as err:
        hub.make_dataset(name)
    assert "\n" not in str(err.value)


def _fake_antgoal_assets(root: Path) -> Path:
    """An untrained goal-reaching actor shipped with a recipe in the format `antmaze ship` writes."""
    import torch

    from modhub.behaviour import antmaze, collect
    from modhub.behaviour.sac import SACActorConfig, TanhGaussianActor

    root.mkdir()
    torch.manual_seed(0)
    actor = TanhGaussianActor(SACActorConfig(obs_dim=29, act_dim=8, hidden=(16,), action_low=(-1.0,) * 8,
                                          action_high=(1.0,) * 8))
    path = root / f"{antmaze.FAMILY}.safetensors"
    actor.save(path, {"level": antmaze.POLICY_LEVEL, "family": antmaze.FAMILY, "step": "100"})
    run = {"run": "ModhubAntGoal-v0-seed0", "command": "test", "train": {"seed": 0}, "sac": {}, "versions": {}}
    recipe = {"format": collect.RECIPE_FORMAT, "env_id": "ModhubAntGoal-v0", **run,
              "policies": {antmaze.POLICY_LEVEL: {"file": path.name, "sha256": collect.file_sha256(path), "step": 100,
                                                  "measured": {"success_rate": {"umaze": 0.0}}, "run": run}}}
    (root / f"{antmaze.FAMILY}.json").write_text(json.dumps(recipe))
    return root


def test_a_recipe_trained_outside_the_goal_ant_versions_is_refused(tmp_path: Path) -> None:
    from modhub.behaviour import antmaze
    from modhub.errors import ArtifactCorrupt

    assets = _fake_antgoal_assets(tmp_path / "assets")
    recipe = json.loads((assets / "antgoal.json").read_text())
    (assets / "antgoal.json").write_text(json.dumps(recipe | {"env_id": "Ant-v5"}))
    with pytest.raises(ArtifactCorrupt, match=r"trained on 'Ant-v5', not on a goal-ant version .*ModhubAntGoal-v1"):
        antmaze.goal_policy(assets)


@pytest.mark.gym
@needs_robotics
def test_antmaze_make_registers_data_in_the_eval_env_with_its_policy(hub: Hub, tmp_path: Path,
                                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    assets = _fake_antgoal_assets(tmp_path / "assets")
    v = hub.make_dataset("antmaze-umaze", size=300, assets_dir=assets)
    assert v.ref == "dataset/antmaze-umaze-n300:v1"
    ds = hub.load_dataset(v.ref)
    md = ds.metadata
    assert ds.env_id == "D4RLAntMaze_UMaze-v5" and ds.obs_dim == 29 and len(ds) == 300
    assert md["collection_env"]["continuing_task"] is True and md["collection_env"]["reset_target"] is False
    assert md["episode_cells"] == [[[1, 1], [3, 1]]] and md["last_episode_cut"] is True
    assert md["action_noise"] == 0.2 and "goal_radius" in md["differences_from_d4rl_v2"]
    assert md["behaviour_policy"]["train_env_id"] == "ModhubAntGoal-v0"  # an older version's policy says so
    assert md["behaviour_policy"]["train_env_kwargs"] == {"progress_scale": 1.0}
    assert np.array_equal(ds.terminals, ds.rewards > 0) and not ds.timeouts.any()  # 300 < 700: one cut episode
    assert float(np.abs(ds.actions).max()) <= 1.0
    edges = [(e.relation, e.parent_ref) for e in hub.show(v.ref).parents]
    assert edges == [("generated_by", "policy/antgoal-goal-reaching-behaviour:v1")]
    again = hub.make_dataset("antmaze-umaze", size=300, assets_dir=assets)
    assert again.existed  # reproducible from (name, size, seed) and the policy
    # so a sweep takes the registered data while the shipped policy file is the one that made it
    made = hub.made_dataset("antmaze-umaze", size=300, assets_dir=assets)
    assert made is not None and made.pinned_ref == v.pinned_ref
    assert hub.made_dataset("antmaze-umaze", size=301, assets_dir=assets) is None  # never made
    assert hub.made_dataset("antmaze-umaze", size=300, seed=1, assets_dir=assets) is None
    from modhub.behaviour import antmaze

    assert md["recipe_version"] == antmaze.RECIPE_VERSION == 2 and md["eval_goal_xy"] == [-4.0, -4.0]
    monkeypatch.setattr(antmaze, "RECIPE_VERSION", 3)  # the recipe changed since: the data must be made again
    assert hub.made_dataset("antmaze-umaze", size=300, assets_dir=assets) is None
    monkeypatch.setattr(antmaze, "RECIPE_VERSION", 2)
    from modhub.behaviour import collect, data_recipe

    assert data_recipe("antmaze-umaze") is antmaze and data_recipe("hopper-medium") is collect
    assert collect.RECIPE_VERSION == 1  # the locomotion data in every hub were made by recipe 1
    policy = assets / "antgoal.safetensors"
    policy.write_bytes(policy.read_bytes() + b" ")  # a policy re-shipped since: the data must be made again
    assert hub.made_dataset("antmaze-umaze", size=300, assets_dir=assets) is None


def test_rewards_are_relabelled_to_the_evaluation_goal() -> None:
    """D4RL's relabel: 1 within v5's 0.45 m of the maze's evaluation goal, whatever goal the episode chased."""
    from modhub.behaviour.antmaze import eval_goal_xy, relabel_rewards

    goal = eval_goal_xy("medium")
    nxt = np.zeros((4, 29), np.float32)
    nxt[:, :2] = goal + np.array([[0.0, 0.0], [0.44, 0.0], [0.0, -0.46], [8.0, 8.0]], np.float32)
    assert relabel_rewards(nxt, "medium").tolist() == [1.0, 1.0, 0.0, 0.0]


@pytest.mark.gym
@needs_robotics
def test_the_evaluation_goal_and_start_stay_within_a_tenth_of_a_metre_of_d4rls() -> None:
    """v5 moves them by up to 1 m; a policy that cannot see the goal could not find it (modhub.eval.antmaze)."""
    import gymnasium as gym

    from modhub.behaviour.antmaze import eval_goal_xy
    from modhub.data.domains import START_CELL, cell_to_xy
    from modhub.eval.antmaze import register_antmaze_envs

    register_antmaze_envs(gym)
    env = gym.make("D4RLAntMaze_UMaze-v5")
    goals, starts = [], []
    for seed in range(20):
        obs, _ = env.reset(seed=seed)
        goals.append(env.unwrapped.goal - eval_goal_xy("umaze"))
        starts.append(obs[:2] - cell_to_xy("umaze", START_CELL))
    assert np.abs(goals).max() <= 0.1 + 1e-9 and np.abs(goals).max() > 0.01  # jittered, but within 0.1 m
    assert np.abs(starts).max() <= 0.1 + 0.05  # the start's noise, plus the ant's own reset noise


@pytest.mark.slow
@pytest.mark.gym
@needs_robotics
def test_an_imported_d4rl_antmaze_file_trains_and_evaluates_in_the_same_frame(hub: Hub, tmp_path: Path) -> None:
    """Import a D4RL-layout umaze file, train IQL guidance and a GFDT DQL policy, score it in D4RLAntMaze_UMaze-v5."""
    import h5py

    from modhub.data import domains as dm

    rng = np.random.default_rng(0)
    n = 400
    obs = np.zeros((n, 29), np.float32)
    obs[:, 2], obs[:, 3] = 0.75, 1.0  # standing torso, identity quaternion, near D4RL's origin
    obs[:, :2] = rng.uniform(-0.5, 0.5, (n, 2))
    path = tmp_path / "antmaze-umaze-v2.hdf5"
    with h5py.File(path, "w") as f:
        f["observations"] = obs
        f["actions"] = rng.uniform(-1, 1, (n, 8)).astype(np.float32)
        f["rewards"] = np.zeros(n, np.float32)
        f["terminals"] = np.zeros(n, np.float32)
        f["timeouts"] = np.r_[np.zeros(n - 1, bool), True]
    data = hub.import_dataset(path)
    ds = hub.load_dataset(data.ref)
    assert ds.env_id == "D4RLAntMaze_UMaze-v5"
    assert dm.xy_to_cell("umaze", ds.observations[0, :2]) == dm.START_CELL  # reflected into v5's start cell
    iql = hub.train_guidance(data.ref, algo="iql", steps=3, hidden=16)
    (diff,) = hub.train_diffusion(data.ref, algo="dql", mode="gfdt", guidance_ref=iql.ref, steps=3, hidden=16)
    record = hub.evaluate(diff.ref, episodes=1, num_envs=1)
    assert record.env_id == "D4RLAntMaze_UMaze-v5"
    assert record.normalized_score in (0.0, 100.0)  # success rate x 100
