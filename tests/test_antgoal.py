"""The goal-reaching ant (modhub.eval.antgoal) and its behaviour-training command, on a tiny budget."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
import torch

from modhub.errors import ConfigError

gym = pytest.importorskip("gymnasium")
pytestmark = pytest.mark.gym


@pytest.mark.parametrize("env_id", ["ModhubAntGoal-v0", "ModhubAntGoal-v1"])
def test_observation_is_antmaze_frame_plus_relative_target(env_id: str) -> None:
    from modhub.eval.envs import make_env

    env = make_env(env_id)
    obs, _ = env.reset(seed=5)
    ant = env.unwrapped.ant
    qpos, qvel = ant.data.qpos.copy(), ant.data.qvel.copy()
    assert obs.shape == (29,)
    np.testing.assert_allclose(obs[:13], qpos[2:15])
    np.testing.assert_allclose(obs[13:27], qvel[:14])
    np.testing.assert_allclose(obs[27:], env.unwrapped.target - qpos[:2])
    assert 1.0 <= np.linalg.norm(obs[27:]) <= 6.0
    again, _ = make_env(env_id).reset(seed=5)
    np.testing.assert_array_equal(obs, again)  # one seed fixes reset noise and target


def test_v1_scales_the_progress_reward_by_ten_and_v0_is_unchanged() -> None:
    """One hand-computed step in each version: same physics, progress term x10 in v1 only."""
    from modhub.eval.antgoal import ANT_GOAL_ID
    from modhub.eval.envs import make_env

    assert ANT_GOAL_ID == "ModhubAntGoal-v1"
    action = np.full(8, 0.3, np.float32)
    rewards, progress = {}, {}
    for env_id, scale in (("ModhubAntGoal-v0", 1.0), ("ModhubAntGoal-v1", 10.0)):
        env = make_env(env_id)
        env.reset(seed=0)
        inner = env.unwrapped
        assert inner.progress_scale == scale and env.spec.kwargs["progress_scale"] == scale  # in the spec
        before = float(np.linalg.norm(inner.target - inner.ant.data.qpos[:2]))
        _, r, _, _, info = env.step(action)
        after = float(np.linalg.norm(inner.target - inner.ant.data.qpos[:2]))
        assert not info["success"] and info["distance"] == pytest.approx(after)
        # Ant-v5: dt = 5 x 0.01 s, survive bonus 1, control cost 0.5 * |a|^2 = 0.5 * 8 * 0.09
        expected = scale * (before - after) / 0.05 + 1.0 - 0.36 + info["reward_contact"]
        assert r == pytest.approx(expected, abs=1e-6)
        assert info["reward_progress"] == pytest.approx(scale * (before - after) / 0.05, abs=1e-9)
        rewards[env_id], progress[env_id] = r, before - after
    assert progress["ModhubAntGoal-v0"] == progress["ModhubAntGoal-v1"] != 0.0  # the same step
    assert rewards["ModhubAntGoal-v1"] - rewards["ModhubAntGoal-v0"] == pytest.approx(
        9.0 * progress["ModhubAntGoal-v0"] / 0.05, abs=1e-9)
    with pytest.raises(ValueError, match="progress_scale > 0"):
        make_env("ModhubAntGoal-v1", progress_scale=0.0)


def test_reaching_the_target_pays_the_bonus_and_moves_the_target() -> None:
    from modhub.eval.antgoal import ANT_GOAL_ID
    from modhub.eval.envs import make_env

    env = make_env(ANT_GOAL_ID)
    env.reset(seed=0)
    inner = env.unwrapped
    zero = np.zeros(8, np.float32)
    _, r_far, *_ = env.step(zero)
    inner.target = inner.ant.data.qpos[:2].copy() + np.array([0.1, 0.0])  # put the target under the torso
    obs, r_near, _, _, info = env.step(zero)
    assert info["success"] and info["goals_reached"] == 1
    assert r_near - r_far == pytest.approx(10.0, abs=2.0)  # the bonus, plus a small progress difference
    assert np.linalg.norm(obs[27:]) >= 1.0  # a new target was drawn around the torso


def test_training_command_starts_checkpoints_and_resumes_exactly(tmp_path: Path) -> None:
    """The launch command (v1, --preset antgoal) on a tiny budget: a split run equals a straight one.

    Stopped at 300 steps and resumed; --set overrides the preset, and config.json records both.
    """
    import json

    from modhub.behaviour.sac import load_actor
    from modhub.behaviour.trainer import CHECKPOINT_DIR, CHECKPOINTS, PRESETS, BehaviourConfig, main, snapshot_steps
    from modhub.config import latest_checkpoint

    small = ["--set", "hidden=[16,16]", "--set", "start_steps=100", "--set", "batch_size=16",
             "--set", "eval_every=300", "--set", "eval_episodes=1", "--set", "snapshot_every=200",
             "--set", "log_every=10000"]
    base = ["train", "--env", "ModhubAntGoal-v1", "--seed", "0", "--preset", "antgoal", *small]
    main([*base, "--steps", "600", "--root", str(tmp_path / "straight")])
    main([*base, "--steps", "300", "--root", str(tmp_path / "split")])
    run = tmp_path / "split" / "ModhubAntGoal-v1-seed0"
    last = latest_checkpoint(run / CHECKPOINT_DIR, CHECKPOINTS)
    assert last is not None and (run / "curve.csv").exists()
    cfg = BehaviourConfig.model_validate_json((run / "config.json").read_text())
    assert cfg.hidden == (16, 16) and cfg.start_steps == 100  # --set wins over the preset
    assert (cfg.env_steps_per_update, cfg.action_noise, cfg.gamma, cfg.tau, cfg.auto_alpha, cfg.alpha) == (
        8, 0.3, 0.991, 0.03, True, 0.1) and PRESETS["antgoal"]["hidden"] == (256,) * 4
    state = json.loads((last / "state.json").read_text())
    assert state["timing"]["updates"] == cfg.updates_at(state["step"]) == (state["step"] - 100) // 8 + 1
    main([*base, "--steps", "600", "--root", str(tmp_path / "split")])
    a = dict(snapshot_steps(tmp_path / "straight" / "ModhubAntGoal-v1-seed0"))
    b = dict(snapshot_steps(run))
    assert sorted(a) == sorted(b) and max(a) >= 600
    sa, sb = load_actor(a[max(a)]).state_dict(), load_actor(b[max(b)]).state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    straight_curve = tmp_path / "straight" / "ModhubAntGoal-v1-seed0" / "curve.csv"
    assert (run / "curve.csv").read_text() == straight_curve.read_text()
    with pytest.raises(ConfigError, match="different config"):  # resuming needs the same --preset and --set
        main(["train", "--env", "ModhubAntGoal-v1", "--seed", "0", *small, "--steps", "900",
              "--root", str(tmp_path / "split")])
    with pytest.raises(ConfigError, match="cannot set"):
        main([*base, "--steps", "900", "--root", str(tmp_path / "x"), "--set", "seed=3"])


@pytest.mark.skipif(importlib.util.find_spec("gymnasium_robotics") is None, reason="needs gymnasium-robotics")
def test_ship_measures_in_the_maze_and_writes_a_loadable_recipe(tmp_path: Path) -> None:
    """`antmaze ship` on a tiny run: the shipped actor and recipe are what `data make antmaze-*` loads."""
    import json

    from modhub.behaviour import antmaze
    from modhub.behaviour.trainer import main, parse_changes, snapshot_steps

    small = ["--set", "hidden=[16,16]", "--set", "start_steps=100", "--set", "batch_size=16",
             "--set", "eval_every=1000", "--set", "eval_episodes=1", "--set", "snapshot_every=500",
             "--set", "log_every=10000"]
    # trains to the first episode's end (1000 steps unless the ant falls): one evaluation, snapshots at 500, 1000
    main(["train", "--env", "ModhubAntGoal-v1", "--seed", "1", *small, "--steps", "300", "--root", str(tmp_path)])
    run = tmp_path / "ModhubAntGoal-v1-seed1"
    logs: list[str] = []
    recipe = antmaze.ship(run, tries=1, episodes=1, mazes=("umaze",), assets_dir=tmp_path / "assets",
                          bench_dir=tmp_path / "bench", log=logs.append)
    entry = recipe["policies"][antmaze.POLICY_LEVEL]
    last = snapshot_steps(run)[-1][0]
    assert last >= 500 and entry["step"] == last and set(entry["measured"]["success_rate"]) == {"umaze"}
    assert len(logs) == 2 and (tmp_path / "bench" / f"{run.name}.csv").exists()
    actor, loaded = antmaze.goal_policy(tmp_path / "assets")
    assert loaded["sha256"] == entry["sha256"] and actor.config.hidden == (16, 16)
    stored = json.loads((tmp_path / "assets" / "antgoal.json").read_text())
    train_cmd = stored["command"].split("  &&  ")[0].split()
    assert train_cmd[:7] == ["python", "-m", "modhub.behaviour.trainer", "train", "--env", "ModhubAntGoal-v1",
                             "--seed"]
    assert stored["env_id"] == "ModhubAntGoal-v1" and stored["env_kwargs"] == {"progress_scale": 10.0}
    sets = [train_cmd[i + 1] for i, a in enumerate(train_cmd) if a == "--set"]
    assert parse_changes(sets)["hidden"] == [16, 16]  # the recorded command remakes this run's config
    ds = antmaze.make_dataset("antmaze-umaze", size=50, assets_dir=tmp_path / "assets")
    assert ds.metadata["behaviour_policy"]["sha256"] == entry["sha256"] and len(ds) == 50
    assert ds.metadata["behaviour_policy"]["train_env_kwargs"] == {"progress_scale": 10.0}
    shown = antmaze.picture(ds, tmp_path / "pics" / "umaze.png", ref="dataset/antmaze-umaze-n50:v1")
    assert (tmp_path / "pics" / "umaze.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert json.loads((tmp_path / "pics" / "umaze.json").read_text()) == shown
    assert shown["size"] == 50 and shown["goal_reached_rate"] == ds.metadata["goal_reached_rate"]
    assert shown["ref"] == "dataset/antmaze-umaze-n50:v1" and shown["png"] == "umaze.png"


def test_episode_bounds_split_where_the_next_row_starts_elsewhere() -> None:
    """Three episodes: one ends on a goal row (terminal, no timeout), one at a timeout, one at the end."""
    from modhub.behaviour.antmaze import episode_bounds
    from modhub.data.dataset import OfflineDataset

    obs = np.array([[0.0], [1.0], [2.0], [10.0], [11.0], [20.0], [21.0]], dtype=np.float32)
    nxt = np.array([[1.0], [2.0], [3.0], [11.0], [12.0], [21.0], [22.0]], dtype=np.float32)
    n = len(obs)
    rewards = np.array([0, 0, 1, 0, 0, 0, 0], dtype=np.float32)
    timeouts = np.array([0, 0, 0, 0, 1, 0, 0], dtype=bool)
    ds = OfflineDataset(observations=obs, actions=np.zeros((n, 1), np.float32), rewards=rewards,
                        next_observations=nxt, terminals=rewards > 0, timeouts=timeouts, env_id="Toy-v0")
    starts, ends = episode_bounds(ds)
    assert starts.tolist() == [0, 3, 5] and ends.tolist() == [2, 4, 6]
