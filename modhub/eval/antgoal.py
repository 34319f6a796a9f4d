"""The goal-reaching Ant that AntMaze data is made with: Ant-v5 walking to a relative (x, y) target.

D4RL made its AntMaze datasets (and Minari remade them) by driving a goal-reaching SAC ant with a
waypoint planner over the maze grid: the ant policy only ever sees its own body state and the
vector from its torso to the *next waypoint*, and was trained in an open arena on random targets.
This is that arena, written for modhub (it is not Minari's ``GoalReachAnt``):

- physics: gymnasium's Ant-v5 (the same ``ant.xml``, frame skip 5 and contact model that
  ``AntMaze_*-v5`` builds its ant from), contact forces left out of the observation;
- observation (29): ``qpos[2:15]`` (13) + ``qvel`` (14), exactly ``AntMaze_*-v5``'s 27-dimensional
  ``observation`` with ``include_cfrc_ext_in_observation=False``, then ``target - torso_xy`` (2).
  In a maze the last two entries are ``waypoint - achieved_goal``, so the policy runs unchanged;
- reward: Ant-v5's terms with the forward velocity replaced by ``progress_scale`` times the speed
  *towards the target*, ``(d_before - d_after) / dt``, plus ``goal_bonus`` each time the torso
  comes within ``goal_radius``; then a new target is drawn around the torso. Following a chain of
  waypoints whose target jumps whenever one is reached is what the planner asks of the policy, so
  the training episodes practise exactly that;
- targets: uniform direction, distance uniform in ``[min_distance, max_distance]`` from the torso
  (an adjacent maze cell's centre is 0-6.3 m away from anywhere in the current cell at the
  maze's 4 m scale); episodes end when the ant is unhealthy (Ant-v5's rule: it flipped or
  jumped) or after 1000 steps.

Versions (:data:`ANT_GOAL_VERSIONS`), each registered with its own ``progress_scale``:

- ``ModhubAntGoal-v0``: ``progress_scale=1``. Its SAC run (133k updates) learned only to stand
  still (deterministic return ~800, about the survive bonus of 1 per step): a slow, turning walk
  earns progress reward of the same order as standing's bonus and costs control effort;
- ``ModhubAntGoal-v1`` (:data:`ANT_GOAL_ID`, what the AntMaze datasets use): ``progress_scale=10``,
  the factor Minari's goal-reaching ant uses for the same reason ("the average velocity is slower
  than in the original env due to the need to turn"). Minari rewards the torso's mean velocity
  dotted with the unit vector to the goal; this keeps the distance difference, which agrees with it
  to first order in the step's displacement and is a potential-based shaping term: over any stretch
  its sum is exactly the distance closed (divided by ``dt``), so no motion can earn progress without
  getting nearer (orbiting, jitter), and the target jump after a success pays nothing.

Registered with gymnasium by :func:`register_modhub_envs` (done by
:func:`modhub.eval.envs.make_env`), so the behaviour trainer trains it like any MuJoCo task.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np

#: every registered version and its constructor arguments; add a version (never edit one) whenever
#: the observation, reward or target rule changes, because a trained policy (and a resumed run) is
#: only valid for the environment it learned in.
ANT_GOAL_VERSIONS: dict[str, dict[str, float]] = {
    "ModhubAntGoal-v0": {"progress_scale": 1.0},
    "ModhubAntGoal-v1": {"progress_scale": 10.0},
}
#: the current version: what the AntMaze datasets' policy is trained, shipped and made with
ANT_GOAL_ID = "ModhubAntGoal-v1"
ANT_GOAL_MAX_STEPS = 1000
DEFAULT_PROGRESS_SCALE = 10.0


def _ant_goal_env_class() -> type:
    """Build the env class on demand: gymnasium and MuJoCo are an optional extra."""
    import gymnasium as gym
    from gymnasium.envs.mujoco.ant_v5 import AntEnv

    class AntGoalEnv(gym.Env):
        """Ant-v5 rewarded for walking to a target that moves on each time it is reached."""

        # a class attribute (gymnasium reads it from the class), which gymnasium's Env declares without ClassVar
        metadata: ClassVar[dict[str, Any]] = {  # type: ignore[misc]
            "render_modes": ["human", "rgb_array", "depth_array"], "render_fps": 20,
        }

        def __init__(self, *, min_distance: float = 1.0, max_distance: float = 6.0, goal_radius: float = 0.5,
                     goal_bonus: float = 10.0, progress_scale: float = DEFAULT_PROGRESS_SCALE,
                     render_mode: str | None = None) -> None:
            if not 0 <= min_distance <= max_distance or goal_radius <= 0:
                raise ValueError(f"need 0 <= min_distance ({min_distance}) <= max_distance ({max_distance}) "
                                 f"and goal_radius > 0 ({goal_radius})")
            if not progress_scale > 0:
                raise ValueError(f"need progress_scale > 0, got {progress_scale}")
            self.ant = AntEnv(exclude_current_positions_from_observation=False,
                              include_cfrc_ext_in_observation=False, render_mode=render_mode)
            self.min_distance, self.max_distance = float(min_distance), float(max_distance)
            self.goal_radius, self.goal_bonus = float(goal_radius), float(goal_bonus)
            self.progress_scale = float(progress_scale)
            self.render_mode = render_mode
            self.action_space = self.ant.action_space
            self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(29,), dtype=np.float64)
            self.target = np.zeros(2)
            self.goals_reached = 0

        def _draw_target(self, xy: np.ndarray) -> np.ndarray:
            angle = self.np_random.uniform(0.0, 2 * np.pi)
            dist = self.np_random.uniform(self.min_distance, self.max_distance)
            return xy + dist * np.array([np.cos(angle), np.sin(angle)])

        def _obs(self, ant_obs: np.ndarray) -> np.ndarray:
            return np.concatenate([ant_obs[2:], self.target - ant_obs[:2]])

        def reset(
            self, *, seed: int | None = None, options: dict[str, Any] | None = None
        ) -> tuple[np.ndarray, dict[str, Any]]:
            super().reset(seed=seed)
            # one seed drives both streams: the ant's reset noise and the targets
            ant_obs, info = self.ant.reset(seed=None if seed is None else int(self.np_random.integers(2**31)))
            self.target = self._draw_target(ant_obs[:2])
            self.goals_reached = 0
            return self._obs(ant_obs), info | {"goals_reached": 0, "success": False}

        def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
            before = float(np.linalg.norm(self.target - self.ant.data.qpos[:2]))
            # gymnasium's AntEnv is unannotated
            ant_obs, _, terminated, truncated, info = self.ant.step(action)  # type: ignore[no-untyped-call]
            after = float(np.linalg.norm(self.target - ant_obs[:2]))
            progress = self.progress_scale * (before - after) / self.ant.dt
            reward = progress + info["reward_survive"] + info["reward_ctrl"] + info["reward_contact"]
            success = after <= self.goal_radius
            if success:
                reward += self.goal_bonus
                self.goals_reached += 1
                self.target = self._draw_target(ant_obs[:2])
            info = info | {"goals_reached": self.goals_reached, "success": success, "distance": after,
                           "reward_progress": progress}
            return self._obs(ant_obs), float(reward), bool(terminated), bool(truncated), info

        def render(self) -> Any:
            return self.ant.render()  # type: ignore[no-untyped-call]  # gymnasium's AntEnv is unannotated

        def close(self) -> None:
            self.ant.close()  # type: ignore[no-untyped-call]  # gymnasium's AntEnv is unannotated

        # MuJoCo handles for EnvSpec.from_env / video helpers
        @property
        def model(self) -> Any:
            return self.ant.model

        @property
        def data(self) -> Any:
            return self.ant.data

    return AntGoalEnv


def make_ant_goal_env(**kwargs: Any) -> Any:
    """Entry point for gymnasium's registry (see :func:`register_modhub_envs`)."""
    return _ant_goal_env_class()(**kwargs)


def register_modhub_envs(gym: Any) -> None:
    """Register modhub's own environments with gymnasium once (idempotent).

    Each version's arguments go into its gymnasium spec (``kwargs``), so the ``progress_scale`` a
    policy learned under is recorded wherever the spec is (:func:`modhub.eval.envs.env_spec`).
    """
    for env_id, kwargs in ANT_GOAL_VERSIONS.items():
        if env_id not in gym.envs.registry:
            gym.register(id=env_id, entry_point="modhub.eval.antgoal:make_ant_goal_env",
                         max_episode_steps=ANT_GOAL_MAX_STEPS, kwargs=dict(kwargs))
