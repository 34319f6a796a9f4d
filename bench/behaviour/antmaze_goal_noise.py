"""Why the AntMaze evaluation env narrows v5's goal noise: a policy that cannot see the goal, at two noise levels.

The 29-vector holds no goal, so a policy learned from data goes where the data's rewards were: the goal
cell's centre. This drives the shipped goal-reaching ant (deterministic, with the maze planner) to that
centre in D4RLAntMaze_UMaze-v5 and counts the episodes that end at the env's own goal, under v5's default
noise (±1 m, ``position_noise_range`` 0.25) and under the evaluation env's (±0.1 m, 0.025):

    python bench/behaviour/antmaze_goal_noise.py --episodes 12
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np
import torch

from modhub.behaviour.antmaze import eval_goal_xy, goal_policy
from modhub.data.domains import EVAL_ENV
from modhub.eval.antmaze import (
    EVAL_POSITION_NOISE,
    MazePlanner,
    WaypointController,
    policy_observation,
    register_antmaze_envs,
)


def blind_success(noise: float, episodes: int, maze: str = "umaze") -> tuple[int, list[float]]:
    """Episodes (of ``episodes``) that reach the env's goal when aimed at the goal cell's centre; goal offsets."""
    register_antmaze_envs(gym)
    actor, _ = goal_policy()
    env = gym.make(EVAL_ENV[maze])
    env.unwrapped.position_noise_range = noise
    centre, hits, offsets = eval_goal_xy(maze), 0, []
    for ep in range(episodes):
        obs, _ = env.reset(seed=1000 + ep)
        offsets.append(float(np.linalg.norm(env.unwrapped.goal - centre)))
        ctrl = WaypointController(MazePlanner(maze), centre, np.random.default_rng(ep))
        while True:
            with torch.no_grad():
                x = torch.as_tensor(policy_observation(obs, ctrl.target(obs[:2])), dtype=torch.float32)
                action = actor.deterministic(x).numpy()
            obs, reward, terminated, truncated, _ = env.step(np.clip(action, -1.0, 1.0))
            if terminated or truncated:
                hits += int(reward > 0)
                break
    env.close()
    return hits, offsets


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--episodes", type=int, default=12)
    args = parser.parse_args()
    for label, noise in (("v5 default (±1 m)", 0.25), ("evaluation env (±0.1 m)", EVAL_POSITION_NOISE)):
        hits, offsets = blind_success(noise, args.episodes)
        print(f"{label}: {hits}/{args.episodes} reached; goal offsets from the centre {np.round(offsets, 2).tolist()}")


if __name__ == "__main__":
    main()
