"""AntMaze and Adroit: frame, reference scores, planner, D4RL/Minari import onto the v5 environments."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from modhub.data import domains as dm
from modhub.data.importers import load_d4rl_hdf5, load_minari
from modhub.data.scores import D4RL_REF_SCORES, normalized_score
from modhub.errors import DatasetFormatError


def test_reference_scores_are_d4rls_literal_values() -> None:
    # d4rl/infos.py REF_MIN_SCORE / REF_MAX_SCORE (Farama-Foundation/D4RL)
    assert D4RL_REF_SCORES == {
        "hopper": (-20.272305, 3234.3), "halfcheetah": (-280.178953, 12135.0), "walker2d": (1.629008, 4592.3),
        "ant": (-325.6, 3879.7), "antmaze": (0.0, 1.0),
        "pen": (96.262799, 3076.8331017826877), "hammer": (-274.856578, 12794.134825156867),
        "relocate": (-6.425911, 4233.877797728884), "door": (-56.512833, 2880.5693087298737),
    }
    assert normalized_score("D4RLAntMaze_Medium-v5", [1.0, 0.0, 1.0]).tolist() == [100.0, 0.0, 100.0]
    assert normalized_score("antmaze-umaze-v2", 0.5) == pytest.approx(50.0)
    assert normalized_score("AdroitHandPen-v1", 3076.8331017826877) == pytest.approx(100.0)
    assert normalized_score("door-human-v1", -56.512833) == pytest.approx(0.0)


def test_d4rl_landmarks_land_on_v5_cell_centres() -> None:
    """D4RL's start (its origin) and evaluation goals, in v5 coordinates: facts of both frames, pinned."""
    assert dm.d4rl_xy_to_v5("umaze", np.array([0.0, 0.0])).tolist() == [-4.0, 4.0]
    assert dm.d4rl_xy_to_v5("umaze", np.array([0.0, 8.0])).tolist() == [-4.0, -4.0]  # antmaze-umaze goal
    assert dm.d4rl_xy_to_v5("medium", np.array([20.0, 20.0])).tolist() == [10.0, -10.0]
    assert dm.d4rl_xy_to_v5("large", np.array([32.0, 24.0])).tolist() == [14.0, -12.0]
    for maze, cell in dm.EVAL_GOAL_CELL.items():
        assert dm.xy_to_cell(maze, dm.cell_to_xy(maze, cell)) == cell
        assert dm.maze_grid(maze)[cell] == 0
    x = np.random.default_rng(0).normal(size=(5, 29))
    np.testing.assert_allclose(dm.v5_to_d4rl("large", dm.d4rl_to_v5("large", x)), x, atol=1e-12)
    np.testing.assert_allclose(dm.mirror_ant_action(dm.mirror_ant_action(x[:, :8])), x[:, :8])


def test_names_and_domains() -> None:
    assert dm.antmaze_task("antmaze-medium-play-v2").name == "antmaze-medium-play"
    assert dm.antmaze_task("D4RL/antmaze/large-diverse-v1").maze == "large"
    assert dm.antmaze_task("antmaze-umaze-diverse").schedule == "diverse"
    assert dm.antmaze_task("hopper-medium-v2") is None
    assert dm.adroit_task("pen-human-v1") == ("pen", "human")
    assert dm.adroit_task("D4RL/door/expert-v2") == ("door", "expert")
    assert [dm.domain_of(e) for e in ("D4RLAntMaze_UMaze-v5", "AdroitHandHammer-v1", "Hopper-v5")] == \
        ["antmaze", "adroit", "locomotion"]


