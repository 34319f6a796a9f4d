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


def test_observation_is_antmaze_frame_plus_relative_target() -> None:
    from modhub.eval.antgoal import ANT_GOAL_ID
    from modhub.eval.envs import make_env

    env = make_env(ANT_GOAL_ID)
    obs, _ = env.reset(seed=5)
    ant = env.unwrapped.ant
    qpos, qvel = ant.data.qpos.copy(), ant.data.qvel.copy()
    assert obs.shape == (29,)
    np.testing.assert_allclose(obs[:13], qpos[2:15])
    np.testing.assert_allclose(obs[13:27], qvel[:14])
    np.testing.assert_allclose(obs[27:], env.unwrapped.target - qpos[:2])
    assert 1.0 <= np.linalg.norm(obs[27:]) <= 6.0
    again, _ = make_env(ANT_GOAL_ID).reset(seed=5)
    np.testing.assert_array_equal(obs, again)  # one seed fixes reset noise and target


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
    """The LAUNCH.md command on a tiny budget: stopped at 300 steps and resumed equals one straight run."""
    from modhub.behaviour.sac import load_actor
    from modhub.behaviour.trainer import CHECKPOINT_DIR, CHECKPOINTS, main, snapshot_steps
    from modhub.config import latest_checkpoint

    small = ["--set", "hidden=[16,16]", "--set", "start_steps=100", "--set", "batch_size=16",
             "--set", "eval_every=300", "--set", "eval_episodes=1", "--set", "snapshot_every=200",
             "--set", "log_every=10000"]
    base = ["train", "--env", "ModhubAntGoal-v0", "--seed", "0", *small]
    main([*base, "--steps", "600", "--root", str(tmp_path / "straight")])
    main([*base, "--steps", "300", "--root", str(tmp_path / "split")])
    run = tmp_path / "split" / "ModhubAntGoal-v0-seed0"
    assert latest_checkpoint(run / CHECKPOINT_DIR, CHECKPOINTS) is not None and (run / "curve.csv").exists()
    main([*base, "--steps", "600", "--root", str(tmp_path / "split")])
    a = dict(snapshot_steps(tmp_path / "straight" / "ModhubAntGoal-v0-seed0"))
    b = dict(snapshot_steps(run))
    assert sorted(a) == sorted(b) and max(a) >= 600
    sa, sb = load_actor(a[max(a)]).state_dict(), load_actor(b[max(b)]).state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    straight_curve = tmp_path / "straight" / "ModhubAntGoal-v0-seed0" / "curve.csv"
    assert (run / "curve.csv").read_text() == straight_curve.read_text()
    with pytest.raises(ConfigError, match="different config"):  # resuming needs the same --set
        main(["train", "--env", "ModhubAntGoal-v0", "--seed", "0", "--steps", "900",
              "--root", str(tmp_path / "split")])
    with pytest.raises(ConfigError, match="cannot set"):
        main([*base, "--steps", "900", "--root", str(tmp_path / "x"), "--set", "seed=3"])


@pytest.mark.skipif(importlib.util.find_spec("gymnasium_robotics") is None, reason="needs gymnasium-robotics")
def test_ship_measures_in_the_maze_and_writes_a_loadable_recipe(tmp_path: Path) -> None:
    """`antmaze ship` on a tiny run: the shipped actor and recipe are what `data make antmaze-*` loads."""
    import json

    from modhub.behaviour import antmaze
    from modhub.behaviour.trainer import main, parse_changes

    small = ["--set", "hidden=[16,16]", "--set", "start_steps=100", "--set", "batch_size=16",
             "--set", "eval_every=300", "--set", "eval_episodes=1", "--set", "snapshot_every=150",
             "--set", "log_every=10000"]
    main(["train", "--env", "ModhubAntGoal-v0", "--seed", "1", *small, "--steps", "300", "--root", str(tmp_path)])
    run = tmp_path / "ModhubAntGoal-v0-seed1"
    logs: list[str] = []
    recipe = antmaze.ship(run, tries=1, episodes=1, mazes=("umaze",), assets_dir=tmp_path / "assets",
                          bench_dir=tmp_path / "bench", log=logs.append)
    entry = recipe["policies"][antmaze.POLICY_LEVEL]
    assert entry["step"] == 300 and set(entry["measured"]["success_rate"]) == {"umaze"}  # the last snapshot
    assert len(logs) == 2 and (tmp_path / "bench" / f"{run.name}.csv").exists()
    actor, loaded = antmaze.goal_policy(tmp_path / "assets")
    assert loaded["sha256"] == entry["sha256"] and actor.config.hidden == (16, 16)
    stored = json.loads((tmp_path / "assets" / "antgoal.json").read_text())
    train_cmd = stored["command"].split("  &&  ")[0].split()
    assert train_cmd[:7] == ["python", "-m", "modhub.behaviour.trainer", "train", "--env", "ModhubAntGoal-v0",
                             "--seed"]
    sets = [train_cmd[i + 1] for i, a in enumerate(train_cmd) if a == "--set"]
    assert parse_changes(sets)["hidden"] == [16, 16]  # the recorded command remakes this run's config
    ds = antmaze.make_dataset("antmaze-umaze", size=50, assets_dir=tmp_path / "assets")
    assert ds.metadata["behaviour_policy"]["sha256"] == entry["sha256"] and len(ds) == 50