def test_planner_paths_and_waypoints_reach_every_goal() -> None:
    """Q-iteration paths are shortest; a point that walks to each target reaches the goal, never via a wall."""
    from modhub.eval.antmaze import MazePlanner, WaypointController

    planner = MazePlanner("medium")
    assert planner.path((1, 1), (6, 6)) == [(1, 1), (2, 1), (2, 2), (3, 2), (3, 3), (3, 4), (4, 4), (4, 5), (4, 6),
                                            (5, 6), (6, 6)]
    rng = np.random.default_rng(0)
    for maze in dm.MAZES:
        planner = MazePlanner(maze)
        pairs = [(dm.START_CELL, dm.EVAL_GOAL_CELL[maze]), *dm.PLAY_PAIRS.get(maze, ())]
        for start, goal in pairs:
            goal_xy = dm.cell_to_xy(maze, goal) + rng.uniform(-1, 1, 2)
            ctrl = WaypointController(planner, goal_xy, rng)
            xy = dm.cell_to_xy(maze, start)
            for _ in range(2000):
                step = ctrl.target(xy) - xy
                xy = xy + step * min(1.0, 0.2 / max(np.linalg.norm(step), 1e-9))
                assert dm.maze_grid(maze)[dm.xy_to_cell(maze, xy)] == 0, (maze, start, goal, xy)
                if np.linalg.norm(xy - goal_xy) < 0.45:
                    break
            else:
                pytest.fail(f"{maze}: {start} -> {goal} never reached")


needs_robotics = pytest.mark.skipif(importlib.util.find_spec("gymnasium_robotics") is None,
                                    reason="needs gymnasium-robotics (pip install 'modhub[gym]')")


@pytest.mark.gym
@needs_robotics
def test_reflection_commutes_with_ant_physics() -> None:
    """Mirroring state and action, then stepping, equals stepping, then mirroring (Ant-v5, open floor)."""
    from gymnasium.envs.mujoco.ant_v5 import AntEnv

    a_env, b_env = (AntEnv(exclude_current_positions_from_observation=False,
                           include_cfrc_ext_in_observation=False) for _ in range(2))
    a_env.reset(seed=1)
    b_env.reset(seed=2)
    rng = np.random.default_rng(0)
    for _ in range(20):
        a_env.step(rng.uniform(-1, 1, 8))
    s = dm.mirror_ant_state(np.r_[a_env.data.qpos, a_env.data.qvel])
    b_env.set_state(s[:15], s[15:])
    for _ in range(10):
        act = rng.uniform(-1, 1, 8)
        a_env.step(act)
        b_env.step(dm.mirror_ant_action(act))
        np.testing.assert_allclose(dm.mirror_ant_state(np.r_[a_env.data.qpos, a_env.data.qvel]),
                                   np.r_[b_env.data.qpos, b_env.data.qvel], atol=1e-9)


def _d4rl_layout_rollout(maze: str, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """A random-action rollout from D4RL's start, in D4RL's own frame: the v5 maze with its rows reversed
    (D4RL's rows grow along +y) and the origin moved to the start cell. No modhub frame code involved."""
    import gymnasium as gym
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    grid = [list(r) for r in dm.MAZES[maze][::-1]]
    rows, cols = len(grid), len(grid[0])
    env = gym.make(dm.COLLECTION_ENV[maze], maze_map=grid, continuing_task=True,
                   include_cfrc_ext_in_observation=False).unwrapped
    env.reset(seed=0, options={"reset_cell": np.array([rows - 2, 1]), "goal_cell": np.array([rows - 2, 2])})
    rng = np.random.default_rng(0)
    obs, acts = [], []
    for _ in range(steps):
        s = np.r_[env.ant_env.data.qpos, env.ant_env.data.qvel]
        s[0] += cols * 2.0 - 6.0  # the start cell's centre is D4RL's origin
        s[1] += rows * 2.0 - 6.0
        obs.append(s)
        acts.append(rng.uniform(-1, 1, 8))
        env.step(acts[-1])
    return np.asarray(obs, np.float32), np.asarray(acts, np.float32)


@pytest.mark.gym
@needs_robotics
def test_d4rl_antmaze_file_imports_into_the_v5_maze_exactly(tmp_path: Path) -> None:
    """States and actions of a D4RL-layout file step like themselves in gymnasium-robotics' maze."""
    from modhub.eval.antmaze import make_collection_env

    obs, acts = _d4rl_layout_rollout("medium", 120)
    assert np.abs(obs[0, :2]).max() < 1.0  # D4RL's start is near its origin
    path = tmp_path / "antmaze-medium-play-v2.hdf5"
    with h5py.File(path, "w") as f:
        f["observations"], f["actions"] = obs, acts
        f["rewards"] = np.zeros(len(obs), np.float32)
        f["terminals"] = np.zeros(len(obs), np.float32)  # float32 0/1, as in the relabelled v2 files
        f["timeouts"] = np.r_[np.zeros(len(obs) - 1, bool), True]
        f["infos/goal"] = np.tile(np.float32([20.0, 20.0]), (len(obs), 1))
    ds = load_d4rl_hdf5(path)
    assert ds.env_id == "D4RLAntMaze_Medium-v5" and len(ds) == len(obs) - 1
    assert ds.metadata["domain"] == "antmaze" and ds.metadata["goal_radius"] == 0.5
    assert ds.metadata["goals_v5"] == [[10.0, -10.0]]
    assert dm.xy_to_cell("medium", ds.observations[0, :2]) == dm.START_CELL
    env = make_collection_env("medium")
    env.reset(seed=0)
    ant = env.unwrapped.ant_env
    for t in range(0, len(ds), 7):
        ant.set_state(ds.observations[t, :15].astype(np.float64), ds.observations[t, 15:].astype(np.float64))
        nxt, *_ = env.step(ds.actions[t])
        np.testing.assert_allclose(nxt, ds.next_observations[t], atol=1e-4)
    with h5py.File(path, "a") as f:  # an unmirrored action would not reproduce it: the check can fail
        del f["actions"]
        f["actions"] = dm.mirror_ant_action(acts).astype(np.float32)
    wrong = load_d4rl_hdf5(path)
    ant.set_state(wrong.observations[3, :15].astype(np.float64), wrong.observations[3, 15:].astype(np.float64))
    nxt, *_ = env.step(wrong.actions[3])
    assert np.abs(nxt - wrong.next_observations[3]).max() > 1e-3


def _write_minari(root: Path, dataset_id: str, episodes: list[dict[str, np.ndarray]], obs_space: dict) -> Path:
    data = root / "data"
    data.mkdir(parents=True)
    meta = {"dataset_id": dataset_id, "total_episodes": len(episodes),
            "total_steps": sum(len(e["actions"]) for e in episodes), "data_format": "hdf5",
            "observation_space": json.dumps(obs_space),
            "action_space": json.dumps({"type": "Box", "dtype": "float32", "shape": [episodes[0]["actions"].shape[1]]}),
            "env_spec": json.dumps({"id": "AntMaze_UMaze-v4" if "antmaze" in dataset_id else "AdroitHandPen-v1"}),
            "minari_version": "0.5.4"}
    (data / "metadata.json").write_text(json.dumps(meta))
    with h5py.File(data / "main_data.hdf5", "w") as f:
        for i, ep in enumerate(episodes):
            g = f.create_group(f"episode_{i}")
            for key, val in ep.items():
                g[key] = val
    return root


@pytest.mark.gym
@needs_robotics
def test_minari_antmaze_goal_dict_is_flattened_and_checked_against_infos(tmp_path: Path) -> None:
    from modhub.eval.antmaze import make_collection_env

    env = make_collection_env("umaze")
    inner = env.unwrapped
    d, _ = inner.reset(seed=3)
    rng = np.random.default_rng(1)
    ob, ag, dg, qpos, qvel, acts = [], [], [], [], [], []
    for _ in range(30):
        ob.append(d["observation"])
        ag.append(d["achieved_goal"])
        dg.append(d["desired_goal"])
        qpos.append(inner.ant_env.data.qpos.copy())
        qvel.append(inner.ant_env.data.qvel.copy())
        acts.append(rng.uniform(-1, 1, 8))
        d, *_ = inner.step(acts[-1])
    for lst, v in ((ob, d["observation"]), (ag, d["achieved_goal"]), (dg, d["desired_goal"]),
                   (qpos, inner.ant_env.data.qpos.copy()), (qvel, inner.ant_env.data.qvel.copy())):
        lst.append(v)
    ep = {"observations/observation": np.array(ob), "observations/achieved_goal": np.array(ag),
          "observations/desired_goal": np.array(dg), "actions": np.array(acts, np.float32),
          "rewards": np.zeros(30), "terminations": np.zeros(30, bool), "truncations": np.r_[np.zeros(29, bool), True],
          "infos/qpos": np.array(qpos), "infos/qvel": np.array(qvel)}
    space = {"type": "Dict", "subspaces": {k: {"type": "Box", "shape": [n]} for k, n in
                                           (("observation", 27), ("achieved_goal", 2), ("desired_goal", 2))}}
    root = _write_minari(tmp_path / "umaze-v1", "D4RL/antmaze/umaze-v1", [ep], space)
    ds = load_minari(root)
    assert ds.env_id == "D4RLAntMaze_UMaze-v5" and len(ds) == 30 and ds.obs_dim == 29
    np.testing.assert_allclose(ds.observations, np.c_[np.array(ag), np.array(ob)][:30], atol=1e-6)
    np.testing.assert_allclose(ds.observations[:, :15], np.array(qpos)[:30], atol=1e-6)  # Minari's qpos layout
    bad = dict(ep)
    bad["infos/qpos"] = np.array(qpos)[:, ::-1].copy()
    root2 = _write_minari(tmp_path / "bad-v1", "D4RL/antmaze/umaze-v1", [bad], space)
    with pytest.raises(DatasetFormatError, match="infos/qpos: does not equal"):
        load_minari(root2)


def test_adroit_files_map_onto_gymnasium_robotics_ids(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    n = 20
    path = tmp_path / "pen-human-v1.hdf5"
    with h5py.File(path, "w") as f:
        f["observations"] = rng.normal(size=(n, 45)).astype(np.float32)
        f["actions"] = rng.uniform(-1, 1, (n, 24)).astype(np.float32)
        f["rewards"] = rng.normal(size=n).astype(np.float32)
        f["terminals"] = np.zeros(n, bool)
        f["timeouts"] = np.r_[np.zeros(n - 1, bool), True]
    ds = load_d4rl_hdf5(path)
    assert ds.env_id == "AdroitHandPen-v1" and ds.metadata["family"] == "pen" and ds.metadata["level"] == "human"
    ep = {"observations": rng.normal(size=(n + 1, 45)), "actions": rng.uniform(-1, 1, (n, 24)).astype(np.float32),
          "rewards": np.zeros(n), "terminations": np.zeros(n, bool), "truncations": np.r_[np.zeros(n - 1, bool), True]}
    root = _write_minari(tmp_path / "expert-v2", "D4RL/pen/expert-v2", [ep], {"type": "Box", "shape": [45]})
    ms = load_minari(root)
    assert ms.env_id == "AdroitHandPen-v1" and ms.metadata["level"] == "expert" and len(ms) == n


@pytest.mark.gym
@needs_robotics
def test_adroit_envs_have_d4rls_dimensions() -> None:
    from modhub.eval.envs import env_spec

    dims = {family: (s.obs_dim, s.act_dim) for family, s in
            ((f, env_spec(eid)) for f, eid in dm.ADROIT_ENVS.items())}
    assert dims == {"pen": (45, 24), "door": (39, 28), "hammer": (46, 26), "relocate": (39, 30)}  # D4RL's v1 layouts
